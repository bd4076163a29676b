"""`coaegis compare`: where two runs of one case part and what each decided, on real short runs."""

import csv
import json
import shutil

import numpy as np
import pytest
from runs import coaegis, run_short

from coaegis.common.cases import EVAL_STREAM, slot_seed
from coaegis.common.distribution_log import read_log
from coaegis.services.report.compare import compare_runs, render
from coaegis.services.report.data import load_run
from coaegis.services.report.evaluate import reevaluate

pytestmark = pytest.mark.integration


def metric_steps(run_dir):
    with open(run_dir / "metrics.csv") as f:
        return [int(float(row["step"])) for row in csv.DictReader(f)]


def prune_events(run_dir):
    return {e["step"]: e for e in read_log(run_dir / "distribution.jsonl").prunes}


def test_options_that_act_only_at_the_end_leave_every_update_identical(short_run, final_choice_run, tmp_path):
    """final_candidates, final_pruned and final_episodes change only the final evaluation: against the
    reference run of the same seed, every update and every prune is the same."""
    (ref_dir, _), (choice_dir, _) = short_run, final_choice_run
    result = compare_runs(load_run(choice_dir), load_run(ref_dir))
    assert result["parted_at_step"] is None
    assert result["identical_updates"] == len(metric_steps(ref_dir)) > 0
    assert result["prunes"] and result["same_decisions"]
    out = tmp_path / "cmp.json"
    cli = coaegis("compare", str(choice_dir), str(ref_dir), "--json", str(out))
    assert cli.returncode == 0, cli.stderr
    assert f"identical in all {result['identical_updates']} PPO updates" in cli.stdout
    assert json.loads(out.read_text())["identical_updates"] == result["identical_updates"]


def test_an_evaluation_budget_parts_the_runs_at_the_update_after_its_first_longer_prune(short_run, tmp_path):
    """eval_max_episodes lets a prune fly more batches. The extra designs come from the
    optimiser's generator, so the runs are identical up to the first prune that flew more
    batches, and differ from the next update on."""
    ref_dir, _ = short_run
    budget_dir = tmp_path / "budget"
    run_short(budget_dir, extra=("--set", "evaluation.eval_max_episodes=256"))
    ref, budget = prune_events(ref_dir), prune_events(budget_dir)
    longer = min(s for s in budget if s in ref and budget[s]["batches"] != ref[s]["batches"])
    steps = metric_steps(ref_dir)
    result = compare_runs(load_run(budget_dir), load_run(ref_dir))
    assert result["parted_at_step"] == min(s for s in steps if s > longer)
    assert result["identical_updates"] == sum(s <= longer for s in steps)
    for p in result["prunes"]:  # each decision as the run recorded it, and "same" when they agree
        assert p["a"]["pruned"] == sorted(budget[p["step"]]["pruned"])
        assert p["b"]["pruned"] == sorted(ref[p["step"]]["pruned"])
        assert p["same"] == (p["a"]["pruned"] == p["b"]["pruned"])
    assert result["same_decisions"] == all(p["same"] for p in result["prunes"])


def test_final_phase_choose_trains_on_its_choice_from_the_last_prune_and_reports_it(short_run, tmp_path):
    """final_phase=choose: after the last prune the optimiser flies the survivor's mean and 3
    draws from it on 4 episodes each and fixes the best. The run is the reference's up to that
    prune, trains on the chosen design alone from the next allocation on, and reports it, scored
    by the final policy on the final evaluation's 4 episodes."""
    ref_dir, _ = short_run
    run_dir = tmp_path / "choose"
    summary = run_short(run_dir, extra=("--set", "evaluation.final_phase=choose", "--set", "evaluation.final_candidates=3",
                                        "--set", "evaluation.final_episodes=4"))
    choice = summary["final_phase_choice"]
    assert len(choice["candidates"]) == 4 and choice["episodes"] == 4 and choice["candidates"][0]["mean"]
    assert choice["eval_return"] == max(c["eval_return"] for c in choice["candidates"])
    assert summary["best_design"] == choice["design"] and summary["final_components"][0]["id"] == choice["component"]
    last_prune = max(prune_events(ref_dir))
    assert choice["step"] == last_prune == max(prune_events(run_dir))
    result = compare_runs(load_run(run_dir), load_run(ref_dir))
    assert result["same_decisions"]
    assert result["parted_at_step"] == min(s for s in metric_steps(ref_dir) if s > last_prune)
    assert result["final"]["a"]["fixed_from_step"] == last_prune and result["final"]["b"]["fixed_from_step"] is None
    assert f"trained on alone from step {last_prune:,}" in render(result)
    # every episode trained on after the choice flew the chosen design
    states = read_log(run_dir / "distribution.jsonl").states
    first_fixed = [st for st in states if st["step"] == last_prune][-1]["epoch"]
    chosen = [choice["design"][n] for n in states[-1]["space"]["names"]]
    after = [d["design"] for st in states for d in st["recent_designs"] if d["epoch"] >= first_fixed]
    before = [d["design"] for st in states for d in st["recent_designs"] if d["epoch"] < first_fixed]
    assert after and all(d == chosen for d in after) and any(d != chosen for d in before)
    # the reported score is the final policy's on the final evaluation's episodes (after 2 prunes and the choice)
    seeds = np.array([slot_seed(0, j, EVAL_STREAM, 3) for j in range(4)], np.uint64)
    again = reevaluate(run_dir, seeds=seeds)
    assert again["design"] == summary["best_design"]
    np.testing.assert_allclose(again["mean"], summary["best_eval_return"], rtol=1e-4)


def test_an_edited_update_or_prune_is_found(short_run, tmp_path):
    """A copy of the run with one update's policy loss changed parts at that update; a copy with
    one prune's decision changed is no replicate, and the text names that prune."""
    ref_dir, _ = short_run
    edited = tmp_path / "edited"
    shutil.copytree(ref_dir, edited)
    with open(edited / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    rows[3]["policy_loss"] = repr(float(rows[3]["policy_loss"]) + 1e-9)
    with open(edited / "metrics.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    result = compare_runs(load_run(edited), load_run(ref_dir))
    assert result["identical_updates"] == 3 and result["parted_at_step"] == int(float(rows[3]["step"]))
    assert result["same_decisions"]

    lines = (edited / "distribution.jsonl").read_text().splitlines()
    at = max(i for i, line in enumerate(lines) if json.loads(line).get("kind") == "prune")  # the last prune
    event = json.loads(lines[at])
    event["pruned"], event["survivors"] = event["survivors"][:1], event["pruned"] + event["survivors"][1:]
    lines[at] = json.dumps(event)
    (edited / "distribution.jsonl").write_text("\n".join(lines) + "\n")
    result = compare_runs(load_run(edited), load_run(ref_dir))
    assert not result["same_decisions"] and [p["same"] for p in result["prunes"]][-1] is False
    cli = coaegis("compare", str(edited), str(ref_dir))
    assert cli.returncode == 0, cli.stderr
    assert f"prune at {event['step']:,} (DIFFERENT)" in cli.stdout and "different prune decisions" in cli.stdout


def test_runs_that_cannot_be_matched_are_refused_by_name(short_run, tmp_path):
    ref_dir, _ = short_run
    other = tmp_path / "other-case"
    shutil.copytree(ref_dir, other)
    summary = json.loads((other / "summary.json").read_text())
    (other / "summary.json").write_text(json.dumps({**summary, "case": "ppf"}))
    result = coaegis("compare", str(other), str(ref_dir))
    assert result.returncode == 2
    assert f"{other} is a ppf run and {ref_dir} a smd run" in result.stderr
    missing = tmp_path / "missing"
    result = coaegis("compare", str(missing), str(ref_dir))
    assert result.returncode == 2 and f"{missing}: not a directory" in result.stderr
    empty = tmp_path / "empty"
    empty.mkdir()
    result = coaegis("compare", str(ref_dir), str(empty))
    assert result.returncode == 2 and "not a run directory" in result.stderr
