"""A forged learner cannot steer a worker (the protocol level): a worker follows only the
learner incarnation whose liveliness token is up, holds what overtook its learner's token, counts
and refuses a message of any other incarnation or of a version behind the one it follows, and
with two learner tokens follows neither and gives up; a learner that sees another learner's token
for longer than a killed one's can linger fails with a clear error. Real Zenoh sessions on
loopback; the services' handlers driven directly."""

from __future__ import annotations

import socket
import time

import numpy as np
import pytest

from coaegis.common.cases import get_case
from coaegis.common.config import build_config
from coaegis.services import learner as learner_pkg  # noqa: F401
from coaegis.services.bus import Bus
from coaegis.services.learner import service as learner_service
from coaegis.services.learner.core import LearnerCore
from coaegis.services.rollout_worker.service import WorkerService
from coaegis.services.runtime import ServiceError

pytestmark = pytest.mark.integration

WAIT_S = 10.0


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def small_config():
    return build_config("smd", overrides={"algorithm.n_env": 4, "algorithm.n_step": 16, "algorithm.total_steps": 128,
                                          "algorithm.n_design": 2})


@pytest.fixture
def buses(request):
    run = f"one-{request.node.name}"[:60].replace("[", "-").replace("]", "")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    hub = Bus(run, listen=[endpoint])
    opened = [hub]

    def connect() -> Bus:
        b = Bus(run, connect=[endpoint])
        opened.append(b)
        return b
    try:
        yield hub, connect
    finally:
        for b in reversed(opened):
            b.close()


def pump(service, until, timeout: float = WAIT_S) -> None:
    deadline = time.monotonic() + timeout
    while not until():
        assert time.monotonic() < deadline, "the condition never came true"
        event = service.bus.next_event(timeout=0.1)
        if event is not None:
            service.handle(event)


def put_until(worker, learner: Bus, kind: str, msg: dict, until, what: str) -> None:
    """Put `msg` again and again (the worker's subscription may not have reached the learner's
    session yet) and let the worker handle what comes, until `until()`."""
    deadline = time.monotonic() + WAIT_S
    while not until():
        assert time.monotonic() < deadline, f"the worker never {what}"
        learner.put(getattr(learner.keys, kind), kind, msg)
        pump(worker, lambda: True, 0.2)
        event = worker.bus.next_event(timeout=0.2)
        if event is not None:
            worker.handle(event)


def weights(core: LearnerCore, incarnation: str | None = None, version: int | None = None) -> dict:
    msg = core.weights_message()
    if incarnation is not None:
        msg["incarnation"] = incarnation
    if version is not None:
        msg["version"] = version
    return msg


def test_a_worker_follows_only_the_live_learner(buses):
    hub, connect = buses
    config = small_config()
    core = LearnerCore(config, get_case("smd"))
    worker = WorkerService(config, hub, "w1")
    learner = connect()
    forger = connect()
    # weights that overtake their learner's token are held, and adopted once it is up
    put_until(worker, learner, "weights", weights(core), lambda: "weights" in worker.held, "received the weights")
    assert worker.core.policy_version == -1
    learner.declare_token(learner.keys.live_learner(core.incarnation))
    pump(worker, lambda: worker.core.policy_version == 0)
    assert worker.core.incarnation == core.incarnation and not worker.held
    # a well-formed copy under another incarnation, and a version behind the one followed: refused, counted
    forger.put(forger.keys.weights, "weights", weights(core, incarnation="f0rged00", version=7))
    pump(worker, lambda: worker.bus.rejected[("weights", "not_live_learner")] == 1)
    learner.put(learner.keys.weights, "weights", weights(core, version=1))
    pump(worker, lambda: worker.core.policy_version == 1)
    forger.put(forger.keys.weights, "weights", weights(core, version=0))
    pump(worker, lambda: worker.bus.rejected[("weights", "stale_version")] == 1)
    assert worker.core.incarnation == core.incarnation and worker.core.policy_version == 1
    # a forged round and evaluation request are refused the same way
    forged_round = core.plan_round(["w1"], _allocation(config))
    forger.put(forger.keys.round, "round", {**forged_round, "incarnation": "f0rged00"})
    pump(worker, lambda: worker.bus.rejected[("round", "not_live_learner")] == 1)
    assert worker.pending_round is None


def _allocation(config) -> dict:
    from coaegis.services.design_optimiser.core import OptimiserCore

    return OptimiserCore(config, get_case("smd")).new_allocation(0)


def test_with_two_learner_tokens_a_worker_follows_neither_and_gives_up(buses):
    hub, connect = buses
    config = small_config()
    a, b = LearnerCore(config, get_case("smd")), LearnerCore(config, get_case("smd"))
    worker = WorkerService(config, hub, "w1")
    worker.rival_wait_s = 1.0
    learner_a, learner_b = connect(), connect()
    learner_a.declare_token(learner_a.keys.live_learner(a.incarnation))
    learner_b.declare_token(learner_b.keys.live_learner(b.incarnation))
    pump(worker, lambda: len(worker.live_learners) == 2)
    put_until(worker, learner_a, "weights", weights(a), lambda: "weights" in worker.held, "received the weights")
    assert worker.core.policy_version == -1  # adopted neither
    started = time.monotonic()
    assert worker.run() == 1  # and stops, saying why (the log)
    assert time.monotonic() - started < WAIT_S


def test_a_learner_fails_when_another_learner_stays_live(buses, tmp_path, monkeypatch):
    hub, connect = buses
    config = small_config()
    monkeypatch.setattr(learner_service, "RIVAL_WAIT_S", 0.5)
    service = learner_service.LearnerService(config, hub, tmp_path / "run", 1, 10.0, False)
    rival = connect()
    other = LearnerCore(config, get_case("smd"))
    rival.declare_token(rival.keys.live_learner(other.incarnation))
    pump(service, lambda: other.incarnation in service.rivals)
    time.sleep(0.6)
    with pytest.raises(ServiceError, match=rf"another learner \(incarnation {other.incarnation}\) has been live"):
        while True:  # the learner's own loops ask next_event
            service.next_event(0.1)
    assert np.isfinite(service.rivals[other.incarnation])
