"""Replay a run directory through the monitor: distribution.jsonl and metrics.csv as a timeline.

The readers here are shared with the live monitor (which back-fills the reward curve from a
run directory's metrics.csv) and with `coaegis report`. A half-written last line (the run is
still writing) is skipped, never fatal; any other line of distribution.jsonl that cannot be
read raises `LogError` naming the file and the line (common/distribution_log.py, which reads
every form of the file).
"""

from __future__ import annotations

import csv
import json
import time
import tomllib
from pathlib import Path

from coaegis.common.config import ConfigError, nested
from coaegis.common import messages
from coaegis.common.distribution_log import FILE_NAME, PRUNE, DistributionLog, read_log
from coaegis.services.monitor.core import MonitorState


def read_distribution(run_dir: Path) -> DistributionLog:
    """The run directory's distribution.jsonl: its states and prune records (empty without one)."""
    return read_log(Path(run_dir) / FILE_NAME)


def read_states(run_dir: Path) -> list[dict]:
    """Every distribution state in distribution.jsonl, in file order (each counts its prunes,
    `n_prunes`; the prunes themselves are read_distribution(run_dir).prunes)."""
    return read_distribution(run_dir).states


def read_metrics(run_dir: Path) -> list[dict]:
    """metrics.csv as metrics messages: [{step, version, values {name: float}}], one per PPO update."""
    path = Path(run_dir) / "metrics.csv"
    out = []
    if not path.exists():
        return out
    with open(path, newline="") as f:
        for i, row in enumerate(csv.DictReader(f)):
            try:
                step = int(float(row.pop("step")))
                values = {k: float(v) for k, v in row.items() if k and v not in (None, "")}
            except (TypeError, ValueError):
                continue  # a partial last row
            out.append(messages.metrics(step=step, version=i + 1, values=values))
    return out


def read_summary(run_dir: Path) -> dict | None:
    try:
        return json.loads((Path(run_dir) / "summary.json").read_text())
    except (OSError, json.JSONDecodeError):
        return None


def read_config(run_dir: Path) -> dict:
    """The run directory's config.toml in the nested shape of RunConfig.to_dict (whichever
    spelling the file has; common.config.nested), or {} if there is none to read."""
    try:
        return nested(tomllib.loads((Path(run_dir) / "config.toml").read_text()))
    except (OSError, tomllib.TOMLDecodeError, ConfigError):
        return {}


def timeline(log: DistributionLog | list[dict], metrics: list[dict]) -> list[tuple[int, str, dict]]:
    """Events (step, kind, message) in run order, kind "metrics", "distribution" or "prune". The
    metrics of the update that reached step s come before the distribution states and prune
    records the optimiser wrote at s (it answers the learner's next allocation request, which
    follows the update); those keep their file order. `log` may be a list of states alone."""
    entries = log.entries if isinstance(log, DistributionLog) else [("state", s) for s in log]
    events = [(m["step"], 0, i, "metrics", m) for i, m in enumerate(metrics)]
    events += [(int(r["step"]), 1, i, PRUNE if kind == PRUNE else "distribution", r)
               for i, (kind, r) in enumerate(entries)]
    events.sort(key=lambda e: e[:3])
    return [(step, kind, msg) for step, _, _, kind, msg in events]


class ReplaySource:
    """Plays a finished (or running) run directory into a MonitorState over `duration` seconds,
    events spaced in proportion to their step; duration 0 shows the final state at once."""

    def __init__(self, run_dir: Path, duration: float = 20.0, clock=time.monotonic):
        self.run_dir = Path(run_dir)
        if not (self.run_dir / "distribution.jsonl").exists():
            raise FileNotFoundError(f"{self.run_dir}: no distribution.jsonl (not a run directory?)")
        self.events = timeline(read_distribution(self.run_dir), read_metrics(self.run_dir))
        self.summary = read_summary(self.run_dir)
        config = read_config(self.run_dir)
        self.total_steps = config.get("algorithm", {}).get("total_steps") or (self.summary or {}).get("total_steps")
        self.run_id = (self.summary or {}).get("run") or self.run_dir.name
        self.duration, self.clock = max(float(duration), 0.0), clock
        self.started: float | None = None
        self.position = 0
        last = self.events[-1][0] if self.events else 0
        self.last_step = max(last, 1)

    def new_state(self) -> MonitorState:
        state = MonitorState(run=self.run_id, total_steps=self.total_steps, source="replay")
        state.set_note(f"replay of {self.run_dir}")
        return state

    @property
    def done(self) -> bool:
        return self.position >= len(self.events)

    def poll(self, state: MonitorState) -> bool:
        """Apply every event that is due; True when the state changed."""
        now = self.clock()
        if self.started is None:
            self.started = now
        elapsed = now - self.started
        changed = False
        while self.position < len(self.events):
            step, kind, msg = self.events[self.position]
            if self.duration > 0 and elapsed < self.duration * step / self.last_step:
                break
            self.position += 1
            if kind == "metrics":
                changed |= state.apply_metrics(msg)
            elif kind == PRUNE:
                changed |= state.apply_prunes([msg])
            else:
                changed |= state.apply_distribution(msg)
        if self.done and self.summary is not None:
            changed |= state.apply_summary(self.summary)
            state.set_note(f"replay of {self.run_dir} (finished)")
        return changed

    def close(self) -> None:
        pass
