"""A round put again while it waits costs no fragment twice: the learner's repeat names only the
workers it still waits for, and a worker ignores a repeat that reached it before its answer
went out. A repeat after the answer is answered again (the fragment may have been lost).
Real Zenoh sessions on loopback; the test plays the learner with a LearnerCore."""

from __future__ import annotations

import time

import numpy as np

from coaegis.common.cases import get_case
from coaegis.services.learner.core import LearnerCore
from coaegis.services.rollout_worker.service import WorkerService

from test_one_learner import WAIT_S, _allocation, buses, pump, put_until, small_config, weights  # noqa: F401


def test_repeats_before_the_answer_are_ignored_and_after_it_answered(buses):  # noqa: F811
    hub, connect = buses
    config = small_config()
    core = LearnerCore(config, get_case("smd"))
    worker = WorkerService(config, hub, "w1")
    learner = connect()
    learner.subscribe(learner.keys.fragment("*"), "fragment")
    learner.declare_token(learner.keys.live_learner(core.incarnation))
    pump(worker, lambda: core.incarnation in worker.live_learners)
    put_until(worker, learner, "weights", weights(core), lambda: worker.core.policy_version == 0, "adopted the weights")
    fragments = []

    def deliver(*rounds: dict) -> None:
        """Put the round messages, wait until all are in the worker's inbox, then let it handle them in order."""
        for msg in rounds:
            learner.put(learner.keys.round, "round", msg)
        deadline = time.monotonic() + WAIT_S
        while worker.bus.inbox.qsize() < len(rounds):
            assert time.monotonic() < deadline, f"{worker.bus.inbox.qsize()} of {len(rounds)} round messages arrived"
            time.sleep(0.01)
        pump(worker, lambda: worker.bus.inbox.qsize() == 0)

    def collect(n: int) -> None:
        deadline = time.monotonic() + WAIT_S
        while len(fragments) < n:
            assert time.monotonic() < deadline, f"{len(fragments)} fragment(s) came, {n} expected"
            event = learner.next_event(timeout=0.1)
            if event is not None:
                msg = learner.decode(event)
                if msg is not None:
                    fragments.append(msg)

    def settle() -> None:
        """Let anything still in flight arrive, then check it is nothing."""
        deadline = time.monotonic() + 1.0
        while time.monotonic() < deadline:
            event = learner.next_event(timeout=0.1)
            assert event is None or learner.decode(event) is None, "an unexpected fragment"

    plan = core.plan_round(["w1", "w2"], _allocation(config))
    assert plan["waiting_for"] == ["w1", "w2"]
    # the round and a repeat, both in the worker's inbox before it starts on the first: the
    # repeat was put before the learner could have the answer
    deliver(plan, core.round_message())
    collect(1)
    settle()
    assert fragments[0]["worker"] == "w1" and fragments[0]["version"] == 0
    # a repeat after the answer, still waiting for w1 (as if its fragment were lost): sent again
    deliver(core.round_message())
    collect(2)
    assert fragments[1]["slots"].tolist() == fragments[0]["slots"].tolist()
    # once the learner has w1's slots its repeat waits for w2 only, and w1 sends nothing ...
    core.add_fragment(fragments[0])
    assert core.round_message()["waiting_for"] == ["w2"]
    # ... shown by a repeat put after it that does ask w1 for its slots (handled in order): one fragment, not two
    assert not set(core.round_message()["missing"].tolist()) & set(fragments[0]["slots"].tolist())
    deliver(core.round_message(), {**core.round_message(), "waiting_for": ["w1", "w2"],
                                   "missing": np.arange(config.n_env, dtype=np.int32)})
    collect(3)
    settle()
    assert len(fragments) == 3


def test_an_evaluation_request_put_again_before_the_answer_costs_no_result_twice(buses):  # noqa: F811
    """The optimiser re-puts an evaluation request every 5 s while results are owed. A repeat that
    reached the worker before its results went out is ignored; one after them is answered from
    the cache (the results may have been lost)."""
    from coaegis.services.design_optimiser.core import OptimiserCore

    hub, connect = buses
    config = small_config()
    core = LearnerCore(config, get_case("smd"))
    optimiser = OptimiserCore(config, get_case("smd"))
    optimiser.incarnation = core.incarnation
    optimiser.new_allocation(0)
    worker = WorkerService(config, hub, "w1")
    peer = connect()
    peer.subscribe(peer.keys.eval_result("*"), "eval_result")
    peer.declare_token(peer.keys.live_learner(core.incarnation))
    pump(worker, lambda: core.incarnation in worker.live_learners)
    put_until(worker, peer, "weights", weights(core), lambda: worker.core.policy_version == 0, "adopted the weights")
    request = optimiser.start_evaluation(["w1"])
    results = []

    def deliver(n: int) -> None:
        for _ in range(n):
            peer.put(peer.keys.eval_request, "eval_request", request)
        deadline = time.monotonic() + WAIT_S
        while worker.bus.inbox.qsize() < n:
            assert time.monotonic() < deadline, f"{worker.bus.inbox.qsize()} of {n} requests arrived"
            time.sleep(0.01)
        pump(worker, lambda: worker.bus.inbox.qsize() == 0)

    def collect(n: int) -> None:
        deadline = time.monotonic() + WAIT_S
        while len(results) < n:
            assert time.monotonic() < deadline, f"{len(results)} result(s) came, {n} expected"
            event = peer.next_event(timeout=0.1)
            if event is not None and (msg := peer.decode(event)) is not None:
                results.append(msg)
        end = time.monotonic() + 1.0  # and nothing more
        while time.monotonic() < end:
            event = peer.next_event(timeout=0.1)
            assert event is None or peer.decode(event) is None, "an unexpected result"

    deliver(2)  # the request and its repeat, both in before the worker starts on the first
    collect(1)
    assert results[0]["request"] == request["request"] and results[0]["worker"] == "w1"
    deliver(1)  # a repeat after the answer: answered again, with the same returns
    collect(2)
    np.testing.assert_array_equal(results[1]["returns"], results[0]["returns"])
