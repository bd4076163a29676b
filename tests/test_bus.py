"""Tests for services.bus on real Zenoh sessions: two peers on loopback, no mocks.

Every wait is bounded; every bus is closed by its fixture.
"""

from __future__ import annotations

import socket
import threading
import time

import msgpack
import numpy as np
import pytest

from coaegis.common import messages
from coaegis.services.bus import Bus

pytestmark = pytest.mark.integration

WAIT_S = 10.0


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def make_request(version: int = 2, step: int = 64) -> dict:
    return {"version": version, "step": step, "incarnation": "abcd", "epoch": 0,
            "episode_slots": np.array([0, 1], np.int32), "episode_indices": np.array([0, 0], np.int64),
            "episode_returns": np.array([-3.0, -4.5]), "episode_lengths": np.array([256, 256], np.int32)}


def make_fragment(worker: str = "w1", version: int = 3, T: int = 4, n: int = 2) -> dict:
    rng = np.random.default_rng(version)
    terminations = np.zeros((T, n), bool)
    terminations[2, 1] = True
    return {
        "worker": worker, "incarnation": "abcd", "version": version, "epoch": 1,
        "n_steps": T, "n_slots": n, "obs_dim": 3, "act_dim": 1, "design_dim": 2,
        "slots": np.arange(n, dtype=np.int32), "designs": rng.uniform(-1, 1, (n, 2)).astype(np.float32),
        "obs": rng.standard_normal((T, n, 3)).astype(np.float32),
        "actions": rng.standard_normal((T, n, 1)).astype(np.float32),
        "logprobs": rng.standard_normal((T, n)).astype(np.float32),
        "rewards": rng.standard_normal((T, n)), "terminations": terminations,
        "truncations": np.zeros((T, n), bool),
        "values": rng.standard_normal((T, n)).astype(np.float32),
        "bootstrap_values": np.zeros((T, n), np.float32),
        "last_values": rng.standard_normal(n).astype(np.float32),
        "episode_slots": np.array([1], np.int32), "episode_indices": np.array([0], np.int64),
        "episode_returns": np.array([-12.5]), "episode_lengths": np.array([3], np.int32),
        "sim_s": 0.004, "policy_s": 0.002, "timeline": {"mujoco": 0.003, "wait": 0.1},
    }


def tamper(payload: bytes, change) -> bytes:
    m = msgpack.unpackb(payload, raw=False, strict_map_key=False)
    change(m)
    return msgpack.packb(m, use_bin_type=True)


def with_nan_obs(m: dict) -> None:
    obs = np.frombuffer(m["obs"]["data"], "<f4").copy()
    obs[0] = np.nan
    m["obs"]["data"] = obs.tobytes()


def make_pair(run: str, inbox_size: int = 4096):
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    a = Bus(run, listen=[endpoint], inbox_size=inbox_size)
    try:
        b = Bus(run, connect=[endpoint])
    except BaseException:
        a.close()
        raise
    return a, b


@pytest.fixture
def pair(request):
    run = f"test-{request.node.name.replace('[', '-').replace(']', '')}"[:64]
    a, b = make_pair(run)
    try:
        yield a, b
    finally:
        b.close()
        a.close()


def wait_routed(receiver: Bus, sender: Bus, drain: bool = True) -> None:
    """Publish valid probe fragments on worker 'probe' until the receiver sees one: the
    subscription has then reached the sender and later puts are delivered. Probes in flight are
    drained (when `drain`), so the inbox starts empty."""
    key = sender.keys.fragment("probe")
    deadline = time.monotonic() + WAIT_S
    while time.monotonic() < deadline:
        sender.put(key, "fragment", make_fragment("probe"))
        ev = receiver.next_event(0.2)
        if ev is not None:
            assert ev.key == key
            break
    else:
        pytest.fail("the subscription never reached the publisher")
    if drain:
        settle = time.monotonic() + 0.5
        while time.monotonic() < settle:
            receiver.next_event(0.05)
    assert not receiver.rejected


def pump(bus: Bus, want: int, skip_key: str | None = None, timeout: float = WAIT_S) -> list:
    """Collect `want` events (ignoring probes on skip_key) within a bounded time."""
    events, deadline = [], time.monotonic() + timeout
    while len(events) < want and time.monotonic() < deadline:
        ev = bus.next_event(0.1)
        if ev is not None and ev.key != skip_key:
            events.append(ev)
    return events


# --- subscriptions, decoding, rejection counters ------------------------------------------

def test_bad_messages_are_counted_and_the_good_one_decodes(pair):
    rx, tx = pair
    rx.subscribe(rx.keys.fragments, "fragment")
    wait_routed(rx, tx, drain=False)
    key = tx.keys.fragment("w1")
    good = messages.encode("fragment", make_fragment())
    sent = [
        (b"\xc1\xc1 not msgpack at all", "not_msgpack"),
        (msgpack.packb([1, 2, 3]), "bad_type"),
        (tamper(good, lambda m: m.update(schema="episode")), "wrong_schema"),
        (tamper(good, lambda m: m.update(v=99)), "wrong_version"),
        (tamper(good, with_nan_obs), "non_finite"),
        (tamper(good, lambda m: m["rewards"].update(dtype="float32")), "bad_dtype"),
        (good, None),
        (tamper(good, lambda m: m.update(schema="episode")), "wrong_schema"),
    ]
    for payload, _ in sent:
        tx.put_bytes(key, payload)

    events = pump(rx, len(sent), skip_key=tx.keys.fragment("probe"))
    assert len(events) == len(sent), f"{len(events)} of {len(sent)} messages arrived"
    decoded = []
    for ev, (payload, reason) in zip(events, sent):  # one publisher, one link: order is kept
        assert (ev.type, ev.kind, ev.key, ev.payload) == ("msg", "fragment", key, payload)
        msg = rx.decode(ev)
        assert (msg is None) == (reason is not None), reason
        if msg is not None:
            decoded.append(msg)
    assert len(decoded) == 1
    want = make_fragment()
    assert decoded[0]["worker"] == "w1" and decoded[0]["version"] == 3
    np.testing.assert_array_equal(decoded[0]["obs"], want["obs"])
    assert decoded[0]["obs"].dtype == np.float32

    expected = {("fragment", "not_msgpack"): 1, ("fragment", "bad_type"): 1, ("fragment", "wrong_schema"): 2,
                ("fragment", "wrong_version"): 1, ("fragment", "non_finite"): 1, ("fragment", "bad_dtype"): 1}
    assert dict(rx.rejected) == expected
    assert rx.rejection_counts() == {f"{t}/{r}": n for (t, r), n in sorted(expected.items())}
    assert not tx.rejected


def test_decode_as_another_kind_counts_under_that_kind(pair):
    rx, tx = pair
    rx.subscribe(rx.keys.fragments, "fragment")
    wait_routed(rx, tx)
    tx.put(tx.keys.fragment("w1"), "fragment", make_fragment())
    (ev,) = pump(rx, 1)
    assert rx.decode(ev, "episode") is None
    assert rx.rejected == {("episode", "wrong_schema"): 1}


def test_put_refuses_an_invalid_message(pair):
    _, tx = pair
    bad = make_fragment()
    bad["rewards"] = bad["rewards"] * np.inf
    with pytest.raises(messages.MessageError) as exc:
        tx.put(tx.keys.fragment("w1"), "fragment", bad)
    assert exc.value.reason == "non_finite"


# --- queryable and request ----------------------------------------------------------------

class Requester(threading.Thread):
    """`Bus.request` blocks until replies arrive, so it runs here while the test's main thread
    plays the responding service: it takes the query Event from its inbox and replies."""

    def __init__(self, bus: Bus, key: str, reply_kind: str, timeout: float):
        super().__init__(daemon=True)
        self.args = (bus, key, reply_kind, timeout)
        self.result, self.error, self.done = None, None, threading.Event()

    def run(self) -> None:
        bus, key, reply_kind, timeout = self.args
        try:
            self.result = bus.request(key, "allocation_request", make_request(),
                                      reply_kind, timeout=timeout)
        except BaseException as exc:  # reported by the test thread
            self.error = exc
        finally:
            self.done.set()


def take_query(bus: Bus) -> object:
    deadline = time.monotonic() + WAIT_S
    while time.monotonic() < deadline:
        ev = bus.next_event(0.1)
        if ev is not None:
            assert ev.type == "query"
            return ev
    pytest.fail("no query arrived")


def allocation(n: int = 4) -> dict:
    return {"epoch": 0, "valid_from_version": 2, "n_env": n,
            "designs": np.linspace(0.1, 0.9, 2 * n).reshape(n, 2), "components": np.arange(n, dtype=np.int32) % 2}


def ask(server: Bus, client: Bus, respond, timeout: float = 5.0):
    """One request from `client`, answered on the main thread by respond(server, event)."""
    req = Requester(client, client.keys.rpc_allocation, "allocation", timeout)
    req.start()
    try:
        ev = take_query(server)
        respond(server, ev)
        assert req.done.wait(WAIT_S), "request did not return"
    finally:
        req.join(WAIT_S)
    if req.error is not None:
        raise req.error
    return ev, req.result


def wait_queryable(server: Bus, client: Bus) -> None:
    """Send throw-away requests until one reaches the queryable (declarations propagate asynchronously)."""
    deadline = time.monotonic() + WAIT_S
    while time.monotonic() < deadline:
        req = Requester(client, client.keys.rpc_allocation, "allocation", 0.5)
        req.start()
        ev = server.next_event(0.5)
        if ev is not None:
            ev.query.drop()  # no reply: the requester gets nothing and returns None
            req.done.wait(WAIT_S)
            req.join(WAIT_S)
            assert req.result is None and req.error is None
            while (ev := server.next_event(0.2)) is not None:  # a straggler from an earlier attempt
                ev.query.drop()
            return
        req.done.wait(WAIT_S)
        req.join(WAIT_S)
    pytest.fail("the queryable never became reachable")


def test_request_reply_round_trip(pair):
    server, client = pair
    server.queryable(server.keys.rpc_allocation, "allocation_request")
    wait_queryable(server, client)

    def respond(bus, ev):
        req = bus.decode(ev)
        assert req["version"] == 2 and req["step"] == 64 and req["incarnation"] == "abcd"
        np.testing.assert_array_equal(req["episode_returns"], [-3.0, -4.5])
        bus.reply(ev.query, "allocation", dict(allocation(), valid_from_version=req["version"]))

    ev, result = ask(server, client, respond)
    assert (ev.kind, ev.key) == ("allocation_request", server.keys.rpc_allocation)
    assert result is not None and result["valid_from_version"] == 2 and result["n_env"] == 4
    np.testing.assert_array_equal(result["designs"], allocation()["designs"])
    assert result["components"].dtype == np.int32
    assert not server.rejected and not client.rejected


@pytest.mark.parametrize("reply, reason", [
    (b"\xc1garbage", "not_msgpack"),
    (msgpack.packb({"schema": "final_report", "v": messages.SCHEMA_VERSION}), "wrong_schema"),
    (None, "non_finite"),  # a valid allocation with a NaN design, tampered after encoding
], ids=["garbage", "wrong-schema", "nan-design"])
def test_malformed_reply_is_rejected(pair, reply, reason):
    server, client = pair
    server.queryable(server.keys.rpc_allocation, "allocation_request")
    wait_queryable(server, client)
    if reply is None:
        def nan_design(m):
            d = np.frombuffer(m["designs"]["data"], "<f8").copy()
            d[3] = np.nan
            m["designs"]["data"] = d.tobytes()
        reply = tamper(messages.encode("allocation", allocation()), nan_design)

    def respond(bus, ev):
        assert bus.decode(ev) is not None
        try:
            ev.query.reply(ev.query.key_expr, reply)
        finally:
            ev.query.drop()

    # With a 120 s timeout, ask() returning within WAIT_S shows the dropped query ended the request.
    _, result = ask(server, client, respond, timeout=120.0)
    assert result is None
    assert client.rejected == {("allocation", reason): 1}
    assert client.rejection_counts() == {f"allocation/{reason}": 1}
    assert not server.rejected


def test_malformed_query_is_counted_by_the_server(pair):
    server, client = pair
    server.queryable(server.keys.rpc_allocation, "allocation_request")
    wait_queryable(server, client)

    def garbage_query():
        list(client.session.get(client.keys.rpc_allocation, payload=b"\x93\x01\x02\x03", timeout=2.0))

    t = threading.Thread(target=garbage_query, daemon=True)
    t.start()
    try:
        ev = take_query(server)
        assert server.decode(ev) is None
        ev.query.drop()
    finally:
        t.join(WAIT_S)
    assert server.rejected == {("allocation_request", "bad_type"): 1}


def test_request_without_a_queryable_returns_none(pair):
    _, client = pair
    assert client.request(client.keys.rpc_finish, "finish_request", make_request(0, 0),
                          "final_report", timeout=1.0) is None


# --- liveliness ---------------------------------------------------------------------------

def test_liveliness_token_appears_and_disappears():
    run = "test-liveliness"
    watcher, worker = make_pair(run)
    closed = False
    try:
        watcher.subscribe_liveliness(watcher.keys.live_workers, "worker")
        worker.declare_token(worker.keys.live_worker("w7"))
        (ev,) = pump(watcher, 1)
        assert (ev.type, ev.kind, ev.key, ev.alive) == ("live", "worker", watcher.keys.live_worker("w7"), True)
        assert watcher.live_keys(watcher.keys.live_workers) == [watcher.keys.live_worker("w7")]

        worker.close()
        closed = True
        (ev,) = pump(watcher, 1)
        assert (ev.type, ev.key, ev.alive) == ("live", watcher.keys.live_worker("w7"), False)
        assert watcher.live_keys(watcher.keys.live_workers, timeout=1.0) == []
        assert not watcher.rejected
    finally:
        if not closed:
            worker.close()
        watcher.close()


def test_liveliness_history_reports_tokens_declared_before_subscribing():
    watcher, worker = make_pair("test-liveliness-history")
    try:
        worker.declare_token(worker.keys.live_worker("early"))
        deadline = time.monotonic() + WAIT_S  # the token must first reach the watcher's session
        while time.monotonic() < deadline and not watcher.live_keys(watcher.keys.live_workers, timeout=0.5):
            pass
        watcher.subscribe_liveliness(watcher.keys.live_workers, "worker")
        (ev,) = pump(watcher, 1)
        assert (ev.key, ev.alive) == (watcher.keys.live_worker("early"), True)
    finally:
        worker.close()
        watcher.close()


# --- a full inbox drops and counts, never blocks --------------------------------------------

def test_inbox_overflow_counts_queue_full_and_never_blocks():
    inbox = 4
    rx, tx = make_pair("test-overflow", inbox_size=inbox)
    try:
        rx.subscribe(rx.keys.fragments, "fragment")
        wait_routed(rx, tx)  # leaves the inbox empty and no rejections
        n = 50
        payload = messages.encode("fragment", make_fragment())
        for _ in range(n):  # (a blocking put would hang here: nothing drains the inbox yet)
            tx.put_bytes(tx.keys.fragment("w1"), payload)

        deadline = time.monotonic() + WAIT_S  # wait until every message is either queued or counted
        while time.monotonic() < deadline and rx.inbox.qsize() + rx.rejected[("fragment", "queue_full")] < n:
            time.sleep(0.05)
        assert rx.inbox.qsize() == inbox
        assert dict(rx.rejected) == {("fragment", "queue_full"): n - inbox}
        assert rx.rejection_counts() == {"fragment/queue_full": n - inbox}

        # The queued ones are intact and the receiver keeps working once drained.
        got = [rx.decode(ev) for ev in pump(rx, inbox, timeout=2.0)]
        assert len(got) == inbox and all(g is not None for g in got)
        tx.put_bytes(tx.keys.fragment("w1"), payload)
        (ev,) = pump(rx, 1)
        assert rx.decode(ev) is not None
        assert rx.rejected[("fragment", "queue_full")] == n - inbox
    finally:
        tx.close()
        rx.close()
