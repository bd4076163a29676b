"""The services' pure cores driven directly, without a network."""

import numpy as np
import pytest

from coaegis.common import messages
from coaegis.common.cases import get_case
from coaegis.common.config import ConfigError, build_config, dotted_name
from coaegis.common.partition import assign_slots
from coaegis.services.design_optimiser.core import OptimiserCore
from coaegis.services.learner.core import FragmentRejected, LearnerCore
from coaegis.services.rollout_worker.core import WorkerCore, eval_block

TARGET = np.array([0.6, -0.7])


def synthetic_return(design):
    return -100.0 * float(np.sum((np.asarray(design) - TARGET) ** 2))


def drive_schedule(config, eval_lengths=None):
    """Run the optimiser through a whole study with synthetic episodes; returns what happened.
    eval_lengths(step, n) gives the evaluation episodes' lengths (default: all run to the limit)."""
    core = OptimiserCore(config, get_case("smd"))
    prunes, updates = [], []
    for version in range(config.num_rounds):
        step = version * config.steps_per_round
        if core.needs_new_epoch(version):
            if core.allocation is not None:
                designs = core.allocation["designs"]
                n = len(designs)
                request = {"epoch": core.epoch, "episode_slots": np.arange(n, dtype=np.int32),
                           "episode_indices": np.full(n, version, np.int64),
                           "episode_returns": np.array([synthetic_return(d) for d in designs]),
                           "episode_lengths": np.full(n, 256, np.int32)}
                if core.end_outer_iteration(step, version, core.episodes_of(request)).get("stepped"):
                    updates.append(step)
                if core.prune_due():
                    request = core.start_evaluation(["w"])
                    fly_synthetic(core, request, None if eval_lengths is None else eval_lengths(step, request["n_items"]))
                    core.finish_prune_evaluation()
                    if not core.prune_postponed:
                        prunes.append((step, core.mixture.n_live))
                if core.choice_due():  # final_phase = "choose"
                    fly_synthetic(core, core.start_choice(["w"]))
                    core.finish_choice()
            core.new_allocation(version)
    return core, prunes, updates


def fly_synthetic(core, request, lengths=None):
    """Answer an evaluation request with each design's synthetic return (episodes of 256 steps
    unless lengths says otherwise)."""
    returns = np.array([synthetic_return(d) for d in request["designs"]])
    core.add_eval_result({"request": request["request"], "worker": "w",
                          "items": np.arange(len(returns), dtype=np.int32), "returns": returns,
                          "lengths": np.full(len(returns), 256, np.int32) if lengths is None else lengths})
    assert core.evaluation_complete


@pytest.mark.integration
def test_paper_schedule_prunes_where_the_paper_shows_it():
    """SMD preset: evaluation-and-prune stages at steps 61 440, 122 880 and 184 320 (the paper's
    figures show the stages at 61 440 and 184 320), halving 8 -> 4 -> 2 -> 1 components."""
    config = build_config("smd")
    core, prunes, updates = drive_schedule(config)
    assert prunes == [(61_440, 4), (122_880, 2), (184_320, 1)]
    assert updates[0] == 49_152  # first outer iteration ending after step > N_freeze N_step N_env = 40 960
    assert all(u > config.freeze_steps for u in updates)
    assert len(updates) == len(range(12, config.num_rounds, 3))
    # The survivor is the component that started nearest the synthetic optimum (0.28 away), and
    # Adam on the reward-weighted NLL walks its mean onto it (0.004 away): a point drawn in the
    # design box lands within 0.02 of the optimum with probability 3e-4.
    initial = OptimiserCore(config, get_case("smd")).mixture.components()
    nearest = int(np.argmin([np.linalg.norm(np.array(c["mean"]) - TARGET) for c in initial]))
    assert core.mixture.live_ids == [nearest]
    survivor = core.mixture.components()[nearest]
    assert np.linalg.norm(np.array(survivor["mean"]) - TARGET) < 0.02
    # Each prune event records what it decided on: N_eval returns per component, best first.
    for event in core.prune_events:
        records = event["components"]
        assert sorted(r["id"] for r in records) == sorted(event["pruned"] + event["survivors"])
        assert [r["id"] for r in records if r["decision"] == "pruned"] == sorted(
            event["pruned"], key=lambda c: -event["eval_returns"][str(c)])
        assert records[0]["decision"] == "best" and records[0]["id"] in event["survivors"]
        for r in records:
            assert len(r["returns"]) == config.evaluation.n_eval
            assert r["mean"] == pytest.approx(event["eval_returns"][str(r["id"])])
            assert r["diff_mean"] == pytest.approx(r["mean"] - records[0]["mean"]) and r["diff_mean"] <= 0


def test_uniform_and_fixed_modes_never_update_or_prune():
    uniform, prunes, updates = drive_schedule(build_config("smd", overrides={"mode": "uniform"}))
    assert prunes == [] and updates == [] and uniform.epoch == build_config("smd").num_rounds // 3
    fixed, prunes, updates = drive_schedule(build_config("smd", overrides={"mode": "fixed", "design": "k=0.5,c=-0.2"}))
    assert prunes == [] and updates == [] and fixed.epoch == 0
    np.testing.assert_array_equal(fixed.allocation["designs"], np.tile([0.5, -0.2], (16, 1)))


def test_allocated_designs_stay_inside_bounds_and_follow_components():
    core = OptimiserCore(build_config("smd"), get_case("smd"))
    alloc = core.new_allocation(0)
    assert np.all(np.abs(alloc["designs"]) <= 1.0)
    assert np.bincount(alloc["components"]).tolist() == [2] * 8


@pytest.mark.parametrize("workers,n", [(["a"], 16), (["b", "a", "c"], 16), (["a", "b"], 3), (list("abcde"), 3)])
def test_slot_assignment_covers_every_slot_once(workers, n):
    out = assign_slots(workers, n)
    slots = np.concatenate(list(out.values()))
    assert sorted(slots.tolist()) == list(range(n))
    sizes = [len(v) for v in out.values()]
    assert max(sizes) - min(sizes) <= 1 and list(out) == sorted(workers)[:n]


def small_config():
    return build_config("smd", overrides={"algorithm.n_env": 4, "algorithm.n_step": 16, "algorithm.total_steps": 128,
                                          "algorithm.n_design": 2})


def one_round(workers):
    config, case = small_config(), get_case("smd")
    learner = LearnerCore(config, case)
    optimiser = OptimiserCore(config, case)
    weights = learner.weights_message()
    plan = learner.plan_round(workers, optimiser.new_allocation(0))
    outputs = {}
    for w in workers:
        core = WorkerCore(w, config, case)
        core.handle_weights(weights)
        [outputs[w]] = core.handle_round(plan)
    return learner, outputs


@pytest.mark.integration
def test_learner_batch_does_not_depend_on_the_worker_split():
    a, out_a = one_round(["w1"])
    b, out_b = one_round(["w1", "w2", "w3"])
    for learner, outs in ((a, out_a), (b, out_b)):
        for fragment, _ in outs.values():
            learner.add_fragment(fragment)
        assert learner.round_complete
    stats_a, stats_b = a.update(), b.update()
    for key in ("policy_loss", "value_loss", "approx_kl", "mean_reward"):
        assert stats_a[key] == stats_b[key], key


@pytest.mark.integration
def test_a_shortened_last_round_lands_exactly_on_total_steps():
    # 4 slots x 16 steps = 64 per round; 168 = 2 full rounds + one of 10 steps per slot.
    config = build_config("smd", overrides={"algorithm.n_env": 4, "algorithm.n_step": 16, "algorithm.total_steps": 168,
                                            "algorithm.n_design": 2})
    case = get_case("smd")
    learner, optimiser = LearnerCore(config, case), OptimiserCore(config, case)
    worker = WorkerCore("w1", config, case)
    assert config.num_rounds == 3
    sizes = []
    for version in range(config.num_rounds):
        assert not learner.finished
        if optimiser.needs_new_epoch(version):
            allocation = optimiser.new_allocation(version)
        worker.handle_weights(learner.weights_message())
        plan = learner.plan_round(["w1"], allocation)
        [(fragment, _)] = worker.handle_round(plan)
        sizes.append(fragment["obs"].shape[0])
        learner.add_fragment(fragment)
        learner.update()
    assert sizes == [16, 16, 10]
    assert learner.step == config.algorithm.total_steps == 168 and learner.finished and learner.version == 3


@pytest.mark.integration
def test_learner_refuses_fragments_without_a_round_of_the_wrong_shape_and_early_updates():
    learner, outs = one_round(["w1", "w2"])
    fragment = outs["w1"][0]
    with pytest.raises(RuntimeError, match="round is not complete"):
        learner.update()  # nothing in yet
    short = {**fragment, **{k: fragment[k][:-1] for k in ("obs", "actions", "logprobs", "rewards", "terminations",
                                                          "truncations", "values", "bootstrap_values")}}
    with pytest.raises(FragmentRejected, match=r"bad_shape.*\(16 steps\)"):
        learner.add_fragment(short)
    learner.add_fragment(fragment)
    with pytest.raises(RuntimeError, match="round is not complete"):
        learner.update()  # w2's slots are still missing
    assert learner.missing_workers() == ["w2"] and learner.step == 0
    learner.add_fragment(outs["w2"][0])
    learner.update()
    with pytest.raises(FragmentRejected, match="no_round"):
        learner.add_fragment(fragment)  # the round is over; no new one planned


def test_learner_rejects_fragments_that_do_not_belong_to_the_round():
    learner, outs = one_round(["w1", "w2"])
    fragment = outs["w1"][0]
    with pytest.raises(FragmentRejected, match="stale_version"):
        learner.add_fragment({**fragment, "version": -1})
    with pytest.raises(FragmentRejected, match="future_version"):
        learner.add_fragment({**fragment, "version": 5})
    with pytest.raises(FragmentRejected, match="wrong_slots"):
        learner.add_fragment({**fragment, "slots": outs["w2"][0]["slots"]})
    with pytest.raises(FragmentRejected, match="wrong_slots"):
        learner.add_fragment({**fragment, "worker": "intruder"})
    with pytest.raises(FragmentRejected, match="wrong_incarnation"):
        learner.add_fragment({**fragment, "incarnation": "other"})
    with pytest.raises(FragmentRejected, match="wrong_design"):
        learner.add_fragment({**fragment, "designs": fragment["designs"] * 0.5})
    with pytest.raises(FragmentRejected, match="wrong_epoch"):
        learner.add_fragment({**fragment, "epoch": 3})
    learner.add_fragment(fragment)
    with pytest.raises(FragmentRejected, match="duplicate"):
        learner.add_fragment(fragment)
    assert not learner.round_complete
    learner.add_fragment(outs["w2"][0])
    assert learner.round_complete


def test_worker_restarts_every_slot_at_an_epoch_start_and_keeps_them_within_one():
    config, case = small_config(), get_case("smd")
    learner, optimiser = LearnerCore(config, case), OptimiserCore(config, case)
    worker = WorkerCore("w", config, case)
    worker.handle_weights(learner.weights_message())
    first = optimiser.new_allocation(0)
    [(_, episodes)] = worker.handle_round(learner.plan_round(["w"], first))
    assert episodes == []  # 16 steps of a 256-step episode: nothing completed yet
    [group] = worker.groups
    assert np.all(group.episode_length == 16)
    # Same epoch, next version: the slots go on.
    plan = dict(learner.plan_round(["w"], first), version=1)
    worker.policy_version = 1
    worker.handle_round(plan)
    assert worker.groups == [group] and np.all(group.episode_length == 32)
    # New epoch: every slot restarts with its new design.
    second = optimiser.new_allocation(2)
    plan = dict(learner.plan_round(["w"], second), version=2)
    worker.policy_version = 2
    worker.handle_round(plan)
    [fresh] = worker.groups
    assert fresh is not group and np.all(fresh.episode_length == 16)
    np.testing.assert_array_equal(fresh.designs, second["designs"])


@pytest.mark.integration
def test_a_worker_answers_a_long_evaluation_in_blocks_the_optimiser_takes_one_by_one():
    """A share of more than one block (eval_block(n_env) items) comes back as one result per
    block, each flown with the item at its row of a block-sized batch: the same returns
    whichever worker flies the block. The optimiser takes each part as progress, refuses an item
    it did not assign, and a request asked again gives the same results without flying them again."""
    config = build_config("smd", overrides={"algorithm.n_env": 4, "algorithm.n_step": 16, "algorithm.total_steps": 128,
                                            "algorithm.n_design": 2, "evaluation.final_candidates": 4,
                                            "evaluation.final_episodes": 40})
    case, block = get_case("smd"), eval_block(4)
    learner, optimiser = LearnerCore(config, case), OptimiserCore(config, case)
    optimiser.incarnation = learner.incarnation
    worker = WorkerCore("w", config, case)
    worker.handle_weights(learner.weights_message())
    optimiser.new_allocation(0)
    request = optimiser.start_evaluation(["w"], final=True)  # 2 components x (8 + 40 + 4 x 40) items
    items = request["assignment"]["w"]
    n_full, rest = divmod(len(items), block)
    assert n_full >= 2
    chunks = list(worker.handle_eval(request))
    assert [c["n_items"] for c in chunks] == [block] * n_full + ([rest] if rest else [])
    np.testing.assert_array_equal(np.concatenate([c["items"] for c in chunks]), items)
    again = list(worker.handle_eval(request))  # cached: the same results, nothing flown
    assert len(again) == len(chunks) and all(a is c for a, c in zip(again, chunks))
    # two workers split the request inside block 1: together their results are the one worker's
    cut = block + 6
    split = dict(request, assignment={"w": items[:cut], "v": items[cut:]})
    other = WorkerCore("v", config, case)
    other.handle_weights(learner.weights_message())
    worker.eval_cache = {}
    parts = list(worker.handle_eval(split)) + list(other.handle_eval(split))
    assert [len(p["items"]) for p in parts][:3] == [block, 6, block - 6]
    for name in ("items", "returns", "lengths"):
        np.testing.assert_array_equal(np.concatenate([p[name] for p in parts]),
                                      np.concatenate([c[name] for c in chunks]), err_msg=name)
    with pytest.raises(ValueError, match="w returned items it was not assigned"):
        optimiser.add_eval_result(dict(chunks[0], items=chunks[0]["items"] + len(items)))
    done = []
    for chunk in chunks:
        assert not optimiser.evaluation_complete
        assert optimiser.add_eval_result(chunk)
        done.append(optimiser.eval_items_done())
    assert done == list(np.cumsum([c["n_items"] for c in chunks])) and optimiser.evaluation_complete
    assert optimiser.add_eval_result(chunks[0]) and optimiser.eval_items_done() == len(items)  # sent twice: once


@pytest.mark.integration
def test_lost_worker_slots_are_reassigned_and_the_batch_completes():
    config, case = small_config(), get_case("smd")
    learner, optimiser = LearnerCore(config, case), OptimiserCore(config, case)
    workers = {w: WorkerCore(w, config, case) for w in ("a", "b")}
    weights = learner.weights_message()
    for core in workers.values():
        core.handle_weights(weights)
    plan = learner.plan_round(["a", "b"], optimiser.new_allocation(0))
    assert plan["waiting_for"] == ["a", "b"]
    [(piece, _)] = workers["a"].handle_round(plan)
    learner.add_fragment(piece)
    assert learner.missing_workers() == ["b"]
    # put again while it waits, the round asks only b: a's fragment is in
    assert learner.round_message()["waiting_for"] == ["b"] and learner.round_message()["revision"] == 0
    revised = learner.reassign(["a"])  # b is gone before sending anything
    assert revised["revision"] == 1 and revised["assignment"]["a"].tolist() == [0, 1, 2, 3]
    assert revised["waiting_for"] == ["a"]  # b's slots are a's now, and not in yet
    assert revised["missing"].tolist() == [2, 3]
    pieces = workers["a"].handle_round(revised)
    assert [p[0]["slots"].tolist() for p in pieces] == [[2, 3]]  # only the new piece: the learner has a's first
    learner.add_fragment(pieces[0][0])
    assert learner.round_complete and learner.missing_slots().size == 0
    with pytest.raises(FragmentRejected, match="duplicate"):
        learner.add_fragment(pieces[0][0])
    before = learner.step
    learner.update()
    assert learner.step - before == config.algorithm.n_env * plan["n_steps"]


def test_a_revised_round_brings_back_a_piece_the_learner_lost():
    """A worker's first piece is lost and its peer is lost too: the revised round names both the
    lost piece's slots and the peer's missing, and the worker sends its cached piece with the new."""
    config, case = small_config(), get_case("smd")
    learner, optimiser = LearnerCore(config, case), OptimiserCore(config, case)
    a = WorkerCore("a", config, case)
    a.handle_weights(learner.weights_message())
    plan = learner.plan_round(["a", "b"], optimiser.new_allocation(0))
    [(first, _)] = a.handle_round(plan)  # never reaches the learner
    revised = learner.reassign(["a"])
    assert revised["missing"].tolist() == [0, 1, 2, 3]
    pieces = [p for p, _ in a.handle_round(revised)]
    assert [p["slots"].tolist() for p in pieces] == [[0, 1], [2, 3]] and pieces[0] is first
    for piece in pieces:
        learner.add_fragment(piece)
    assert learner.round_complete


def test_a_slot_in_the_batch_is_not_stepped_again_when_its_dead_workers_slots_move():
    """b answers, takes c's slot in a revision and dies before its second piece is in: all of b's
    slots go to a, one of them already in the batch. a steps only the missing one; a piece with
    the other in it would be rejected as a duplicate and the round would never complete."""
    config, case = small_config(), get_case("smd")
    learner, optimiser = LearnerCore(config, case), OptimiserCore(config, case)
    workers = {w: WorkerCore(w, config, case) for w in ("a", "b", "c")}
    weights = learner.weights_message()
    for core in workers.values():
        core.handle_weights(weights)
    plan = learner.plan_round(["a", "b", "c"], optimiser.new_allocation(0))
    assert {w: s.tolist() for w, s in plan["assignment"].items()} == {"a": [0, 1], "b": [2], "c": [3]}
    for w in ("a", "b"):
        [(piece, _)] = workers[w].handle_round(plan)
        learner.add_fragment(piece)
    revised = learner.reassign(["a", "b"])  # c is lost
    assert revised["assignment"]["b"].tolist() == [2, 3] and revised["missing"].tolist() == [3]
    [(lost, _)] = workers["b"].handle_round(revised)  # its piece [3] never arrives: b is lost too
    assert lost["slots"].tolist() == [3]
    revised = learner.reassign(["a"])
    assert revised["assignment"]["a"].tolist() == [0, 1, 2, 3] and revised["missing"].tolist() == [3]
    [(piece, _)] = workers["a"].handle_round(revised)
    assert piece["slots"].tolist() == [3]
    learner.add_fragment(piece)
    assert learner.round_complete


def test_epoch_end_version_matches_the_optimisers_schedule():
    for mode, extra in (("gmm", {}), ("uniform", {}), ("fixed", {"design": "k=0.5,c=0.0"})):
        config = build_config("smd", overrides={"mode": mode, "algorithm.n_env": 4, "algorithm.n_step": 16,
                                                "algorithm.n_inner": 3, "algorithm.total_steps": 4 * 16 * 10 + 4 * 8,
                                                **extra})
        assert config.num_rounds == 11 and config.round_steps(10) == 8  # a shortened last round
        optimiser = OptimiserCore(config, get_case("smd"))
        starts = []
        for version in range(config.num_rounds):
            if optimiser.needs_new_epoch(version):
                optimiser.new_allocation(version)
                starts.append(version)
        ends = starts[1:] + [config.num_rounds]
        assert [config.epoch_end_version(s) for s in starts] == ends
        assert config.epoch_steps_left(starts[-1], starts[-1]) == sum(map(config.round_steps, range(starts[-1], 11)))
    assert starts == [0] and config.epoch_steps_left(0, 0) == 10 * 16 + 8  # fixed: one epoch


def test_worker_reports_only_episodes_that_start_with_room_to_finish():
    """Episodes cut by the epoch's end are never reported, so an episode that starts mid-epoch is
    reported only if it started with the whole episode limit left: its outcome cannot decide."""
    L, T, n_env = 30, 20, 16  # epoch of 3 x 20 = 60 steps; an episode needs 30 of them
    config = build_config("ppf", overrides={"algorithm.n_env": n_env, "algorithm.n_step": T, "algorithm.n_inner": 3,
                                            "episode_steps": L, "algorithm.total_steps": n_env * T * 6,
                                            "algorithm.n_design": 4})
    case = get_case("ppf", episode_steps=L)
    learner, optimiser = LearnerCore(config, case), OptimiserCore(config, case)
    worker = WorkerCore("w", config, case)
    alloc = optimiser.new_allocation(0)
    fragments, reported = [], []
    for version in range(3):
        worker.handle_weights(dict(learner.weights_message(), version=version))
        plan = dict(learner.plan_round(["w"], alloc), version=version)
        [(fragment, episodes)] = worker.handle_round(plan)
        fragments.append(fragment)
        reported += [(e["slot"], e["length"], e["return"]) for e in episodes]
    rewards = np.concatenate([f["rewards"] for f in fragments])  # (60, n_env)
    ended = np.concatenate([f["terminations"] | f["truncations"] for f in fragments])
    expected, cut_short = [], 0
    for slot in range(n_env):
        start = 0
        for t in np.flatnonzero(ended[:, slot]):
            episode = (slot, int(t + 1 - start), float(rewards[start:t + 1, slot].sum()))
            if 3 * T - start >= L:
                expected.append(episode)
            else:
                cut_short += 1  # ended inside the epoch, but only because it was short
            start = t + 1
    reported, expected = sorted(reported), sorted(expected)
    assert [r[:2] for r in reported] == [e[:2] for e in expected]
    np.testing.assert_allclose([r[2] for r in reported], [e[2] for e in expected], rtol=1e-12)
    # The case exercises both sides of the rule: episodes that start mid-epoch and are reported,
    # and short ones the old rule (report whatever ends) would have counted.
    assert any(length < L for _, length, _ in expected) and len(expected) > n_env // 2
    assert cut_short > 0


def evaluate_until_decided(core, returns_of):
    """An adaptive prune evaluation driven as the optimiser service drives it; returns_of(designs,
    seeds) gives the returns of one batch."""
    request = core.start_evaluation(["w"])
    while True:
        returns = returns_of(request["designs"], request["seeds"])
        core.add_eval_result({"request": request["request"], "worker": "w",
                              "items": np.arange(len(returns), dtype=np.int32), "returns": returns,
                              "lengths": np.full(len(returns), 256, np.int32)})
        assert core.evaluation_complete
        if not core.more_evaluation_needed():
            break
        request = core.extend_evaluation(["w"])
    core.finish_prune_evaluation()
    return core.prune_events[-1]


def gmm_core(**overrides):
    """An smd optimiser core at its first allocation; `overrides` by flat name (eval_max_batches=1)."""
    changes = {dotted_name(k): v for k, v in overrides.items()}
    config = build_config("smd", overrides={"evaluation.n_eval": 4, "evaluation.eval_max_batches": 5, **changes})
    core = OptimiserCore(config, get_case("smd"))
    core.new_allocation(0)
    return core


def test_adaptive_evaluation_stops_once_separated_and_runs_to_the_cap_on_a_coin_toss():
    # component c (items 4c..4c+3) returns -100 c plus the episode's own difficulty: the paired
    # differences are exactly -100 (c - c'), so one batch separates every pair
    separated = evaluate_until_decided(gmm_core(), lambda d, s: -100.0 * (np.arange(len(d)) // 4)
                                       - (s % 89).astype(np.float64))
    assert separated["batches"] == 1 and separated["unresolved"] == []
    # every component the same in expectation, noise independent per episode: never resolved,
    # so every batch up to the cap is flown, each with new designs and new shared episode seeds
    rng = np.random.default_rng(3)
    seen = []

    def coin(designs, seeds):
        seen.append(seeds)
        return rng.normal(-100.0, 50.0, len(designs))

    core = gmm_core()
    tossed = evaluate_until_decided(core, coin)
    assert tossed["batches"] == 5 and tossed["unresolved"]
    assert all(len(r["returns"]) == 5 * 4 for r in tossed["components"])
    assert core.eval_steps == 5 * 8 * 4 * 256  # 5 batches of 8 components x 4 episodes of 256 steps
    assert len({int(x) for batch in seen for x in batch}) == 5 * 4  # 4 new seeds a batch, shared by components
    # the same return for every component on each episode (common random numbers, no design
    # effect): the paired differences are all zero, inside the margin: tied after one batch
    tied = evaluate_until_decided(gmm_core(), lambda d, s: -100.0 - (s % 97).astype(np.float64))
    assert tied["batches"] == 1 and tied["unresolved"] == []
    # eval_max_batches = 1 is the paper's single batch, however unresolved
    assert evaluate_until_decided(gmm_core(eval_max_batches=1), coin)["batches"] == 1


@pytest.mark.integration
def test_a_prune_waits_until_the_policy_keeps_some_components_designs_alive():
    """prune_min_length: while every evaluation episode ends early (the env terminated it), the
    scheduled prune drops nothing and is recorded as postponed; the next N_prune boundary tries
    again. Without it (the paper's schedule) the same evaluations prune on time."""
    def crash_before_100k(step, n):  # every episode of the first evaluation ends at step 64 of 256
        return np.full(n, 64 if step < 100_000 else 256, np.int32)

    config = build_config("smd", overrides={"evaluation.prune_min_length": 0.5})
    core, prunes, _ = drive_schedule(config, crash_before_100k)
    assert prunes == [(122_880, 4), (184_320, 2), (245_760, 1)]  # each one boundary later
    (postponed,) = core.postponed_prunes
    assert postponed["step"] == 61_440 and postponed["needed"] == 0.5
    assert postponed["best_length_share"] == 0.25 and set(postponed["length_share"].values()) == {0.25}
    assert set(postponed["survival"].values()) == {0.0}
    assert sorted(postponed["length_share"]) == sorted(postponed["eval_returns"]) == [str(c) for c in range(8)]
    assert [e["step"] for e in core.prune_events] == [p for p, _ in prunes]
    assert all(set(e["length_share"].values()) == set(e["survival"].values()) == {1.0} for e in core.prune_events)
    assert core.distribution_state()["postponed_prunes"] == [postponed]
    paper, paper_prunes, _ = drive_schedule(build_config("smd"), crash_before_100k)
    assert paper_prunes == [(61_440, 4), (122_880, 2), (184_320, 1)] and paper.postponed_prunes == []
    with pytest.raises(Exception, match="prune_min_length"):
        build_config("smd", overrides={"evaluation.prune_min_length": 1.5})


def test_one_component_living_long_enough_lets_the_prune_go_ahead():
    def lengths_test(lengths_of_component_0, needed):
        core = gmm_core(eval_max_batches=1, prune_min_length=needed)
        request = core.start_evaluation(["w"])
        n = len(request["designs"])
        lengths = np.full(n, 64, np.int32)  # every episode terminated a quarter of the way ...
        lengths[:4] = lengths_of_component_0  # ... but component 0's (items 0-3)
        core.add_eval_result({"request": request["request"], "worker": "w", "items": np.arange(n, dtype=np.int32),
                              "returns": -np.arange(n, dtype=np.float64), "lengths": lengths})
        shares, survival = core.length_share(), core.survival()
        return core, shares, survival, core.finish_prune_evaluation()

    # on average half the limit (one episode ran to it): exactly enough
    core, shares, survival, pruned = lengths_test([256, 128, 64, 64], 0.5)
    assert shares == {0: 0.5, **{c: 0.25 for c in range(1, 8)}}
    assert survival == {0: 0.25, **{c: 0.0 for c in range(1, 8)}}
    assert not core.prune_postponed and len(pruned) == 4 and core.postponed_prunes == []
    core, _, _, pruned = lengths_test([256, 128, 64, 63], 0.5)  # one step short on average
    assert core.prune_postponed and pruned == [] and core.mixture.n_live == 8
    assert core.postponed_prunes[0]["best_length_share"] == pytest.approx(511 / 1024)
    assert not core.evaluating and core.evaluation is None  # the next prune starts a new evaluation
    # the state survives a checkpoint
    again = OptimiserCore(core.config, get_case("smd"))
    again.load_state_dict(core.state_dict())
    assert again.postponed_prunes == core.postponed_prunes


def test_a_postponed_prune_flies_one_batch_however_unresolved():
    core = gmm_core(prune_min_length=0.5)  # adaptive, up to 5 batches
    request = core.start_evaluation(["w"])
    n = len(request["designs"])
    core.add_eval_result({"request": request["request"], "worker": "w", "items": np.arange(n, dtype=np.int32),
                          "returns": np.random.default_rng(0).normal(-100.0, 50.0, n),
                          "lengths": np.full(n, 10, np.int32)})
    assert not core.more_evaluation_needed()  # a coin toss, but nothing lives long: no prune to resolve
    assert core.finish_prune_evaluation() == [] and core.prune_postponed


@pytest.mark.integration
def test_final_phase_fix_trains_on_the_survivors_mean_after_the_last_prune():
    sample, _, updates_sample = drive_schedule(build_config("smd"))
    config = build_config("smd", overrides={"evaluation.final_phase": "fix"})
    core, prunes, updates = drive_schedule(config)
    assert prunes == [(61_440, 4), (122_880, 2), (184_320, 1)]
    last_prune = prunes[-1][0]
    # the same run up to the last prune; no mixture update after it (sample mode goes on updating)
    assert updates == [u for u in updates_sample if u <= last_prune] and max(updates_sample) > last_prune
    (survivor,) = core.mixture.live_ids
    mean = core.space.clip(np.array(core.mixture.components()[survivor]["mean"]))
    assert np.array_equal(core.allocation["designs"], np.repeat(mean[None], config.algorithm.n_env, axis=0))
    assert set(core.allocation["components"].tolist()) == {survivor}
    assert core.last_update["reason"].startswith("final phase")
    # the distribution state names the phase and its design, and the bus carries both
    state = messages.decode("distribution", messages.encode("distribution", core.distribution_state()))
    assert state["phase"] == "final"
    assert state["final_design"] == {"design": pytest.approx(mean.tolist()), "source": "mean", "since_step": last_prune}
    assert sample.phase == "codesign" and "final_design" not in sample.distribution_state()
    with pytest.raises(Exception, match="final_phase"):
        build_config("smd", overrides={"evaluation.final_phase": "shrink"})


@pytest.mark.integration
def test_final_phase_choose_fixes_the_best_of_the_survivors_mean_and_draws_after_the_last_prune():
    sample, _, updates_sample = drive_schedule(build_config("smd"))
    config = build_config("smd", overrides={"evaluation.final_phase": "choose", "evaluation.final_candidates": 5,
                                            "evaluation.final_episodes": 3})
    core, prunes, updates = drive_schedule(config)
    assert prunes == [(61_440, 4), (122_880, 2), (184_320, 1)]
    last_prune = prunes[-1][0]
    assert updates == [u for u in updates_sample if u <= last_prune] and max(updates_sample) > last_prune
    choice, names = core.choice, core.space.names
    assert choice["step"] == last_prune and choice["episodes"] == 3 and len(choice["candidates"]) == 6
    assert [c["mean"] for c in choice["candidates"]] == [True] + [False] * 5
    (survivor,) = core.mixture.live_ids
    mean = core.space.clip(np.array(core.mixture.components()[survivor]["mean"]))  # frozen since the choice
    assert [choice["candidates"][0]["design"][n] for n in names] == pytest.approx(mean.tolist())
    # the best candidate by its (synthetic) return, over the three episodes each flew
    scored = [synthetic_return([c["design"][n] for n in names]) for c in choice["candidates"]]
    assert [c["eval_return"] for c in choice["candidates"]] == pytest.approx(scored)
    best = choice["candidates"][int(np.argmax(scored))]
    assert choice["design"] == best["design"] and not best["mean"]  # the draws matter on this landscape
    chosen = np.array([choice["design"][n] for n in names])
    assert np.array_equal(core.allocation["designs"], np.repeat(chosen[None], config.algorithm.n_env, axis=0))
    assert set(core.allocation["components"].tolist()) == {survivor}
    assert core.last_update["reason"].startswith("final phase")
    # a resumed optimiser keeps the choice and allocates it again
    again = OptimiserCore(config, get_case("smd"))
    again.load_state_dict(core.state_dict())
    assert again.choice == choice and again.in_final_phase and not again.choice_due()
    assert np.array_equal(again.new_allocation(core.version)["designs"], core.allocation["designs"])
    final_design = {"design": pytest.approx(chosen.tolist()), "source": "chosen", "since_step": choice["step"]}
    assert core.phase == "final" and core.distribution_state()["final_design"] == final_design
    # the final evaluation flies the chosen design, which the run reports whatever the mean scores there
    request = core.start_evaluation(["w"], final=True)
    assert core.phase == "evaluating" and core.distribution_state()["final_design"] == final_design
    kinds = [what for what, _, _ in core.evaluation["groups"]]
    assert kinds == ["samples", "mean", "chosen"] and request["n_items"] == config.evaluation.n_eval + 2 * 3
    fly_synthetic(core, request)
    report = core.finish_final_evaluation()
    assert report["best_design"] == choice["design"] and report["choice"] == choice
    assert report["best_eval_return"] == pytest.approx(best["eval_return"]) and "candidates" not in report


def test_final_phase_choose_needs_candidates_to_choose_among():
    with pytest.raises(ConfigError, match="final_candidates.*final_phase=choose"):
        build_config("smd", overrides={"evaluation.final_phase": "choose"})
    assert build_config("smd", overrides={"evaluation.final_phase": "choose",
                                          "evaluation.final_candidates": 1}).evaluation.final_phase == "choose"


@pytest.mark.integration
def test_outer_weights_raw_reaches_the_mixture_and_changes_its_path_not_its_schedule():
    standard, prunes_standard, updates_standard = drive_schedule(build_config("smd"))
    raw, prunes_raw, updates_raw = drive_schedule(build_config("smd", overrides={"algorithm.outer_weights": "raw"}))
    assert standard.mixture.weights == "standardised" and raw.mixture.weights == "raw"
    assert [n for _, n in prunes_raw] == [n for _, n in prunes_standard] == [4, 2, 1]
    assert updates_raw == updates_standard  # the same update steps, with other weights
    means = [np.array([c["mean"] for c in core.mixture.components()]) for core in (standard, raw)]
    assert not np.allclose(means[0], means[1])
    with pytest.raises(Exception, match="outer_weights"):
        build_config("smd", overrides={"algorithm.outer_weights": "ranked"})


def test_prune_evaluation_uses_common_random_numbers_and_ranks_by_them():
    core = gmm_core(eval_max_batches=1)
    request = core.start_evaluation(["w1", "w2"])
    n_live, n_eval = core.mixture.n_live, core.config.evaluation.n_eval
    seeds = request["seeds"].reshape(n_live, n_eval)
    # the j-th design of every component meets the same episode, and the n_eval episodes differ
    assert (seeds == seeds[0]).all() and len(set(seeds[0].tolist())) == n_eval
    # Hand-made returns where CRN decides: component c is worth -10 c, but episode j's own
    # difficulty (shared by every component, spread 0..900) is 90 times larger. Ranked on
    # the same episodes the design effect comes out exactly; on independent ones it would not.
    component = np.repeat(core.mixture.live_ids, n_eval)
    difficulty = -100.0 * (seeds[0] % 10).astype(np.float64)
    returns = -10.0 * component + np.tile(difficulty, n_live)
    assignment = request["assignment"]
    assert sorted(assignment) == ["w1", "w2"] and core.missing_eval_workers() == ["w1", "w2"]
    with pytest.raises(ValueError, match="w1 returned items it was not assigned"):
        other = assignment["w2"]
        core.add_eval_result({"request": request["request"], "worker": "w1", "items": other,
                              "returns": returns[other], "lengths": np.full(len(other), 256)})
    stale = {"request": request["request"] - 1, "worker": "w1", "items": assignment["w1"],
             "returns": returns[assignment["w1"]], "lengths": np.full(len(assignment["w1"]), 256)}
    assert core.add_eval_result(stale) is False and core.missing_eval_workers() == ["w1", "w2"]
    for worker in ("w1", "w2"):
        items = assignment[worker]
        assert core.add_eval_result({"request": request["request"], "worker": worker, "items": items,
                                     "returns": returns[items], "lengths": np.full(len(items), 256)})
        assert worker not in core.missing_eval_workers()
    assert core.evaluation_complete and core.eval_steps == n_live * n_eval * 256
    pruned = core.finish_prune_evaluation()
    assert sorted(pruned) == list(range(n_live - n_live // 2, n_live))  # the worst half: highest c
    event = core.prune_events[-1]
    assert event["pruned"] == pruned and event["survivors"] == list(range(n_live // 2))
    records = {r["id"]: r for r in event["components"]}
    decisions = ["best"] + ["survived"] * (n_live // 2 - 1) + ["pruned"] * (n_live - n_live // 2)
    assert [records[c]["decision"] for c in range(n_live)] == decisions
    for c in range(1, n_live):  # paired with the best (c = 0) on the same episodes: exactly -10 c
        assert records[c]["diff_mean"] == pytest.approx(-10.0 * c)
        assert records[c]["diff_sem"] == pytest.approx(0.0, abs=1e-9)
    # the next evaluation meets new episodes
    assert not set(core.start_evaluation(["w1"])["seeds"].tolist()) & set(seeds[0].tolist())


def test_a_prune_waits_until_some_component_earns_the_return_asked_for():
    """prune_min_return: a prune goes ahead only if some component's evaluation episodes return
    on average at least the bar, whatever their lengths; with both rules set both must pass and
    the record gives every reason."""
    def evaluated(best_of_component_0, short=False, **rules):
        core = gmm_core(eval_max_batches=3, **rules)
        request = core.start_evaluation(["w"])
        n = len(request["designs"])
        returns = -100.0 - np.arange(n, dtype=np.float64)  # components 1-7: at most -104 on average
        returns[:4] = best_of_component_0 + np.array([-3.0, -1.0, 1.0, 3.0])  # component 0: mean as given
        core.add_eval_result({"request": request["request"], "worker": "w", "items": np.arange(n, dtype=np.int32),
                              "returns": returns, "lengths": np.full(n, 64 if short else 256, np.int32)})
        return core

    ready = evaluated(-50.0, prune_min_return=-50.0)  # exactly the bar
    assert ready.unready_reasons() == [] and len(ready.finish_prune_evaluation()) == 4
    assert not ready.prune_postponed and ready.postponed_prunes == []
    waiting = evaluated(-50.5, prune_min_return=-50.0)
    assert waiting.unready_reasons() == ["the best component returned -50.5 on average, -50.0 needed"]
    assert not waiting.more_evaluation_needed()  # no prune to resolve: one batch
    assert waiting.finish_prune_evaluation() == [] and waiting.prune_postponed and waiting.mixture.n_live == 8
    (record,) = waiting.postponed_prunes
    assert record["best_return"] == -50.5 and record["needed_return"] == -50.0
    assert record["reason"] == "the best component returned -50.5 on average, -50.0 needed"
    assert record["eval_returns"]["0"] == -50.5
    # long episodes that earn little wait; short ones that earn enough wait for the length rule
    both = evaluated(-80.0, short=True, prune_min_return=-50.0, prune_min_length=0.5)
    both.finish_prune_evaluation()
    assert both.postponed_prunes[0]["reason"] == ("evaluation episodes lasted at most 25% of the limit on average, "
                                                  "50% needed; the best component returned -80.0 on average, "
                                                  "-50.0 needed")
    short = evaluated(0.0, short=True, prune_min_return=-50.0, prune_min_length=0.5)
    assert short.unready_reasons() == ["evaluation episodes lasted at most 25% of the limit on average, 50% needed"]
    # off by default: the paper's schedule prunes whatever the returns
    paper = evaluated(-1e6)
    assert paper.config.evaluation.prune_min_return is None and len(paper.finish_prune_evaluation()) == 4


def test_prune_min_return_is_checked_and_written_only_when_set(tmp_path):
    from coaegis.common.config import ConfigError, to_toml

    for bad in (float("nan"), float("inf")):
        with pytest.raises(ConfigError, match="prune_min_return: must be a finite number"):
            build_config("glider", overrides={"evaluation.prune_min_return": bad})
    with pytest.raises(ConfigError, match="prune_min_return"):
        build_config("glider", overrides={"evaluation.prune_min_return": "high"})
    off, on = build_config("glider"), build_config("glider", overrides={"evaluation.prune_min_return": 0})
    assert "prune_min_return" not in to_toml(off) and "prune_min_return = 0.0" in to_toml(on)
    for config in (off, on):
        path = tmp_path / "config.toml"
        path.write_text(to_toml(config))
        assert build_config("glider", file=path) == config


@pytest.mark.integration
def test_an_episode_budget_gives_fewer_components_more_batches():
    """eval_max_episodes: while a prune stays unresolved it flies as many batches as the budget
    pays for at its number of live components, never fewer than eval_max_batches."""
    def never_resolved(designs, seeds):
        # the k-th live component (items 4k..4k+3) returns -100 - 0.01 k +- 50, the sign
        # alternating by episode and by k: components of unlike parity differ by +-100 per
        # episode around a mean of 0.01 (never separated, never equivalent), so every prune
        # (component 0 best, the highest k pruned) keeps an unresolved pair
        k, j = np.divmod(np.arange(len(designs)), 4)
        return -100.0 - 0.01 * k + 50.0 * (-1.0) ** (j + k)

    def batches_per_prune(core):
        flown = []
        while core.mixture.n_live > 1:
            live = core.mixture.n_live
            event = evaluate_until_decided(core, never_resolved)
            assert event["unresolved"] and all(len(c["returns"]) == event["batches"] * 4 for c in event["components"])
            flown.append((live, event["batches"]))
        return flown

    # 64 episodes a prune: 8 x 4 x 2, 4 x 4 x 4, 2 x 4 x 8 (n_eval 4)
    assert batches_per_prune(gmm_core(eval_max_batches=2, eval_max_episodes=64)) == [(8, 2), (4, 4), (2, 8)]
    assert batches_per_prune(gmm_core(eval_max_batches=2)) == [(8, 2), (4, 2), (2, 2)]  # off: the cap alone
    # a budget below the batch cap does not lower it
    assert batches_per_prune(gmm_core(eval_max_batches=3, eval_max_episodes=40)) == [(8, 3), (4, 3), (2, 5)]
    with pytest.raises(Exception, match="eval_max_episodes: must be >= 0"):
        build_config("smd", overrides={"evaluation.eval_max_episodes": -1})


def by_design(groups):
    """Every design flown earns its synthetic return (closer to TARGET: more)."""
    return np.concatenate([[synthetic_return(d) for d in designs] for _, _, designs in groups])


def final_evaluation(core, returns_of):
    """The end-of-run evaluation driven as the optimiser service drives it; returns_of(groups)
    gives every item's return from the request's (what, component, designs) groups."""
    request = core.start_evaluation(["w"], final=True)
    returns = returns_of(core.evaluation["groups"])
    core.add_eval_result({"request": request["request"], "worker": "w",
                          "items": np.arange(len(returns), dtype=np.int32), "returns": returns,
                          "lengths": np.full(len(returns), 256, np.int32)})
    return request, messages.decode("final_report", messages.encode("final_report", core.finish_final_evaluation()))


def test_final_candidates_choose_among_designs_drawn_from_each_survivor():
    """final_candidates: the final choice also scores that many designs drawn from each live
    component, each on the n_eval episodes its mean meets, and the best of all is the run's."""
    _, plain = final_evaluation(gmm_core(), by_design)
    assert "candidates" not in plain  # off: the means alone, as before
    core = gmm_core(final_candidates=6, init_std_fraction=0.3)
    request, report = final_evaluation(core, by_design)
    assert request["n_items"] == 8 * (4 + 4 + 6 * 4)  # samples, the mean and 6 candidates, 4 episodes each
    drawn = report["candidates"]
    assert len(drawn) == 6 * 8 and {c["component"] for c in drawn} == set(core.mixture.live_ids)
    space = core.space
    assert all(space.contains(space.from_mapping(c["design"])) for c in drawn)
    means = [c["mean_eval_return"] for c in report["components"]]
    best = max([*means, *(c["eval_return"] for c in drawn)])
    assert best > max(means)  # 48 draws of std 0.3 span: one lands nearer the target than every mean
    assert report["best_eval_return"] == best
    assert synthetic_return(space.from_mapping(report["best_design"])) == pytest.approx(best)
    # common random numbers: every group, candidates included, meets the same 4 episode seeds
    per_group = request["seeds"].reshape(-1, 4)
    assert (per_group == per_group[0]).all() and len(set(per_group[0].tolist())) == 4
    # each candidate (and each mean) is one design flown 4 times: items 4..31 of each component's 32
    blocks = request["designs"].reshape(8, 8, 4, 2)[:, 1:]
    assert (blocks == blocks[:, :, :1]).all()

    # a candidate that flies worse than its mean is not chosen: the best mean stands
    def candidates_crash(groups):
        return np.concatenate([np.full(len(d), -1e6) if what == "candidate" else [synthetic_return(x) for x in d]
                               for what, _, d in groups])

    _, report = final_evaluation(gmm_core(final_candidates=6, init_std_fraction=0.3), candidates_crash)
    assert report["best_eval_return"] == max(c["mean_eval_return"] for c in report["components"])
    with pytest.raises(Exception, match="final_candidates: must be >= 0"):
        build_config("smd", overrides={"evaluation.final_candidates": -1})


def test_final_episodes_fly_every_candidate_of_the_final_choice_longer_on_shared_seeds():
    """final_episodes: each candidate of the final choice (gmm's means and draws, uniform's LHS
    designs, fixed's design) is flown on that many episodes, the j-th on the same seed for all,
    and the choice goes to the best mean return over them; the prune evaluation keeps n_eval."""
    core = gmm_core(final_candidates=3, final_episodes=10)
    request, report = final_evaluation(core, by_design)
    assert request["n_items"] == 8 * (4 + 10 + 3 * 10)
    per_component = np.split(request["seeds"], 8)
    for seeds in per_component:
        samples, rest = seeds[:4], seeds[4:].reshape(4, 10)
        assert (rest == rest[0]).all() and (samples == rest[0, :4]).all()
    assert len(report["candidates"]) == 3 * 8
    for mode, overrides, n in (("uniform", {}, 8 * 10), ("fixed", {"design": "k=0.5,c=0"}, 10)):
        config = build_config("smd", overrides={"mode": mode, "evaluation.n_eval": 4, "evaluation.final_episodes": 10,
                                                **overrides})
        other = OptimiserCore(config, get_case("smd"))
        other.new_allocation(0)
        request, _ = final_evaluation(other, by_design)
        assert request["n_items"] == n and len(set(request["seeds"].tolist())) == 10
    with pytest.raises(Exception, match="final_episodes: must be >= 0"):
        build_config("smd", overrides={"evaluation.final_episodes": -2})


def test_final_pruned_judges_every_pruned_component_again_by_the_final_policy():
    """final_pruned: the final choice also flies each pruned component's mean, where its prune
    left it, on the final_episodes seeds the live means meet; a prune that dropped the design
    the final policy flies best is undone in the run's best design, and a pruned mean that flies
    worse is not chosen."""
    def pruned_wrongly(**overrides):
        core = gmm_core(final_episodes=3, **overrides)
        means = {k["id"]: core.space.clip(np.array(k["mean"])) for k in core.mixture.components()}
        nearest = min(means, key=lambda c: -synthetic_return(means[c]))
        # a prune of half the components that drops the one nearest TARGET (it scored worst)
        scores = {c: (-1e9 if c == nearest else synthetic_return(m)) for c, m in means.items()}
        dropped = core.mixture.prune(scores, 0.5, step=100)
        assert nearest in dropped and len(dropped) == len(means) // 2
        return core, means, nearest, dropped

    core, means, nearest, dropped = pruned_wrongly()
    request, plain = final_evaluation(core, by_design)
    assert "pruned_candidates" not in plain and request["n_items"] == 4 * (4 + 3)  # off: the live means alone
    assert plain["best_design"] != dict(zip(core.space.names, means[nearest].tolist()))

    core, means, nearest, dropped = pruned_wrongly(final_pruned=True)
    request, report = final_evaluation(core, by_design)
    assert request["n_items"] == 4 * (4 + 3) + len(dropped) * 3
    pruned = report["pruned_candidates"]
    assert sorted(c["component"] for c in pruned) == sorted(dropped)
    for c in pruned:  # each pruned mean, flown as it stood at its prune
        np.testing.assert_allclose(core.space.from_mapping(c["design"]), means[c["component"]])
        assert c["eval_return"] == pytest.approx(synthetic_return(means[c["component"]]))
    assert report["best_design"] == dict(zip(core.space.names, means[nearest].tolist()))
    assert report["best_eval_return"] == pytest.approx(synthetic_return(means[nearest]))
    # common random numbers: the pruned means meet the 3 seeds every live mean meets
    final_seeds = request["seeds"][4:7]
    for g in np.split(request["seeds"][4 * 7:], len(dropped)):
        np.testing.assert_array_equal(g, final_seeds)

    # a pruned mean that flies worse than the live ones is listed but not chosen
    def pruned_crash(groups):
        return np.concatenate([np.full(len(d), -1e6) if what == "pruned" else [synthetic_return(x) for x in d]
                               for what, _, d in groups])

    core, *_ = pruned_wrongly(final_pruned=True)
    _, report = final_evaluation(core, pruned_crash)
    assert len(report["pruned_candidates"]) == len(dropped)
    assert report["best_eval_return"] == max(c["mean_eval_return"] for c in report["components"])
    with pytest.raises(ConfigError, match="final_pruned.*final_phase=choose"):
        build_config("smd", overrides={"evaluation.final_pruned": True, "evaluation.final_phase": "choose",
                                       "evaluation.final_candidates": 2})


@pytest.mark.parametrize("mode", ["uniform", "gmm"])
def test_an_optimiser_restored_from_a_checkpoint_draws_what_it_would_have_drawn(mode):
    """The Latin hypercubes draw from children spawned off the generator's seed sequence, a count
    the generator's state leaves out: a restored uniform optimiser once drew its first epochs'
    designs again. Restored from its checkpoint (and from one written before the count was
    saved), it draws the same next allocation and final candidates as the optimiser that ran on."""
    config = build_config("smd", overrides={"algorithm.n_env": 4, "algorithm.n_step": 16, "algorithm.total_steps": 128,
                                            "algorithm.n_design": 4,
                                            "mode": mode})
    ran_on = OptimiserCore(config, get_case("smd"))
    for version in range(3):
        ran_on.new_allocation(version)
    checkpoint = ran_on.state_dict()
    legacy = {k: v for k, v in checkpoint.items() if k != "np_rng_spawned"}
    expected_next = ran_on.new_allocation(3)["designs"]
    expected_final = ran_on.start_evaluation(["w"], final=True)["designs"]
    for state in (checkpoint, legacy):
        restored = OptimiserCore(config, get_case("smd"))
        restored.load_state_dict(state)
        np.testing.assert_array_equal(restored.new_allocation(3)["designs"], expected_next)
        np.testing.assert_array_equal(restored.start_evaluation(["w"], final=True)["designs"], expected_final)
    first = OptimiserCore(config, get_case("smd")).new_allocation(0)["designs"]
    assert mode == "gmm" or not np.array_equal(expected_next, first)  # uniform: a new hypercube each epoch
