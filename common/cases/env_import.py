"""Importing the env module a run's config names (`case_params.env`, "PKG.MODULE:ENV_ID").

A run directory is data: a `PKG/MODULE.py` put into it, or into whatever directory a
`coaegis evaluate` or `--resume` is started from, must not be the code that runs. So the module
and the entry points gymnasium loads for it are imported with neither the current directory
('' or its path, which `python -m` and pytest put on sys.path) nor the run directory on sys.path:
only installed packages and PYTHONPATH supply them. The import is said on stderr, once a module.
"""

from __future__ import annotations

import importlib
import sys
from contextlib import contextmanager
from pathlib import Path

_source = {"named_by": "--env (case_params.env)", "run_dir": None}
_announced: set[str] = set()


def named_by(config_file: str | Path) -> None:
    """The env module comes from this config file: name it when importing, and keep its
    directory (the run directory) off sys.path."""
    _source["named_by"] = str(config_file)
    _source["run_dir"] = Path(config_file).parent


def _untrusted_dirs() -> set[Path]:
    dirs = {Path.cwd().resolve()}
    if _source["run_dir"] is not None:
        dirs.add(Path(_source["run_dir"]).resolve())
    return dirs


def _trusted(entry: str, untrusted: set[Path]) -> bool:
    if entry in ("", "."):
        return False
    try:
        return Path(entry).resolve() not in untrusted
    except OSError:
        return True


@contextmanager
def installed_only():
    """sys.path without the current and the run directory, for the block's imports; what the
    imported code adds to sys.path stays."""
    untrusted = _untrusted_dirs()
    saved = list(sys.path)
    sys.path[:] = [p for p in saved if _trusted(p, untrusted)]
    kept = list(sys.path)
    try:
        yield
    finally:
        added = [p for p in sys.path if p not in kept]
        sys.path[:] = saved + [p for p in added if p not in saved]


def import_env_module(module: str) -> None:
    if module not in _announced:
        _announced.add(module)
        print(f"coaegis: importing the env module {module!r} named by {_source['named_by']} "
              "(from the installed packages and PYTHONPATH, never the current or the run directory)",
              file=sys.stderr, flush=True)
    with installed_only():
        stale = sys.modules.get(module)
        if stale is not None and not _from_trusted(stale):
            raise ImportError(f"{module!r} is already imported from {getattr(stale, '__file__', '?')}, "
                              "the current or the run directory")
        importlib.import_module(module)


def _from_trusted(mod) -> bool:
    """Whether an imported module came from a sys.path entry other than the current or the run
    directory (the entry is the directory its top-level package or module lies in)."""
    where = getattr(mod, "__file__", None)
    if not where:
        return True
    root = Path(where).resolve().parent
    for _ in range(mod.__name__.count(".") + (Path(where).name == "__init__.py")):
        root = root.parent
    return root not in _untrusted_dirs()
