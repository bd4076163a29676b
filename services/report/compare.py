"""`coaegis compare RUN_A RUN_B`: where two runs of one case part, and what each then decided.

Two runs with the same seed and settings are identical update for update (the bit-for-bit
resume test holds them to that). A lever that changes only what an evaluation flies changes
the runs from the first update after that evaluation, yet it may leave every prune decision as
it was. Then the two runs are replicates: the same algorithm and the same decisions on other
random numbers, and their difference measures the noise of a run, not the lever. This command
says which: the first PPO update whose training quantities differ, each prune's decision in
both runs, and the final survivors' mean designs at every prune and at the end.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

from coaegis.services.report.data import RunData, RunDirError, load_run

# metrics.csv columns that depend only on the data and the network, never on the wall clock
TRAINING_COLUMNS = ("policy_loss", "value_loss", "entropy", "approx_kl", "mean_return_round")


def first_parting(a: RunData, b: RunData) -> tuple[int, int | None]:
    """(the number of PPO updates identical in both runs, the step of the first that differs or
    None when every update the shorter run made is identical in the other)."""
    steps_a, steps_b = a.metrics.get("step"), b.metrics.get("step")
    if steps_a is None or steps_b is None:
        raise RunDirError("compare: both runs need a metrics.csv")
    n = min(steps_a.size, steps_b.size)
    for i in range(n):
        if steps_a[i] != steps_b[i]:
            return i, int(min(steps_a[i], steps_b[i]))
        for name in TRAINING_COLUMNS:
            x, y = a.metrics.get(name), b.metrics.get(name)
            if x is None or y is None:
                continue
            if not (x[i] == y[i] or (math.isnan(x[i]) and math.isnan(y[i]))):
                return i, int(steps_a[i])
    return n, None


def _events(run: RunData) -> dict[int, dict]:
    """The run's prune events (its prune records) and postponed prunes (from its last
    distribution state) by step."""
    if not run.states:
        return {}
    last = run.states[-1]
    out = {int(e["step"]): {"pruned": sorted(int(c) for c in e["pruned"]),
                             "survivors": sorted(int(c) for c in e["survivors"]),
                             "batches": e.get("batches"), "unresolved": len(e.get("unresolved") or [])}
           for e in run.prunes}
    for e in last.get("postponed_prunes") or []:
        out.setdefault(int(e["step"]), {"postponed": True})
    return out


def _means_at(run: RunData, step: int, ids: list[int]) -> dict[int, list[float]]:
    """The mean designs of components `ids` in the run's last distribution record at `step`."""
    records = [r for r in run.states if int(r["step"]) == step]
    if not records:
        return {}
    comps = {int(c["id"]): c for c in records[-1]["components"]}
    return {k: [float(v) for v in comps[k]["mean"]] for k in ids if k in comps}


def _final(run: RunData) -> dict:
    s = run.summary or {}
    live = [int(c["id"]) for c in run.states[-1]["components"] if c.get("live")] if run.states else []
    choice = s.get("final_phase_choice")  # final_phase = "choose": the design fixed after the last prune
    return {"best_design": s.get("best_design"), "best_eval_return": s.get("best_eval_return"), "survivors": live,
            "fixed_from_step": choice["step"] if choice else None}


def compare_runs(a: RunData, b: RunData) -> dict:
    """What compare reports, as a JSON-ready dict. Raises RunDirError for runs of different cases
    or design spaces, whose updates and components cannot be matched."""
    if a.case != b.case:
        raise RunDirError(f"compare: {a.path} is a {a.case} run and {b.path} a {b.case} run")
    if a.space and b.space and a.space["names"] != b.space["names"]:
        raise RunDirError(f"compare: the design spaces differ ({a.space['names']} against {b.space['names']})")
    identical, parted = first_parting(a, b)
    ev_a, ev_b = _events(a), _events(b)
    prunes = [{"step": step, "a": ev_a.get(step), "b": ev_b.get(step),
               "same": ev_a.get(step) is not None and ev_b.get(step) is not None
               and ev_a[step].get("pruned") == ev_b[step].get("pruned")}
              for step in sorted(set(ev_a) | set(ev_b))]
    final_a, final_b = _final(a), _final(b)
    shared = sorted(set(final_a["survivors"]) & set(final_b["survivors"]))
    path_steps = sorted({p["step"] for p in prunes} | {a.last_step, b.last_step})
    paths = [{"step": step, "a": _means_at(a, step, shared), "b": _means_at(b, step, shared)} for step in path_steps]
    return {
        "case": a.case, "runs": [str(a.path), str(b.path)], "seeds": [a.seed, b.seed],
        "names": a.space["names"] if a.space else None,
        "identical_updates": identical, "parted_at_step": parted,
        "prunes": prunes, "same_decisions": bool(prunes) and all(p["same"] for p in prunes),
        "final": {"a": final_a, "b": final_b}, "shared_survivors": shared,
        "survivor_means": [p for p in paths if p["a"] or p["b"]],
    }


def _design(mean, digits: int = 3) -> str:
    return "(" + ", ".join(f"{v:.{digits}g}" for v in mean) + ")" if mean else "–"


def _decision(e: dict | None) -> str:
    if e is None:
        return "no prune"
    if e.get("postponed"):
        return "postponed"
    return f"dropped {e['pruned']} after {e['batches']} batches, {e['unresolved']} pairs unresolved"


def render(result: dict) -> str:
    a, b = result["runs"]
    lines = [f"A: {a} (seed {result['seeds'][0]})", f"B: {b} (seed {result['seeds'][1]})", ""]
    if result["parted_at_step"] is None:
        lines.append(f"identical in all {result['identical_updates']} PPO updates both made")
    else:
        lines.append(f"identical for {result['identical_updates']} PPO updates; "
                     f"parted at step {result['parted_at_step']:,}")
    for p in result["prunes"]:
        mark = "same" if p["same"] else "DIFFERENT"
        lines.append(f"prune at {p['step']:,} ({mark}): A {_decision(p['a'])}; B {_decision(p['b'])}")
    if result["prunes"]:
        lines.append("every prune dropped the same components: the runs are replicates of one another"
                     if result["same_decisions"] else "the runs made different prune decisions")
    if result["shared_survivors"]:
        lines.append(f"survivors in both: {result['shared_survivors']}; their means "
                     f"({', '.join(result['names'] or [])}):")
        for p in result["survivor_means"]:
            for k in result["shared_survivors"]:
                lines.append(f"  step {p['step']:>11,}  component {k}:  A {_design(p['a'].get(k))}"
                             f"  B {_design(p['b'].get(k))}")
    for tag in ("a", "b"):
        f = result["final"][tag]
        design = f["best_design"]
        shown = _design(list(design.values())) if isinstance(design, dict) else "–"
        ret = f["best_eval_return"]
        lines.append(f"{tag.upper()} best design {shown}"
                     + ("" if ret is None else f", optimiser's evaluation {ret:,.0f}")
                     + ("" if f["fixed_from_step"] is None else f"; chosen and trained on alone from step "
                        f"{f['fixed_from_step']:,} (final_phase = choose)"))
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="coaegis compare", description=__doc__.split("\n\n")[0])
    p.add_argument("run_a", metavar="RUN_A", help="a run directory")
    p.add_argument("run_b", metavar="RUN_B", help="another run directory of the same case")
    p.add_argument("--json", metavar="FILE", help="also write the comparison to FILE")
    args = p.parse_args(argv)
    try:
        result = compare_runs(load_run(args.run_a), load_run(args.run_b))
    except RunDirError as exc:
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(2)
    print(render(result))
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=1) + "\n")
