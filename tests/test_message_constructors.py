"""The message constructors of common.messages: what each builds passes its kind's decoder and
comes back through the real encoding as it went in, in the order it goes on the wire; and the
constructors and the decoders agree on every kind's fields, so a field added to one and not to
the other fails here. Random (seeded) sizes and values, so these hold beyond one example.

Pure (no network, no simulator).
"""

from __future__ import annotations

import inspect
import math
import random

import msgpack
import numpy as np
import pytest

from coaegis.common import messages
from coaegis.common.messages import CONSTRUCTORS, DECODERS, MessageError

KINDS = sorted(CONSTRUCTORS)
SETTINGS = range(12)  # random settings per kind

# The sizes a message carries so that its arrays can be checked: the constructors read them off
# the arrays, and the decoders drop them once they have checked the arrays.
DERIVED = {"fragment": {"n_steps", "n_slots", "obs_dim", "act_dim", "design_dim"}, "allocation": {"n_env"},
           "eval_request": {"n_items"}, "eval_result": {"n_items"}}
OPTIONAL = {"final_report": {"candidates", "pruned_candidates", "choice"},
            "distribution": {"final_design", "new_prunes"}}  # omitted when not given
KEYWORDS = {"return_": "return"}  # arguments named for a field that is a Python keyword

# msgpack keeps a map's order: the order each kind goes on the wire in
WIRE_ORDER = {
    "weights": ["version", "incarnation", "tensors", "action_std", "action_log_std", "obs_mean", "obs_var", "case"],
    "round": ["version", "incarnation", "revision", "n_steps", "assignment", "waiting_for", "missing", "allocation"],
    "allocation": ["epoch", "valid_from_version", "n_env", "designs", "components"],
    "fragment": ["obs", "actions", "logprobs", "rewards", "terminations", "truncations", "values", "bootstrap_values",
                 "worker", "incarnation", "version", "epoch", "n_steps", "n_slots", "obs_dim", "act_dim",
                 "design_dim", "slots", "designs", "last_values", "episode_slots", "episode_indices",
                 "episode_returns", "episode_lengths", "sim_s", "policy_s", "timeline"],
    "episode": ["worker", "slot", "index", "epoch", "version", "component", "design", "return", "length"],
    "eval_request": ["request", "version", "incarnation", "n_items", "designs", "seeds", "assignment"],
    "eval_result": ["request", "worker", "n_items", "items", "returns", "lengths"],
    "allocation_request": ["version", "step", "incarnation", "epoch", "episode_slots", "episode_indices",
                           "episode_returns", "episode_lengths"],
    "final_report": ["components", "best_design", "best_eval_return", "eval_steps", "candidates",
                     "pruned_candidates", "choice"],
    "distribution": ["step", "version", "epoch", "phase", "mode", "space", "components", "ranking", "n_prunes",
                     "postponed_prunes", "recent_designs", "n_updates", "final_design", "new_prunes"],
    "prune_history": ["prunes"],
    "metrics": ["step", "version", "values"],
    "control": ["command", "reason"],
    "crash": ["worker", "signature", "traceback"],
}
WIRE_ORDER["finish_request"] = WIRE_ORDER["allocation_request"]


# --- arguments -----------------------------------------------------------------------------

def _ids(rng: np.random.Generator, n: int, high: int) -> np.ndarray:
    return np.sort(rng.choice(high, n, replace=False)).astype(np.int32)


def _episodes(rng: np.random.Generator, slots: np.ndarray, most: np.ndarray) -> dict:
    """Up to most[i] episodes of slot i, as the parallel arrays."""
    counts = [int(rng.integers(0, m + 1)) for m in most]
    ep_slots = np.repeat(slots, counts).astype(np.int32)
    k = len(ep_slots)
    return {"episode_slots": ep_slots, "episode_indices": rng.integers(0, 50, k).astype(np.int64),
            "episode_returns": rng.normal(-200.0, 80.0, k), "episode_lengths": rng.integers(1, 300, k).astype(np.int32)}


def _design(rng: random.Random) -> dict:
    return {"k": rng.uniform(0.1, 2.0), "c": rng.uniform(0.0, 1.0)}


def arguments(kind: str, seed: int) -> dict:
    """Valid keyword arguments of `kind`'s constructor, sizes and values drawn from `seed`."""
    rng, prng = np.random.default_rng(seed), random.Random(seed)
    obs_dim, act_dim, d = (int(x) for x in rng.integers(1, 6, 3))
    n = int(rng.integers(1, 9))
    if kind == "weights":
        std = rng.uniform(0.1, 2.0, (1, act_dim)).astype(np.float32)
        return {"version": int(rng.integers(0, 1000)), "incarnation": "ab12cd34",
                "tensors": {"actor.0.weight": rng.normal(size=(8, obs_dim + d)).astype(np.float32),
                            "actor.0.bias": rng.normal(size=8).astype(np.float32),
                            "critic.0.weight": rng.normal(size=(1, 8)).astype(np.float32)},
                "action_std": std, "action_log_std": np.log(std), "obs_mean": rng.normal(size=obs_dim),
                "obs_var": rng.uniform(0.0, 3.0, obs_dim),
                "case": {"case": "smd", "origin": "builtin", "env": "", "obs_dim": obs_dim, "act_dim": act_dim,
                         "episode_steps": 256, "design_space": [[f"p{i}", -1.0, 2.0] for i in range(d)]}}
    if kind == "allocation":
        return {"epoch": int(rng.integers(0, 50)), "valid_from_version": int(rng.integers(0, 500)),
                "designs": rng.uniform(-3.0, 3.0, (n, d)), "components": rng.integers(-1, 6, n).astype(np.int32)}
    if kind == "round":
        slots = rng.permutation(n).astype(np.int32)
        cut = int(rng.integers(0, n + 1))
        assignment = {"w1": np.sort(slots[:cut]), "w2": np.sort(slots[cut:])}
        return {"version": int(rng.integers(0, 500)), "incarnation": "ab12cd34", "revision": int(rng.integers(0, 3)),
                "n_steps": int(rng.integers(1, 600)), "assignment": assignment,
                "waiting_for": [w for w in assignment if prng.random() < 0.5],
                "missing": _ids(rng, int(rng.integers(0, n + 1)), n),
                "allocation": messages.allocation(**arguments("allocation", seed))}
    if kind == "fragment":
        T = int(rng.integers(1, 20))
        slots = _ids(rng, n, 64)
        terminations = rng.random((T, n)) < 0.2
        truncations = (rng.random((T, n)) < 0.1) & ~terminations
        return {"worker": "w1", "incarnation": "ab12cd34", "version": int(rng.integers(0, 500)),
                "epoch": int(rng.integers(0, 50)), "slots": slots,
                "designs": rng.uniform(-1.0, 1.0, (n, d)).astype(np.float32),
                "last_values": rng.normal(size=n).astype(np.float32),
                "obs": rng.normal(size=(T, n, obs_dim)).astype(np.float32),
                "actions": rng.normal(size=(T, n, act_dim)).astype(np.float32),
                "logprobs": rng.normal(size=(T, n)).astype(np.float32), "rewards": rng.normal(size=(T, n)),
                "terminations": terminations, "truncations": truncations,
                "values": rng.normal(size=(T, n)).astype(np.float32),
                "bootstrap_values": np.where(truncations, rng.normal(size=(T, n)), 0.0).astype(np.float32),
                **_episodes(rng, slots, (terminations | truncations).sum(axis=0)),
                "sim_s": float(rng.uniform(0, 3)), "policy_s": float(rng.uniform(0, 1)),
                "timeline": {"env": float(rng.uniform(0, 1)), "wait": 0.25} if seed % 2 else {}}
    if kind == "episode":
        return {"worker": "w2", "slot": int(rng.integers(0, 64)), "index": int(rng.integers(0, 9)),
                "epoch": int(rng.integers(0, 50)), "version": int(rng.integers(0, 500)),
                "component": int(rng.integers(-1, 6)), "design": rng.uniform(-3.0, 3.0, d),
                "return_": float(rng.normal(-200.0, 80.0)), "length": int(rng.integers(1, 300))}
    if kind == "eval_request":
        items = rng.permutation(n).astype(np.int32)
        cut = int(rng.integers(1, n + 1))
        return {"request": int(rng.integers(1, 100)), "version": int(rng.integers(0, 500)),
                "incarnation": "ab12cd34", "designs": rng.uniform(-3.0, 3.0, (n, d)),
                "seeds": rng.integers(0, 2**63, n, dtype=np.uint64) * np.uint64(2),
                "assignment": {"w1": np.sort(items[:cut]), "w2": np.sort(items[cut:])}}
    if kind == "eval_result":
        return {"request": int(rng.integers(1, 100)), "worker": "w1", "items": _ids(rng, n, 200),
                "returns": rng.normal(-200.0, 80.0, n), "lengths": rng.integers(1, 300, n).astype(np.int32)}
    if kind in ("allocation_request", "finish_request"):
        return {"version": int(rng.integers(0, 500)), "step": int(rng.integers(0, 10**7)), "incarnation": "ab12cd34",
                "epoch": int(rng.integers(0, 50)), **_episodes(rng, _ids(rng, n, 64), np.full(n, 3))}
    if kind == "final_report":
        pick = lambda: [{"component": prng.randrange(8), "design": _design(prng),  # noqa: E731
                         "eval_return": prng.uniform(-400, 0)} for _ in range(prng.randrange(4))]
        return {"components": [{"id": 3, "mean": _design(prng), "cov": [[0.1, 0.0], [0.0, 0.2]],
                                "eval_return": -250.5, "mean_eval_return": -240.0}],
                "best_design": _design(prng), "best_eval_return": prng.uniform(-400, 0),
                "eval_steps": prng.randrange(10**6),
                "candidates": pick(), "pruned_candidates": pick(),
                "choice": {"step": 184_320, "version": 90, "component": 3, "design": _design(prng),
                           "eval_return": -12.5, "episodes": 3,
                           "candidates": [{"design": _design(prng), "eval_return": -14.0, "mean": True}]}}
    if kind == "distribution":
        final = {"final_design": {"design": [0.86, -0.39], "source": "mean" if seed % 2 else "chosen",
                                  "since_step": 184_320}}
        return {"step": int(rng.integers(0, 10**7)), "version": int(rng.integers(0, 500)), "epoch": seed,
                "phase": "final" if seed % 2 else "finished", "mode": "gmm",
                "space": {"names": ["k", "c"], "lower": [-1.0, -1.0], "upper": [1.0, 1.0], "units": ["N/m", "N s/m"]},
                "components": [{"id": i, "live": i < 2, "mean": [float(x) for x in rng.uniform(-1, 1, 2)],
                                "cov": [[0.04, 0.0], [0.0, 0.04]], "scale_tril": [[0.2, 0.0], [0.0, 0.2]],
                                "pruned_at": None if i < 2 else 61_440} for i in range(1 + seed % 4)],
                "ranking": [{"component": 0, "eval_return": -285.3}], "n_prunes": 1 + seed % 3,
                "postponed_prunes": [], "recent_designs": [{"design": [0.1, 0.2], "return": -300.0}],
                "n_updates": seed, **final,
                "new_prunes": [{"kind": "prune", "index": seed % 3, "step": 61_440, "version": 15, "pruned": [1, 5],
                                "survivors": [0, 3], "eval_returns": {"0": -462.2}}]}
    if kind == "prune_history":
        return {"prunes": [{"kind": "prune", "index": i, "step": 61_440 * (i + 1), "version": 15 * (i + 1),
                            "pruned": [int(c) for c in _ids(rng, 2, 8)], "survivors": [int(c) for c in _ids(rng, 2, 8)],
                            "eval_returns": {"0": -462.2}} for i in range(seed % 4)]}
    if kind == "metrics":
        return {"step": int(rng.integers(0, 10**7)), "version": int(rng.integers(0, 500)),
                "values": {"policy_loss": float(rng.normal()), "episodes": 4.0, "workers": 2,
                           "mean_return": math.nan if seed % 2 else -201.5}}
    if kind == "control":
        return {"command": "stop", "reason": "run finished" if seed % 2 else "learner failed: " + "x" * 3000}
    if kind == "crash":
        return {"worker": "w1", "signature": "KeyError at core.py:12 " + "s" * (seed * 300),
                "traceback": "Traceback (most recent call last):\n" + "  frame\n" * (seed * 500) + "KeyError: 'slot'"}
    raise AssertionError(f"no arguments for {kind}")


def test_every_kind_has_a_constructor():
    assert set(CONSTRUCTORS) == set(DECODERS)


def fields_of(kind: str) -> set[str]:
    """The fields a constructor's keyword arguments name."""
    return {KEYWORDS.get(p, p) for p in inspect.signature(CONSTRUCTORS[kind]).parameters}


# --- each constructor: its decoder accepts it, the encoding gives its fields back ------------

def same(got, want, path: str) -> None:
    """Decoded `got` holds the value `want` was given as (arrays compared by value)."""
    if isinstance(got, np.ndarray):
        assert np.array_equal(got, np.asarray(want)), f"{path}: values differ"
    elif isinstance(got, dict):
        assert isinstance(want, dict) and set(got) == set(want), f"{path}: keys {sorted(got)} != {sorted(want)}"
        for k in got:
            same(got[k], want[k], f"{path}.{k}")
    elif isinstance(got, list):
        assert len(got) == len(want), f"{path}: {got!r} != {want!r}"
        for i, (g, w) in enumerate(zip(got, want)):
            same(g, w, f"{path}[{i}]")
    elif isinstance(got, float) and math.isnan(got):
        assert math.isnan(want), f"{path}: {got!r} != {want!r}"
    else:
        assert got == want, f"{path}: {got!r} != {want!r}"


@pytest.mark.parametrize("seed", SETTINGS)
@pytest.mark.parametrize("kind", KINDS)
def test_a_constructed_message_passes_its_decoder_and_comes_back(kind, seed):
    args = arguments(kind, seed)
    msg = CONSTRUCTORS[kind](**args)
    assert list(msg) == [f for f in WIRE_ORDER[kind] if f in msg], "the wire order changed"
    out = messages.decode(kind, messages.encode(kind, msg))  # encode checks too
    for param, want in args.items():
        field = KEYWORDS.get(param, param)
        if kind in ("control", "crash"):  # texts cut to the decoder's limits (see the test below)
            want = msg[field]
        same(out[field], want, f"{kind}.{field}")
    for field in set(msg) - DERIVED.get(kind, set()):  # the arrays as the wire's dtypes
        if isinstance(msg[field], np.ndarray):
            assert out[field].dtype == msg[field].dtype, f"{kind}.{field}"


def test_the_sizes_are_read_off_the_arrays():
    frag = messages.fragment(**arguments("fragment", 3))
    T, n, obs_dim = frag["obs"].shape
    assert (frag["n_steps"], frag["n_slots"], frag["obs_dim"]) == (T, n, obs_dim)
    assert (frag["act_dim"], frag["design_dim"]) == (frag["actions"].shape[2], frag["designs"].shape[1])
    assert messages.allocation(**arguments("allocation", 3))["n_env"] == len(arguments("allocation", 3)["designs"])
    assert messages.eval_request(**arguments("eval_request", 3))["n_items"] == len(arguments("eval_request", 3)["seeds"])
    assert messages.eval_result(**arguments("eval_result", 3))["n_items"] == len(arguments("eval_result", 3)["items"])


def test_arrays_are_given_the_wire_dtypes():
    args = dict(arguments("eval_result", 1), items=[4, 2, 7], returns=[1, 2, 3], lengths=np.array([5, 6, 7]))
    msg = messages.eval_result(**args)
    assert (msg["items"].dtype, msg["returns"].dtype, msg["lengths"].dtype) == (np.int32, np.float64, np.int32)
    messages.encode("eval_result", msg)


def test_long_texts_are_cut_to_what_the_decoder_takes():
    out = messages.decode("control", messages.encode("control", messages.control(**arguments("control", 0))))
    assert out["reason"] == ("learner failed: " + "x" * 3000)[:2000]
    args = arguments("crash", 40)
    out = messages.decode("crash", messages.encode("crash", messages.crash(**args)))
    assert out["signature"] == args["signature"][:2000]
    assert out["traceback"] == args["traceback"][-20000:] and out["traceback"].endswith("KeyError: 'slot'")


def test_optional_fields_are_left_out_when_not_given():
    args = {k: v for k, v in arguments("final_report", 2).items() if k not in OPTIONAL["final_report"]}
    msg = messages.final_report(**args)
    assert set(msg) == set(args)
    assert set(messages.decode("final_report", messages.encode("final_report", msg))) == set(args)


# --- constructors and decoders agree on the fields ------------------------------------------

class Reads(dict):
    """A map that records which of its keys are looked at."""

    def __init__(self, *args):
        super().__init__(*args)
        self.read: set = set()

    def get(self, key, default=None):
        self.read.add(key)
        return super().get(key, default)

    def __getitem__(self, key):
        self.read.add(key)
        return super().__getitem__(key)

    def __contains__(self, key):
        self.read.add(key)
        return super().__contains__(key)


def wire_map(kind: str, msg: dict) -> dict:
    return msgpack.unpackb(messages.encode(kind, msg), raw=False, strict_map_key=False)


@pytest.mark.parametrize("seed", SETTINGS)
@pytest.mark.parametrize("kind", KINDS)
def test_constructors_and_decoders_agree_on_the_fields(kind, seed):
    """The constructor's arguments and the sizes it derives are the fields it makes; those are
    the fields the decoder reads; and each one the decoder requires, but the optional ones."""
    msg = CONSTRUCTORS[kind](**arguments(kind, seed))
    made = set(msg)
    assert made == fields_of(kind) | DERIVED.get(kind, set()), made ^ (fields_of(kind) | DERIVED.get(kind, set()))
    raw = wire_map(kind, msg)
    top = Reads({k: v for k, v in raw.items() if k not in ("schema", "v")})
    DECODERS[kind](top)
    assert top.read == made, f"decoder reads {sorted(top.read - made)} not made, ignores {sorted(made - top.read)}"
    for field in made - OPTIONAL.get(kind, set()):
        without = {k: v for k, v in raw.items() if k != field}
        with pytest.raises(MessageError):
            messages.decode(kind, msgpack.packb(without, use_bin_type=True))
