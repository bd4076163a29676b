"""`coaegis sweep`: the grid and its bad input, the ground-truth statistics (by hand), retries of
crashed runs as real processes, the heat map, and one tiny real sweep through the CLI, run twice."""

from __future__ import annotations

import json
import math
import sys
import time

import matplotlib
import numpy as np
import pytest

from runs import coaegis
from coaegis.services.report.data import load_run
from coaegis.services.report.evaluate import reevaluate
from coaegis.services.study.core import run_state
from coaegis.services.study.runner import Job
from coaegis.services.sweep import core
from coaegis.services.sweep.cli import collect, run_sweep, run_with_retries
from coaegis.services.sweep.core import SweepError, build_spec

matplotlib.use("Agg")


# --- the grid ------------------------------------------------------------------------------------

def test_grid_points_span_the_bounds_exactly_row_major():
    spec = build_spec("smd", "3x2", (0,))
    assert spec.shape == (3, 2)
    assert [a.values for a in spec.axes] == [(-1.0, 0.0, 1.0), (-1.0, 1.0)]
    assert spec.points() == [{"k": k, "c": c} for k in (-1.0, 0.0, 1.0) for c in (-1.0, 1.0)]
    # a slice and a sub-range: x_cg_w held, k_beta over part of its bounds
    ppf = build_spec("ppf", "2x3", (0,), at="x_cg_w=-0.54", ranges="k_beta=10:30")
    assert [a.name for a in ppf.swept] == ["k_alpha", "k_beta"] and ppf.shape == (2, 3)
    assert ppf.axes[0].values == (-0.54,) and ppf.axes[2].values == (10.0, 20.0, 30.0)
    assert all(p["x_cg_w"] == -0.54 for p in ppf.points()) and len(ppf.points()) == 6


def test_point_designs_round_trip_exactly_through_the_design_option(tmp_path):
    spec = build_spec("ppf", "3x3x3", (0,))
    planned = core.plan_points(spec, tmp_path)
    assert len(planned) == 27 and [i for i, _, _ in planned] == list(range(27))
    for i, run, one in planned:
        assert run.run_dir == tmp_path / "runs" / core.point_name(i, 0)
        assert run.config.mode == "fixed" and run.config.design == one.design
        parsed = dict(zip(("x_cg_w", "k_alpha", "k_beta"),
                          run.config.case_spec().parse_design(run.config.design).tolist()))
        assert parsed == spec.points()[i]  # bitwise: repr-exact text


@pytest.mark.parametrize("kwargs, message", [
    (dict(case_name="nope", grid="5x5"), r"^CASE: unknown .*'nope'"),
    (dict(case_name="smd", grid="1x5"), r"^--grid: 1 points for k is outside 2\.\.20"),
    (dict(case_name="smd", grid="5x21"), r"^--grid: 21 points for c is outside 2\.\.20"),
    (dict(case_name="smd", grid="5"), r"^--grid: '5' gives 1 axis count\(s\) but 2"),
    (dict(case_name="smd", grid="5xa"), r"^--grid: '5xa' is not points per axis"),
    (dict(case_name="smd", grid="5", at="k=1.5"), r"^--at: k=1\.5 is outside the design space \[-1, 1\]"),
    (dict(case_name="smd", grid="5", at="k=nan"), r"^--at: k='nan' is not finite"),
    (dict(case_name="smd", grid="5", at="m=1"), r"^--at: unknown design parameter 'm'"),
    (dict(case_name="smd", grid="5", at="k=0,c=0"), r"^--at: every design parameter is held"),
    (dict(case_name="smd", grid="5x5", ranges="c=-2:0"), r"^--range: c value -2 is outside the design space"),
    (dict(case_name="smd", grid="5x5", ranges="c=0.5:0"), r"^--range: c=0.5:0 needs LO < HI"),
    (dict(case_name="smd", grid="5x5", ranges="c=0"), r"^--range: c='0': expected LO:HI"),
    (dict(case_name="smd", grid="5", at="k=0", ranges="k=0:1"), r"^--range: 'k' is held fixed"),
    (dict(case_name="smd", grid="5x5", episodes=1), r"^--episodes: must be >= 2"),
])
def test_bad_input_is_refused_naming_the_value(kwargs, message):
    with pytest.raises(SweepError, match=message):
        build_spec(seeds=(0,), **kwargs)


@pytest.mark.parametrize("args, field", [
    (["nope", "--grid", "2x2"], "CASE"), (["smd", "--grid", "2x30"], "--grid"), (["smd", "--grid", "2x2",
     "--seeds", "0"], "--seeds"), (["smd", "--grid", "2x2", "--retries", "-1"], "--retries"),
    (["smd", "--grid", "2x2", "--set", "n_envs=8"], "n_envs"), (["smd", "--grid", "2x2", "--set", "seed=1"],
                                                                  "--set seed"),
])
def test_cli_refuses_bad_input_before_making_anything(tmp_path, capsys, args, field):
    out = tmp_path / "sweep"
    assert run_sweep([*args, "--out", str(out)]) == 2
    assert capsys.readouterr().err.startswith(f"error: {field}")
    assert not out.exists()


# --- the ground truth ----------------------------------------------------------------------------

def test_point_score_landscape_and_near_optimal_by_hand():
    one = core.point_score([{"mean": -10.0, "sem": 2.0, "mean_length": 100.0}])
    assert one == {"n_seeds": 1, "mean": -10.0, "sem": 2.0, "mean_length": 100.0}
    # three seeds: mean -20, sample std of (-10, -20, -30) is 10, s.e. 10 / sqrt(3)
    three = core.point_score([{"mean": m, "sem": 1.0} for m in (-10.0, -20.0, -30.0)])
    assert three["mean"] == -20.0 and three["sem"] == pytest.approx(10 / math.sqrt(3))
    points = [{"index": i, "design": {"k": float(i)}, "score": {"mean": m, "sem": 1.0}}
              for i, m in enumerate([-40.0, -10.0, -30.0, -20.0])]
    points.append({"index": 4, "design": {"k": 4.0}, "score": {"mean": None, "sem": None}})  # crashed
    land = core.landscape(points)
    # scores -40, -30, -20, -10: the 75th percentile by linear interpolation is -17.5
    assert land["scored_points"] == 4 and land["best"]["index"] == 1 and land["best"]["mean"] == -10.0
    assert land["p75"] == pytest.approx(-17.5) and land["median"] == pytest.approx(-25.0)
    assert core.near_optimal(land, -18.0, 1.0) and not core.near_optimal(land, -19.0, 1.0)
    assert core.landscape(points[4:])["best"] is None


def test_collect_scores_only_points_whose_every_seed_finished(tmp_path):
    """A point with a crashed seed is listed with its exit code and gets no score."""
    spec = build_spec("smd", "2x2", (0, 1), total_steps=4096, sets=("n_env=8",))
    planned = core.plan_points(spec, tmp_path)
    for i, run, _ in planned:
        if (i, run.seed) == (3, 1):
            continue  # crashed for good: no summary
        run.run_dir.mkdir(parents=True)
        (run.run_dir / "summary.json").write_text(json.dumps({
            "run": run.name, "case": "smd", "mode": "fixed", "seed": run.seed, "total_steps": 4096,
            "wall_time_s": 1.0, "best_design": spec.points()[i], "best_eval_return": -1.0,
            "final_components": [{"id": 0}]}))
        (tmp_path / "evaluations").mkdir(exist_ok=True)
        (tmp_path / "evaluations" / f"{run.name}.json").write_text(json.dumps({
            "run": run.name, "episodes": 128, "mean": -10.0 * (i + 1) - run.seed, "sem": 1.0, "std": 11.3,
            "mean_length": 256.0, "returns": [0.0] * 128}))
    sweep = collect(spec, planned, {"p003-s1": 3}, {"p003-s1": 2}, tmp_path, echo=lambda _: None)
    by_index = {p["index"]: p for p in sweep["points"]}
    assert by_index[0]["score"]["mean"] == pytest.approx(-10.5)  # seeds: -10, -11
    assert by_index[2]["score"]["mean"] == pytest.approx(-30.5)
    crashed = by_index[3]
    assert crashed["score"]["mean"] is None
    assert {"seed": 1, "status": "failed", "exit_code": 3, "attempts": 2} == {
        k: crashed["runs"][1][k] for k in ("seed", "status", "exit_code", "attempts")}
    assert sweep["landscape"]["scored_points"] == 3 and sweep["landscape"]["best"]["index"] == 0
    json.dumps(sweep, allow_nan=False)


@pytest.mark.integration
def test_a_crashed_run_is_retried_as_a_new_process(tmp_path):
    """The first start of the run exits 3 (and leaves a mark); the retry then succeeds."""
    spec = build_spec("smd", "2x2", (0,), total_steps=4096, sets=("n_env=8",))
    planned = core.plan_points(spec, tmp_path)[:2]
    marks = {run.name: tmp_path / f"{run.name}.mark" for _, run, _ in planned}
    flaky = "import pathlib, sys; p = pathlib.Path(sys.argv[1]); sys.exit(0 if p.exists() else p.touch() or 3)"
    fails = "raise SystemExit(5)"

    def make_job(run, one, action):
        code = flaky if run.name == "p000-s0" else fails
        return Job(run, action, [sys.executable, "-c", code, str(marks[run.name])])

    todo = [(run, one) for _, run, one in planned]
    states = {run.name: run_state(run) for run, _ in todo}
    codes, attempts = run_with_retries(todo, make_job, states, retries=2, parallel=2, echo=lambda _: None)
    assert codes == {"p000-s0": 0, "p001-s0": 5}
    assert attempts == {"p000-s0": 2, "p001-s0": 3}
    marks["p000-s0"].unlink()
    codes, attempts = run_with_retries(todo, make_job, states, retries=0, parallel=2, echo=lambda _: None)
    assert codes == {"p000-s0": 3, "p001-s0": 5} and attempts == {"p000-s0": 1, "p001-s0": 1}


# --- the figure ----------------------------------------------------------------------------------

def fake_sweep(axes: list[dict], scores: list[float | None]) -> dict:
    shape = [len(a["values"]) for a in axes if a["swept"]]
    grids = np.meshgrid(*[a["values"] for a in axes], indexing="ij")
    points = [{"index": i, "design": {a["name"]: float(g.reshape(-1)[i]) for a, g in zip(axes, grids)},
               "score": {"mean": s, "sem": None if s is None else 1.0}} for i, s in enumerate(scores)]
    return {"case": "ppf", "grid": shape, "seeds": [0], "episodes": 4, "total_steps": 4096, "axes": axes,
            "points": points, "landscape": core.landscape(points)}


def test_heat_map_of_three_axes_draws_a_panel_per_value_and_marks_the_best(tmp_path):
    from coaegis.services.report import figures, sweep_figures

    axes = [{"name": "x_cg_w", "unit": "", "values": [-0.8, 0.0, 0.8], "swept": True},
            {"name": "k_alpha", "unit": "N m/rad", "values": [50.0, 260.0], "swept": True},
            {"name": "k_beta", "unit": "N m/rad", "values": [1.0, 15.0, 30.0], "swept": True}]
    scores = [float(-i) for i in range(18)]
    scores[5] = None
    fig = sweep_figures.sweep_figure(fake_sweep(axes, scores))
    heat = [ax for ax in fig.axes if ax.collections and ax.get_label() != "<colorbar>"]
    assert len(heat) == 3 + 1  # three panels and the colour bar
    assert [ax.get_title() for ax in heat[:3]] == [f"k_beta = {v:g} N m/rad" for v in (1, 15, 30)]
    texts = [t.get_text() for ax in heat[:3] for t in ax.texts]
    assert texts.count("×") == 1 and "-17" in texts and "0" in texts
    stars = [line for ax in heat[:3] for line in ax.lines if line.get_marker() == "*"]
    assert len(stars) == 1 and stars[0].axes is heat[0]  # the best point (index 0) lies at k_beta = 1
    path = figures.save(fig, tmp_path / "sweep.png")
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(ValueError, match="1 to 3 swept axes"):
        sweep_figures.sweep_figure(fake_sweep([{**a, "values": a["values"][:1], "swept": False} for a in axes],
                                              [1.0]))


# --- end to end ----------------------------------------------------------------------------------

@pytest.mark.integration
def test_tiny_sweep_end_to_end_then_nothing_reruns(tmp_path, short_run):
    """smd, a 2x2 grid of two-round fixed-design runs, two at a time, through the real CLI; each
    point's score is its run flown again by `coaegis evaluate`'s code; the co-design run of the
    session overlays the heat map in `coaegis report --sweep`."""
    out = tmp_path / "sweep"
    args = ["sweep", "smd", "--grid", "2x2", "--range", "c=-0.5:0.5", "--episodes", "4", "--workers", "1",
            "--parallel", "2", "--out", str(out), "--no-progress", "--total-steps", "4096", "--set", "algorithm.n_env=8",
            "--set", "evaluation.n_eval=2"]
    first = coaegis(*args, timeout=240)
    assert first.returncode == 0, first.stderr[-3000:]
    sweep = json.loads((out / "sweep.json").read_text())
    assert sweep["grid"] == [2, 2] and [p["design"] for p in sweep["points"]] == [
        {"k": k, "c": c} for k in (-1.0, 1.0) for c in (-0.5, 0.5)]
    for p in sweep["points"]:
        (r,) = p["runs"]
        summary = json.loads((out / r["dir"] / "summary.json").read_text())
        assert summary["mode"] == "fixed" and summary["best_design"] == p["design"] and r["attempts"] == 1
        again = reevaluate(out / r["dir"], 4)
        assert p["score"]["mean"] == again["mean"] and p["score"]["sem"] == again["sem"]
    scores = [p["score"]["mean"] for p in sweep["points"]]
    assert sweep["landscape"]["best"]["mean"] == max(scores)
    assert (out / "sweep.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    md = (out / "sweep.md").read_text()
    assert "| 4/4 |" in md and f"{max(scores):,.1f} ±" in md

    started = time.monotonic()
    second = coaegis(*args, timeout=90)
    assert second.returncode == 0, second.stderr[-3000:]
    assert "4 finished (skipped), 0 to run" in second.stderr and "starting" not in second.stderr
    assert time.monotonic() - started < 30
    assert [p["score"] for p in json.loads((out / "sweep.json").read_text())["points"]] == \
        [p["score"] for p in sweep["points"]]

    run_dir, _ = short_run
    report = coaegis("report", str(run_dir), "--sweep", str(out), "--out", str(tmp_path / "report"), timeout=120)
    assert report.returncode == 0, report.stderr[-3000:]
    name = f"sweep_{load_run(run_dir).run_id}.png"
    assert (tmp_path / "report" / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert name in (tmp_path / "report" / "report.md").read_text()
