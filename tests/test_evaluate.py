"""`coaegis evaluate`: a finished run's final design flown by its final policy on fresh episodes."""

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from coaegis.common.cases import EVAL_STREAM, slot_seed
from coaegis.common.distribution_log import read_log
from coaegis.services.report.evaluate import episode_seeds, prepare, reevaluate

pytestmark = pytest.mark.integration


def evaluate(*args):
    return subprocess.run([sys.executable, "-m", "coaegis.services.cli", "evaluate", *args], capture_output=True, text=True,
                          timeout=120)


def test_reevaluation_on_the_optimisers_own_episodes_reproduces_its_final_score(short_run):
    """The final evaluation scored the best design on n_eval episodes seeded by (run seed, j,
    evaluation stream, evaluations before it); flying it again on those seeds gives its score."""
    run_dir, summary = short_run
    prunes = len(read_log(run_dir / "distribution.jsonl").prunes)
    assert prunes == 2  # the short study prunes twice, so the final evaluation is the third
    n_eval = 4
    seeds = [slot_seed(0, j, EVAL_STREAM, prunes) for j in range(n_eval)]
    again = reevaluate(run_dir, seeds=np.array(seeds, np.uint64))
    assert again["design"] == summary["best_design"] and again["episodes"] == n_eval
    np.testing.assert_allclose(again["mean"], summary["best_eval_return"], rtol=1e-4)
    fresh = reevaluate(run_dir, episodes=n_eval)
    assert fresh["mean"] != again["mean"]  # other episodes, another score


def test_evaluate_command_prints_a_table_and_writes_every_return(short_run, tmp_path):
    run_dir, summary = short_run
    result = evaluate(str(run_dir), "--episodes", "6", "--json", str(tmp_path / "out.json"))
    assert result.returncode == 0, result.stderr
    [row] = json.loads((tmp_path / "out.json").read_text())
    # the run named from the JSON file's folder, not by this machine's absolute path
    assert not Path(row["path"]).is_absolute() and (tmp_path / row["path"]).resolve() == run_dir.resolve()
    assert len(row["returns"]) == 6 and row["mean"] == np.mean(row["returns"])
    assert row["sem"] == np.std(row["returns"], ddof=1) / np.sqrt(6)
    assert f"| {summary['run']} | gmm | 0 |" in result.stdout and "| gmm | 1 |" in result.stdout
    # the same episode set whatever the run or the machine: seeds depend on --seed and the index
    # only (pinned: a change here re-draws every published evaluation's episodes)
    assert episode_seeds(6).tolist() == [5418397405620618563, 5276725955892761082, 3118132001673402714,
                                         1451592251969167124, 6169237115530891877, 8435031017018158374]
    assert episode_seeds(3, 1).tolist() == [2337072513691244622, 3982963915557413359, 6498626229777268288]


def test_evaluate_refuses_what_it_cannot_evaluate(short_run, tmp_path):
    run_dir, _ = short_run
    result = evaluate(str(tmp_path))
    assert result.returncode == 2 and "not a finished run" in result.stderr
    result = evaluate(str(run_dir), "--episodes", "1")
    assert result.returncode == 2 and "--episodes: must be >= 2" in result.stderr
    unfinished = tmp_path / "unfinished"
    unfinished.mkdir()
    (unfinished / "summary.json").write_text(json.dumps({"best_design": {"k": 0.0, "c": 0.0}}))
    (unfinished / "config.toml").write_text((run_dir / "config.toml").read_text())
    result = evaluate(str(unfinished))
    assert result.returncode == 2 and "no checkpoints/learner.pt" in result.stderr


def test_evaluate_checks_every_directory_before_flying_any(short_run, tmp_path):
    run_dir, _ = short_run
    missing, empty = tmp_path / "missing", tmp_path / "empty"
    empty.mkdir()
    out = tmp_path / "out.json"
    result = evaluate(str(run_dir), str(missing), str(empty), "--episodes", "4", "--json", str(out))
    assert result.returncode == 2
    assert f"{missing}: not a finished run" in result.stderr and f"{empty}: not a finished run" in result.stderr
    assert "2 of 3 run directories cannot be evaluated; nothing was flown" in result.stderr
    flown = [line for line in result.stderr.splitlines() if line.startswith("evaluated ")]
    assert flown == [] and not out.exists()  # the good run, first in line, was not flown


def test_evaluate_flies_under_changed_case_parameters_and_names_a_bad_one(short_run, tmp_path):
    run_dir, _ = short_run
    own, weak = tmp_path / "own.json", tmp_path / "weak.json"
    assert evaluate(str(run_dir), "--episodes", "4", "--json", str(own)).returncode == 0
    result = evaluate(str(run_dir), "--episodes", "4", "--json", str(weak), "--case-param", "f_max=0.05")
    assert result.returncode == 0, result.stderr
    assert "Flown with case parameters {'f_max': 0.05}" in result.stdout
    (a,), (b,) = json.loads(own.read_text()), json.loads(weak.read_text())
    assert a["case_params"] == {} and b["case_params"] == {"f_max": 0.05}
    assert b["mean"] != a["mean"]  # a weaker actuator flies the same episodes differently
    result = evaluate(str(run_dir), "--episodes", "4", "--case-param", "f_maks=1.0")
    assert result.returncode == 2 and "case_params.f_maks: unknown field (allowed: " in result.stderr
    assert "f_max, " in result.stderr  # the allowed fields are SMDParams'
    assert "nothing was flown" in result.stderr


def test_evaluate_flies_each_policy_on_another_design_when_asked(short_run, tmp_path):
    """--design and --design-of fly the run's policy on a design other than its own best: on the
    run's own design it gives the plain evaluation's returns exactly, on another design other
    returns, and the row says which design was flown and that the optimiser never scored it."""
    run_dir, summary = short_run
    own_text = ",".join(f"{k}={v!r}" for k, v in summary["best_design"].items())
    plain, same, other, of = (tmp_path / f"{n}.json" for n in ("plain", "same", "other", "of"))
    assert evaluate(str(run_dir), "--episodes", "4", "--json", str(plain)).returncode == 0
    assert evaluate(str(run_dir), "--episodes", "4", "--json", str(same), "--design", own_text).returncode == 0
    (a,), (b,) = json.loads(plain.read_text()), json.loads(same.read_text())
    assert b["returns"] == a["returns"] and b["flies_own_design"] and a["flies_own_design"]
    k, c = summary["best_design"]["k"], summary["best_design"]["c"]
    elsewhere = {"k": -0.9 if k > 0 else 0.9, "c": -0.9 if c > 0 else 0.9}
    text = ",".join(f"{n}={v}" for n, v in elsewhere.items())
    result = evaluate(str(run_dir), "--episodes", "4", "--json", str(other), "--design", text)
    assert result.returncode == 0, result.stderr
    assert f"Each policy flown on {text} in place of its run's own best design." in result.stdout
    [row] = json.loads(other.read_text())
    assert row["design"] == elsewhere and row["own_design"] == summary["best_design"]
    assert not row["flies_own_design"] and row["returns"] != a["returns"]
    assert f"| k={elsewhere['k']:.4g}, c={elsewhere['c']:.4g} |" in result.stdout  # the design flown
    assert f"{summary['best_eval_return']:,.1f}" not in result.stdout  # the optimiser never scored it
    # another run's best design: only its summary.json is read
    donor = tmp_path / "donor"
    donor.mkdir()
    (donor / "summary.json").write_text(json.dumps({"run": "donor", "best_design": elsewhere}))
    result = evaluate(str(run_dir), "--episodes", "4", "--json", str(of), "--design-of", str(donor))
    assert result.returncode == 0, result.stderr
    assert f"Each policy flown on the best design of {donor} in place" in result.stdout
    [row_of] = json.loads(of.read_text())
    assert row_of["returns"] == row["returns"] and row_of["design"] == elsewhere


def test_evaluate_refuses_a_design_it_cannot_fly_before_flying_anything(short_run, tmp_path):
    run_dir, _ = short_run
    out = tmp_path / "out.json"
    result = evaluate(str(run_dir), "--episodes", "4", "--json", str(out), "--design", "k=3,c=0")
    assert result.returncode == 2 and f"{run_dir}: --design: " in result.stderr and "'k'" in result.stderr
    assert "nothing was flown" in result.stderr and not out.exists()
    result = evaluate(str(run_dir), "--episodes", "4", "--design", "feather")  # the glider's, not smd's
    assert result.returncode == 2 and "--design: " in result.stderr and "nothing was flown" in result.stderr
    result = evaluate(str(run_dir), "--episodes", "4", "--design-of", str(tmp_path / "nowhere"))
    assert result.returncode == 2 and "--design-of: " in result.stderr and "not a finished run" in result.stderr
    glider = tmp_path / "glider"
    glider.mkdir()
    (glider / "summary.json").write_text(json.dumps({"run": "g", "best_design": {"s_ref": 0.1, "aspect_ratio": 9.0}}))
    result = evaluate(str(run_dir), "--episodes", "4", "--design-of", str(glider))
    assert result.returncode == 2 and "does not fit its smd design space" in result.stderr
    assert "unknown parameter(s) 's_ref', 'aspect_ratio'" in result.stderr
    outside = tmp_path / "outside"
    outside.mkdir()
    (outside / "summary.json").write_text(json.dumps({"run": "o", "best_design": {"k": 0.5, "c": -1.5}}))
    result = evaluate(str(run_dir), "--episodes", "4", "--design-of", str(outside))
    assert result.returncode == 2 and "k=0.5, c=-1.5, lies outside its smd design space" in result.stderr
    result = evaluate(str(run_dir), "--design", "k=0,c=0", "--design-of", str(outside))
    assert result.returncode == 2 and "not allowed with argument" in result.stderr
    assert not out.exists()


def test_a_run_with_final_candidates_chooses_among_them_and_its_score_reproduces(final_choice_run):
    """final_candidates: the run's final evaluation also flies designs drawn from each live
    component, and final_pruned each pruned component's mean (final_episodes: each on 6
    episodes); summary.json lists them, the best design is the best of the means and them, and
    a score is what the final policy earns on the final evaluation's 6 episodes."""
    run_dir, summary = final_choice_run
    drawn = summary["final_candidates"]
    live = summary["final_components"]
    assert len(drawn) == 6 * len(live) and {c["component"] for c in drawn} == {c["id"] for c in live}
    # final_pruned: every pruned component's mean, where its prune left it, is a candidate too
    last = json.loads((run_dir / "distribution.jsonl").read_text().splitlines()[-1])
    dead = {c["id"]: c["mean"] for c in last["components"] if not c["live"]}
    pruned = summary["final_pruned_candidates"]
    assert dead and sorted(c["component"] for c in pruned) == sorted(dead)
    for c in pruned:
        np.testing.assert_allclose(list(c["design"].values()), dead[c["component"]])
    scores = [c["mean_eval_return"] for c in live] + [c["eval_return"] for c in drawn + pruned]
    assert summary["best_eval_return"] == max(scores)
    seeds = np.array([slot_seed(0, j, EVAL_STREAM, 2) for j in range(6)], np.uint64)  # after two prunes
    again = reevaluate(run_dir, seeds=seeds, prepared=prepare(run_dir))
    assert again["design"] == summary["best_design"]
    np.testing.assert_allclose(again["mean"], summary["best_eval_return"], rtol=1e-4)
    worst = min(pruned, key=lambda c: c["eval_return"])  # a pruned mean's score reproduces as well
    again = reevaluate(run_dir, seeds=seeds, prepared=prepare(run_dir, design=worst["design"]))
    np.testing.assert_allclose(again["mean"], worst["eval_return"], rtol=1e-4)


def test_evaluate_choose_flies_the_design_the_policy_chooses_on_episodes_of_its_own(short_run, tmp_path):
    """--choose K: each final component's mean and K draws from it are flown on selection
    episodes; the best is then flown on the fresh episodes, as --design would fly it."""
    run_dir, summary = short_run
    chose, plain = tmp_path / "chose.json", tmp_path / "plain.json"
    result = evaluate(str(run_dir), "--episodes", "4", "--json", str(chose), "--choose", "5", "--choose-episodes", "3")
    assert result.returncode == 0, result.stderr
    [row] = json.loads(chose.read_text())
    choice = row["choice"]
    assert len(choice["candidates"]) == 6 * len(summary["final_components"]) and choice["selection_episodes"] == 3
    picked = choice["candidates"][choice["chosen"]]
    assert picked["selection_return"] == max(c["selection_return"] for c in choice["candidates"])
    assert row["design"] == picked["design"]
    assert [c["source"] for c in choice["candidates"]].count("mean") == len(summary["final_components"])
    # the selection episodes are not the fresh ones: flying the chosen design as --design gives
    # the same fresh returns, and the selection return is another number
    text = ",".join(f"{k}={v!r}" for k, v in picked["design"].items())
    assert evaluate(str(run_dir), "--episodes", "4", "--json", str(plain), "--design", text).returncode == 0
    [same] = json.loads(plain.read_text())
    assert same["returns"] == row["returns"] and row["mean"] != picked["selection_return"]


def test_evaluate_choose_draws_a_uniform_runs_candidates_from_the_whole_space(short_run, tmp_path):
    """A uniform run's policy trained on the whole space: its candidates are its own best design
    and K Latin-hypercube designs, one in each of K strata of every parameter."""
    run_dir, summary = short_run
    uniform = tmp_path / "uniform"
    shutil.copytree(run_dir, uniform)
    config = uniform / "config.toml"
    config.write_text(config.read_text().replace('mode = "gmm"', 'mode = "uniform"'))
    out = tmp_path / "uniform.json"
    result = evaluate(str(uniform), "--episodes", "4", "--json", str(out), "--choose", "5", "--choose-episodes", "2")
    assert result.returncode == 0, result.stderr
    [row] = json.loads(out.read_text())
    own, *drawn = row["choice"]["candidates"]
    assert own["source"] == "own" and own["design"] == summary["best_design"] and len(drawn) == 5
    for name, lo, hi in (("k", -1.0, 1.0), ("c", -1.0, 1.0)):  # the smd space
        strata = sorted(int((c["design"][name] - lo) / (hi - lo) * 5) for c in drawn)
        assert strata == [0, 1, 2, 3, 4]


def test_evaluate_choose_pruned_adds_every_pruned_mean_and_keeps_the_other_candidates(short_run, tmp_path):
    """--choose-pruned: the pruned components' means, where their prunes left them, join the
    candidates after the draws; the draws and their selection returns are those of --choose
    alone (same draws, same selection episodes), so the two choices differ only by the pruned."""
    run_dir, summary = short_run
    last = json.loads((run_dir / "distribution.jsonl").read_text().splitlines()[-1])
    dead = {c["id"]: c["mean"] for c in last["components"] if not c["live"]}
    assert dead  # the short study prunes twice
    with_pruned, alone = tmp_path / "with.json", tmp_path / "alone.json"
    common = ("--episodes", "3", "--choose", "2", "--choose-episodes", "2")
    result = evaluate(str(run_dir), *common, "--choose-pruned", "--json", str(with_pruned))
    assert result.returncode == 0, result.stderr
    assert evaluate(str(run_dir), *common, "--json", str(alone)).returncode == 0
    [row], [plain] = json.loads(with_pruned.read_text()), json.loads(alone.read_text())
    candidates, others = row["choice"]["candidates"], plain["choice"]["candidates"]
    # the same designs; their returns agree to the float32 rounding of a larger policy batch
    assert [(c["source"], c["design"]) for c in candidates[:len(others)]] == [(c["source"], c["design"]) for c in others]
    assert [c["selection_return"] for c in candidates[:len(others)]] == pytest.approx(
        [c["selection_return"] for c in others], rel=1e-6)
    added = candidates[len(others):]
    assert [c["source"] for c in added] == ["pruned"] * len(dead)
    assert sorted(c["component"] for c in added) == sorted(dead)
    for c in added:  # each where its prune left it (the smd space holds them unclipped)
        np.testing.assert_allclose([c["design"]["k"], c["design"]["c"]], dead[c["component"]])
    picked = candidates[row["choice"]["chosen"]]
    assert picked["selection_return"] == max(c["selection_return"] for c in candidates)
    assert row["design"] == picked["design"]
    assert "and its pruned components' means" in result.stdout


def test_evaluate_choose_pruned_refuses_what_has_no_pruned_means(short_run, tmp_path):
    run_dir, _ = short_run
    result = evaluate(str(run_dir), "--choose-pruned")
    assert result.returncode == 2 and "--choose-pruned: needs --choose" in result.stderr
    uniform, damaged = tmp_path / "uniform", tmp_path / "damaged"
    for copy in (uniform, damaged):
        shutil.copytree(run_dir, copy)
    config = uniform / "config.toml"
    config.write_text(config.read_text().replace('mode = "gmm"', 'mode = "uniform"'))
    (damaged / "distribution.jsonl").write_text('{"step": 0, "components": [{"id": 0, "live": false}]}\n')
    result = evaluate(str(uniform), str(damaged), "--choose", "2", "--choose-pruned")
    assert result.returncode == 2 and "nothing was flown" in result.stderr
    assert f"{uniform}: --choose-pruned needs a mode=gmm run" in result.stderr
    assert f"{damaged}: --choose-pruned: {damaged / 'distribution.jsonl'}: no last distribution state" in result.stderr


def test_evaluate_choose_refuses_runs_and_values_it_cannot_use(short_run, tmp_path):
    run_dir, _ = short_run
    fixed = tmp_path / "fixed"
    shutil.copytree(run_dir, fixed)
    config = fixed / "config.toml"
    config.write_text(config.read_text().replace('mode = "gmm"', 'mode = "fixed"').replace('design = ""',
                                                                                        'design = "k=0.5,c=0"'))
    result = evaluate(str(run_dir), str(fixed), "--episodes", "4", "--choose", "3")
    assert result.returncode == 2 and f"{fixed}: --choose needs a mode=gmm or mode=uniform run" in result.stderr
    assert "nothing was flown" in result.stderr
    no_mixture = tmp_path / "no_mixture"
    shutil.copytree(run_dir, no_mixture)
    summary = json.loads((no_mixture / "summary.json").read_text())
    (no_mixture / "summary.json").write_text(json.dumps({**summary, "final_components": []}))
    result = evaluate(str(no_mixture), "--episodes", "4", "--choose", "3")
    assert result.returncode == 2 and "summary.json has no final_components (id, mean, cov)" in result.stderr
    result = evaluate(str(run_dir), "--choose", "0")
    assert result.returncode == 2 and "--choose: must be >= 1 (got 0)" in result.stderr
    result = evaluate(str(run_dir), "--choose-episodes", "4")
    assert result.returncode == 2 and "--choose-episodes: needs --choose" in result.stderr
    result = evaluate(str(run_dir), "--choose", "3", "--design", "k=0,c=0")
    assert result.returncode == 2 and "not allowed with argument" in result.stderr
