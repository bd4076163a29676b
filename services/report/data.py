"""Load a run directory for the report: summary, configuration, metrics, distribution states and prunes."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from coaegis.common.distribution_log import LogError
from coaegis.services.monitor.replay import read_config, read_distribution, read_metrics, read_summary


class RunDirError(ValueError):
    """A directory is not a run directory (or holds nothing to plot)."""


@dataclass
class RunData:
    path: Path
    run_id: str
    case: str
    mode: str
    seed: int | None
    total_steps: int | None
    config: dict = field(default_factory=dict)
    """Its config.toml, nested as RunConfig.to_dict is ({"algorithm": {"n_inner": 3}, ...})."""
    summary: dict | None = None
    metrics: dict[str, np.ndarray] = field(default_factory=dict)
    states: list[dict] = field(default_factory=list)
    prunes: list[dict] = field(default_factory=list)  # the prune records of distribution.jsonl, in order

    @property
    def label(self) -> str:
        return f"{self.run_id} ({self.case}, {self.mode}, seed {self.seed})"

    @property
    def space(self) -> dict | None:
        return self.states[-1]["space"] if self.states else None

    def prune_steps(self) -> list[int]:
        return sorted({int(e["step"]) for e in self.prunes})

    @property
    def last_step(self) -> int:
        return int(self.states[-1]["step"]) if self.states else 0


def load_run(path: str | Path) -> RunData:
    path = Path(path)
    if not path.is_dir():
        raise RunDirError(f"{path}: not a directory")
    summary = read_summary(path)
    config = read_config(path)
    rows = read_metrics(path)
    try:
        log = read_distribution(path)
    except LogError as exc:
        raise RunDirError(str(exc)) from None
    states = log.states
    if not rows and not states:
        raise RunDirError(f"{path}: no metrics.csv or distribution.jsonl (not a run directory?)")
    metrics: dict[str, np.ndarray] = {}
    if rows:
        names = sorted({k for r in rows for k in r["values"]})
        metrics["step"] = np.array([r["step"] for r in rows], dtype=np.float64)
        for name in names:
            metrics[name] = np.array([r["values"].get(name, np.nan) for r in rows], dtype=np.float64)
    s = summary or {}
    mode = s.get("mode") or config.get("mode") or (states[-1]["mode"] if states else "?")
    return RunData(path=path, run_id=s.get("run") or path.name, case=s.get("case") or config.get("case") or "?",
                   mode=mode, seed=s.get("seed", config.get("seed")),
                   total_steps=s.get("total_steps") or config.get("algorithm", {}).get("total_steps"), config=config,
                   summary=summary, metrics=metrics, states=states, prunes=log.prunes)
