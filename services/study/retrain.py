"""Is a study's final design near-optimal? Retrain it alone and hold it against a sweep.

A co-design run reports a design and a policy that was trained on a whole distribution of
designs; whether the *design* is good is a separate question from whether its policy is. So each
finished run's best design is trained again in fixed mode exactly as the sweep trained its points
(the sweep's seeds, steps and --set: the same training noise as theirs, so seed luck does not
decide), and scored on the same fresh episodes as the sweep's points:
near-optimal when that score is at or above the sweep's 75th percentile minus one standard error
of it (services.sweep.core).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

from coaegis.common.config import OUTER_LOOP_FIELDS
from coaegis.services.study.core import StudyError, StudySpec, config_differences, plan
from coaegis.services.sweep.core import design_text, near_optimal, point_score

RETRAIN_MODES = ("gmm", "uniform")
"""The modes whose final designs are found by the run, so can be judged; gmm first, since a
study stopped among its retrainings should have co-design's verdicts."""


def load_landscape(sweep_dir: Path, spec: StudySpec) -> dict:
    """The sweep's landscape with the training settings of its points (total_steps, set), refused
    (naming the field) when it is of another case or has no scored point."""
    try:
        sweep = json.loads((Path(sweep_dir) / "sweep.json").read_text())
        land = sweep["landscape"]
    except (OSError, ValueError, KeyError) as exc:
        raise StudyError(f"--sweep: {sweep_dir} has no readable sweep.json ({exc})") from None
    if sweep.get("case") != spec.case:
        raise StudyError(f"--sweep: the sweep is of case {sweep.get('case')!r}, the study of {spec.case!r}")
    if not isinstance(sweep.get("total_steps"), int) or not isinstance(sweep.get("set", []), list) \
            or not isinstance(sweep.get("episodes"), int):
        raise StudyError(f"--sweep: {sweep_dir}/sweep.json lacks total_steps, set or episodes")
    if land.get("p75") is None:
        raise StudyError(f"--sweep: {sweep_dir} has no scored point yet")
    seeds = sweep.get("seeds", [0])
    if not isinstance(seeds, list) or not seeds or not all(isinstance(x, int) for x in seeds):
        raise StudyError(f"--sweep: {sweep_dir}/sweep.json has no list of training seeds")
    _check_trained_alike(sweep_dir, sweep, spec, seeds)
    return {**land, "dir": str(sweep_dir), "total_steps": sweep["total_steps"], "set": list(sweep.get("set", [])),
            "seeds": seeds, "episodes": sweep["episodes"]}


def _check_trained_alike(sweep_dir: Path, sweep: dict, spec: StudySpec, seeds: list[int]) -> None:
    """Refuse a sweep whose finished points were trained with other settings than a retraining
    on their seed would be. The sweep records its steps and --set, not the case's preset, so once
    a preset (or a default of this version) changes, retraining "as the sweep did" would compare
    two trainings, and the verdict would be silently wrong. Fields that a fixed run does not read
    (OUTER_LOOP_FIELDS) may differ."""
    for point in sweep.get("points", []):
        for r in point.get("runs", []):
            path = Path(sweep_dir) / str(r.get("dir", "")) / "config.toml"
            if r.get("status") != "finished" or r.get("seed") not in seeds or not path.is_file():
                continue
            one = StudySpec(spec.case, (r["seed"],), ("fixed",), design=design_text(point["design"]),
                            total_steps=sweep["total_steps"], sets=tuple(sweep.get("set", [])))
            (run,) = plan(one, Path(sweep_dir))
            diffs = config_differences(run, path, ignore=("design", *OUTER_LOOP_FIELDS))
            if diffs:
                raise StudyError(f"--sweep: its point {r['dir']} was trained with other settings than a "
                                 f"retraining would be ({'; '.join(diffs)}): a retraining takes the sweep's "
                                 "steps and --set on this version's preset; sweep again to judge against it")


def plan_retrains(spec: StudySpec, records: list[dict], out: Path, landscape: dict,
                  modes: tuple[str, ...] = RETRAIN_MODES) -> list[tuple]:
    """(record, its retraining run, the one-run spec of its command line) for every finished run
    of `modes` and every seed of the sweep: mode fixed at the run's best design (repr-exact),
    trained as the sweep trained its points (its seeds, steps and --set). In the order of
    `modes`, then of the records: co-design's verdict is the one a study is for, so a study
    stopped part way through its retrainings has it first."""
    planned = []
    for rec in sorted(records, key=lambda r: modes.index(r["mode"]) if r["mode"] in modes else len(modes)):
        if rec["status"] != "finished" or rec["mode"] not in modes:
            continue
        for seed in landscape["seeds"]:
            one = StudySpec(spec.case, (seed,), ("fixed",), design=design_text(rec["best_design"]),
                            total_steps=landscape["total_steps"], sets=tuple(landscape["set"]))
            (run,) = plan(one, out)
            run_dir = Path(out) / "retrain" / f"{rec['dir']}-on-s{seed}"
            planned.append((rec, dataclasses.replace(run, run_dir=run_dir), one))
    return planned


def verdict(landscape: dict, fresh: list[dict]) -> dict:
    """The retrained design's score over the sweep's seeds (as a sweep point's) and its verdict."""
    score = point_score(fresh)
    return {"episodes": fresh[0]["episodes"], "seeds": len(fresh), "mean": score["mean"], "sem": score["sem"],
            "near_optimal": near_optimal(landscape, score["mean"], score["sem"])}


def near_optimal_counts(records: list[dict], modes) -> dict:
    out = {}
    for mode in modes:
        judged = [r for r in records if r["mode"] == mode and "retrain" in r]
        out[mode] = {"judged": len(judged), "near_optimal": sum(r["retrain"]["near_optimal"] for r in judged)}
    return out

