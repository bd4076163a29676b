"""`coaegis report` on real runs of a tiny study (two seeds x two modes), and the ppf figures on a
synthetic pitch-plunge-flap run directory (3 design parameters: the pairwise grid)."""

from __future__ import annotations

import json
import math
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from coaegis.services.report import figures
from coaegis.services.report.cli import main as report_main
from coaegis.services.report.data import RunData, load_run

TINY = ["--workers", "1", "--no-progress", "--set", "algorithm.n_env=8", "--set", "algorithm.n_design=4",
        "--set", "algorithm.n_inner=1", "--set", "algorithm.n_freeze=1", "--set", "algorithm.n_prune=2",
        "--set", "evaluation.n_eval=2", "--total-steps", "8192"]
STUDY = [(mode, seed) for mode in ("gmm", "uniform") for seed in (0, 1)]


def png_size(path: Path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and data[12:16] == b"IHDR", f"{path} is not a PNG"
    return struct.unpack(">II", data[16:24])


def pixels(size_in: tuple[float, float]) -> tuple[int, int]:
    return round(size_in[0] * figures.DPI), round(size_in[1] * figures.DPI)


def figure_text(fig) -> str:
    return "\n".join(t.get_text() for t in fig.texts)


def report(*args: str) -> subprocess.CompletedProcess:
    """`coaegis report` as a user runs it."""
    return subprocess.run([sys.executable, "-m", "coaegis.services.cli", "report", *args], capture_output=True, text=True,
                          timeout=120)


def report_here(capsys, *args: str) -> tuple[int, str, str]:
    """The same command in this process (no second matplotlib start-up): (exit code, stdout, stderr)."""
    code = 0
    try:
        report_main(list(args))
    except SystemExit as exc:
        code = exc.code if isinstance(exc.code, int) else 1
    out = capsys.readouterr()
    return code, out.out, out.err


@pytest.fixture(scope="module")
def study(tmp_path_factory) -> dict[tuple[str, int], Path]:
    """The four runs, started together (each is mostly process start-up on two cores)."""
    base = tmp_path_factory.mktemp("study")
    dirs = {(mode, seed): base / f"{mode}-s{seed}" for mode, seed in STUDY}
    procs = {key: subprocess.Popen([sys.executable, "-m", "coaegis.services.cli", "run", "smd", "--mode", key[0], "--seed",
                                    str(key[1]), "--run-dir", str(d), *TINY],
                                   stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
             for key, d in dirs.items()}
    deadline = time.monotonic() + 240  # one budget for the four, which run at once
    for key, proc in procs.items():
        _, err = proc.communicate(timeout=max(1.0, deadline - time.monotonic()))
        assert proc.returncode == 0, f"{key}: {err[-2000:]}"
    return dirs


@pytest.mark.integration
def test_report_of_a_study_writes_every_figure(study, tmp_path):
    out = tmp_path / "report"
    result = report(*map(str, study.values()), "--out", str(out))
    assert result.returncode == 0, result.stderr
    runs = {key: load_run(d) for key, d in study.items()}
    expected = {"reward.png": pixels(figures.REWARD_SIZE)}
    for (mode, seed), run in runs.items():
        # default landscapes: every prune (gmm prunes at step 4096 here) and the end
        steps = [4096, 8192] if mode == "gmm" else [8192]
        assert run.prune_steps() == steps[:-1]
        for step in steps:
            expected[f"landscape_{run.run_id}_step{step}.png"] = pixels(figures.LANDSCAPE_SIZE_2D)
        if mode == "gmm":  # one prune: one row of the prune-decision figure
            expected[f"prunes_{run.run_id}.png"] = pixels((10.0, 1.2 + 2.6))
    written = sorted(p.name for p in out.glob("*.png"))
    assert written == sorted(expected)
    for name, size in expected.items():
        path = out / name
        assert path.stat().st_size > 20_000, name  # a drawn figure, not a blank canvas
        assert png_size(path) == size, name
        assert str(path) in result.stdout
    md = (out / "report.md").read_text()
    for name in expected:
        assert f"![{name}]({name})" in md
    for run in runs.values():
        assert f"| {run.run_id} |" in md and f"{run.summary['best_eval_return']:,.2f}" in md
    assert "| gmm |" in md and "| uniform |" in md


@pytest.mark.integration
def test_prune_figure_draws_each_components_standard_error(study):
    """The error bars are the recorded mean ± 1 s.e.; the records are the optimiser's own N_eval returns."""
    from coaegis.services.report import prune_figures

    run = load_run(study[("gmm", 0)])
    (event,) = prune_figures.prune_events_with_records(run)
    records = event["components"]
    assert [r["decision"] for r in records] == ["best", "survived", "pruned", "pruned"]
    for r in records:
        returns = np.array(r["returns"])
        assert len(returns) == 2 and r["mean"] == pytest.approx(returns.mean())
        assert r["sem"] == pytest.approx(returns.std(ddof=1) / np.sqrt(2))
    fig = prune_figures.prune_figure(run)
    means_ax = fig.axes[0]
    # the ±1 s.e. bars: the second of each component's two errorbar containers
    bars = [c for c in means_ax.containers][1::2]
    assert len(bars) == 4
    for r, bar in zip(records, bars):
        (segments,) = bar.lines[2]
        (x0, y0), (x1, y1) = segments.get_segments()[0]
        assert (y0, y1) == pytest.approx((r["mean"] - r["sem"], r["mean"] + r["sem"]))


@pytest.mark.integration
def test_reward_curve_aggregates_seeds_per_mode(study):
    runs = [load_run(d) for d in study.values()]
    fig = figures.reward_figure(runs)
    ax = fig.axes[0]
    labels = [line.get_label() for line in ax.get_lines()]
    assert any(lbl.startswith("gmm — 2 seed(s): 0, 1") for lbl in labels), labels
    assert any(lbl.startswith("uniform — 2 seed(s): 0, 1") for lbl in labels), labels
    assert len(ax.collections) == 2  # one band per mode
    gmm = next(line for line in ax.get_lines() if line.get_label().startswith("gmm"))
    both = [r for r in runs if r.mode == "gmm"]
    # by hand: each update's mean over the episodes that ended in the last 2 x N_inner updates (N_inner = 1 here)
    by_hand = []
    for r in both:
        n, mean_round = r.metrics["episodes_this_round"], r.metrics["mean_return_round"]
        per = [sum(n[j] * mean_round[j] for j in range(max(0, i - 1), i + 1) if n[j] > 0)
               / sum(n[j] for j in range(max(0, i - 1), i + 1)) for i in range(len(n))]
        by_hand.append(per)
    assert np.all(np.sum([r.metrics["episodes_this_round"] for r in both], axis=0) > 0)  # every point defined
    assert np.allclose(gmm.get_ydata(), np.mean(by_hand, axis=0))
    uniform = next(line for line in ax.get_lines() if line.get_label().startswith("uniform"))
    assert gmm.get_color() != uniform.get_color()
    assert ax.get_xlabel() == "environment steps" and "return" in ax.get_ylabel()
    assert all(r.run_id in figure_text(fig) for r in runs)


@pytest.mark.integration
def test_a_studys_list_of_run_ids_stays_below_the_axis_label_and_inside_the_figure(study):
    """Twenty-one runs (a seven-seed study of three modes) name themselves in a footer of several
    lines; it must not cover the x-axis label or the tick labels, nor run past the right edge."""
    import dataclasses

    from matplotlib.backends.backend_agg import FigureCanvasAgg

    runs = [load_run(d) for d in study.values()]
    many = [dataclasses.replace(runs[i % len(runs)], run_id=f"glider-uniform-s{i}-20261224-203232-{i:04x}")
            for i in range(21)]
    for some in (runs, many):
        fig = figures.reward_figure(some)
        renderer = FigureCanvasAgg(fig).get_renderer()
        (footer,) = [t for t in fig.texts if "runs:" in t.get_text()]
        ax = fig.axes[0]
        box = footer.get_window_extent(renderer)
        for other in (ax.xaxis.label, *ax.get_xticklabels()):
            if other.get_text():
                assert not box.overlaps(other.get_window_extent(renderer)), other.get_text()
        assert box.x1 <= fig.bbox.x1 and box.y0 >= fig.bbox.y0
        assert all(r.run_id in footer.get_text().replace("\n", " ") for r in some)


@pytest.mark.integration
def test_landscape_at_requested_steps_labels_units_and_prunes(study, tmp_path, capsys):
    gmm = study[("gmm", 0)]
    out = tmp_path / "one"
    code, _, err = report_here(capsys, str(gmm), "--out", str(out), "--steps", "4000,99999")
    assert code == 0, err
    run = load_run(gmm)
    assert sorted(p.name for p in out.glob("*.png")) == ["landscape_%s_step4096.png" % run.run_id,
                                                         "prunes_%s.png" % run.run_id, "reward.png"]
    md = (out / "report.md").read_text()
    assert "(requested 4,000)" in md and "no distribution state at or after step 99,999" in md
    index = figures.state_at(run, 4000)
    assert run.states[index]["step"] == 4096 and any(not c["live"] for c in run.states[index]["components"])
    fig = figures.landscape_figure(run, index)
    ax = fig.axes[0]
    assert ax.get_xlabel() == "k [N/m]" and ax.get_ylabel() == "c [N s/m]"
    notes = [t.get_text() for t in ax.texts]
    assert any("pruned @ 4,096" in t for t in notes), notes
    assert run.run_id in figure_text(fig) and "step 4,096" in figure_text(fig)


def write_ppf_run(run_dir: Path) -> None:
    """A pitch-plunge-flap run directory as the optimiser and learner would leave it (3 parameters)."""
    names, lower, upper = ["x_cg_w", "k_alpha", "k_beta"], [-0.8, 50.0, 1.0], [0.4, 260.0, 30.0]
    space = {"names": names, "lower": lower, "upper": upper, "units": ["semi-chords", "N m/rad", "N m/rad"]}
    rng = np.random.default_rng(0)
    cov = np.diag([0.05**2, 15.0**2, 2.0**2])
    states = []
    for k, step in enumerate([0, 2048, 4096, 6144]):
        comps = []
        for i, mean in enumerate([[-0.2, 150, 10], [0.1, 100, 20], [-0.5, 200, 5]]):
            pruned = 4096 if i == 2 and step >= 4096 else None
            moved = np.array(mean) + k * np.array([0.02, 3, 0.5])
            comps.append({"id": i, "live": pruned is None, "mean": moved.tolist(), "cov": cov.tolist(),
                          "scale_tril": np.sqrt(cov).tolist(), "pruned_at": pruned})
        designs = [{"design": rng.uniform(lower, upper).tolist(), "return": float(rng.normal(-100, 30)),
                    "component": int(rng.integers(3)), "epoch": k} for _ in range(20)]
        event = {"step": 4096, "version": 2, "pruned": [2], "survivors": [0, 1], "eval_returns": {}}
        events = [event] if step >= 4096 else []
        states.append({"step": step, "version": k, "epoch": k, "phase": "finished" if step == 6144 else "codesign",
                       "mode": "gmm", "space": space, "components": comps, "ranking": [], "prune_events": events,
                       "recent_designs": designs, "n_updates": k})
    run_dir.mkdir(parents=True)
    (run_dir / "distribution.jsonl").write_text("".join(json.dumps(s) + "\n" for s in states))
    (run_dir / "config.toml").write_text('case = "ppf"\nmode = "gmm"\nseed = 3\ntotal_steps = 6144\n')
    (run_dir / "metrics.csv").write_text("step,episodes_this_round,mean_return_round\n2048,8,-200\n4096,8,-150\n"
                                        "6144,8,-120\n")
    (run_dir / "summary.json").write_text(json.dumps({
        "run": "ppf-synthetic", "case": "ppf", "mode": "gmm", "seed": 3, "total_steps": 6144,
        "best_design": {"x_cg_w": -0.14, "k_alpha": 159.0, "k_beta": 11.5}, "best_eval_return": -90.0}))


@pytest.mark.integration
def test_ppf_report_draws_critical_speeds_root_locus_and_the_pairwise_grid(tmp_path, capsys):
    write_ppf_run(tmp_path / "ppf")
    out = tmp_path / "out"
    code, _, err = report_here(capsys, str(tmp_path / "ppf"), "--out", str(out))
    assert code == 0, err
    expected = {"reward.png": pixels(figures.REWARD_SIZE),
                "landscape_ppf-synthetic_step4096.png": pixels(figures.landscape_size(3)),
                "landscape_ppf-synthetic_step6144.png": pixels(figures.landscape_size(3)),
                "critical_speeds_ppf-synthetic.png": pixels(figures.CRITICAL_SIZE),
                "root_locus_ppf-synthetic.png": pixels(figures.LOCUS_SIZE)}
    assert sorted(p.name for p in out.glob("*.png")) == sorted(expected)
    for name, size in expected.items():
        assert png_size(out / name) == size and (out / name).stat().st_size > 20_000, name
    assert pixels(figures.landscape_size(3)) == (880, 760)
    run = load_run(tmp_path / "ppf")
    fig = figures.landscape_figure(run, len(run.states) - 1)
    labels = {(ax.get_xlabel(), ax.get_ylabel()) for ax in fig.axes if ax.get_xlabel()}
    assert labels == {("x_cg_w [semi-chords]", "k_alpha [N m/rad]"), ("x_cg_w [semi-chords]", "k_beta [N m/rad]"),
                      ("k_alpha [N m/rad]", "k_beta [N m/rad]")}
    md = (out / "report.md").read_text()
    assert all(f"![{name}]({name})" in md for name in expected)


def test_the_final_phases_design_is_a_star_in_every_pair_plot_and_named_in_the_title(tmp_path):
    """A state of the final phase carries final_design (docs/architecture.md): the landscape marks
    it in each pair of the pairwise grid and names it above the plots; a damaged one (a replayed
    line is not validated like a bus message) and a state without one draw no star."""
    write_ppf_run(tmp_path / "ppf")
    run = load_run(tmp_path / "ppf")
    last = run.states[-1]
    design = [-0.31, 171.5, 7.25]
    last["phase"] = "final"
    last["final_design"] = {"design": design, "source": "chosen", "since_step": 4096}

    def stars(fig):
        return {(ax.get_xlabel().split()[0], ax.get_ylabel().split()[0]): line.get_xydata().tolist()
                for ax in fig.axes for line in ax.get_lines() if line.get_marker() == "*"}

    fig = figures.landscape_figure(run, len(run.states) - 1)
    names = last["space"]["names"]
    assert stars(fig) == {(names[j], names[i]): [[design[j], design[i]]] for i in range(1, 3) for j in range(i)}
    assert "final design (the chosen design): x_cg_w -0.31, k_alpha 171.5, k_beta 7.25, since step 4,096" \
        in fig._suptitle.get_text()
    for damaged in ({"design": design[:2], "source": "chosen", "since_step": 4096},
                    {"design": [math.nan, *design[1:]], "source": "chosen", "since_step": 4096},
                    {"design": design, "source": "guess", "since_step": 4096}, "star"):
        last["final_design"] = damaged
        fig = figures.landscape_figure(run, len(run.states) - 1)
        assert stars(fig) == {} and "final design" not in fig._suptitle.get_text(), damaged
    assert stars(figures.landscape_figure(run, 0)) == {}


def test_a_one_parameter_landscape_draws_returns_bands_and_the_final_design(tmp_path):
    """One design parameter (a user's env may have one): returns against the parameter, one mean
    line per component, and the final phase's design as a star on the top edge, named in the title."""
    write_ppf_run(tmp_path / "ppf")
    run = load_run(tmp_path / "ppf")
    for state in run.states:
        space = state["space"]
        state["space"] = {k: v[:1] for k, v in space.items()}
        for c in state["components"]:
            c["mean"], c["cov"] = c["mean"][:1], [[np.asarray(c["cov"])[0, 0]]]
        for d in state["recent_designs"]:
            d["design"] = d["design"][:1]
    last = run.states[-1]
    last["phase"], last["final_design"] = "final", {"design": [-0.31], "source": "mean", "since_step": 4096}
    fig = figures.landscape_figure(run, len(run.states) - 1)
    ax = fig.axes[0]
    assert ax.get_xlabel() == "x_cg_w [semi-chords]" and ax.get_ylabel() == "episode return"
    means = sorted(line.get_xdata()[0] for line in ax.get_lines() if line.get_marker() != "*")
    assert means == pytest.approx(sorted(c["mean"][0] for c in last["components"]))
    (star,) = [line for line in ax.get_lines() if line.get_marker() == "*"]
    assert star.get_xydata().tolist() == [[-0.31, 1.0]]
    assert "final design (the survivor's mean): x_cg_w -0.31, since step 4,096" in fig._suptitle.get_text()
    returns = sorted(d["return"] for d in figures.designs_for(run, len(run.states) - 1))
    assert sorted(ax.collections[0].get_offsets()[:, 1]) == pytest.approx(returns)


def test_glider_flight_path_needs_a_final_design_and_a_policy(tmp_path, capsys):
    run_dir = tmp_path / "glider"
    run_dir.mkdir()
    (run_dir / "metrics.csv").write_text("step,episodes_this_round,mean_return_round\n100,3,1.0\n200,3,2.0\n")
    (run_dir / "summary.json").write_text(json.dumps({"run": "g", "case": "glider", "mode": "fixed", "seed": 0}))
    out = tmp_path / "out"
    code, _, err = report_here(capsys, str(run_dir), "--out", str(out))
    assert code == 0, err
    assert [p.name for p in out.glob("*.png")] == ["reward.png"]
    assert "no final design (unfinished run?), no flight path" in (out / "report.md").read_text()
    assert "no flight path" in err
    # With a design but no learner checkpoint, the note says what is missing.
    (run_dir / "summary.json").write_text(json.dumps({"run": "g", "case": "glider", "mode": "fixed", "seed": 0,
                                                      "best_design": {"s_ref": 0.24, "aspect_ratio": 17.25}}))
    code, _, err = report_here(capsys, str(run_dir), "--out", str(out))
    assert code == 0 and "no checkpoints/learner.pt, no flight path" in err
    code, _, err = report_here(capsys, str(tmp_path / "nothing-here"))
    assert code == 2 and "not a directory" in err


@pytest.mark.integration
def test_glider_runs_are_drawn_over_the_maps_of_analyse_glider_grid(tmp_path, capsys):
    from coaegis.common.cases.glider.flight_metrics import METRICS

    run_dir = tmp_path / "glider"
    run_dir.mkdir()
    (run_dir / "metrics.csv").write_text("step,episodes_this_round,mean_return_round\n100,3,1.0\n200,3,2.0\n")
    (run_dir / "summary.json").write_text(json.dumps({"run": "g", "case": "glider", "mode": "fixed", "seed": 0,
                                                      "best_design": {"s_ref": 0.24, "aspect_ratio": 17.25}}))
    rows = [{"s_ref": s, "aspect_ratio": a, **{name: s * a + k for k, name in enumerate(METRICS)}}
            for s in (0.04, 0.3) for a in (4.0, 24.0)]
    maps = tmp_path / "glider_metrics.json"
    maps.write_text(json.dumps({"grid": [2, 2], "units": METRICS, "designs": rows}))
    out = tmp_path / "out"
    code, _, err = report_here(capsys, str(run_dir), "--out", str(out), "--glider-maps", str(maps))
    assert code == 0, err
    assert (out / "glider_maps_g.png").stat().st_size > 10_000
    assert "![glider_maps_g.png](glider_maps_g.png)" in (out / "report.md").read_text()
    for bad, why in (("{}", "no designs"), ("not json", "not a readable")):
        maps.write_text(bad)
        code, _, err = report_here(capsys, str(run_dir), "--out", str(out), "--glider-maps", str(maps))
        assert code == 2 and "--glider-maps" in err and why in err


@pytest.mark.integration
def test_a_report_names_no_directory_of_this_machine(study, tmp_path, monkeypatch):
    """Every text of every figure, and report.md, name runs by id or by a path relative to the
    report: nothing that holds the absolute directory the runs sit in."""
    import matplotlib.text

    from coaegis.services.report import cli as report_cli

    texts = []
    real_save = figures.save

    def capture(fig, path):
        texts.extend(t.get_text() for t in fig.findobj(matplotlib.text.Text))
        return real_save(fig, path)

    monkeypatch.setattr(figures, "save", capture)
    out = tmp_path / "report"
    report_cli.main([*map(str, study.values()), "--out", str(out)])
    base = str(next(iter(study.values())).parent.resolve())
    assert texts and any("seed" in t for t in texts)  # (the footers were seen)
    assert not [t for t in texts if base in t or str(tmp_path) in t]
    md = (out / "report.md").read_text()
    assert base not in md and str(tmp_path) not in md
    assert "../" in md  # the run directories, relative to the report


def test_smoothed_return_averages_whole_bursts_so_a_reset_burst_does_not_zigzag():
    """Episodes that start together end in bursts: 120 at -800 every second update, 4 at +1000 in
    between (the pattern of a gmm glider run, N_inner = 2). A fixed number of episodes zigzags with
    period 2; whole outer iterations give one value throughout."""
    counts = np.array([120, 4] * 10, float)
    means = np.array([-800.0, 1000.0] * 10)
    smooth = figures.smoothed_return(counts, means, window=4)
    expected = (2 * 120 * -800 + 2 * 4 * 1000) / (2 * 124)
    assert np.allclose(smooth[3:], expected)
    last_100 = [np.mean(np.concatenate([np.full(int(c), m) for c, m in zip(counts[: i + 1], means[: i + 1])])[-100:])
                for i in range(len(counts))]
    # the fixed-count window does zigzag: all burst after a burst, 4 of the few and 96 of the burst after those
    assert np.allclose(last_100[2::2], -800.0) and np.allclose(last_100[3::2], (4 * 1000 - 96 * 800) / 100)
    # an update with no episode weighs nothing, and a window with none is NaN, not 0
    gaps = figures.smoothed_return(np.array([0, 0, 2, 0]), np.array([np.nan, np.nan, 5.0, np.nan]), window=2)
    assert np.isnan(gaps[:2]).all() and gaps[2:].tolist() == [5.0, 5.0]


def test_run_curve_ends_at_the_last_update_that_reported_an_episode():
    """A gmm run stops inside an outer iteration: its last two updates report no episode. A window
    of four updates ending there holds two bursts and one update between them, then one and one,
    and the curve would jump; it ends where the episodes do, on a whole window."""
    counts = np.array([120, 4] * 6 + [0, 0], float)
    means = np.concatenate([np.array([-800.0, 1000.0] * 6), [np.nan, np.nan]])
    steps = np.arange(1, counts.size + 1) * 65536
    run = RunData(path=Path("r"), run_id="r", case="glider", mode="gmm", seed=0, total_steps=int(steps[-1]),
                  config={"algorithm": {"n_inner": 2}}, metrics={"step": steps, "episodes_this_round": counts,
                                                  "mean_return_round": means})
    x, y = figures.run_curve(run)
    assert x[-1] == steps[11]  # the last update with episodes
    whole = (2 * 120 * -800 + 2 * 4 * 1000) / (2 * 124)
    assert np.allclose(y[3:], whole)
    # without the cut the two trailing windows would differ from the whole-window value
    untrimmed = figures.smoothed_return(counts, means, window=4)
    assert not np.isclose(untrimmed[-2], whole) and not np.isclose(untrimmed[-1], untrimmed[-2])
    none = RunData(path=Path("r"), run_id="r", case="glider", mode="gmm", seed=0, total_steps=2,
                   config={"algorithm": {"n_inner": 2}}, metrics={"step": steps[:2], "episodes_this_round": np.zeros(2),
                                                   "mean_return_round": np.full(2, np.nan)})
    assert figures.run_curve(none)[0].size == 0


def test_a_fixed_run_curve_ends_where_every_ending_episode_is_still_reported():
    """mode=fixed is one allocation epoch, and a worker reports only the episodes that start with
    the whole limit L left in it. A glider run of 3 rounds x 512 steps x 128 slots, L = 1024: from
    512 steps per slot on, short episodes begun after the cut-off go unreported and the updates
    after it hold only long, high-return ones. The curve stops at the cut, (1536 - 1024) x 128."""
    from coaegis.common.config import build_config

    config = build_config("glider", overrides={"mode": "fixed", "design": "feather", "algorithm.total_steps": 3 * 512 * 128,
                                               "algorithm.n_env": 128, "algorithm.n_step": 512,
                                               "algorithm.n_inner": 2}).to_dict()
    steps = np.array([1, 2, 3]) * 512 * 128.0
    metrics = {"step": steps, "episodes_this_round": np.array([110.0, 70.0, 10.0]),
               "mean_return_round": np.array([1500.0, 3000.0, 6000.0])}
    run = RunData(path=Path("r"), run_id="r", case="glider", mode="fixed", seed=0, total_steps=int(steps[-1]),
                  config=config, metrics=metrics)
    assert figures.complete_until(run) == (1536 - 1024) * 128
    x, y = figures.run_curve(run)
    assert x.tolist() == [steps[0]] and y.tolist() == [1500.0]
    gmm = RunData(path=Path("r"), run_id="r", case="glider", mode="gmm", seed=0, total_steps=int(steps[-1]),
                  config={**config, "mode": "gmm"}, metrics=metrics)
    assert figures.complete_until(gmm) == np.inf and figures.run_curve(gmm)[0].size == 3
    unreadable = RunData(path=Path("r"), run_id="r", case="glider", mode="fixed", seed=0, total_steps=3,
                         config={"case": "no-such-case"}, metrics=metrics)
    assert figures.complete_until(unreadable) == np.inf  # no cut rather than a wrong one
