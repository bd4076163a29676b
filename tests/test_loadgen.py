"""The synthetic workers of `coaegis loadgen`: their fragments pass the learner's checks, their
episodes carry the synthetic return, and a real run of learner + optimiser + loadgen over a
router completes with no rejected message."""

import json
import subprocess
import sys

import numpy as np
import pytest

from coaegis.common import messages
from coaegis.common.cases import get_case
from coaegis.common.config import build_config, to_toml
from coaegis.services.learner.core import FragmentRejected, LearnerCore
from coaegis.services.loadgen.core import PEAK, SyntheticWorker, synthetic_return

from _cluster import Procs, free_port, port_open, wait_for


def wire(kind: str, fields: dict) -> dict:
    """What the other side decodes: every message goes through encode/decode as on the bus."""
    return messages.decode(kind, messages.encode(kind, fields))


def allocation(config, case, epoch: int, version: int, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    space = case.design_space
    designs = space.lower + (space.upper - space.lower) * rng.random((config.algorithm.n_env, space.dim))
    return {"epoch": epoch, "valid_from_version": version, "n_env": config.algorithm.n_env, "designs": designs,
            "components": np.zeros(config.algorithm.n_env, np.int32)}


@pytest.fixture
def setting():
    config = build_config("smd", overrides={"algorithm.n_env": 8, "algorithm.n_step": 64, "algorithm.total_steps": 8 * 64 * 8})
    return config, get_case("smd")


@pytest.mark.integration
def test_fragments_are_accepted_and_episodes_carry_the_synthetic_return(setting):
    config, case = setting
    learner = LearnerCore(config, case)
    workers = [SyntheticWorker(f"synth-{i:04d}", config, case, seed=i) for i in range(3)]
    alloc = allocation(config, case, epoch=0, version=0)
    for version in range(4):  # 4 x 64 steps = one 256-step smd episode per slot
        plan = wire("round", learner.plan_round([w.worker_id for w in workers], alloc))
        for w in workers:
            for frag in w.handle_round(plan):
                learner.add_fragment(wire("fragment", frag))
        assert learner.round_complete
        stats = learner.update()
        assert stats["fragments"] == 3
    episodes = learner.episodes_message()
    assert sorted(episodes["episode_slots"].tolist()) == list(range(8))
    assert (episodes["episode_indices"] == 0).all() and (episodes["episode_lengths"] == case.episode_steps).all()
    # of the normalised designs as the fragments carry them (float32)
    sent = case.design_space.normalise(alloc["designs"][episodes["episode_slots"]]).astype(np.float32)
    expected = synthetic_return(sent)
    np.testing.assert_allclose(episodes["episode_returns"], expected, rtol=1e-12)


def test_a_repeated_round_resends_and_a_revised_one_sends_only_the_new_slots(setting):
    config, case = setting
    learner = LearnerCore(config, case)
    a, b = (SyntheticWorker(f"synth-{i:04d}", config, case, seed=i) for i in range(2))
    plan = wire("round", learner.plan_round([a.worker_id, b.worker_id], allocation(config, case, 0, 0)))
    first = a.handle_round(plan)
    learner.add_fragment(wire("fragment", first[0]))
    assert a.handle_round(plan) == first  # re-sent round: the cached fragment again
    with pytest.raises(FragmentRejected, match="duplicate"):
        learner.add_fragment(wire("fragment", first[0]))
    revised = wire("round", learner.reassign([a.worker_id]))  # b was lost before answering
    pieces = a.handle_round(revised)  # not the first piece again: the round names only b's slots missing
    assert len(pieces) == 1
    assert sorted(pieces[0]["slots"].tolist()) == sorted(set(range(8)) - set(first[0]["slots"].tolist()))
    learner.add_fragment(wire("fragment", pieces[0]))
    assert learner.round_complete


def test_evaluation_answers_only_the_assigned_items_with_the_synthetic_return(setting):
    config, case = setting
    w = SyntheticWorker("synth-0000", config, case, seed=0)
    space = case.design_space
    designs = np.stack([space.denormalise(np.full(space.dim, PEAK)), space.lower, space.upper])
    request = wire("eval_request", {"request": 7, "version": 0, "incarnation": "x", "n_items": 3, "designs": designs,
                                    "seeds": np.arange(3, dtype=np.uint64),
                                    "assignment": {"synth-0000": np.array([0, 2], np.int32),
                                                   "other": np.array([1], np.int32)}})
    result = wire("eval_result", w.handle_eval(request))
    assert result["items"].tolist() == [0, 2]
    assert result["returns"][0] == pytest.approx(100.0)  # the peak
    assert result["returns"][1] < result["returns"][0]
    assert SyntheticWorker("absent", config, case, seed=1).handle_eval(request) is None


@pytest.mark.integration
def test_loadgen_rejects_a_bad_count_and_prefix():
    for args, field in ((["--count", "0"], "--count"), (["--count", "2", "--worker-prefix", "a/b"], "--worker-prefix")):
        proc = subprocess.run([sys.executable, "-m", "coaegis.services.loadgen", "--run", "x", *args],
                              capture_output=True, text=True, timeout=60)
        assert proc.returncode == 2 and field in proc.stderr


@pytest.mark.integration
@pytest.mark.timeout(420)  # its waits: the learner 240 s, the load generator 30 s, its stats 10 s
def test_learner_and_optimiser_run_against_many_synthetic_workers(tmp_path):
    """Eight synthetic workers, each with its own session through a router: the run ends on
    exactly total_steps, every round is split over all eight, nothing is rejected, and the
    optimiser reports as best the final component mean that scores highest, with its return."""
    count = 8
    config = build_config("smd", overrides={"algorithm.n_env": 32, "algorithm.n_step": 64, "episode_steps": 64,
                                            "algorithm.n_inner": 1, "algorithm.n_freeze": 1, "algorithm.n_prune": 2,
                                            "algorithm.n_design": 4, "evaluation.n_eval": 4,
                                            "algorithm.total_steps": 32 * 64 * 12,
                                            "ppo.update_epochs": 1})
    (tmp_path / "config.toml").write_text(to_toml(config))
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    common = ["--run", "scale", "--config", str(tmp_path / "config.toml"), "--connect", endpoint,
              "--zenoh-mode", "client"]
    procs = Procs(tmp_path / "logs")
    py = [sys.executable, "-m"]
    try:
        procs.start("router", py + ["coaegis.services.cli", "router", "--listen", endpoint])
        procs.start("optimiser", py + ["coaegis.services.design_optimiser", *common, "--run-dir", str(tmp_path / "run")])
        procs.start("learner", py + ["coaegis.services.learner", *common, "--run-dir", str(tmp_path / "run"),
                                     "--min-workers", str(count)])
        procs.start("loadgen", py + ["coaegis.services.loadgen", *common, "--count", str(count),
                                     "--stats", str(tmp_path / "loadgen.json")])
        assert procs.wait("learner", timeout=240) == 0, procs.logs()
        assert procs.wait("loadgen", timeout=30) == 0, procs.logs()
        wait_for(lambda: (tmp_path / "loadgen.json").exists(), 10, "the load generator's stats")
    finally:
        procs.stop_all()
    summary = json.loads((tmp_path / "run" / "summary.json").read_text())
    assert summary["total_steps"] == config.algorithm.total_steps and summary["workers"] == count
    assert summary["rejected_messages"] == {}
    rows = (tmp_path / "run" / "metrics.csv").read_text().splitlines()
    header = rows[0].split(",")
    fragments = [float(r.split(",")[header.index("fragments")]) for r in rows[1:]]
    assert fragments == [count] * 12
    assert {"alloc_s", "collect_s"} <= set(header)
    stats = json.loads((tmp_path / "loadgen.json").read_text())
    assert stats["sessions"] == count and stats["rejected"] == 0 and stats["fragments_sent"] >= 12 * count
    assert stats["eval_results_sent"] > 0  # the optimiser evaluated on the synthetic workers
    last = json.loads((tmp_path / "run" / "distribution.jsonl").read_text().splitlines()[-1])
    assert last["n_updates"] >= 9  # every outer iteration past the warm start had episodes to learn from
    space = get_case("smd").design_space
    best = np.array([summary["best_design"][n] for n in space.names])
    # Twelve rounds are too few for the outer loop to converge (the best design ends near the
    # 80th percentile of the box), so what is checked is what the optimiser must get right in any
    # run: the synthetic return is noise-free, so the reported best design is the final mean
    # whose evaluation scored highest, and its reported return is that design's own return.
    finals = [space.clip(np.array([c["mean"][n] for n in space.names])) for c in summary["final_components"]]
    scores = [float(synthetic_return(space.normalise(m))) for m in finals]
    assert summary["best_eval_return"] == pytest.approx(float(synthetic_return(space.normalise(best))), rel=1e-9)
    assert summary["best_eval_return"] == pytest.approx(max(scores), rel=1e-9)


@pytest.mark.integration
@pytest.mark.timeout(240)  # its waits: the load generator's exit 90 s, the probe token 20 s
def test_synthetic_workers_of_another_case_never_declare_a_token(tmp_path):
    """As real workers: a token only after the first weights show the run's case. Load generated
    for the pitch-plunge-flap case against an smd learner exits 3 having received weights, and
    no worker token ever appears (a probe token from this test shows the watch would see one)."""
    import zenoh

    from coaegis.services.bus import zenoh_config
    from coaegis.services.keys import Keys

    smd = build_config("smd", overrides={"algorithm.n_env": 8, "algorithm.n_step": 64, "algorithm.total_steps": 8 * 64 * 4})
    ppf = build_config("ppf", overrides={"algorithm.n_env": 8, "algorithm.n_step": 64, "algorithm.total_steps": 8 * 64 * 4})
    (tmp_path / "smd.toml").write_text(to_toml(smd))
    (tmp_path / "ppf.toml").write_text(to_toml(ppf))
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    common = ["--run", "other", "--connect", endpoint, "--zenoh-mode", "client"]
    keys = Keys("other")
    procs = Procs(tmp_path / "logs")
    py = [sys.executable, "-m"]
    tokens, session = [], None
    try:
        procs.start("router", py + ["coaegis.services.cli", "router", "--listen", endpoint])
        wait_for(lambda: port_open("127.0.0.1", port), 30, "the router")
        session = zenoh.open(zenoh_config([endpoint], mode="client"))
        watch = session.liveliness().declare_subscriber(
            keys.live_workers, lambda s: tokens.append((str(s.kind), str(s.key_expr))), history=True)
        probe = session.liveliness().declare_token(keys.live_worker("probe"))
        wait_for(lambda: any(k.endswith("/probe") for _, k in tokens), 20, "the probe token")
        procs.start("learner", py + ["coaegis.services.learner", *common, "--config", str(tmp_path / "smd.toml"),
                                     "--run-dir", str(tmp_path / "run")])
        procs.start("loadgen", py + ["coaegis.services.loadgen", *common, "--config", str(tmp_path / "ppf.toml"),
                                     "--count", "3", "--stats", str(tmp_path / "loadgen.json")])
        assert procs.wait("loadgen", timeout=90) == 3, procs.logs()
        stats = json.loads((tmp_path / "loadgen.json").read_text())
        assert stats["weights_received"] >= 1 and stats["fragments_sent"] == 0
        assert "case is not the run's" in (tmp_path / "logs" / "loadgen.log").read_text()
        assert [k for _, k in tokens if not k.endswith("/probe")] == []
        probe.undeclare()
        watch.undeclare()
    finally:
        if session is not None:
            session.close()
        procs.stop_all()

