"""RUN_DIR/run.json, `{"run": RUN_ID}`: the run id `coaegis run` wrote, read as data."""

from __future__ import annotations

import json
from pathlib import Path


class RunJsonError(ValueError):
    """A run.json that cannot be used; the message names the file and what is wrong."""


def read_run_id(run_dir: str | Path) -> str:
    """The run id of RUN_DIR/run.json; raises RunJsonError naming the file if it is missing or
    malformed (not a JSON object with a "run" string usable as a key chunk)."""
    from coaegis.services.keys import check_chunk

    path = Path(run_dir) / "run.json"
    try:
        data = json.loads(path.read_text())
    except OSError as exc:
        raise RunJsonError(f"{path}: cannot read it ({exc.strerror or exc})") from None
    except ValueError as exc:  # JSONDecodeError and UnicodeDecodeError
        raise RunJsonError(f"{path}: not JSON ({exc})") from None
    run = data.get("run") if isinstance(data, dict) else None
    if not isinstance(run, str):
        raise RunJsonError(f"{path}: expected {{\"run\": RUN_ID}}, got {json.dumps(data)[:80]}")
    try:
        return check_chunk(run, "run id")
    except ValueError as exc:
        raise RunJsonError(f"{path}: {exc}") from None
