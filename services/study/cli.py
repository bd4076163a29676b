"""`coaegis study CASE`: the seeds x modes grid of runs, then the figures, study.md and study.json."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from coaegis.common.atomic_io import atomic_write_text
from coaegis.services.cli import add_env_options, case_names, parse_case_args
from coaegis.services.study import aggregate, markdown, retrain
from coaegis.services.study.core import StudyError, StudySpec, parse_modes, plan, read_summary, run_state, seed_range
from coaegis.services.study.runner import Job, execute, run_argv, workers_per_run


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="coaegis study", description="run a seeds x modes grid of co-design runs "
                                "(resumable) and aggregate them into figures, study.md and study.json")
    p.add_argument("case", nargs="?", help=f"case study: {case_names()} (coaegis cases lists them), or --env")
    p.add_argument("--seeds", type=int, default=5, help="number of seeds: runs seeds 0..N-1 (default 5)")
    p.add_argument("--first-seed", type=int, default=0, metavar="K",
                   help="with --seeds N, run seeds K..K+N-1 instead (default 0)")
    p.add_argument("--modes", default="gmm,uniform", help="comma-separated modes (default gmm,uniform)")
    p.add_argument("--design", default="", help="the design for mode fixed, e.g. k=0.5,c=-0.2")
    p.add_argument("--out", metavar="DIR", help="study directory (default studies/CASE)")
    p.add_argument("--parallel", type=int, default=1, help="runs at once (default 1: one after another)")
    p.add_argument("--workers", type=int, help="rollout workers per run (default: cores / --parallel)")
    p.add_argument("--total-steps", type=int, help="steps per run (default: the case preset)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override one config field of every run, as for coaegis run")
    p.add_argument("--evaluate", type=int, default=0, metavar="N",
                   help="also fly each finished run's best design on N fresh episodes, the same for every run "
                        "(coaegis evaluate; cached in DIR/evaluations); 0: off (default)")
    p.add_argument("--sweep", metavar="SWEEP_DIR",
                   help="with --evaluate: retrain every gmm and uniform run's (or --retrain's) best design in fixed "
                        "mode as the sweep trained its points (its seeds, steps and --set) and judge it near-optimal "
                        "against it")
    p.add_argument("--retrain", metavar="MODES",
                   help="with --sweep: whose best designs to retrain, a comma-separated subset of the study's gmm "
                        "and uniform (default both; each retraining is a full fixed run per sweep seed)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar from the runs")
    add_env_options(p)
    return p


def write_report(run_dirs: list[Path], out: Path) -> tuple[list[dict], list[str]]:
    """The `coaegis report` figures of the finished runs, written into the study directory."""
    import matplotlib

    matplotlib.use("Agg")
    from coaegis.services.report.cli import Report
    from coaegis.services.report.data import RunDirError, load_run

    try:
        report = Report([load_run(d) for d in run_dirs], out)
    except RunDirError as exc:
        return [], [f"no figures: {exc}"]
    report.reward()
    report.landscapes(None)
    report.prunes()
    report.case_figures()
    (out / "report.md").write_text(report.markdown())
    return [{"file": name, "section": sec, "caption": cap} for sec, name, cap in report.figures], report.notes


def fresh_evaluation(run_dir: Path, cache: Path, episodes: int) -> dict:
    """The run's best design on `episodes` fresh episodes (seed set 0), cached per run id and count."""
    from coaegis.services.report.evaluate import cached_reevaluate

    result = cached_reevaluate(run_dir, cache, episodes)
    return {k: result[k] for k in ("episodes", "mean", "sem")}


def retrain_modes(text: str | None, spec: StudySpec, sweep: str | None) -> tuple[str, ...]:
    """The modes whose best designs --sweep retrains: --retrain's, checked, or the study's gmm and
    uniform. Mode fixed flies the design it is given, so it has no found design to judge."""
    if text is None:
        return tuple(m for m in retrain.RETRAIN_MODES if m in spec.modes)
    if not sweep:
        raise StudyError("--retrain: needs --sweep (the retrained designs are judged against a sweep)")
    modes = parse_modes(text, "--retrain")
    for m in modes:
        if m not in retrain.RETRAIN_MODES:
            raise StudyError(f"--retrain: mode {m!r} has no design of its own to judge "
                             f"(choose from {', '.join(retrain.RETRAIN_MODES)})")
        if m not in spec.modes:
            raise StudyError(f"--retrain: mode {m!r} is not among the study's --modes ({', '.join(spec.modes)})")
    return modes


def judge_designs(spec: StudySpec, records: list[dict], landscape: dict, out: Path, workers: int,
                  parallel: int, progress: bool, echo, modes: tuple[str, ...] = retrain.RETRAIN_MODES) -> int:
    """Retrain each finished run of `modes` (gmm, uniform) alone at its best design as the sweep
    trained its points (its seeds, steps and --set; resumable, in DIR/retrain) and add its fresh
    score and near-optimal verdict to the run's record as "retrain"."""
    from coaegis.services.report.evaluate import EvaluateError, cached_reevaluate

    planned = retrain.plan_retrains(spec, records, out, landscape, modes)
    try:
        states = {run.run_dir: run_state(run) for _, run, _ in planned}
    except StudyError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    jobs = [Job(run, states[run.run_dir].action, run_argv(one, run, states[run.run_dir].action, workers, progress),
                None if parallel == 1 else out / "logs" / f"retrain-{run.run_dir.name}.log")
            for _, run, one in planned if states[run.run_dir].action != "skip"]
    echo(f"retraining {len(jobs)} final design(s) in fixed mode ({len(planned) - len(jobs)} done before)")
    try:
        execute(jobs, parallel, echo)
    except KeyboardInterrupt:
        echo("interrupted; run the same command again to continue where it stopped")
        return 130
    fresh: dict[str, list] = {}
    for rec, run, _ in planned:
        if read_summary(run.run_dir) is None:
            echo(f"retraining {run.run_dir.name} did not finish; {rec['dir']}'s design is not judged")
            fresh[rec["dir"]] = None
            continue
        try:
            # on the sweep's own number of fresh episodes, so the score is a point's in every respect
            result = cached_reevaluate(run.run_dir, out / "evaluations" / "retrain", landscape["episodes"])
        except EvaluateError as exc:
            echo(f"retraining {run.run_dir.name} not evaluated: {exc}")
            fresh[rec["dir"]] = None
            continue
        if fresh.setdefault(rec["dir"], []) is not None:
            fresh[rec["dir"]].append(result)
    for rec in records:
        if fresh.get(rec["dir"]):  # every seed of the sweep retrained and flown
            rec["retrain"] = retrain.verdict(landscape, fresh[rec["dir"]])
    return 0


def main(argv: list[str] | None = None) -> None:
    sys.exit(run_study(sys.argv[1:] if argv is None else argv))


def run_study(argv: list[str]) -> int:
    args = parse_case_args(parser(), argv)
    out = Path(args.out) if args.out else Path("studies") / args.case
    try:
        spec = StudySpec(case=args.case, seeds=seed_range(args.seeds, args.first_seed), modes=parse_modes(args.modes),
                         design=args.design, total_steps=args.total_steps, sets=tuple(args.set))
        if args.evaluate != 0 and args.evaluate < 2:
            raise StudyError(f"--evaluate: must be 0 (off) or >= 2 episodes (got {args.evaluate})")
        workers = workers_per_run(args.parallel, args.workers)
        runs = plan(spec, out)
        states = {r.name: run_state(r) for r in runs}
        landscape = None
        if args.sweep:
            if not args.evaluate:
                raise StudyError("--sweep: needs --evaluate N (the retrained designs are scored on fresh episodes)")
            landscape = retrain.load_landscape(Path(args.sweep), spec)
        judged_modes = retrain_modes(args.retrain, spec, args.sweep)
    except StudyError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    if spec.design and "fixed" not in spec.modes:
        print("note: --design is used by mode fixed only; ignored", file=sys.stderr)
    echo = lambda text: print(f"study: {text}", file=sys.stderr, flush=True)  # noqa: E731
    todo = [r for r in runs if states[r.name].action != "skip"]
    echo(f"{spec.case}: {len(spec.seeds)} seed(s) x {len(spec.modes)} mode(s) = {len(runs)} runs in {out}; "
         f"{len(runs) - len(todo)} finished (skipped), "
         f"{sum(states[r.name].action == 'resume' for r in todo)} to resume, "
         f"{sum(states[r.name].action == 'start' for r in todo)} to start")
    out.mkdir(parents=True, exist_ok=True)
    # One run at a time may use the terminal (its progress bar); concurrent runs write logs.
    progress = not args.no_progress and args.parallel == 1
    jobs = [Job(r, states[r.name].action, run_argv(spec, r, states[r.name].action, workers, progress),
                None if args.parallel == 1 else out / "logs" / f"{r.name}.log") for r in todo]
    try:
        codes = execute(jobs, args.parallel, echo)
    except KeyboardInterrupt:
        echo("interrupted; run the same command again to continue where it stopped")
        return 130
    did = {"skip": "skipped", "resume": "resumed", "start": "started"}
    records = [aggregate.run_record(r, read_summary(r.run_dir), did[states[r.name].action], codes.get(r.name))
               for r in runs]
    evaluation_notes = []
    if args.evaluate:
        from coaegis.services.report.evaluate import EvaluateError

        for r, rec in zip(runs, records):
            if rec["status"] == "finished":
                try:
                    rec["fresh_eval"] = fresh_evaluation(r.run_dir, out / "evaluations", args.evaluate)
                except EvaluateError as exc:
                    evaluation_notes.append(f"not evaluated on fresh episodes: {exc}")
    if landscape is not None:
        code = judge_designs(spec, records, landscape, out, workers, args.parallel, progress, echo, judged_modes)
        if code:
            return code
    result = aggregate.aggregate(spec, runs, records)
    if landscape is not None:
        from coaegis.services.report.evaluate import path_from

        result["sweep"] = {**landscape, "dir": path_from(out, landscape["dir"]),  # as the study names it
                           "retrained_modes": list(judged_modes)}
        result["near_optimal"] = retrain.near_optimal_counts(records, spec.modes)
    finished = [r.run_dir for r, rec in zip(runs, records) if rec["status"] == "finished"]
    result["figures"], result["notes"] = write_report(finished, out) if finished else ([], ["no finished run"])
    result["notes"] = result["notes"] + evaluation_notes
    atomic_write_text(out / "study.json", json.dumps(result, indent=2) + "\n")
    atomic_write_text(out / "study.md", markdown.render(result))
    failed = [rec["dir"] for rec in records if rec["status"] != "finished"]
    echo(f"wrote {out / 'study.md'}, {out / 'study.json'} and {len(result['figures'])} figure(s)")
    if failed:
        echo(f"{len(failed)} run(s) did not finish: {', '.join(failed)}; run the same command again to resume them")
        return 1
    return 0


if __name__ == "__main__":
    main()
