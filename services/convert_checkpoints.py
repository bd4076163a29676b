"""`coaegis convert-checkpoints RUN_DIR [RUN_DIR ...]`: a run's pickled checkpoints, as an older
coaegis wrote them, rewritten in the data-only format (common/checkpoint.py).

Reading a pickle can run any code it holds, so this is the one place coaegis unpickles a
checkpoint, and only when asked for the run directories named: it says so, and asks (or takes
--yes). Each converted file is rewritten in place, atomically, after its original bytes are kept
beside it as NAME.pt.pickle.bak; files already in the format are left alone, damaged ones are
named and left alone.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from coaegis.common import checkpoint
from coaegis.common.atomic_io import atomic_write

WARNING = ("convert-checkpoints unpickles the old checkpoints of the run directories named: a pickle can run "
           "any code it holds, so convert only run directories you trust (ones you or your own coaegis wrote).")


def pickled(path: Path) -> bool:
    """A whole torch archive whose data is more than tensors and plain containers."""
    raw = path.read_bytes()
    try:
        checkpoint.check_archive(path, raw)
        checkpoint.read_data(path, raw)
    except checkpoint.HoldsObjects:
        return True
    except checkpoint.CheckpointError:
        return False
    return False


def convert(path: Path) -> str:
    """Convert one file; returns what was done, raises CheckpointError if it cannot be."""
    import torch

    kind = checkpoint.kind_of(path)
    try:
        checkpoint.load(path, kind)
        return f"{path}: already {checkpoint.format_name(kind)}, left as it is"
    except checkpoint.CheckpointError as exc:
        if not pickled(path):
            raise
        refused = exc
    raw = path.read_bytes()
    try:
        state = torch.load(path, weights_only=False, map_location="cpu")
    except Exception as exc:  # noqa: BLE001 - an unreadable pickle fails in many ways: say how
        raise checkpoint.CheckpointError(f"{path}: cannot unpickle it ({type(exc).__name__}: {exc})") from None
    if not isinstance(state, dict):
        raise checkpoint.CheckpointError(f"{path}: holds a {type(state).__name__}, not a coaegis checkpoint") from refused
    backup = path.with_name(path.name + ".pickle.bak")
    atomic_write(backup, lambda f: f.write(raw))
    try:
        checkpoint.save(path, kind, state)
    except TypeError as exc:
        raise checkpoint.CheckpointError(f"{path}: cannot be written as data ({exc}); left as it was") from None
    checkpoint.load(path, kind)  # read back as every later resume and evaluate will
    return f"{path}: converted to {checkpoint.format_name(kind)} (the pickle kept as {backup.name})"


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="coaegis convert-checkpoints", description=__doc__.split("\n\n")[0],
                                epilog=WARNING)
    p.add_argument("run_dirs", nargs="+", metavar="RUN_DIR")
    p.add_argument("--yes", action="store_true", help="do not ask: the run directories named are trusted")
    args = p.parse_args(argv)
    dirs = [Path(d) for d in args.run_dirs]
    missing = [d for d in dirs if not (d / "checkpoints").is_dir()]
    if missing:
        sys.exit(f"error: {', '.join(map(str, missing))}: no checkpoints/ directory (not a run directory?)")
    print(WARNING, file=sys.stderr)
    if not args.yes:
        if not sys.stdin.isatty():
            sys.exit("error: not converting without confirmation: pass --yes to convert the run directories named")
        if input(f"convert the checkpoints of {', '.join(map(str, dirs))}? [y/N] ").strip().lower() not in ("y", "yes"):
            sys.exit("not converted")
    failed = 0
    for d in dirs:
        paths = checkpoint.run_checkpoints(d)
        if not paths:
            print(f"{d}: no checkpoints/*.pt")
        for path in paths:
            try:
                print(convert(path))
            except checkpoint.CheckpointError as exc:
                print(f"error: {exc}", file=sys.stderr)
                failed += 1
    sys.exit(1 if failed else 0)


if __name__ == "__main__":
    main()
