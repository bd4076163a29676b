"""`coaegis sweep CASE --grid 5x5`: a fixed-design policy trained at every grid point (resumable),
each scored on the same fresh episodes; writes sweep.json, sweep.md and a heat map."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from coaegis.common.atomic_io import atomic_write_text
from coaegis.services.cli import add_env_options, case_names, parse_case_args
from coaegis.services.study.core import StudyError, read_summary, run_state, seed_range
from coaegis.services.study.runner import Job, execute, run_argv, workers_per_run
from coaegis.services.sweep import core
from coaegis.services.sweep.core import SweepError


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="coaegis sweep", description="the ground truth of a design space: a fixed-design "
                                "policy trained at every point of a grid, each flown on the same fresh episodes")
    p.add_argument("case", nargs="?", help=f"case study: {case_names()} (coaegis cases lists them), or --env")
    p.add_argument("--grid", required=True, help="points per swept axis, e.g. 5x5 (2..20 each; the axes in the design "
                                                 "space's order, without those held by --at)")
    p.add_argument("--at", default="", metavar="NAME=VALUE[,...]",
                   help="hold these design parameters at a value instead of sweeping them (a slice)")
    p.add_argument("--range", default="", dest="ranges", metavar="NAME=LO:HI[,...]",
                   help="sweep these parameters over LO..HI instead of their whole bounds")
    p.add_argument("--seeds", type=int, default=1, help="training seeds per point: 0..K-1 (default 1)")
    p.add_argument("--episodes", type=int, default=128, help="fresh episodes per point and seed (default 128)")
    p.add_argument("--total-steps", type=int, help="steps per point (default: the case preset)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override one config field of every point's run, as for coaegis run")
    p.add_argument("--out", metavar="DIR", help="sweep directory (default sweeps/CASE)")
    p.add_argument("--parallel", type=int, default=1, help="runs at once (default 1)")
    p.add_argument("--workers", type=int, help="rollout workers per run (default: cores / --parallel)")
    p.add_argument("--retries", type=int, default=1, help="times a crashed point is run again (default 1)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar from the runs")
    add_env_options(p)
    return p


def main(argv: list[str] | None = None) -> None:
    sys.exit(run_sweep(sys.argv[1:] if argv is None else argv))


def run_sweep(argv: list[str]) -> int:
    args = parse_case_args(parser(), argv)
    out = Path(args.out) if args.out else Path("sweeps") / args.case
    try:
        spec = core.build_spec(args.case, args.grid, seed_range(args.seeds), args.at, args.ranges,
                               args.total_steps, tuple(args.set), args.episodes)
        if args.retries < 0:
            raise SweepError(f"--retries: must be >= 0 (got {args.retries})")
        workers = workers_per_run(args.parallel, args.workers)
        planned = core.plan_points(spec, out)
        states = {run.name: run_state(run) for _, run, _ in planned}
    except StudyError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    echo = lambda text: print(f"sweep: {text}", file=sys.stderr, flush=True)  # noqa: E731
    todo = [(run, one) for _, run, one in planned if states[run.name].action != "skip"]
    echo(f"{spec.case}: grid {'x'.join(map(str, spec.shape))} x {len(spec.seeds)} seed(s) = {len(planned)} runs in "
         f"{out}; {len(planned) - len(todo)} finished (skipped), {len(todo)} to run")
    out.mkdir(parents=True, exist_ok=True)
    progress = not args.no_progress and args.parallel == 1

    def job(run, one, action):
        log = None if args.parallel == 1 else out / "logs" / f"{run.name}.log"
        return Job(run, action, run_argv(one, run, action, workers, progress), log)

    try:
        codes, attempts = run_with_retries(todo, job, states, args.retries, args.parallel, echo)
    except KeyboardInterrupt:
        echo("interrupted; run the same command again to continue where it stopped")
        return 130
    except StudyError as exc:  # a crashed run left a directory we cannot read as a run directory
        print(f"error: {exc}", file=sys.stderr)
        return 1
    sweep = collect(spec, planned, codes, attempts, out, echo)
    atomic_write_text(out / "sweep.json", json.dumps(sweep, indent=1, allow_nan=False) + "\n")
    figure_note = write_figure(sweep, out)
    atomic_write_text(out / "sweep.md", render(sweep, figure_note))
    unscored = [p for p in sweep["points"] if p["score"]["mean"] is None]
    echo(f"wrote {out / 'sweep.json'}, {out / 'sweep.md'}" + ("" if figure_note else f" and {out / 'sweep.png'}"))
    if unscored:
        echo(f"{len(unscored)} point(s) have no score; run the same command again to retry them")
        return 1
    return 0


def run_with_retries(todo, make_job, states: dict, retries: int, parallel: int, echo) -> tuple[dict, dict]:
    """Run every (run, its one-run study spec) of `todo`; a run that exits non-zero is run again,
    up to `retries` times, resumed from its checkpoints if it has any, else started afresh.
    Returns each run's last exit code and how many times it was started, by run name."""
    codes: dict[str, int] = {}
    attempts = {run.name: 0 for run, _ in todo}
    batch = [make_job(run, one, states[run.name].action) for run, one in todo]
    for attempt in range(retries + 1):
        if not batch:
            break
        for j in batch:
            attempts[j.run.name] += 1
        codes.update(execute(batch, parallel, echo))
        failed = [(run, one) for run, one in todo if codes.get(run.name, 0) != 0]
        if failed and attempt < retries:
            echo(f"{len(failed)} run(s) crashed: {', '.join(r.name for r, _ in failed)}; running them again")
            batch = [make_job(run, one, run_state(run).action) for run, one in failed]
        else:
            batch = []
    return codes, attempts


def collect(spec: core.SweepSpec, planned, codes: dict, attempts: dict, out: Path, echo) -> dict:
    """sweep.json: every point with its runs' fresh evaluations and its score, and the landscape.
    A point scores only when every one of its seeds finished and was flown; a crashed run is listed
    with its exit code and never counts."""
    from coaegis.services.report.evaluate import EvaluateError, cached_reevaluate

    points = [{"index": i, "design": d, "runs": []} for i, d in enumerate(spec.points())]
    for i, run, _ in planned:
        rec = {"seed": run.seed, "dir": str(run.run_dir.relative_to(out)), "attempts": attempts.get(run.name, 0)}
        summary = read_summary(run.run_dir)
        if summary is None:
            rec.update(status="failed", exit_code=codes.get(run.name))
        else:
            rec.update(status="finished", run=summary.get("run"), optimiser_return=summary["best_eval_return"],
                       wall_time_s=summary["wall_time_s"])
            try:
                result = cached_reevaluate(run.run_dir, out / "evaluations", spec.episodes)
                rec["fresh"] = {k: result[k] for k in ("episodes", "mean", "sem", "std", "mean_length")}
            except EvaluateError as exc:
                rec.update(status="not evaluated", error=str(exc))
                echo(f"not evaluated: {exc}")
        points[i]["runs"].append(rec)
    for p in points:
        complete = len(p["runs"]) == len(spec.seeds) and all("fresh" in r for r in p["runs"])
        p["score"] = core.point_score([r["fresh"] for r in p["runs"]]) if complete else \
            {"n_seeds": 0, "mean": None, "sem": None, "mean_length": None}
    return {"case": spec.case, "grid": list(spec.shape), "seeds": list(spec.seeds), "episodes": spec.episodes,
            "episode_seed_set": 0, "total_steps": planned[0][1].config.algorithm.total_steps, "set": list(spec.sets),
            "axes": [{"name": a.name, "unit": a.unit, "values": list(a.values), "swept": a.swept} for a in spec.axes],
            "score": "mean fresh-episode return over seeds; sem: the episodes' standard error with one seed, the "
                     "spread over seeds / sqrt(seeds) with more",
            "points": points, "landscape": core.landscape(points)}


def write_figure(sweep: dict, out: Path) -> str:
    """The heat map as sweep.png; returns why there is none, or ''."""
    import matplotlib

    matplotlib.use("Agg")
    from coaegis.services.report import figures, sweep_figures

    if sweep["landscape"]["scored_points"] == 0:
        return "no heat map: no point has a score yet"
    try:
        fig = sweep_figures.sweep_figure(sweep)
    except ValueError as exc:
        return f"no heat map: {exc}"
    figures.save(fig, out / "sweep.png")
    return ""


def _num(x, spec: str = ",.1f") -> str:
    return "–" if x is None else format(x, spec)


def render(sweep: dict, figure_note: str) -> str:
    swept = [a for a in sweep["axes"] if a["swept"]]
    held = [a for a in sweep["axes"] if not a["swept"]]
    land = sweep["landscape"]
    lines = [f"# Sweep: {sweep['case']} — grid {'x'.join(map(str, sweep['grid']))} over "
             f"{', '.join(a['name'] for a in swept)}", "",
             f"A fixed-design policy trained for {sweep['total_steps']:,} steps at every point "
             + (f"(with {' '.join('`--set ' + s + '`' for s in sweep['set'])}) " if sweep["set"] else "")
             + f"on seed(s) {', '.join(map(str, sweep['seeds']))}, each flown by its final policy on the same "
             f"{sweep['episodes']} fresh episodes (`coaegis evaluate`, episode seed set 0)."
             + (" Held fixed: " + ", ".join(f"{a['name']} = {a['values'][0]:g}" for a in held) + "." if held else ""),
             "", f"Score: {sweep['score']}.", ""]
    if land["best"] is not None:
        best = land["best"]
        lines += ["| scored points | best point | best score ± s.e. | 75th percentile | median | worst |",
                  "|---|---|---|---|---|---|",
                  f"| {land['scored_points']}/{len(sweep['points'])} | "
                  f"{', '.join(f'{k}={v:.4g}' for k, v in best['design'].items())} | "
                  f"{_num(best['mean'])} ± {_num(best['sem'])} | {_num(land['p75'])} | {_num(land['median'])} | "
                  f"{_num(land['min'])} |", "",
                  "A design is *near-optimal* when its fixed-mode retraining for the same steps scores at or above "
                  "the 75th percentile minus one standard error of its own score.", ""]
    names = [a["name"] for a in sweep["axes"]]
    lines += ["| point | " + " | ".join(names) + " | score ± s.e. | mean episode length | optimiser's evaluation "
              "| runs |", "|---|" + "---|" * len(names) + "---|---|---|---|"]
    for p in sweep["points"]:
        s = p["score"]
        opt = [r["optimiser_return"] for r in p["runs"] if r.get("optimiser_return") is not None]
        state = ", ".join(f"s{r['seed']} {r['status']}" + (f" (exit {r.get('exit_code')})" if r["status"] == "failed"
                                                           else "") for r in p["runs"])
        score = "not scored" if s["mean"] is None else f"{_num(s['mean'])} ± {_num(s['sem'])}"
        lines.append(f"| {p['index']} | " + " | ".join(f"{p['design'][n]:.4g}" for n in names) + f" | {score} | "
                     f"{_num(s.get('mean_length'), '.0f')} | {_num(sum(opt) / len(opt) if opt else None)} | {state} |")
    lines += ["", "## Figure", "", figure_note or "![heat map](sweep.png)"]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    main()
