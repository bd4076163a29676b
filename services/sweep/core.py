"""The pure core of a sweep: the grid of designs, each point's fixed-mode runs, and the ground truth.

No processes here. A sweep trains one fixed-design policy per grid point and seed (an ordinary
`coaegis run --mode fixed`, planned and resumed exactly as a study's runs are) and scores each
point by its fresh-episode mean. From those scores come the landscape a co-design run can be
held against: the best point, the 75th percentile, and whether a given design is near-optimal.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from coaegis.services.study.core import PlannedRun, StudyError, StudySpec, plan

GRID_MIN, GRID_MAX = 2, 20  # points per swept axis


class SweepError(StudyError):
    """Bad sweep input; the message starts with the option it concerns."""


@dataclass(frozen=True)
class Axis:
    name: str
    unit: str
    values: tuple[float, ...]  # one value for an axis held fixed (--at)

    @property
    def swept(self) -> bool:
        return len(self.values) > 1


@dataclass(frozen=True)
class SweepSpec:
    case: str
    axes: tuple[Axis, ...]  # every design parameter, in the design space's order
    seeds: tuple[int, ...]
    total_steps: int | None = None
    sets: tuple[str, ...] = ()
    episodes: int = 128

    @property
    def swept(self) -> tuple[Axis, ...]:
        return tuple(a for a in self.axes if a.swept)

    @property
    def shape(self) -> tuple[int, ...]:
        return tuple(len(a.values) for a in self.swept)

    def points(self) -> list[dict[str, float]]:
        """Every grid point as {name: value}, row-major over the swept axes (the last varies fastest)."""
        grids = np.meshgrid(*[np.array(a.values) for a in self.axes], indexing="ij")
        flat = [g.reshape(-1) for g in grids]
        return [{a.name: float(f[i]) for a, f in zip(self.axes, flat)} for i in range(flat[0].size)]


def _pairs(text: str, option: str) -> dict[str, str]:
    out = {}
    for item in (s.strip() for s in text.split(",") if s.strip()):
        name, sep, value = item.partition("=")
        if not sep or not name.strip():
            raise SweepError(f"{option}: expected NAME=VALUE, got {item!r}")
        if name.strip() in out:
            raise SweepError(f"{option}: {name.strip()!r} given twice")
        out[name.strip()] = value.strip()
    return out


def _number(text: str, option: str, name: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise SweepError(f"{option}: {name}={text!r} is not a number") from None
    if not math.isfinite(value):
        raise SweepError(f"{option}: {name}={text!r} is not finite")
    return value


def build_spec(case_name: str, grid: str, seeds: tuple[int, ...], at: str = "", ranges: str = "",
               total_steps: int | None = None, sets: tuple[str, ...] = (), episodes: int = 128) -> SweepSpec:
    """The sweep's axes from `--grid 5x5` (points per swept axis), `--at NAME=VALUE` (axes held
    fixed, not swept) and `--range NAME=LO:HI` (a swept axis's interval; default its bounds).
    Raises SweepError naming the option and the offending value."""
    from coaegis.common.cases import available_cases
    from coaegis.services.study.core import case_of

    if case_name not in available_cases():
        raise SweepError(f"CASE: unknown or not implemented case {case_name!r} "
                         f"(available: {', '.join(available_cases())})")
    if not seeds:
        raise SweepError("--seeds: must be >= 1 (got 0)")
    if episodes < 2:
        raise SweepError(f"--episodes: must be >= 2 (got {episodes})")
    try:
        space = case_of(case_name, sets).design_space
    except StudyError as exc:
        raise SweepError(str(exc)) from None
    held = _pairs(at, "--at")
    spans = _pairs(ranges, "--range")
    for option, given in (("--at", held), ("--range", spans)):
        unknown = [n for n in given if n not in space.names]
        if unknown:
            raise SweepError(f"{option}: unknown design parameter {unknown[0]!r} "
                             f"(the {case_name} design space: {space.describe()})")
    both = [n for n in held if n in spans]
    if both:
        raise SweepError(f"--range: {both[0]!r} is held fixed by --at; it cannot also be swept")
    free = [p for p in space.parameters if p.name not in held]
    if not free:
        raise SweepError("--at: every design parameter is held fixed; leave at least one to sweep")
    try:
        counts = [int(c) for c in grid.lower().split("x")]
    except ValueError:
        raise SweepError(f"--grid: {grid!r} is not points per axis such as 5x5") from None
    if len(counts) != len(free):
        names = ", ".join(p.name for p in free)
        raise SweepError(f"--grid: {grid!r} gives {len(counts)} axis count(s) but {len(free)} parameter(s) are "
                         f"swept ({names}); give one count per swept axis, or hold parameters with --at")
    for p, n in zip(free, counts):
        if not GRID_MIN <= n <= GRID_MAX:
            raise SweepError(f"--grid: {n} points for {p.name} is outside {GRID_MIN}..{GRID_MAX} per axis")
    axes, count = [], iter(counts)
    for p in space.parameters:
        if p.name in held:
            value = _number(held[p.name], "--at", p.name)
            if not p.lower <= value <= p.upper:
                raise SweepError(f"--at: {p.name}={value:g} is outside the design space [{p.lower:g}, {p.upper:g}]")
            axes.append(Axis(p.name, p.unit, (value,)))
            continue
        lo, hi = p.lower, p.upper
        if p.name in spans:
            lo_text, sep, hi_text = spans[p.name].partition(":")
            if not sep:
                raise SweepError(f"--range: {p.name}={spans[p.name]!r}: expected LO:HI")
            lo, hi = _number(lo_text, "--range", p.name), _number(hi_text, "--range", p.name)
            for value in (lo, hi):
                if not p.lower <= value <= p.upper:
                    raise SweepError(f"--range: {p.name} value {value:g} is outside the design space "
                                     f"[{p.lower:g}, {p.upper:g}]")
            if not lo < hi:
                raise SweepError(f"--range: {p.name}={lo:g}:{hi:g} needs LO < HI")
        n = next(count)
        values = np.linspace(lo, hi, n)
        values[0], values[-1] = lo, hi  # the bounds exactly, never one ulp outside
        axes.append(Axis(p.name, p.unit, tuple(float(v) for v in values)))
    return SweepSpec(case_name, tuple(axes), tuple(seeds), total_steps, tuple(sets), episodes)


def design_text(design: dict[str, float]) -> str:
    """The `--design` text of a grid point; repr-exact, so it parses back to the same floats."""
    return ",".join(f"{k}={v!r}" for k, v in design.items())


def point_name(index: int, seed: int) -> str:
    return f"p{index:03d}-s{seed}"


def plan_points(spec: SweepSpec, out: Path) -> list[tuple[int, PlannedRun, StudySpec]]:
    """(point index, its run, the one-run study spec that makes its command line) for every grid
    point and seed, seed-major, so a sweep stopped early has a whole landscape of its first seed.
    Each run is the study's fixed-mode run of that design, so a bad --set fails here, naming the field."""
    out = Path(out)
    planned = []
    points = spec.points()
    for seed in spec.seeds:
        for i, design in enumerate(points):
            one = StudySpec(spec.case, (seed,), ("fixed",), design=design_text(design),
                            total_steps=spec.total_steps, sets=spec.sets)
            (run,) = plan(one, out)
            planned.append((i, dataclasses.replace(run, run_dir=out / "runs" / point_name(i, seed)), one))
    return planned


def point_score(per_seed: list[dict]) -> dict:
    """A point's fresh score from its seeds' evaluations ({"mean", "sem", ...} each): the mean
    over seeds; its standard error is the episodes' with one seed, and the spread over seeds
    (which holds the episode noise too) with more."""
    means = np.array([e["mean"] for e in per_seed], dtype=np.float64)
    if means.size == 0:
        return {"n_seeds": 0, "mean": None, "sem": None}
    if means.size == 1:
        sem = per_seed[0]["sem"]
    else:
        sem = float(means.std(ddof=1) / math.sqrt(means.size))
    lengths = [e["mean_length"] for e in per_seed if e.get("mean_length") is not None]
    return {"n_seeds": int(means.size), "mean": float(means.mean()), "sem": None if sem is None else float(sem),
            "mean_length": float(np.mean(lengths)) if lengths else None}


def landscape(points: list[dict]) -> dict:
    """The ground truth over the scored points: the best one, the 75th percentile of the scores,
    and the near-optimal threshold rule (see near_optimal)."""
    scored = [p for p in points if p["score"]["mean"] is not None]
    if not scored:
        return {"scored_points": 0, "best": None, "p75": None, "median": None}
    scores = np.array([p["score"]["mean"] for p in scored])
    best = scored[int(np.argmax(scores))]
    return {"scored_points": len(scored), "best": {"index": best["index"], "design": best["design"],
                                                   **best["score"]},
            "p75": float(np.percentile(scores, 75)), "median": float(np.median(scores)),
            "min": float(scores.min()), "max": float(scores.max())}


def near_optimal(sweep_landscape: dict, score: float, sem: float) -> bool:
    """The study's rule: a design is near-optimal when its fixed-mode retraining's fresh
    score is at or above the sweep's 75th percentile minus one standard error (of that score)."""
    if sweep_landscape.get("p75") is None:
        raise ValueError("the sweep has no scored point")
    return bool(score >= sweep_landscape["p75"] - sem)
