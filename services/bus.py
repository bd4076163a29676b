"""The Zenoh shell every service shares: session set-up, a bounded inbox, decoding with counters.

Zenoh calls our callbacks on its own threads. They only copy the payload into a bounded
inbox; each service's main loop drains the inbox and drives its pure core, so no core code
ever runs on a Zenoh thread and a slow service can never block the transport. Messages are
decoded on the main thread; a malformed one is logged (rate-limited) and counted per
topic and reason, never used.
"""

from __future__ import annotations

import json
import logging
import queue
import time
from collections import Counter
from dataclasses import dataclass, field
from typing import Any

import zenoh

from coaegis.common import messages
from coaegis.services.keys import Keys

log = logging.getLogger("coaegis.bus")


def zenoh_config(connect: list[str] | None = None, listen: list[str] | None = None, mode: str = "peer",
                 lease_ms: int = 3_000, base_file: str | None = None) -> zenoh.Config:
    """Peer or client config with multicast scouting off: peers find each other through the
    endpoints they are given (and gossip), never by shouting on the local network.

    `base_file` is a Zenoh JSON5 config (e.g. a deployment's TLS and user/password settings);
    the mode, endpoints, scouting and lease given here are applied on top of it."""
    if mode not in ("peer", "client"):
        raise ValueError(f"zenoh mode must be peer or client, got {mode!r}")
    conf = zenoh.Config.from_file(base_file) if base_file else zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if mode == "peer":
        conf.insert_json5("listen/endpoints", json.dumps(list(listen) if listen else ["tcp/127.0.0.1:0"]))
    conf.insert_json5("transport/link/tx/lease", str(int(lease_ms)))
    return conf


@dataclass
class Event:
    """Something that arrived: a message (kind, key, payload), a liveliness change or a query."""

    type: str  # "msg" | "live" | "query"
    kind: str
    key: str
    payload: bytes | None = None
    alive: bool = True
    query: Any = None
    received: float = field(default_factory=time.monotonic)  # when it arrived (monotonic s), not when handled


class RateLimitedLog:
    """Log the first occurrence of each (topic, reason), then at most once per `every_s`."""

    def __init__(self, every_s: float = 10.0):
        self.every_s, self.last = every_s, {}

    def __call__(self, key: tuple, text: str) -> None:
        now = time.monotonic()
        if now - self.last.get(key, -1e9) >= self.every_s:
            self.last[key] = now
            log.warning(text)


class Bus:
    """One Zenoh session of one service of one run."""

    def __init__(self, run_id: str, connect: list[str] | None = None, listen: list[str] | None = None,
                 mode: str = "peer", inbox_size: int = 4096, config_file: str | None = None):
        self.keys = Keys(run_id)
        self.session = zenoh.open(zenoh_config(connect, listen, mode, base_file=config_file))
        self.inbox: queue.Queue[Event] = queue.Queue(maxsize=inbox_size)
        self.rejected: Counter[tuple[str, str]] = Counter()
        self._warn = RateLimitedLog()
        self._entities: list[Any] = []

    # --- inbound ---------------------------------------------------------------------------
    def _enqueue(self, event: Event) -> None:
        try:
            self.inbox.put_nowait(event)
        except queue.Full:  # never block a Zenoh thread; count and drop
            self.count_reject(event.kind, "queue_full", "inbox full, message dropped")

    def subscribe(self, key: str, kind: str) -> None:
        def on_sample(sample: zenoh.Sample) -> None:
            self._enqueue(Event("msg", kind, str(sample.key_expr), sample.payload.to_bytes()))
        self._entities.append(self.session.declare_subscriber(key, on_sample))

    def subscribe_liveliness(self, key: str, kind: str = "live") -> None:
        def on_token(sample: zenoh.Sample) -> None:
            self._enqueue(Event("live", kind, str(sample.key_expr), alive=sample.kind == zenoh.SampleKind.PUT))
        self._entities.append(self.session.liveliness().declare_subscriber(key, on_token, history=True))

    def queryable(self, key: str, kind: str) -> None:
        """Queries are queued with the Query object; the main loop replies (and drops) later."""
        def on_query(query: zenoh.Query) -> None:
            payload = query.payload.to_bytes() if query.payload is not None else b""
            self._enqueue(Event("query", kind, str(query.key_expr), payload, query=query))
        self._entities.append(self.session.declare_queryable(key, on_query))

    def next_event(self, timeout: float) -> Event | None:
        try:
            return self.inbox.get(timeout=timeout)
        except queue.Empty:
            return None

    def decode(self, event: Event, kind: str | None = None) -> dict | None:
        """Decode an event's payload; on failure count it, log it (rate-limited) and return None."""
        kind = kind or event.kind
        try:
            return messages.decode(kind, event.payload or b"")
        except messages.MessageError as exc:
            self.count_reject(kind, exc.reason, f"{event.key}: {exc}")
            return None

    def count_reject(self, topic: str, reason: str, text: str) -> None:
        self.rejected[(topic, reason)] += 1
        self._warn((topic, reason), f"rejected {topic} message ({reason}): {text} "
                                    f"[{self.rejected[(topic, reason)]} so far]")

    # --- outbound --------------------------------------------------------------------------
    def put(self, key: str, kind: str, fields: dict, droppable: bool = False) -> None:
        self.put_bytes(key, messages.encode(kind, fields), droppable)

    def put_bytes(self, key: str, payload: bytes, droppable: bool = False) -> None:
        """Run traffic blocks under congestion (it must arrive); `droppable` traffic for observers
        (metrics, distribution states) is dropped instead, so a stalled monitor cannot stall a run."""
        congestion = zenoh.CongestionControl.DROP if droppable else zenoh.CongestionControl.BLOCK
        self.session.put(key, payload, congestion_control=congestion)

    def reply(self, query: zenoh.Query, kind: str, fields: dict) -> None:
        try:
            query.reply(query.key_expr, messages.encode(kind, fields))
        finally:
            query.drop()

    def request(self, key: str, kind: str, fields: dict, reply_kind: str, timeout: float) -> dict | None:
        """Query `key`; return the first valid decoded reply, or None when nobody answered in time."""
        replies = self.session.get(key, payload=messages.encode(kind, fields), timeout=timeout)
        for reply in replies:
            if reply.ok is None:
                continue
            try:
                return messages.decode(reply_kind, reply.ok.payload.to_bytes())
            except messages.MessageError as exc:
                self.count_reject(reply_kind, exc.reason, f"reply on {key}: {exc}")
        return None

    def declare_token(self, key: str) -> None:
        self._entities.append(self.session.liveliness().declare_token(key))

    def live_keys(self, key: str, timeout: float = 2.0) -> list[str]:
        return sorted(str(r.ok.key_expr) for r in self.session.liveliness().get(key, timeout=timeout) if r.ok)

    def rejection_counts(self) -> dict[str, int]:
        return {f"{t}/{r}": n for (t, r), n in sorted(self.rejected.items())}

    def close(self) -> None:
        undeclare_all(self._entities)
        self.session.close()

    def __enter__(self) -> "Bus":
        return self

    def __exit__(self, *exc_info) -> None:
        self.close()


def undeclare_all(entities: list) -> None:
    """Undeclare Zenoh subscribers, queryables and tokens, newest first, and forget them."""
    for entity in reversed(entities):
        try:
            entity.undeclare()
        except Exception:  # already gone with its session
            pass
    entities.clear()
