"""The learner's one resend timer: `ResendTimer` on a fake clock, and the learner's waits putting
their messages again every RESEND_S — the weights for a joiner while no worker is live, weights
and round while a round waits for a worker that may have missed them. Real Zenoh sessions on
loopback; the learner's waits run in a thread and end by its stop flag."""

from __future__ import annotations

import threading
import time

import pytest

from coaegis.common import messages
from coaegis.services.learner import service as learner_service
from coaegis.services.learner.service import ResendTimer
from coaegis.services.runtime import ServiceError

from test_one_learner import WAIT_S, _allocation, buses, small_config  # noqa: F401

PERIOD_S = 0.3  # short, so that a test sees a few repeats
WATCH_S = 1.5


class FakeClock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def test_the_timer_is_due_one_period_after_each_reset():
    clock = FakeClock()
    timer = ResendTimer(2.0, clock=clock)
    assert not timer.due()
    clock.now += 1.999
    assert not timer.due()
    clock.now += 0.001
    assert timer.due()
    clock.now += 5.0
    assert timer.due()  # stays due until the message goes out
    timer.reset()
    assert not timer.due()
    clock.now += 2.0
    assert timer.due()


def test_a_timer_made_due_now_is_due_at_once_and_then_every_period():
    clock = FakeClock()
    timer = ResendTimer(2.0, due_now=True, clock=clock)
    assert timer.due()
    timer.reset()
    clock.now += 1.0
    assert not timer.due()
    clock.now += 1.0
    assert timer.due()


def watch(service, wait, peer) -> list[tuple[float, str, dict]]:
    """Run the service's `wait` in a thread for WATCH_S and return what the peer received:
    (seconds after the wait started, kind, message)."""
    def run() -> None:
        try:
            wait()
        except ServiceError:  # the stop flag, set below
            pass

    seen = []
    start = time.monotonic()  # anything that arrived before it (the warm-up's weights) is left out
    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    while time.monotonic() - start < WATCH_S:
        event = peer.next_event(timeout=0.05)
        if event is not None and event.received >= start and (msg := peer.decode(event)) is not None:
            seen.append((event.received - start, event.kind, msg))
    service.stop.set = True
    thread.join(WAIT_S)
    assert not thread.is_alive()
    while (event := peer.next_event(timeout=0.3)) is not None:  # what was put before the stop
        if event.received >= start and (msg := peer.decode(event)) is not None:
            seen.append((event.received - start, event.kind, msg))
    return seen


def learner_and_peer(buses, tmp_path, monkeypatch):  # noqa: F811
    """A learner service with its weights encoded, and a peer session that hears its weights and
    rounds (its subscriptions known to the learner's session)."""
    hub, connect = buses
    monkeypatch.setattr(learner_service, "RESEND_S", PERIOD_S)
    service = learner_service.LearnerService(small_config(), hub, tmp_path / "run", 1, 10.0, False)
    service.weights_payload = messages.encode("weights", service.core.weights_message())
    peer = connect()
    peer.subscribe(peer.keys.weights, "weights")
    peer.subscribe(peer.keys.round, "round")
    deadline = time.monotonic() + WAIT_S
    while peer.next_event(timeout=0.1) is None:
        assert time.monotonic() < deadline, "the peer never heard the learner"
        hub.put_bytes(hub.keys.weights, service.weights_payload)
    while peer.next_event(timeout=0.3) is not None:
        pass
    return service, peer


@pytest.mark.integration
def test_while_no_worker_is_live_the_weights_go_out_at_once_and_every_period(buses, tmp_path, monkeypatch):  # noqa: F811
    service, peer = learner_and_peer(buses, tmp_path, monkeypatch)
    seen = watch(service, service.wait_for_worker, peer)
    times = [t for t, kind, _ in seen if kind == "weights"]
    assert {kind for _, kind, _ in seen} == {"weights"}
    # at once, then every PERIOD_S until the stop (which the wait sees a little after WATCH_S)
    assert 3 <= len(times) <= WATCH_S / PERIOD_S + 2, times
    assert times[0] < PERIOD_S, times


@pytest.mark.integration
def test_a_waiting_round_and_its_weights_go_out_again_every_period(buses, tmp_path, monkeypatch):  # noqa: F811
    service, peer = learner_and_peer(buses, tmp_path, monkeypatch)
    service.workers = {"w1", "w2"}
    plan = service.core.plan_round(["w1", "w2"], _allocation(service.config))
    seen = watch(service, service.wait_for_round, peer)
    rounds = [(t, msg) for t, kind, msg in seen if kind == "round"]
    weights = [t for t, kind, _ in seen if kind == "weights"]
    assert len(rounds) >= 2, seen
    assert rounds[0][0] >= PERIOD_S, rounds  # the round itself has just gone out: the first repeat waits a period
    assert len(weights) == len(rounds)  # each repeat puts the weights too, for a worker that missed them
    assert min(weights) >= PERIOD_S, weights
    assert all(msg["version"] == plan["version"] and msg["waiting_for"] == ["w1", "w2"] for _, msg in rounds)
