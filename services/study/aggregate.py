"""The study's numbers from the runs' summary.json files: per-seed rows and per-mode statistics.

`study.json` is exactly `aggregate(...)` (plus the figure list); `study.md` renders the same dict,
so the two never disagree.
"""

from __future__ import annotations

import math

from coaegis.services.study.core import PlannedRun, StudySpec

STD_NOTE = "sample standard deviation over seeds (n - 1 in the denominator); null for fewer than 2 seeds"


def _finite(x) -> float | None:
    return float(x) if isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) else None


def mean_std(values) -> dict:
    """{"n", "mean", "std"} over the finite values; std is the sample standard deviation (ddof=1)."""
    xs = [v for v in (_finite(x) for x in values) if v is not None]
    n = len(xs)
    mean = sum(xs) / n if n else None
    std = math.sqrt(sum((x - mean) ** 2 for x in xs) / (n - 1)) if n >= 2 else None
    return {"n": n, "mean": mean, "std": std}


def run_record(run: PlannedRun, summary: dict | None, this_invocation: str, exit_code: int | None = None) -> dict:
    """One row: what the run's summary.json says (or why there is none)."""
    row = {"mode": run.mode, "seed": run.seed, "dir": run.name, "this_invocation": this_invocation}
    if summary is None:
        return {**row, "status": "failed", "exit_code": exit_code}
    return {**row, "status": "finished",
            "final_eval_return": _finite(summary["best_eval_return"]),
            "best_design": {k: float(v) for k, v in summary["best_design"].items()},
            "wall_time_s": _finite(summary["wall_time_s"]),
            # A resumed run's wall time counts only its last learner process.
            "resumed": bool(summary.get("resumed", False)),
            "total_steps": summary["total_steps"],
            "final_components": len(summary["final_components"]),
            "final_mean_return_100": _finite(summary.get("final_mean_return_100"))}


def mode_statistics(rows: list[dict]) -> dict:
    done = [r for r in rows if r["status"] == "finished"]
    names = list(dict.fromkeys(k for r in done for k in r["best_design"]))
    wall = mean_std(r["wall_time_s"] for r in done)
    return {"seeds": [r["seed"] for r in done],
            "failed_seeds": [r["seed"] for r in rows if r["status"] != "finished"],
            "final_eval_return": mean_std(r["final_eval_return"] for r in done),
            "fresh_eval_return": mean_std(r["fresh_eval"]["mean"] for r in done if "fresh_eval" in r),
            "wall_time_s": {**wall, "total": sum(r["wall_time_s"] or 0.0 for r in done)},
            "final_design": {n: mean_std(r["best_design"][n] for r in done if n in r["best_design"]) for n in names}}


BEATS_RULE = ("A beats B when the mean over seeds of the per-seed difference of fresh-episode means (the same "
              "episodes for both) exceeds 2 standard errors of that mean and the difference is positive in at least "
              "80 % of the seeds (4 of 5, 3 of 3)")


def paired(records: list[dict], a: str, b: str) -> dict:
    """Mode a against mode b on fresh episodes, seed by seed (common random numbers: every run is
    flown on the same episodes, so the per-seed difference carries no episode noise of its own)."""
    fresh = {(r["mode"], r["seed"]): r["fresh_eval"]["mean"] for r in records if "fresh_eval" in r}
    seeds = sorted(s for (m, s) in fresh if m == a and (b, s) in fresh)
    diffs = [fresh[(a, s)] - fresh[(b, s)] for s in seeds]
    n = len(diffs)
    mean = sum(diffs) / n if n else None
    sem = math.sqrt(sum((d - mean) ** 2 for d in diffs) / (n - 1) / n) if n >= 2 else None
    need = math.ceil(0.8 * n)
    verdict = None
    if sem is not None:
        for sign, winner, loser in ((1, a, b), (-1, b, a)):
            if sign * mean > 2 * sem and sum(sign * d > 0 for d in diffs) >= need:
                verdict = f"{winner} beats {loser}"
    return {"a": a, "b": b, "seeds": seeds, "differences": diffs, "mean": mean, "sem": sem,
            "positive": sum(d > 0 for d in diffs), "verdict": verdict}


def aggregate(spec: StudySpec, runs: list[PlannedRun], records: list[dict]) -> dict:
    out = {"case": spec.case, "seeds": list(spec.seeds), "modes": list(spec.modes), "design": spec.design,
           "total_steps": runs[0].config.algorithm.total_steps if runs else spec.total_steps, "set": list(spec.sets),
           "std": STD_NOTE, "runs": records,
           "by_mode": {m: mode_statistics([r for r in records if r["mode"] == m]) for m in spec.modes}}
    if any("fresh_eval" in r for r in records):
        modes = list(spec.modes)
        out["paired"] = [paired(records, a, b) for i, a in enumerate(modes) for b in modes[i + 1:]]
        out["beats_rule"] = BEATS_RULE
    return out
