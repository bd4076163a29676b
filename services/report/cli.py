"""`coaegis report RUN_DIR [RUN_DIR ...]`: PNG figures of finished runs and a report.md beside them."""

from __future__ import annotations

import argparse
import importlib
import os
import re
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

from coaegis.services.report import figures  # noqa: E402
from coaegis.services.report.data import RunData, RunDirError, load_run  # noqa: E402

MAX_ANALYSED_STATES = 30  # critical speeds: states sampled evenly over the run (each mean costs a scan)


def parse_steps(text: str | None) -> list[int] | None:
    if not text:
        return None
    try:
        steps = sorted({int(x.replace("_", "")) for x in text.split(",") if x.strip()})
    except ValueError:
        raise SystemExit(f"error: --steps {text!r}: expected comma-separated step counts, e.g. 61440,184320")
    if any(s < 0 for s in steps):
        raise SystemExit("error: --steps: steps must be non-negative")
    return steps


def safe_name(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", text)


def _fmt(x, spec: str = ",.2f") -> str:
    return "–" if x is None else format(x, spec)


def load_sweep(sweep_dir: Path) -> dict:
    import json

    try:
        sweep = json.loads((sweep_dir / "sweep.json").read_text())
    except (OSError, ValueError) as exc:
        raise RunDirError(f"--sweep {sweep_dir}: no readable sweep.json ({exc})") from None
    if not isinstance(sweep, dict) or not all(k in sweep for k in ("case", "axes", "points", "landscape")):
        raise RunDirError(f"--sweep {sweep_dir}: sweep.json lacks case, axes, points or landscape")
    return sweep


def load_glider_maps(path: Path) -> dict:
    """A glider_metrics.json of `coaegis analyse glider --grid`, checked enough to draw."""
    import json

    try:
        maps = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise RunDirError(f"--glider-maps {path}: not a readable glider_metrics.json ({exc})") from None
    if not isinstance(maps, dict) or not isinstance(maps.get("designs"), list) or not maps["designs"]:
        raise RunDirError(f"--glider-maps {path}: no designs (write it with coaegis analyse glider --grid NxM)")
    return maps


class Report:
    def __init__(self, runs: list[RunData], out: Path):
        self.runs, self.out = runs, out
        self.figures: list[tuple[str, str, str]] = []  # (section, file name, caption)
        self.notes: list[str] = []

    def add(self, section: str, fig, name: str, caption: str) -> None:
        figures.save(fig, self.out / name)
        self.figures.append((section, name, caption))

    # --- figures ---------------------------------------------------------------------------
    def reward(self) -> None:
        with_metrics = [r for r in self.runs if figures.run_curve(r) is not None]
        if not with_metrics:
            self.notes.append("reward curve skipped: no run has a metrics.csv with episodes_this_round "
                              "and mean_return_round")
            return
        self.add("Reward curve", figures.reward_figure(with_metrics), "reward.png",
                 f"Mean return of the episodes that ended in the last {figures.SMOOTHING_EPOCHS} outer iterations "
                 "(whole outer iterations, because gmm and uniform reset every slot at each one), vs environment "
                 "steps; runs of one mode aggregated over seeds as mean ± 1 standard deviation.")

    def landscapes(self, steps: list[int] | None) -> None:
        for run in self.runs:
            if not run.states:
                self.notes.append(f"{run.run_id}: no distribution.jsonl, no design landscape")
                continue
            wanted = steps if steps is not None else [*run.prune_steps(), run.last_step]
            done = set()
            for step in wanted:
                index = figures.state_at(run, step)
                if index is None:
                    self.notes.append(f"{run.run_id}: no distribution state at or after step {step:,} "
                                      f"(the run ends at {run.last_step:,})")
                    continue
                if index in done:
                    continue
                done.add(index)
                shown = int(run.states[index]["step"])
                name = f"landscape_{safe_name(run.run_id)}_step{shown}.png"
                self.add("Design landscapes", figures.landscape_figure(run, index), name,
                         f"{run.run_id}: the design distribution at step {shown:,}"
                         + (f" (requested {step:,})" if shown != step else "")
                         + " — 1σ/2σ ellipses and means of the components, sampled designs coloured by return.")

    def prunes(self) -> None:
        from coaegis.services.report import prune_figures

        for run in self.runs:
            if not prune_figures.prune_events_with_records(run):
                continue  # fixed and uniform runs never prune; older runs have no per-component record
            self.add("Prune decisions", prune_figures.prune_figure(run), f"prunes_{safe_name(run.run_id)}.png",
                     f"{run.run_id}: at every prune, each component's evaluation mean and its paired difference to "
                     "the best with ±1 and ±2 standard-error bars, and what the prune decided.")

    def sweep(self, sweep: dict, sweep_dir: Path) -> None:
        """Each run's component means over its iterations, drawn over a `coaegis sweep` heat map
        (sweep.json of sweep_dir, read by load_sweep)."""
        from coaegis.services.report import sweep_figures

        for run in self.runs:
            if run.case != sweep.get("case") or not run.states:
                self.notes.append(f"{run.run_id}: not drawn over the sweep (case {run.case}, the sweep's "
                                  f"{sweep.get('case')}; {len(run.states)} distribution states)")
                continue
            try:
                fig = sweep_figures.sweep_figure(sweep, [run])
            except ValueError as exc:
                self.notes.append(f"{run.run_id}: no sweep overlay ({exc})")
                continue
            self.add("Against the sweep", fig, f"sweep_{safe_name(run.run_id)}.png",
                     f"{run.run_id}: its components' means over the outer iterations (lines, a dot at the last) "
                     f"over the fresh scores of fixed-design policies from `coaegis sweep` ({sweep_dir.name}).")

    def case_figures(self) -> None:
        """Each run's own case figures (coaegis.services.case_hooks: a function(report, run) that
        calls report.add and may append to report.notes)."""
        from coaegis.common.cases import describe_case
        from coaegis.services.case_hooks import report_figures_of

        for run in self.runs:
            try:
                spec = describe_case(run.case, run.config.get("case_params"), run.config.get("episode_steps") or 0)
            except ValueError as exc:
                self.notes.append(f"{run.run_id}: no case figures ({exc})")
                continue
            figures = report_figures_of(spec)
            if figures is not None:
                figures(self, run)

    def glider_maps(self, maps: dict, path: Path) -> None:
        """Each glider run's component means over the outer iterations, and its best design, over
        the maps of the model's flight physics (a --grid glider_metrics.json)."""
        from coaegis.services.report import glider_maps

        for run in self.runs:
            if run.case != "glider":
                continue
            overlays = []
            if run.states:
                names = run.states[-1]["space"]["names"]
                s, a = names.index("s_ref"), names.index("aspect_ratio")
                tracks: dict[int, list[tuple[float, float]]] = {}
                for state in run.states:
                    for c in state["components"]:
                        if c.get("live", True):
                            tracks.setdefault(int(c["id"]), []).append((float(c["mean"][s]), float(c["mean"][a])))
                overlays += [(f"component {cid}", points) for cid, points in sorted(tracks.items())]
            best = (run.summary or {}).get("best_design")
            if best:
                overlays.append(("best design", [(float(best["s_ref"]), float(best["aspect_ratio"]))]))
            if not overlays:
                self.notes.append(f"{run.run_id}: no distribution and no final design to draw over the glider maps")
                continue
            fig = glider_maps.metric_maps(maps["designs"], glider_maps.REPORT_METRICS, columns=3,
                                          overlays=tuple(overlays))
            self.add("Glider", fig, f"glider_maps_{safe_name(run.run_id)}.png",
                     f"{run.run_id}: its components' means (lines, a dot at the last) and its best design over the "
                     f"model's flight physics from `coaegis analyse glider --grid` ({path.name}).")

    def glider(self, run: RunData) -> None:
        design = (run.summary or {}).get("best_design")
        if not design:
            self.notes.append(f"{run.run_id}: no final design (unfinished run?), no flight path")
            return
        if not (run.path / "checkpoints" / "learner.pt").exists():
            self.notes.append(f"{run.run_id}: no checkpoints/learner.pt, no flight path")
            return
        from coaegis.services.report import flight

        path = flight.fly(run.path, design, seed=run.seed or 0)
        self.add("Glider", flight.flight_path_figure(run, path), f"flight_path_{safe_name(run.run_id)}.png",
                 f"{run.run_id}: one mission of the final policy with the best design, in 3-D over the thermal "
                 f"field, {path.reached} waypoint(s) reached, ended by {path.outcome}.")

    def ppf(self, run: RunData) -> None:
        try:
            analysis = importlib.import_module("coaegis.common.cases.ppf.analysis")
        except ImportError as exc:
            self.notes.append(f"{run.run_id}: critical speeds and root locus skipped — common.cases.ppf is not "
                              f"available ({exc})")
            return
        if run.states:
            states = run.states
            if len(states) > MAX_ANALYSED_STATES:
                keep = sorted(set(round(i * (len(states) - 1) / (MAX_ANALYSED_STATES - 1))
                                  for i in range(MAX_ANALYSED_STATES)))
                states = [states[i] for i in keep]
            history = analysis.critical_speed_history(states)
            self.add("Pitch-plunge-flap", figures.critical_speed_figure(run, history),
                     f"critical_speeds_{safe_name(run.run_id)}.png",
                     f"{run.run_id}: flutter, divergence and control-reversal speeds of the live components' means "
                     f"over the run ({len(states)} distribution states).")
        design = (run.summary or {}).get("best_design")
        if not design and run.states:
            live = [c for c in run.states[-1]["components"] if c.get("live", True)]
            if live:
                design = dict(zip(run.states[-1]["space"]["names"], live[0]["mean"]))
        if not design:
            self.notes.append(f"{run.run_id}: no final design, no root locus")
            return
        speeds, eigenvalues = analysis.root_locus(design)
        self.add("Pitch-plunge-flap", figures.root_locus_figure(run, design, speeds, eigenvalues),
                 f"root_locus_{safe_name(run.run_id)}.png",
                 f"{run.run_id}: root locus of the final design over airspeed {speeds[0]:g}–{speeds[-1]:g} m/s.")

    # --- report.md -------------------------------------------------------------------------
    def relative(self, path: Path) -> str:
        """`path` relative to the report's directory: what a report says must not name this
        machine's directories, and stays true when the study directory moves."""
        return os.path.relpath(Path(path).resolve(), Path(self.out).resolve())

    def markdown(self) -> str:
        lines = ["# coaegis report", "", f"{len(self.runs)} run(s), figures in this directory.", "", "## Runs", "",
                 "| run | directory | case | mode | seed | steps | wall time [s] | final mean return (100) | "
                 "best evaluation return | best design | final components |",
                 "|---|---|---|---|---|---|---|---|---|---|---|"]
        for r in self.runs:
            s = r.summary or {}
            best = ", ".join(f"{k}={v:.4g}" for k, v in (s.get("best_design") or {}).items()) or "–"
            lines.append(f"| {r.run_id} | `{self.relative(r.path)}` | {r.case} | {r.mode} | {r.seed} | "
                         f"{_fmt(s.get('total_steps', r.total_steps), ',')} | {_fmt(s.get('wall_time_s'), '.1f')} | "
                         f"{_fmt(s.get('final_mean_return_100'))} | {_fmt(s.get('best_eval_return'))} | {best} | "
                         f"{len(s.get('final_components') or []) or '–'} |")
        section = None
        lines += ["", "## Figures"]
        for sec, name, caption in self.figures:
            if sec != section:
                lines += ["", f"### {sec}"]
                section = sec
            lines += ["", f"![{name}]({name})", "", f"`{name}` — {caption}"]
        if self.notes:
            lines += ["", "## Notes", ""] + [f"- {n}" for n in self.notes]
        return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="coaegis report", description="paper-style figures of finished runs")
    p.add_argument("run_dirs", nargs="+", metavar="RUN_DIR")
    p.add_argument("--out", metavar="DIR", help="output directory (default RUN_DIR/report for one run, ./report "
                                                "for several)")
    p.add_argument("--steps", help="steps of the design landscapes, e.g. 61440,184320 (default: every prune and "
                                   "the end)")
    p.add_argument("--sweep", metavar="SWEEP_DIR", help="also draw each run's component means over this `coaegis "
                                                         "sweep` heat map")
    p.add_argument("--glider-maps", metavar="FILE", help="a glider_metrics.json of `coaegis analyse glider --grid`: "
                                                          "draw each glider run's designs over its maps")
    args = p.parse_args(argv)
    steps = parse_steps(args.steps)
    try:
        runs = [load_run(d) for d in args.run_dirs]
        sweep = load_sweep(Path(args.sweep)) if args.sweep else None
        maps = load_glider_maps(Path(args.glider_maps)) if args.glider_maps else None
    except RunDirError as exc:
        print(f"error: {exc}", file=sys.stderr)
        sys.exit(2)
    out = Path(args.out) if args.out else (runs[0].path / "report" if len(runs) == 1 else Path("report"))
    out.mkdir(parents=True, exist_ok=True)
    report = Report(runs, out)
    report.reward()
    report.landscapes(steps)
    report.prunes()
    report.case_figures()
    if sweep is not None:
        report.sweep(sweep, Path(args.sweep))
    if maps is not None:
        report.glider_maps(maps, Path(args.glider_maps))
    (out / "report.md").write_text(report.markdown())
    for _, name, _ in report.figures:
        print(out / name)
    print(out / "report.md")
    for note in report.notes:
        print(f"note: {note}", file=sys.stderr)


if __name__ == "__main__":
    main()
