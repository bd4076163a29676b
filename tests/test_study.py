"""`coaegis study`: planning, what counts as finished, the aggregated numbers (from fabricated
summary.json files), and one tiny real study through the CLI, run twice (the second time runs nothing)."""

from __future__ import annotations

import dataclasses
import json
import math
import sys
import tomllib
from pathlib import Path

import pytest

from coaegis.common.config import IDENTITY, replace, to_toml, toml_value
from runs import coaegis
from coaegis.services.study import aggregate, markdown
from coaegis.services.study.cli import run_study
from coaegis.services.study.core import (StudyError, StudySpec, config_differences, parse_modes, plan, run_state,
                                         seed_range)
from coaegis.services.study.runner import Job, execute, run_argv

REPO = Path(__file__).resolve().parents[1]
DESIGN = "k=0.5,c=-0.2"
SPEC = StudySpec("smd", (0, 1), ("gmm", "fixed"), design=DESIGN, total_steps=4096, sets=("algorithm.n_env=8",))


def fake_summary(mode: str, seed: int, ret: float, wall: float, design: dict, steps: int = 4096, **extra) -> dict:
    return {"run": f"smd-{mode}-s{seed}-x", "case": "smd", "mode": mode, "seed": seed, "total_steps": steps,
            "wall_time_s": wall, "steps_per_s": steps / wall, "final_components": [{"id": 0}],
            "best_design": design, "best_eval_return": ret, "final_mean_return_100": ret - 1.0, **extra}


def make_run_dir(run, summary: dict | None = None, checkpoint: bool = False, config=None) -> Path:
    """A run directory as `coaegis run` leaves it: config.toml, run.json, maybe checkpoints and a summary."""
    d = run.run_dir
    (d / "logs").mkdir(parents=True, exist_ok=True)
    (d / "config.toml").write_text(to_toml(config or run.config))
    (d / "run.json").write_text(json.dumps({"run": run.name}))
    if checkpoint:
        (d / "checkpoints").mkdir(exist_ok=True)
        (d / "checkpoints" / "learner.pt").write_bytes(b"x")
    if summary is not None:
        (d / "summary.json").write_text(json.dumps(summary))
    return d


# --- planning and input validation -------------------------------------------------------------

def test_plan_is_seed_major_and_resolves_each_config(tmp_path):
    runs = plan(SPEC, tmp_path)
    assert [r.name for r in runs] == ["smd-gmm-s0", "smd-fixed-s0", "smd-gmm-s1", "smd-fixed-s1"]
    assert all(r.run_dir == tmp_path / r.name for r in runs)
    for r in runs:
        assert (r.config.mode, r.config.seed, r.config.algorithm.total_steps, r.config.algorithm.n_env) == \
            (r.mode, r.seed, 4096, 8)
        assert r.config.design == (DESIGN if r.mode == "fixed" else "")
    assert parse_modes(" gmm, uniform,gmm ") == ("gmm", "uniform")
    assert seed_range(3) == (0, 1, 2)
    assert seed_range(2, first=5) == (5, 6)  # --first-seed: new seeds beside an earlier study's
    assert [r.name for r in plan(StudySpec("smd", seed_range(2, first=5), ("gmm",)), tmp_path)] == [
        "smd-gmm-s5", "smd-gmm-s6"]


@pytest.mark.parametrize("make, field", [
    (lambda: seed_range(0), "--seeds"),
    (lambda: seed_range(2, first=-1), "--first-seed"),
    (lambda: parse_modes("gmm,random"), "--modes"),
    (lambda: parse_modes(" , "), "--modes"),
    (lambda: plan(StudySpec("nope", (0,), ("gmm",)), Path("x")), "CASE"),
    (lambda: plan(StudySpec("smd", (0,), ("fixed",)), Path("x")), "--design"),
    (lambda: plan(StudySpec("smd", (0,), ("fixed",), design="k=5,c=0"), Path("x")), "--design"),
    (lambda: plan(StudySpec("smd", (0,), ("gmm",), sets=("seed=3",)), Path("x")), "--set seed"),
    (lambda: plan(StudySpec("smd", (0,), ("gmm",), sets=("n_envs=8",)), Path("x")), "n_envs"),
    (lambda: plan(StudySpec("smd", (0,), ("gmm",), total_steps=1000), Path("x")), "algorithm.total_steps"),
])
def test_bad_input_names_the_field(make, field):
    with pytest.raises(StudyError, match=f"^{field}"):
        make()


@pytest.mark.parametrize("args, field", [
    (["nope"], "CASE"), (["smd", "--seeds", "0"], "--seeds"), (["smd", "--first-seed", "-2"], "--first-seed"),
    (["smd", "--modes", "gmm,x"], "--modes"),
    (["smd", "--modes", "fixed"], "--design"), (["smd", "--parallel", "0"], "--parallel"),
    (["smd", "--workers", "0"], "--workers"), (["smd", "--evaluate", "1"], "--evaluate"),
])
def test_cli_rejects_bad_input_before_starting_anything(tmp_path, capsys, args, field):
    out = tmp_path / "study"
    assert run_study([*args, "--out", str(out)]) == 2
    assert capsys.readouterr().err.startswith(f"error: {field}")
    assert not out.exists()


# --- what is finished ---------------------------------------------------------------------------

def test_run_state_skips_finished_resumes_checkpointed_restarts_the_rest(tmp_path):
    gmm0, fixed0, gmm1, fixed1 = plan(SPEC, tmp_path)
    make_run_dir(gmm0, fake_summary("gmm", 0, -1.0, 1.0, {"k": 0.0, "c": 0.0}))
    make_run_dir(fixed0, checkpoint=True)
    make_run_dir(gmm1)  # crashed before its first checkpoint
    assert run_state(gmm0).action == "skip" and run_state(gmm0).summary["best_eval_return"] == -1.0
    assert run_state(fixed0).action == "resume"
    assert run_state(gmm1).action == "start"
    assert run_state(fixed1).action == "start"  # no directory yet
    # A summary.json without every field the study reads is not a finished run.
    (fixed0.run_dir / "summary.json").write_text(json.dumps({"case": "smd", "mode": "fixed"}))
    assert run_state(fixed0).action == "resume"


def test_run_state_refuses_directories_of_other_settings(tmp_path):
    gmm0, fixed0, gmm1, _ = plan(SPEC, tmp_path)
    other = plan(StudySpec("smd", (0,), ("gmm",), total_steps=8192, sets=("n_env=8",)), tmp_path)[0].config
    make_run_dir(gmm0, config=other)
    with pytest.raises(StudyError, match="total_steps=8192 there, 4096 here"):
        run_state(gmm0)
    make_run_dir(fixed0, fake_summary("fixed", 5, -1.0, 1.0, {"k": 0.5, "c": -0.2}))
    with pytest.raises(StudyError, match="seed=5, expected 0"):
        run_state(fixed0)
    gmm1.run_dir.mkdir()
    (gmm1.run_dir / "notes.txt").write_text("mine")
    with pytest.raises(StudyError, match="not a run directory"):
        run_state(gmm1)


def test_a_fixed_run_made_at_other_outer_loop_settings_is_the_same_run_and_a_gmm_one_is_not(tmp_path):
    """A fixed run does not read OUTER_LOOP_FIELDS (the next test shows it bit for bit), so a
    preset change in them leaves a sweep's finished and half-run points usable; a gmm run reads
    them, and is refused."""
    gmm0, fixed0, _, _ = plan(SPEC, tmp_path)
    make_run_dir(fixed0, checkpoint=True, config=replace(fixed0.config, algorithm={"n_freeze": 20},
                                                         evaluation={"eval_max_batches": 4}))
    assert run_state(fixed0).action == "resume"
    make_run_dir(fixed0, checkpoint=True, config=replace(fixed0.config, algorithm={"n_step": 128}))
    with pytest.raises(StudyError, match="n_step=128 there"):
        run_state(fixed0)
    make_run_dir(gmm0, checkpoint=True, config=replace(gmm0.config, algorithm={"n_freeze": 20}))
    with pytest.raises(StudyError, match=f"n_freeze=20 there, {gmm0.config.algorithm.n_freeze} here"):
        run_state(gmm0)


def test_a_uniform_run_made_at_another_final_pruned_is_the_same_run_and_a_gmm_one_is_not(tmp_path):
    """final_pruned is read by mode gmm alone (GMM_ONLY_FIELDS; the test after the next flies it),
    so the glider preset's switch to it leaves uniform runs made before it resumable; a uniform
    run made at another outer-loop field, and a gmm run made at another final_pruned, are refused."""
    spec = dataclasses.replace(SPEC, modes=("gmm", "uniform"))
    gmm0, uniform0, _, _ = plan(spec, tmp_path)
    make_run_dir(uniform0, checkpoint=True, config=replace(uniform0.config, evaluation={"final_pruned": True}))
    assert run_state(uniform0).action == "resume"
    make_run_dir(uniform0, checkpoint=True, config=replace(uniform0.config, evaluation={"final_episodes": 6}))
    with pytest.raises(StudyError, match="final_episodes=6 there"):
        run_state(uniform0)
    make_run_dir(gmm0, checkpoint=True, config=replace(gmm0.config, evaluation={"final_pruned": True}))
    with pytest.raises(StudyError, match="final_pruned=True there, False here"):
        run_state(gmm0)


def flat_toml(config) -> str:
    """`config` as a config.toml in the flat spelling: every group's field at the top, by its flat name."""
    d = config.to_dict()
    top = {**{k: d[k] for k in IDENTITY}, **{k: v for t in ("algorithm", "evaluation", "transport") for k, v in d[t].items()}}
    lines = [f"{k} = {toml_value(v)}" for k, v in top.items() if v is not None]
    lines += ["", "[case_params]"] + [f"{k} = {toml_value(v)}" for k, v in d["case_params"].items()]
    lines += ["", "[ppo]"] + [f"{k} = {toml_value(v)}" for k, v in d["ppo"].items() if v is not None]
    return "\n".join(lines) + "\n"


def test_a_run_directory_with_a_flat_config_toml_is_matched_field_by_field(tmp_path):
    """A run directory's config.toml in the flat spelling is the same run as the study's when it
    says the same, is refused naming the field by its dotted name when it does not, and the
    outer-loop fields a fixed run does not read may differ in it too."""
    gmm0, fixed0, _, _ = plan(SPEC, tmp_path)
    make_run_dir(gmm0, checkpoint=True)
    (gmm0.run_dir / "config.toml").write_text(flat_toml(gmm0.config))
    assert "n_freeze = " in (gmm0.run_dir / "config.toml").read_text()
    assert run_state(gmm0).action == "resume"
    (gmm0.run_dir / "config.toml").write_text(flat_toml(replace(gmm0.config, algorithm={"n_freeze": 20})))
    with pytest.raises(StudyError, match=f"algorithm.n_freeze=20 there, {gmm0.config.algorithm.n_freeze} here"):
        run_state(gmm0)
    make_run_dir(fixed0, checkpoint=True)
    (fixed0.run_dir / "config.toml").write_text(flat_toml(replace(fixed0.config, algorithm={"n_freeze": 20})))
    assert run_state(fixed0).action == "resume"
    # a committed run directory of an older glider preset: its differences are named field by field
    (glider,) = plan(StudySpec("glider", (0,), ("gmm",)), tmp_path / "glider")
    diffs = config_differences(glider, REPO / "studies" / "glider" / "glider-gmm-s0" / "config.toml")
    assert "algorithm.n_freeze=10 there, 20 here" in diffs and "evaluation.eval_max_batches=1 there, 4 here" in diffs
    assert not any(d.startswith(("algorithm.total_steps=", "algorithm.n_env=", "seed=", "case=")) for d in diffs)


def test_run_state_takes_one_design_spelled_two_ways_as_the_same_and_refuses_another(tmp_path):
    fixed0 = plan(SPEC, tmp_path)[1]
    respelled = replace(fixed0.config, design="c=-0.20,k=0.50")  # same point, other text
    make_run_dir(fixed0, checkpoint=True, config=respelled)
    assert run_state(fixed0).action == "resume"
    moved = replace(fixed0.config, design="k=0.5,c=-0.25")
    make_run_dir(fixed0, checkpoint=True, config=moved)
    with pytest.raises(StudyError, match="design='k=0.5,c=-0.25' there"):
        run_state(fixed0)


# --- the runner ---------------------------------------------------------------------------------

def test_run_argv_is_the_coaegis_run_command(tmp_path):
    gmm0, fixed0 = plan(SPEC, tmp_path)[:2]
    head = [sys.executable, "-m", "coaegis.services.cli", "run"]
    assert run_argv(SPEC, fixed0, "start", 1, progress=False) == head + [
        "smd", "--mode", "fixed", "--seed", "0", "--run-dir", str(fixed0.run_dir), "--design", DESIGN,
        "--total-steps", "4096", "--set", "algorithm.n_env=8", "--workers", "1", "--no-progress"]
    assert "--design" not in run_argv(SPEC, gmm0, "start", 1, progress=True)
    assert run_argv(SPEC, gmm0, "resume", 2, progress=True) == head + ["--resume", str(gmm0.run_dir),
                                                                       "--workers", "2"]


@pytest.mark.integration
def test_execute_cleans_stale_state_and_reports_exit_codes(tmp_path):
    gmm0, fixed0, gmm1 = plan(SPEC, tmp_path)[:3]
    make_run_dir(gmm0)
    (gmm0.run_dir / "metrics.csv").write_text("stale")
    make_run_dir(fixed0, {"case": "smd"}, checkpoint=True)  # a partial summary would block --resume
    ok, fail = [sys.executable, "-c", "pass"], [sys.executable, "-c", "raise SystemExit(3)"]
    jobs = [Job(gmm0, "start", ok), Job(fixed0, "resume", ok), Job(gmm1, "start", fail, tmp_path / "l" / "g1.log")]
    assert execute(jobs, parallel=2, echo=lambda _: None) == {"smd-gmm-s0": 0, "smd-fixed-s0": 0, "smd-gmm-s1": 3}
    assert not gmm0.run_dir.exists()  # restarted cleanly: the launcher makes the directory again
    assert not (fixed0.run_dir / "summary.json").exists() and (fixed0.run_dir / "checkpoints").exists()
    assert (tmp_path / "l" / "g1.log").exists()


# --- aggregation --------------------------------------------------------------------------------

def test_aggregate_numbers_from_fabricated_summaries(tmp_path):
    spec = StudySpec("smd", (0, 1, 2), ("gmm", "fixed"), design=DESIGN, total_steps=4096)
    runs = {(r.mode, r.seed): r for r in plan(spec, tmp_path)}
    summaries = {
        ("gmm", 0): fake_summary("gmm", 0, -100.0, 10.0, {"k": 0.25, "c": -0.5}),
        ("gmm", 1): fake_summary("gmm", 1, -200.0, 20.0, {"k": 0.5, "c": -0.5}, resumed=True),
        ("gmm", 2): fake_summary("gmm", 2, -300.0, 30.0, {"k": 0.75, "c": -0.5}),
        ("fixed", 0): fake_summary("fixed", 0, -50.0, 4.0, {"k": 0.5, "c": -0.2}),
        ("fixed", 1): fake_summary("fixed", 1, -70.0, 6.0, {"k": 0.5, "c": -0.2}),
        ("fixed", 2): None,  # crashed for good
    }
    records = [aggregate.run_record(r, summaries[key], "skipped" if summaries[key] else "started",
                                    None if summaries[key] else 1) for key, r in runs.items()]
    study = aggregate.aggregate(spec, list(runs.values()), records)
    gmm, fixed = study["by_mode"]["gmm"], study["by_mode"]["fixed"]
    # by hand: mean(-100, -200, -300) = -200, sample std sqrt((100² + 0 + 100²) / 2) = 100
    assert gmm["final_eval_return"] == {"n": 3, "mean": -200.0, "std": 100.0}
    assert gmm["wall_time_s"] == {"n": 3, "mean": 20.0, "std": 10.0, "total": 60.0}
    assert gmm["final_design"] == {"k": {"n": 3, "mean": 0.5, "std": 0.25}, "c": {"n": 3, "mean": -0.5, "std": 0.0}}
    assert gmm["seeds"] == [0, 1, 2] and gmm["failed_seeds"] == []
    # fixed: seeds 0 and 1 only; sqrt((10² + 10²) / 1) = sqrt(200)
    assert fixed["final_eval_return"]["mean"] == -60.0 and fixed["final_eval_return"]["std"] == math.sqrt(200)
    assert fixed["wall_time_s"]["total"] == 10.0 and fixed["failed_seeds"] == [2]
    assert fixed["final_design"]["k"] == {"n": 2, "mean": 0.5, "std": 0.0}
    assert aggregate.mean_std([7.0]) == {"n": 1, "mean": 7.0, "std": None}
    assert aggregate.mean_std([1.0, float("nan")]) == {"n": 1, "mean": 1.0, "std": None}

    study["figures"] = [{"file": "reward.png", "section": "Reward curve", "caption": "the curve"}]
    md = markdown.render(study)
    assert "| gmm | 3/3 | -200.00 ± 100.00 | 20.0 ± 10.0 | 60.0 |" in md
    assert "| fixed | 2/3 | -60.00 ± 14.14 | 5.0 ± 1.4 | 10.0 |" in md
    assert "| 1 | -200.00 | k=0.5, c=-0.5 | 20.0 † | [`smd-gmm-s1`](smd-gmm-s1/) |" in md
    assert "| 2 | not finished |" in md and "`smd-fixed-s2`: `coaegis run` exited with code 1" in md
    assert "| gmm | 0.25 | 0 | 0.5 | -0.5 |" in md and "| fixed | 0 | 0 | 0.5 | -0.2 |" in md
    assert "- [`reward.png`](reward.png) — the curve" in md
    assert md.index("## Mode gmm") < md.index("## Mode fixed") < md.index("## Mean ± std") < md.index("## Spread")
    json.dumps(study, allow_nan=False)  # study.json is strict JSON


# --- end to end ---------------------------------------------------------------------------------

@pytest.mark.integration
def test_tiny_study_end_to_end_then_nothing_reruns(tmp_path):
    """smd, 2 seeds x (gmm, fixed), two rounds per run, two runs at a time (each run is mostly process
    start-up, so on two cores that is faster than one after another) through the real CLI."""
    out = tmp_path / "study"
    args = ["study", "smd", "--seeds", "2", "--modes", "gmm,fixed", "--design", DESIGN, "--workers", "1",
            "--parallel", "2", "--out", str(out), "--no-progress", "--total-steps", "4096", "--set", "algorithm.n_env=8",
            "--set", "algorithm.n_design=4", "--set", "algorithm.n_inner=1", "--set", "algorithm.n_freeze=1",
            "--set", "evaluation.n_eval=2",
            "--evaluate", "4"]
    first = coaegis(*args, timeout=200)
    assert first.returncode == 0, first.stderr[-3000:]
    names = ["smd-gmm-s0", "smd-fixed-s0", "smd-gmm-s1", "smd-fixed-s1"]
    summaries = {n: json.loads((out / n / "summary.json").read_text()) for n in names}
    study = json.loads((out / "study.json").read_text())
    assert [r["dir"] for r in study["runs"]] == names
    for rec in study["runs"]:
        s = summaries[rec["dir"]]
        assert rec["status"] == "finished" and rec["this_invocation"] == "started"
        assert (rec["final_eval_return"], rec["best_design"], rec["wall_time_s"]) == (
            s["best_eval_return"], s["best_design"], s["wall_time_s"])
        assert (s["mode"], s["seed"], s["total_steps"]) == (rec["mode"], rec["seed"], 4096)
    for mode in ("gmm", "fixed"):
        rets = [s["best_eval_return"] for s in summaries.values() if s["mode"] == mode]
        stats = study["by_mode"][mode]["final_eval_return"]
        assert stats["mean"] == pytest.approx(sum(rets) / 2)
        assert stats["std"] == pytest.approx(abs(rets[0] - rets[1]) / math.sqrt(2))
    assert study["by_mode"]["fixed"]["final_design"]["k"] == {"n": 2, "mean": 0.5, "std": 0.0}
    figures = [f["file"] for f in study["figures"]]
    assert "reward.png" in figures and sum(f.startswith("landscape_") for f in figures) == 4
    for f in figures:
        assert (out / f).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    md = (out / "study.md").read_text()
    assert all(f"[`{n}`]({n}/)" in md and f"[`{f}`]({f})" in md for n in names for f in figures)
    assert f"{study['by_mode']['gmm']['final_eval_return']['mean']:.2f} ± " in md
    # --evaluate 4: every run's best design on the same 4 fresh episodes, cached beside the runs
    for rec in study["runs"]:
        cached = json.loads((out / "evaluations" / f"{rec['dir']}.json").read_text())
        assert cached["run"] == summaries[rec["dir"]]["run"] and len(cached["returns"]) == 4
        # named from the cache's folder, so the study stays valid when moved or committed
        assert cached["path"] == f"../{rec['dir']}" and (out / "evaluations" / cached["path"]).is_dir()
        assert rec["fresh_eval"] == {"episodes": 4, "mean": cached["mean"], "sem": cached["sem"]}
        assert f"| {rec['fresh_eval']['mean']:.2f} ± {rec['fresh_eval']['sem']:.2f} |" in md
    fixed_fresh = [r["fresh_eval"]["mean"] for r in study["runs"] if r["mode"] == "fixed"]
    assert study["by_mode"]["fixed"]["fresh_eval_return"]["mean"] == pytest.approx(sum(fixed_fresh) / 2)
    assert "fresh episodes (4), mean ± s.e." in md
    assert (out / "report.md").exists() and all((out / "logs" / f"{n}.log").exists() for n in names)

    def fingerprint():
        return {p.relative_to(out): p.stat().st_mtime_ns for n in names for p in (out / n).rglob("*")}

    before = fingerprint()
    again = coaegis(*args, timeout=90)
    assert again.returncode == 0, again.stderr[-3000:]
    assert "4 finished (skipped), 0 to resume, 0 to start" in again.stderr and "starting" not in again.stderr
    assert fingerprint() == before  # no run directory was touched
    second = json.loads((out / "study.json").read_text())
    assert all(r["this_invocation"] == "skipped" for r in second["runs"])
    assert second["by_mode"] == study["by_mode"] and second["figures"] == study["figures"]


def test_paired_comparison_by_hand():
    """gmm − uniform per seed: +10, +20, +30, +40, −5 → mean 19, sample std 17.82, s.e. 7.97;
    19 > 2 × 7.97 and 4 of 5 positive: gmm beats uniform. Against fixed: +1, −1, ... ties."""
    gmm = [-100.0, -90.0, -80.0, -70.0, -105.0]
    uniform = [-110.0, -110.0, -110.0, -110.0, -100.0]
    fixed = [-99.0, -91.0, -81.0, -69.0, -106.0]
    records = [{"mode": m, "seed": s, "fresh_eval": {"mean": v}}
               for m, values in (("gmm", gmm), ("uniform", uniform), ("fixed", fixed)) for s, v in enumerate(values)]
    records.append({"mode": "fixed", "seed": 5, "fresh_eval": {"mean": 0.0}})  # no gmm seed 5: not paired
    c = aggregate.paired(records, "gmm", "uniform")
    diffs = [10.0, 20.0, 30.0, 40.0, -5.0]
    assert c["seeds"] == [0, 1, 2, 3, 4] and c["differences"] == pytest.approx(diffs)
    mean = sum(diffs) / 5
    sem = math.sqrt(sum((d - mean) ** 2 for d in diffs) / 4 / 5)
    assert c["mean"] == pytest.approx(mean) and c["sem"] == pytest.approx(sem) and c["positive"] == 4
    assert c["verdict"] == "gmm beats uniform"
    assert aggregate.paired(records, "uniform", "gmm")["verdict"] == "gmm beats uniform"
    assert aggregate.paired(records, "gmm", "fixed")["verdict"] is None  # -1, +1, +1, -1, +1
    # 3 of 5 positive with a large mean is not enough: the rule asks 4 of 5
    lopsided = [dict(r) for r in records if r["mode"] != "fixed"]
    for r, v in zip((r for r in lopsided if r["mode"] == "uniform"), [-110.0, -110.0, -110.0, -60.0, -90.0]):
        r["fresh_eval"] = {"mean": v}
    c = aggregate.paired(lopsided, "gmm", "uniform")  # +10, +20, +30, -10, -15
    assert c["positive"] == 3 and c["verdict"] is None
    assert aggregate.paired(records[:1], "gmm", "uniform")["sem"] is None


def fake_landscape(p75: float) -> dict:
    return {"scored_points": 4, "best": {"index": 0, "design": {"k": 1.0, "c": 0.0}, "mean": p75 + 50, "sem": 5.0},
            "p75": p75, "median": p75 - 50, "min": p75 - 100, "max": p75 + 50}


def fake_sweep_dir(path: Path, case="smd", total_steps=4096, p75=-500.0, sets=("n_env=8",)) -> Path:
    path.mkdir(parents=True)
    land = fake_landscape(p75)
    (path / "sweep.json").write_text(json.dumps({"case": case, "total_steps": total_steps, "set": list(sets),
                                                 "seeds": [0], "episodes": 4, "landscape": land}))
    return path


@pytest.mark.parametrize("extra, message", [
    (["--sweep", "SWEEP"], "--sweep: needs --evaluate"),
    (["--sweep", "OTHER_CASE", "--evaluate", "4"], "--sweep: the sweep is of case 'ppf'"),
    (["--sweep", "MISSING", "--evaluate", "4"], "--sweep: .* has no readable sweep.json"),
    (["--retrain", "gmm"], "--retrain: needs --sweep"),
    (["--sweep", "SWEEP", "--evaluate", "4", "--retrain", "fixed"], "--retrain: mode 'fixed' has no design of its own"),
    (["--sweep", "SWEEP", "--evaluate", "4", "--retrain", "uniform"],
     r"--retrain: mode 'uniform' is not among the study's --modes \(gmm\)"),
    (["--sweep", "SWEEP", "--evaluate", "4", "--retrain", "gmn"], "--retrain: unknown mode 'gmn'"),
    (["--sweep", "SWEEP", "--evaluate", "4", "--retrain", ","], "--retrain: give at least one of"),
])
def test_sweep_option_is_checked_before_anything_runs(tmp_path, capsys, extra, message):
    import re

    dirs = {"SWEEP": fake_sweep_dir(tmp_path / "s1"), "OTHER_CASE": fake_sweep_dir(tmp_path / "s3", case="ppf"),
            "MISSING": tmp_path / "none"}
    out = tmp_path / "study"
    args = ["smd", "--seeds", "1", "--modes", "gmm", "--total-steps", "4096", "--set", "algorithm.n_env=8", "--out", str(out)]
    assert run_study(args + [str(dirs.get(x, x)) for x in extra]) == 2
    assert re.match(f"error: {message}", capsys.readouterr().err)
    assert not out.exists()


def test_a_sweep_trained_at_other_settings_than_a_retraining_is_refused(tmp_path, capsys):
    """The sweep records its steps and --set, not the preset: a point whose config.toml says
    another learning-rate schedule (as after a preset change) cannot be the yardstick."""
    from coaegis.common.config import build_config
    from coaegis.services.study import retrain

    sweep = fake_sweep_dir(tmp_path / "sweep")
    record = json.loads((sweep / "sweep.json").read_text())
    record["points"] = [{"design": {"k": 1.0, "c": 0.0},
                         "runs": [{"seed": 0, "dir": "runs/p000-s0", "status": "finished"}]}]
    (sweep / "sweep.json").write_text(json.dumps(record))
    point = sweep / "runs" / "p000-s0"
    point.mkdir(parents=True)
    trained = {"mode": "fixed", "design": "k=1.0,c=0.0", "seed": 0, "total_steps": 4096, "n_env": 8}
    spec = StudySpec("smd", (0,), ("gmm",), total_steps=4096, sets=("n_env=8",))
    (point / "config.toml").write_text(to_toml(build_config("smd", overrides=trained)))
    assert retrain.load_landscape(sweep, spec)["p75"] == -500.0  # trained as a retraining would be
    (point / "config.toml").write_text(to_toml(build_config("smd", overrides={**trained, "ppo.anneal_lr": True})))
    out = tmp_path / "study"
    args = ["smd", "--seeds", "1", "--modes", "gmm", "--total-steps", "4096", "--set", "algorithm.n_env=8", "--out", str(out),
            "--evaluate", "4", "--sweep", str(sweep)]
    assert run_study(args) == 2
    err = capsys.readouterr().err
    assert "--sweep: its point runs/p000-s0 was trained with other settings" in err
    assert "ppo.anneal_lr=True there, False here" in err and not out.exists()


def run_with_and_without(tmp_path: Path, argv: list[str], fields: dict) -> list[Path]:
    """`coaegis` argv run twice, into tmp_path/a as it is and into tmp_path/b with every field set."""
    dirs = [tmp_path / "a", tmp_path / "b"]
    for d, sets in zip(dirs, ([], [x for k, v in fields.items() for x in ("--set", f"{k}={v}")])):
        result = coaegis(*argv, "--run-dir", str(d), *sets, timeout=120)
        assert result.returncode == 0, result.stderr[-3000:]
    return dirs


def assert_trained_alike(dirs: list[Path]) -> None:
    """Two run directories whose learners end with bit-identical tensors (policy, optimiser) and
    whose every update logged the same losses and episodes."""
    import torch

    from coaegis.common import checkpoint

    def tensors(state, prefix=""):
        for k, v in state.items():
            if isinstance(v, torch.Tensor):
                yield f"{prefix}{k}", v
            elif isinstance(v, dict):
                yield from tensors(v, f"{prefix}{k}.")
    a, b = (dict(tensors(checkpoint.load(d / "checkpoints" / "learner.pt", "learner"))) for d in dirs)
    assert a and a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    rows = [(d / "metrics.csv").read_text().splitlines() for d in dirs]
    header = rows[0][0].split(",")
    learned = [i for i, name in enumerate(header) if name in ("policy_loss", "value_loss", "approx_kl", "entropy",
                                                               "mean_return_round", "episodes_this_round")]
    assert len(learned) == 6 and len(rows[0]) == len(rows[1]) > 2
    assert [[r.split(",")[i] for i in learned] for r in rows[0][1:]] == \
        [[r.split(",")[i] for i in learned] for r in rows[1][1:]]


@pytest.mark.integration
def test_a_uniform_run_trains_and_chooses_the_same_whatever_the_gmm_only_fields_say(tmp_path):
    """GMM_ONLY_FIELDS may differ between a uniform run and its resume at a later preset: two uniform
    runs that differ in every one of them end with bit-identical policies, training metrics and
    final choice."""
    from coaegis.common.config import GMM_ONLY_FIELDS

    other = {"evaluation.final_pruned": "true"}
    assert set(other) == set(GMM_ONLY_FIELDS)
    base = ["run", "smd", "--mode", "uniform", "--workers", "1", "--no-progress", "--total-steps", "6144",
            "--set", "algorithm.n_env=8", "--set", "algorithm.n_inner=1", "--set", "algorithm.n_design=4"]
    dirs = run_with_and_without(tmp_path, base, other)
    assert tomllib.loads((dirs[1] / "config.toml").read_text())["evaluation"]["final_pruned"] is True  # set
    assert_trained_alike(dirs)
    summaries = [json.loads((d / "summary.json").read_text()) for d in dirs]
    assert summaries[0]["best_design"] == summaries[1]["best_design"]
    assert summaries[0]["best_eval_return"] == summaries[1]["best_eval_return"]
    assert "final_pruned_candidates" not in summaries[1]


@pytest.mark.integration
def test_a_fixed_run_trains_the_same_whatever_the_outer_loop_fields_say(tmp_path):
    """OUTER_LOOP_FIELDS may differ between a sweep's points and their retraining: two fixed runs
    that differ in every one of them end with bit-identical policies and training metrics."""
    from coaegis.common.config import OUTER_LOOP_FIELDS

    other = {"algorithm.n_design": 3, "algorithm.n_freeze": 7, "algorithm.n_prune": 9, "algorithm.prune_fraction": 0.25,
             "algorithm.design_lr": 0.2, "algorithm.design_steps_per_update": 2, "algorithm.outer_weights": "raw",
             "algorithm.init_std_fraction": 0.3, "evaluation.prune_min_length": 0.8,
             "evaluation.prune_min_return": 50.0, "evaluation.eval_max_episodes": 96, "evaluation.eval_max_batches": 3,
             "evaluation.eval_z": 1.5, "evaluation.eval_margin": 0.3, "evaluation.final_candidates": 4,
             "evaluation.final_pruned": "true", "evaluation.final_episodes": 6, "evaluation.final_phase": "fix"}
    assert set(other) == set(OUTER_LOOP_FIELDS)
    base = ["run", "smd", "--mode", "fixed", "--design", "k=0.6,c=0.1", "--workers", "1", "--no-progress",
            "--total-steps", "6144", "--set", "algorithm.n_env=8", "--set", "algorithm.n_inner=1"]
    dirs = run_with_and_without(tmp_path, base, other)
    assert_trained_alike(dirs)


def test_co_designs_final_designs_are_retrained_before_uniforms(tmp_path):
    """The retrainings run one after another and a study may be stopped among them: gmm's, whose
    verdict the study is for, come first, each on every seed of the sweep."""
    from coaegis.services.study import retrain

    spec = StudySpec(case="smd", seeds=(0, 1), modes=("gmm", "fixed", "uniform"), design="k=0.2,c=0.0",
                     total_steps=4096, sets=("n_env=8",))
    records = [{"dir": f"smd-{mode}-s{seed}", "mode": mode, "seed": seed, "status": status,
                "best_design": {"k": 0.5 - seed, "c": 0.1}}
               for seed in (0, 1) for mode, status in (("gmm", "finished"), ("fixed", "finished"),
                                                       ("uniform", "failed" if seed else "finished"))]
    landscape = {"seeds": [0, 3], "total_steps": 2048, "set": ["n_env=8"]}
    planned = retrain.plan_retrains(spec, records, tmp_path, landscape)
    assert [run.run_dir.name for _, run, _ in planned] == [
        "smd-gmm-s0-on-s0", "smd-gmm-s0-on-s3", "smd-gmm-s1-on-s0", "smd-gmm-s1-on-s3",
        "smd-uniform-s0-on-s0", "smd-uniform-s0-on-s3"]
    assert {one.seeds for _, _, one in planned} == {(0,), (3,)} and all(one.modes == ("fixed",)
                                                                         for _, _, one in planned)


def test_retrain_names_whose_designs_are_retrained_and_study_md_says_whose_are_not(tmp_path):
    """--retrain uniform plans uniform's retrainings only (each is a full run per sweep seed, so a
    user may judge one mode's designs); without it both modes the study has are retrained."""
    from coaegis.services.study import markdown, retrain
    from coaegis.services.study.cli import retrain_modes

    spec = StudySpec(case="smd", seeds=(0,), modes=("gmm", "uniform"), total_steps=4096, sets=("n_env=8",))
    assert retrain_modes(None, spec, None) == ("gmm", "uniform")
    assert retrain_modes(None, dataclasses.replace(spec, modes=("uniform", "fixed")), None) == ("uniform",)
    assert retrain_modes("uniform", spec, "SWEEP") == ("uniform",)
    runs = plan(spec, tmp_path)
    summary = {"best_eval_return": -400.0, "best_design": {"k": 0.5, "c": 0.1}, "wall_time_s": 1.0,
               "total_steps": 4096, "final_components": [{}]}
    records = [aggregate.run_record(run, summary, "skipped") for run in runs]
    landscape = {"seeds": [0], "total_steps": 2048, "set": ["n_env=8"]}
    planned = retrain.plan_retrains(spec, records, tmp_path, landscape, ("uniform",))
    assert [run.run_dir.name for _, run, _ in planned] == ["smd-uniform-s0-on-s0"]
    (uniform,) = [r for r in records if r["mode"] == "uniform"]
    uniform["retrain"] = {"episodes": 4, "seeds": 1, "mean": -420.0, "sem": 3.0, "near_optimal": True}
    land = {**fake_landscape(-500.0), "dir": "../sweep", "seeds": [0], "total_steps": 2048,
            "retrained_modes": ["uniform"]}
    md = markdown.render({**aggregate.aggregate(spec, runs, records), "sweep": land,
                          "near_optimal": retrain.near_optimal_counts(records, spec.modes)})
    assert "- uniform: 1 of 1 near-optimal" in md and "- gmm: not retrained (`--retrain uniform`)" in md


@pytest.mark.integration
def test_final_designs_are_retrained_and_judged_against_the_sweep(tmp_path):
    from coaegis.services.report.evaluate import reevaluate
    from coaegis.services.sweep.core import near_optimal

    # the sweep trains its points on seed 0 for 2048 steps with 8 slots: so does the retraining,
    # whatever the study's runs do (seed 1 here)
    sweep = fake_sweep_dir(tmp_path / "sweep", p75=-2000.0, total_steps=2048, sets=("n_env=8", "n_eval=2"))
    out = tmp_path / "study"
    args = ["study", "smd", "--seeds", "2", "--modes", "gmm", "--workers", "1", "--out", str(out), "--no-progress",
            "--total-steps", "4096", "--set", "algorithm.n_env=8", "--set", "algorithm.n_design=4",
            "--set", "algorithm.n_inner=1", "--set", "algorithm.n_freeze=1", "--set", "evaluation.n_eval=2",
            "--evaluate", "4", "--sweep", str(sweep), "--parallel", "2"]
    result = coaegis(*args, timeout=240)
    assert result.returncode == 0, result.stderr[-3000:]
    study = json.loads((out / "study.json").read_text())
    rec = study["runs"][1]
    assert rec["seed"] == 1
    retrained = out / "retrain" / f"{rec['dir']}-on-s0"
    summary = json.loads((retrained / "summary.json").read_text())
    assert summary["mode"] == "fixed" and summary["seed"] == 0 and summary["total_steps"] == 2048
    assert summary["best_design"] == rec["best_design"]  # bit for bit: the repr-exact design text
    again = reevaluate(retrained, 4)
    assert rec["retrain"]["mean"] == again["mean"] and rec["retrain"]["sem"] == again["sem"]
    land = json.loads((sweep / "sweep.json").read_text())["landscape"]
    assert rec["retrain"]["near_optimal"] == near_optimal(land, again["mean"], again["sem"])
    assert study["near_optimal"]["gmm"]["judged"] == 2 and rec["retrain"]["seeds"] == 1
    assert study["sweep"]["dir"] == "../sweep"  # named from the study, not as typed on the command line
    md = (out / "study.md").read_text()
    assert "## Near-optimal designs" in md and f"{again['mean']:.1f} ± {again['sem']:.1f}" in md
    # a second invocation retrains nothing
    second = coaegis(*args, timeout=120)
    assert second.returncode == 0 and "retraining 0 final design(s) in fixed mode (2 done before)" in second.stderr
