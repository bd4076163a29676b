"""A round put again while it waits costs no fragment twice: the learner's repeat names only the
workers it still waits for, and a worker ignores a repeat that reached it before its answer
went out. A repeat after the answer is answered again (the fragment may have been lost).
Real Zenoh sessions on loopback; the test plays the learner with a LearnerCore."""

from __future__ import annotations

import time

import numpy as np
import pytest

from coaegis.common.cases import get_case
from coaegis.services.learner.core import LearnerCore
from coaegis.services.rollout_worker.service import WorkerService

from test_one_learner import WAIT_S, _allocation, buses, pump, put_until, small_config, weights  # noqa: F401

pytestmark = pytest.mark.integration


def deliver(sender, worker, key: str, kind: str, messages: list[dict]) -> None:
    """Put the messages, wait until all are in the worker's inbox, then let it handle them in order."""
    for msg in messages:
        sender.put(key, kind, msg)
    deadline = time.monotonic() + WAIT_S
    while worker.bus.inbox.qsize() < len(messages):
        assert time.monotonic() < deadline, f"{worker.bus.inbox.qsize()} of {len(messages)} messages arrived"
        time.sleep(0.01)
    pump(worker, lambda: worker.bus.inbox.qsize() == 0)


def collect(receiver, into: list, n: int) -> None:
    """Decode what arrives into `into` until it holds n messages."""
    deadline = time.monotonic() + WAIT_S
    while len(into) < n:
        assert time.monotonic() < deadline, f"{len(into)} message(s) came, {n} expected"
        event = receiver.next_event(timeout=0.1)
        if event is not None and (msg := receiver.decode(event)) is not None:
            into.append(msg)


def settle(receiver) -> None:
    """Let anything still in flight arrive, then check it is nothing."""
    deadline = time.monotonic() + 1.0
    while time.monotonic() < deadline:
        event = receiver.next_event(timeout=0.1)
        assert event is None or receiver.decode(event) is None, "an unexpected message"


def worker_with_weights(hub, connect, config, core: LearnerCore, key: str, kind: str):
    """A worker service that follows `core`'s learner and holds its weights, and a peer session
    that subscribes to what the worker answers on `key` and holds the learner's token."""
    worker = WorkerService(config, hub, "w1")
    peer = connect()
    peer.subscribe(key, kind)
    peer.declare_token(peer.keys.live_learner(core.incarnation))
    pump(worker, lambda: core.incarnation in worker.live_learners)
    put_until(worker, peer, "weights", weights(core), lambda: worker.core.policy_version == 0, "adopted the weights")
    return worker, peer


def test_repeats_before_the_answer_are_ignored_and_after_it_answered(buses):  # noqa: F811
    hub, connect = buses
    config = small_config()
    core = LearnerCore(config, get_case("smd"))
    worker, learner = worker_with_weights(hub, connect, config, core, hub.keys.fragment("*"), "fragment")
    fragments = []

    plan = core.plan_round(["w1", "w2"], _allocation(config))
    assert plan["waiting_for"] == ["w1", "w2"]
    # the round and a repeat, both in the worker's inbox before it starts on the first: the
    # repeat was put before the learner could have the answer
    deliver(learner, worker, learner.keys.round, "round", [plan, core.round_message()])
    collect(learner, fragments, 1)
    settle(learner)
    assert fragments[0]["worker"] == "w1" and fragments[0]["version"] == 0
    # a repeat after the answer, still waiting for w1 (as if its fragment were lost): sent again
    deliver(learner, worker, learner.keys.round, "round", [core.round_message()])
    collect(learner, fragments, 2)
    assert fragments[1]["slots"].tolist() == fragments[0]["slots"].tolist()
    # once the learner has w1's slots its repeat waits for w2 only, and w1 sends nothing ...
    core.add_fragment(fragments[0])
    assert core.round_message()["waiting_for"] == ["w2"]
    # ... shown by a repeat put after it that does ask w1 for its slots (handled in order): one fragment, not two
    assert not set(core.round_message()["missing"].tolist()) & set(fragments[0]["slots"].tolist())
    deliver(learner, worker, learner.keys.round, "round",
            [core.round_message(), {**core.round_message(), "waiting_for": ["w1", "w2"],
                                    "missing": np.arange(config.algorithm.n_env, dtype=np.int32)}])
    collect(learner, fragments, 3)
    settle(learner)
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
    worker, peer = worker_with_weights(hub, connect, config, core, hub.keys.eval_result("*"), "eval_result")
    request = optimiser.start_evaluation(["w1"])
    results = []

    # the request and its repeat, both in before the worker starts on the first
    deliver(peer, worker, peer.keys.eval_request, "eval_request", [request, request])
    collect(peer, results, 1)
    settle(peer)
    assert results[0]["request"] == request["request"] and results[0]["worker"] == "w1"
    deliver(peer, worker, peer.keys.eval_request, "eval_request", [request])  # after the answer: answered again
    collect(peer, results, 2)
    settle(peer)
    np.testing.assert_array_equal(results[1]["returns"], results[0]["returns"])
