"""A hostile peer for a live run: publishes broken, stale, duplicated and oversized messages on
every topic of the run, and garbage queries on the optimiser's rpc keys.

    python tests/fuzz_harness.py --run RUN_ID --connect tcp/127.0.0.1:PORT --stop-file RUN_DIR/summary.json

Bounded: at most --max-messages messages and --seconds seconds. It re-sends real messages it
captured, late (stale versions, duplicated and reordered fragments), and well-formed copies of
the learner's weights, rounds and evaluation requests under a made-up incarnation (altered
tensors, versions ahead, in-range floats, another worker's slots): the workers follow only the
learner whose liveliness token is up, so none of them may be adopted. Forging the live learner's
own incarnation is what authentication and access control are for (docs/deploy.md). Prints
what it sent, per topic and variant.
"""

from __future__ import annotations

import argparse
import collections
import random
import time
from pathlib import Path

import msgpack
import numpy as np
import zenoh


from coaegis.common import messages  # noqa: E402
from coaegis.services.bus import zenoh_config  # noqa: E402
from coaegis.services.keys import Keys  # noqa: E402


def mutations(kind: str, captured: bytes | None, rng: random.Random) -> list[tuple[str, bytes]]:
    """(variant, payload) pairs for one topic."""
    out = [("random_bytes", rng.randbytes(rng.randint(1, 4096))),
           ("wrong_shape", msgpack.packb([1, 2, {"schema": kind}])),
           ("empty_map", msgpack.packb({})),
           ("wrong_schema", msgpack.packb({"schema": "nonsense", "v": messages.SCHEMA_VERSION})),
           ("wrong_version", msgpack.packb({"schema": kind, "v": 99}))]
    if captured is None:
        return out
    raw = msgpack.unpackb(captured, raw=False, strict_map_key=False)
    out.append(("truncated", captured[: max(len(captured) // 2, 1)]))
    for name, value in list(raw.items()):
        if isinstance(value, dict) and set(value) == {"dtype", "shape", "data"}:
            a = np.frombuffer(value["data"], dtype=np.dtype(value["dtype"]).newbyteorder("<")).copy()
            if a.dtype.kind == "f" and a.size:
                bad = a.copy()
                bad[rng.randrange(a.size)] = rng.choice([np.nan, np.inf, -np.inf])
                out.append((f"non_finite:{name}", msgpack.packb({**raw, name: {**value, "data": bad.tobytes()}})))
                out.append((f"wrong_dtype:{name}", msgpack.packb({**raw, name: {**value, "dtype": "int64"}})))
            out.append((f"wrong_shape:{name}",
                        msgpack.packb({**raw, name: {**value, "shape": [s + 1 for s in value["shape"]]}})))
    if kind == "fragment":
        d = raw["designs"]
        far = np.full(int(np.prod(d["shape"])), 5.0, np.float32)
        out.append(("design_out_of_bounds", msgpack.packb({**raw, "designs": {**d, "data": far.tobytes()}})))
        for shift, name in ((-1, "stale_version"), (7, "future_version")):
            if raw["version"] + shift >= 0:
                out.append((name, msgpack.packb({**raw, "version": raw["version"] + shift})))
        out.append(("duplicate", captured))
    if "version" in raw and kind in ("weights", "round"):
        out.append(("stale_version", msgpack.packb({**raw, "version": max(raw["version"] - 1, 0)})))
    if kind in ("weights", "round", "eval_request"):
        out.extend(forgeries(kind, raw, rng))
    return out


FORGED = "f0rged00"  # an incarnation no learner of the run has


def _scaled(value: dict, factor: float) -> dict:
    """A float array field with every element scaled: still finite, still in range."""
    a = np.frombuffer(value["data"], dtype=np.dtype(value["dtype"]).newbyteorder("<")) * factor
    return {**value, "data": a.astype(np.dtype(value["dtype"]).newbyteorder("<")).tobytes()}


def forgeries(kind: str, raw: dict, rng: random.Random) -> list[tuple[str, bytes]]:
    """Well-formed copies of a learner's message under FORGED, each one a decoder accepts."""
    forged = {**raw, "incarnation": FORGED}
    out = [("forged_incarnation", msgpack.packb(forged)),
           ("forged_ahead", msgpack.packb({**forged, "version": raw["version"] + rng.randint(1, 5)}))]
    if kind == "weights":
        tensors = {name: _scaled(t, rng.uniform(0.5, 1.5)) for name, t in raw["tensors"].items()}
        out.append(("forged_tensors", msgpack.packb({**forged, "tensors": tensors, "version": raw["version"] + 1})))
        out.append(("forged_normaliser", msgpack.packb({**forged, "obs_mean": _scaled(raw["obs_mean"], 2.0)})))
    elif kind == "round":
        workers = sorted(raw["assignment"])
        if len(workers) >= 2:  # every slot to one worker: a valid assignment, not the learner's
            a, b = (raw["assignment"][w] for w in workers[:2])
            both = np.concatenate([np.frombuffer(x["data"], np.dtype(x["dtype"]).newbyteorder("<")) for x in (a, b)])
            data = both.astype(np.dtype(a["dtype"]).newbyteorder("<")).tobytes()
            merged = {**a, "shape": [int(both.size)], "data": data}
            assignment = {workers[0]: merged, **{w: {**a, "shape": [0], "data": b""} for w in workers[1:]}}
            out.append(("forged_slots", msgpack.packb({**forged, "assignment": assignment})))
        out.append(("forged_steps", msgpack.packb({**forged, "n_steps": max(1, raw["n_steps"] // 2)})))
    elif kind == "eval_request":
        out.append(("forged_request", msgpack.packb({**forged, "request": raw["request"] + 1000})))
    valid = []
    for variant, payload in out:
        try:
            messages.decode(kind, payload)
        except messages.MessageError:
            continue  # (only well-formed forgeries belong here)
        valid.append((variant, payload))
    return valid


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--run", required=True)
    p.add_argument("--connect", required=True)
    p.add_argument("--stop-file", type=Path)
    p.add_argument("--seconds", type=float, default=90.0)
    p.add_argument("--max-messages", type=int, default=4000)
    p.add_argument("--rate", type=float, default=60.0, help="messages per second")
    p.add_argument("--huge-mib", type=int, default=40, help="size of the oversized payloads")
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args()
    rng = random.Random(args.seed)
    keys = Keys(args.run)
    session = zenoh.open(zenoh_config(connect=[args.connect]))
    captured: dict[str, tuple[str, bytes]] = {}  # kind -> (key, payload) of the latest real message
    generation: collections.Counter[str] = collections.Counter()  # captures per kind

    def capture(kind):
        def cb(sample):  # only real messages (we also hear our own junk on these keys)
            payload = sample.payload.to_bytes()
            try:
                messages.decode(kind, payload)
            except messages.MessageError:
                return
            captured[kind] = (str(sample.key_expr), payload)
            generation[kind] += 1  # its variants may have changed: look for unsent ones again
        return cb

    subs = [session.declare_subscriber(keys.fragments, capture("fragment")),
            session.declare_subscriber(keys.weights, capture("weights")),
            session.declare_subscriber(keys.round, capture("round")),
            session.declare_subscriber(keys.eval_request, capture("eval_request"))]
    topics = {
        "weights": [keys.weights], "round": [keys.round], "eval_request": [keys.eval_request],
        "control": [keys.control], "fragment": [keys.fragment("fuzz")], "episode": [keys.episode("fuzz")],
        "eval_result": [keys.eval_result("fuzz")], "metrics": [keys.metrics], "distribution": [keys.distribution],
        "allocation": [keys.allocation],
    }
    sent: collections.Counter[str] = collections.Counter()
    turn: collections.Counter[str] = collections.Counter()
    done: collections.defaultdict[str, set[str]] = collections.defaultdict(set)  # variant names sent per kind
    checked: collections.Counter[str] = collections.Counter()  # the generation whose variants are all sent
    deadline = time.monotonic() + args.seconds
    huge_done = set()
    held_back: list[tuple[str, bytes]] = []  # real fragments re-sent later, out of order
    while time.monotonic() < deadline and sum(sent.values()) < args.max_messages:
        if args.stop_file is not None and args.stop_file.exists():
            break
        # A captured kind with variants not yet sent goes first, the least-served of them, so that
        # every variant of every kind is out within moments of the run going live, however short
        # the run; otherwise a random kind, fragments most often.
        owed = [k for k in sorted(generation) if generation[k] != checked[k]]
        kind = min(owed, key=lambda k: len(done[k])) if owed else None
        kind = kind or rng.choice(sorted(topics) + ["rpc"] + ["fragment"] * 4)
        if kind == "rpc":
            stray = msgpack.packb({"schema": "allocation_request", "v": messages.SCHEMA_VERSION})
            payload = rng.choice([rng.randbytes(64), stray])
            for _ in session.get(rng.choice([keys.rpc_allocation, keys.rpc_finish]), payload=payload, timeout=0.5):
                pass
            sent["rpc/garbage_query"] += 1
        else:
            seen = generation[kind]
            key_payload = captured.get(kind)
            if kind == "fragment" and key_payload is not None:
                held_back.append(key_payload)
            variants = mutations(kind, key_payload[1] if key_payload else None, rng)
            unsent = [i for i, (name, _) in enumerate(variants) if name not in done[kind]]
            if key_payload is not None and unsent:
                index = unsent[0]
                if len(unsent) == 1:
                    checked[kind] = seen  # (a capture since then makes it owed again)
            elif kind in owed:
                checked[kind] = seen  # a new capture, but every variant of it is out already
                continue
            else:
                index = turn[kind] % len(variants)  # cycle through the variants
                turn[kind] += 1
            variant, payload = variants[index]
            done[kind].add(variant)
            key = rng.choice(topics[kind] + ([key_payload[0]] if key_payload else []))
            if kind == "fragment" and variant == "duplicate" and len(held_back) > 3:
                key, payload = held_back.pop(rng.randrange(len(held_back) - 1))  # an older one: reordered
                variant = "reordered"
            session.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)
            sent[f"{kind}/{variant.split(':')[0]}"] += 1
            if kind in ("fragment", "weights") and kind not in huge_done and key_payload is not None:
                huge_done.add(kind)
                session.put(key, b"\x00" * (args.huge_mib << 20), congestion_control=zenoh.CongestionControl.BLOCK)
                sent[f"{kind}/huge"] += 1
            if owed:
                continue  # (owed variants go out back to back)
        time.sleep(1.0 / args.rate)
    for s in subs:
        s.undeclare()
    session.close()
    for name, count in sorted(sent.items()):
        print(f"{name} {count}")
    print(f"total {sum(sent.values())}")


if __name__ == "__main__":
    main()
