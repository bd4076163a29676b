"""The pure core of a study: plan the seeds x modes grid and decide what each run directory needs.

No processes here. `plan` resolves every run's configuration exactly as `coaegis run` would, so
bad input fails before anything starts; `run_state` reads a run directory and says whether it is
finished (a complete summary.json), can be resumed (checkpoints) or must start again.
"""

from __future__ import annotations

import json
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from coaegis.common.config import (GMM_ONLY_FIELDS, MODES, OUTER_LOOP_FIELDS, ConfigError, RunConfig, build_config,
                                   config_from_dict)

# What the study reads from summary.json; the learner writes them all at once, atomically, at the end.
SUMMARY_KEYS = ("case", "mode", "seed", "total_steps", "wall_time_s", "best_design", "best_eval_return",
                "final_components")
# Fields the grid sets per run: a --set of one of them would silently fight it.
GRID_FIELDS = ("case", "mode", "seed", "design")
# What `coaegis run` puts in a run directory; a directory holding none of them is not ours to delete.
RUN_DIR_MARKERS = ("run.json", "config.toml", "logs", "metrics.csv", "checkpoints")


class StudyError(ValueError):
    """Bad study input, or a run directory made with other settings; the message names the field."""


@dataclass(frozen=True)
class StudySpec:
    case: str
    seeds: tuple[int, ...]
    modes: tuple[str, ...]
    design: str = ""
    total_steps: int | None = None
    sets: tuple[str, ...] = ()  # KEY=VALUE, exactly as `coaegis run --set` takes them


@dataclass(frozen=True)
class PlannedRun:
    mode: str
    seed: int
    run_dir: Path
    config: RunConfig

    @property
    def name(self) -> str:
        return self.run_dir.name


@dataclass(frozen=True)
class RunState:
    action: str  # "skip" (finished), "resume" (has checkpoints) or "start" (new, or restart from scratch)
    why: str
    summary: dict | None = None


def run_name(case: str, mode: str, seed: int) -> str:
    return f"{case}-{mode}-s{seed}"


def seed_range(n: int, first: int = 0) -> tuple[int, ...]:
    """--seeds N means seeds 0..N-1, so growing N later reuses the runs already made; with
    --first-seed K, seeds K..K+N-1 (new seeds for a check out of sample)."""
    if n < 1:
        raise StudyError(f"--seeds: must be >= 1 (got {n})")
    if first < 0:
        raise StudyError(f"--first-seed: must be >= 0 (got {first})")
    return tuple(range(first, first + n))


def parse_modes(text: str, option: str = "--modes") -> tuple[str, ...]:
    modes = [m.strip() for m in text.split(",") if m.strip()]
    if not modes:
        raise StudyError(f"{option}: give at least one of {', '.join(MODES)}")
    for m in modes:
        if m not in MODES:
            raise StudyError(f"{option}: unknown mode {m!r} (choose from {', '.join(MODES)})")
    return tuple(dict.fromkeys(modes))


def case_of(case: str, sets: tuple[str, ...]):
    """The CaseSpec a study or sweep of `case` with these --set items runs (for the Gymnasium
    adapter, the items carry its env and design space); StudyError with the reason."""
    from coaegis.common.cases import describe_case
    from coaegis.services.cli import parse_set

    try:
        items = parse_set(list(sets))
        params = {k[len("case_params."):]: v for k, v in items.items() if k.startswith("case_params.")}
        return describe_case(case, params, int(items.get("episode_steps", 0)))
    except (ValueError, TypeError) as exc:  # ConfigError is a ValueError
        raise StudyError(str(exc)) from None


def plan(spec: StudySpec, out: Path) -> list[PlannedRun]:
    """Every run of the grid, seed-major (all modes of seed 0 first, so a study stopped early
    still compares the modes), each with its configuration resolved."""
    from coaegis.common.cases import available_cases
    from coaegis.services.cli import parse_set

    if spec.case not in available_cases():
        raise StudyError(f"CASE: unknown or not implemented case {spec.case!r} "
                         f"(available: {', '.join(available_cases())})")
    if not spec.seeds:
        raise StudyError("--seeds: must be >= 1 (got 0)")
    if not spec.modes:
        raise StudyError(f"--modes: give at least one of {', '.join(MODES)}")
    case = case_of(spec.case, spec.sets)
    space = case.design_space
    if "fixed" in spec.modes:
        if not spec.design:
            example = ",".join(f"{n}={(lo + hi) / 2:g}" for n, lo, hi in zip(space.names, space.lower, space.upper))
            raise StudyError(f"--design: mode fixed needs a design, e.g. --design {example}")
        try:  # as `coaegis run` checks it (named designs such as the glider's "feather" included)
            case.parse_design(spec.design)
        except ValueError as exc:
            raise StudyError(f"--design: {exc}") from None
    try:
        sets = parse_set(list(spec.sets))
    except ConfigError as exc:
        raise StudyError(str(exc)) from None
    for key in sets:
        if key in GRID_FIELDS:
            raise StudyError(f"--set {key}: set by the study for each run (use CASE, --modes, --seeds, --design)")
    runs = []
    for seed in spec.seeds:
        for mode in spec.modes:
            overrides = {**sets, "seed": seed, "mode": mode}
            if mode == "fixed":
                overrides["design"] = spec.design
            if spec.total_steps is not None:
                overrides["algorithm.total_steps"] = spec.total_steps
            try:
                config = build_config(spec.case, overrides=overrides)
            except ConfigError as exc:
                raise StudyError(str(exc)) from None
            runs.append(PlannedRun(mode, seed, Path(out) / run_name(spec.case, mode, seed), config))
    return runs


def read_summary(run_dir: Path) -> dict | None:
    """The run's summary.json if it is complete, else None."""
    try:
        summary = json.loads((Path(run_dir) / "summary.json").read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(summary, dict) or any(k not in summary for k in SUMMARY_KEYS):
        return None
    if not isinstance(summary["best_design"], dict) or not isinstance(summary["final_components"], list):
        return None
    return summary


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        out.update(_flat(v, f"{prefix}{k}.") if isinstance(v, dict) else {f"{prefix}{k}": v})
    return out


def config_differences(run: PlannedRun, path: Path | None = None, ignore: tuple[str, ...] = ()) -> list[str]:
    """Fields in which a config.toml (the run directory's, or `path`) differs from what the study
    asks for, leaving out the fields in `ignore`."""
    path = run.run_dir / "config.toml" if path is None else path
    if not path.exists():
        return []
    try:
        theirs = _flat(config_from_dict(tomllib.loads(path.read_text())).to_dict())
    except (OSError, tomllib.TOMLDecodeError, ConfigError) as exc:
        raise StudyError(f"{path}: not a configuration this version can read ({exc}); "
                         "remove the directory or choose another --out") from None
    ours = _flat(run.config.to_dict())
    return [f"{k}={theirs.get(k)!r} there, {ours.get(k)!r} here" for k in sorted(set(theirs) | set(ours))
            if k not in ignore and theirs.get(k) != ours.get(k)
            and not (k == "design" and _same_design(run, theirs[k], ours[k]))]


def _same_design(run: PlannedRun, theirs, ours) -> bool:
    """Two design texts that name the same point ("aspect_ratio=4" and "aspect_ratio=4.0", or a
    named design and its values) are one design: the run flies the parsed values, not the text."""
    if not (isinstance(theirs, str) and isinstance(ours, str) and theirs and ours):
        return False
    try:
        case = run.config.case_spec()
        return bool(np.array_equal(case.parse_design(theirs), case.parse_design(ours)))
    except (ConfigError, ValueError):
        return False


def run_state(run: PlannedRun) -> RunState:
    """What the study must do with this run. Raises StudyError, before anything starts, for a
    directory that is not a run directory or was made with other settings (mixing them into one
    table would be silently wrong)."""
    d = run.run_dir
    if not d.exists():
        return RunState("start", "new")
    if not d.is_dir():
        raise StudyError(f"{d}: exists and is not a directory")
    # a fixed run does not read the outer loop's fields, nor a uniform run gmm's own: one made at
    # another preset that differs only in those is the same run
    ignore = {"fixed": OUTER_LOOP_FIELDS, "uniform": GMM_ONLY_FIELDS}.get(run.mode, ())
    diffs = config_differences(run, ignore=ignore)
    if diffs:
        raise StudyError(f"{d}: made with other settings ({'; '.join(diffs)}); "
                         "choose another --out or remove the directory")
    summary = read_summary(d)
    if summary is not None:
        want = {"case": run.config.case, "mode": run.mode, "seed": run.seed, "total_steps": run.config.algorithm.total_steps}
        wrong = [f"{k}={summary[k]!r}, expected {v!r}" for k, v in want.items() if summary[k] != v]
        if wrong:
            raise StudyError(f"{d}/summary.json: another run's ({'; '.join(wrong)}); "
                             "choose another --out or remove the directory")
        return RunState("skip", "finished", summary)
    if all((d / f).exists() for f in ("checkpoints/learner.pt", "run.json", "config.toml")):
        return RunState("resume", "interrupted: resuming from its checkpoints")
    if any(d.iterdir()) and not any((d / m).exists() for m in RUN_DIR_MARKERS):
        raise StudyError(f"{d}: exists and is not a run directory; move it away or choose another --out")
    return RunState("start", "interrupted before its first checkpoint: starting it again")
