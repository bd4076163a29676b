"""distribution.jsonl, the optimiser's record of a run's design distribution: one JSON object a line.

A line is one of two records:

* a distribution state: the fields of the `distribution` message as the optimiser published it
  (no "kind"); its `n_prunes` counts the prunes made so far;
* a prune record, ``{"kind": "prune", "index": i, **event}``: the i-th prune event (0-based), written
  once, before the first state that counts it.

A file may instead carry, in every state, the whole prune history so far as `prune_events` (and no
`n_prunes`, no prune records), or begin so and go on with prune records (a run of that form
resumed by this code). `parse` reads every form into the same thing: the states without
`prune_events`, each with its `n_prunes`, and the prune records in index order.

A half-written last line (the run is still writing it) is left out; anything else that cannot be
read raises `LogError` naming the file, the line and what is wrong.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from dataclasses import dataclass, field
from pathlib import Path

PRUNE = "prune"
FILE_NAME = "distribution.jsonl"


class LogError(ValueError):
    """A line of distribution.jsonl cannot be read; the text names the file, the line and why."""


def prune_record(index: int, event: dict) -> dict:
    """The line of the index-th prune event."""
    return {"kind": PRUNE, "index": int(index), **event}


@dataclass
class DistributionLog:
    """What a distribution.jsonl holds: `entries` ("state" | "prune", record) in file order."""

    entries: list[tuple[str, dict]] = field(default_factory=list)

    @property
    def states(self) -> list[dict]:
        return [r for kind, r in self.entries if kind == "state"]

    @property
    def prunes(self) -> list[dict]:
        return [r for kind, r in self.entries if kind == PRUNE]


def _int_field(record: dict, name: str, where: str) -> int:
    value = record.get(name)
    if not isinstance(value, int) or isinstance(value, bool) or value < 0:
        raise LogError(f"{where}: {name!r} is {value!r}, not a non-negative integer")
    return value


def _check_prune(record: dict, expected: int, where: str) -> dict:
    index = _int_field(record, "index", where)
    if index != expected:
        raise LogError(f"{where}: prune record {index} where prune {expected} was due "
                       f"({'a record is missing' if index > expected else 'a prune written twice'})")
    _int_field(record, "step", where)
    _int_field(record, "version", where)
    for name in ("pruned", "survivors"):
        if not isinstance(record.get(name), list):
            raise LogError(f"{where}: prune record {index} has no list {name!r}")
    return record


def parse(lines: Iterable[str], path: str | Path = FILE_NAME) -> DistributionLog:
    """Read the lines of a distribution.jsonl (see the module doc); `path` names it in errors."""
    log = DistributionLog()
    n_prunes = 0
    numbered = [(n, line.strip()) for n, line in enumerate(lines, start=1)]
    numbered = [(n, line) for n, line in numbered if line]
    for position, (n, line) in enumerate(numbered):
        where = f"{path}, line {n}"
        try:
            record = json.loads(line)
        except json.JSONDecodeError as exc:
            if position == len(numbered) - 1:
                break  # the line being written right now
            raise LogError(f"{where}: not JSON ({exc.msg} at column {exc.colno})") from None
        if not isinstance(record, dict):
            raise LogError(f"{where}: a {type(record).__name__}, not a JSON object")
        kind = record.get("kind")
        if kind == PRUNE:
            log.entries.append((PRUNE, _check_prune(record, n_prunes, where)))
            n_prunes += 1
            continue
        if kind is not None:
            raise LogError(f"{where}: unknown record kind {kind!r} (a state has none, a prune record 'prune')")
        _int_field(record, "step", where)
        _int_field(record, "version", where)
        if not isinstance(record.get("components"), list) or not isinstance(record.get("space"), dict):
            raise LogError(f"{where}: a distribution state needs a 'components' list and a 'space' map")
        if "prune_events" in record:  # the whole history so far, in the state itself
            history = record.pop("prune_events")
            if not isinstance(history, list):
                raise LogError(f"{where}: 'prune_events' is not a list")
            if len(history) < n_prunes:
                raise LogError(f"{where}: the state holds {len(history)} prune events, "
                               f"{n_prunes} were read before it")
            for index in range(n_prunes, len(history)):
                event = history[index]
                if not isinstance(event, dict):
                    raise LogError(f"{where}: prune event {index} of 'prune_events' is not a JSON object")
                log.entries.append((PRUNE, _check_prune(prune_record(index, event), index, where)))
            n_prunes = len(history)
            record.setdefault("n_prunes", n_prunes)
        count = _int_field(record, "n_prunes", where)
        if count > n_prunes:
            raise LogError(f"{where}: the state counts {count} prunes, but {n_prunes} prune records precede it")
        log.entries.append(("state", record))
    return log


def read_log(path: str | Path) -> DistributionLog:
    """distribution.jsonl at `path` (an empty log when there is no such file)."""
    path = Path(path)
    if not path.exists():
        return DistributionLog()
    with open(path) as f:
        return parse(f, path)
