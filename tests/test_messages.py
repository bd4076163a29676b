"""Tests for common.messages: round trips of every kind and rejection of malformed payloads.

Pure (no network). The valid messages come from the services' own cores driven on the smd
case, so the round trips cover exactly what the services send; malformed ones are built by
encoding a valid message, unpacking the map, mutating it and packing it again.
"""

from __future__ import annotations

import math
import random

import msgpack
import numpy as np
import pytest
import torch

from coaegis.common import messages
from coaegis.common.cases import get_case
from coaegis.common.config import build_config
from coaegis.common.messages import MAX_PAYLOAD_BYTES, MessageError
from coaegis.services.design_optimiser.core import OptimiserCore
from coaegis.services.learner.core import LearnerCore
from coaegis.services.rollout_worker.core import WorkerCore

KINDS = sorted(messages.DECODERS)
NAN, INF = float("nan"), float("inf")


# --- valid messages, produced by the cores -----------------------------------------------

@pytest.fixture(scope="module")
def samples() -> dict[str, dict]:
    """kind -> the fields of one realistic message of that kind."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return _build_samples()
    finally:
        torch.set_num_threads(previous)


def _build_samples() -> dict[str, dict]:
    cfg = build_config("smd", overrides={"algorithm.n_env": 4, "algorithm.total_steps": 4 * 256 * 3,
                                         "algorithm.n_step": 256, "algorithm.n_design": 2, "evaluation.n_eval": 2})
    case = get_case("smd")
    learner, optimiser = LearnerCore(cfg, case), OptimiserCore(cfg, case)
    optimiser.incarnation = learner.incarnation
    worker = WorkerCore("w1", cfg, case)

    allocation = optimiser.new_allocation(0)
    round_msg = learner.plan_round(["w1", "w2"], allocation)
    weights = learner.weights_message()
    worker.handle_weights(messages.decode("weights", messages.encode("weights", weights)))
    # A round as long as an episode, so every slot ends at least one episode inside the fragment.
    long_round = messages.decode("round", messages.encode("round", dict(round_msg, n_steps=case.episode_steps)))
    [(fragment, episodes)] = worker.handle_round(long_round)
    assert len(episodes) >= 2 and len(fragment["episode_returns"]) == len(episodes)

    eval_request = optimiser.start_evaluation(["w1", "w2"])
    eval_result = next(worker.handle_eval(messages.decode("eval_request", messages.encode("eval_request", eval_request))))
    assert eval_result["n_items"] > 1

    final = optimiser.start_evaluation(["w1"], final=True)
    rng = np.random.default_rng(0)
    optimiser.add_eval_result({"request": final["request"], "worker": "w1",
                               "items": np.arange(final["n_items"], dtype=np.int32),
                               "returns": -rng.random(final["n_items"]) * 100,
                               "lengths": np.full(final["n_items"], 256, np.int32)})
    final_report = optimiser.finish_final_evaluation()
    prune_history = {"prunes": _pruned_once(cfg, case).prune_records()}

    rpc = {"version": learner.version, "step": learner.step, "incarnation": learner.incarnation,
           "epoch": allocation["epoch"],
           **{k: fragment[k] for k in ("episode_slots", "episode_indices", "episode_returns", "episode_lengths")}}
    return {
        "weights": weights,
        "round": round_msg,
        "allocation": allocation,
        "fragment": fragment,
        "episode": episodes[0],
        "eval_request": eval_request,
        "eval_result": eval_result,
        "allocation_request": dict(rpc),
        "finish_request": dict(rpc, version=3, step=96),
        "final_report": final_report,
        "distribution": optimiser.distribution_state(),
        "prune_history": prune_history,
        "metrics": {"step": 32, "version": 1, "values": {"policy_loss": -0.012, "value_loss": 3.5,
                                                         "episodes": 4.0, "workers": 2}},
        "control": {"command": "stop", "reason": "run finished"},
        "crash": _crash_report(),
    }


def _pruned_once(cfg, case) -> OptimiserCore:
    """An optimiser past one prune (of its two components), its evaluation flown with made-up returns."""
    core = OptimiserCore(cfg, case)
    core.new_allocation(0)
    request = core.start_evaluation(["w1"])
    core.add_eval_result({"request": request["request"], "worker": "w1",
                          "items": np.arange(request["n_items"], dtype=np.int32),
                          "returns": -np.arange(request["n_items"], dtype=np.float64),
                          "lengths": np.full(request["n_items"], case.episode_steps, np.int32)})
    assert len(core.finish_prune_evaluation()) == 1
    return core


def _crash_report() -> dict:
    """A worker's crash report as the worker builds it, from a real exception."""
    import traceback

    from coaegis.services.runtime import crash_signature

    try:
        {}["slot"]
    except KeyError as exc:
        return {"worker": "w1", "signature": crash_signature(exc), "traceback": "".join(traceback.format_exception(exc))}


def test_samples_cover_every_kind(samples):
    assert set(samples) == set(messages.DECODERS)


# --- round trips -------------------------------------------------------------------------

def assert_same(got, want, path="msg"):
    """Arrays must come back with identical dtype, shape and values; containers recursively."""
    if isinstance(want, np.ndarray):
        assert isinstance(got, np.ndarray), f"{path}: {type(got).__name__} is not an array"
        assert got.dtype == want.dtype, f"{path}: dtype {got.dtype} != {want.dtype}"
        assert got.shape == want.shape, f"{path}: shape {got.shape} != {want.shape}"
        assert np.array_equal(got, want), f"{path}: values differ"
        assert got.flags.writeable and got.flags.c_contiguous, f"{path}: not an owned C-order array"
    elif isinstance(want, dict):
        assert isinstance(got, dict) and set(got) == set(want), f"{path}: keys {sorted(got)} != {sorted(want)}"
        for k in want:
            assert_same(got[k], want[k], f"{path}.{k}")
    elif isinstance(want, (list, tuple)):
        assert isinstance(got, list) and len(got) == len(want), f"{path}: {got!r} != {want!r}"
        for i, (g, w) in enumerate(zip(got, want)):
            assert_same(g, w, f"{path}[{i}]")
    elif isinstance(want, np.generic):
        assert got == want.item(), f"{path}: {got!r} != {want!r}"
    else:
        assert type(got) is type(want) or (isinstance(want, float) and isinstance(got, float)), \
            f"{path}: type {type(got).__name__} != {type(want).__name__}"
        assert got == want, f"{path}: {got!r} != {want!r}"


# The sizes a message carries so that its arrays can be checked; decoders drop them, since the
# arrays themselves carry them. Nothing else may be dropped.
DROPPED = {"fragment": {"act_dim", "design_dim", "n_slots", "n_steps", "obs_dim"},
           "eval_request": {"n_items"}, "eval_result": {"n_items"}}


@pytest.mark.parametrize("kind", KINDS)
def test_round_trip(samples, kind):
    fields = samples[kind]
    out = messages.decode(kind, messages.encode(kind, fields))
    assert set(out) == set(fields) - DROPPED.get(kind, set()), set(out) ^ set(fields)
    for name in out:
        assert_same(out[name], fields[name], f"{kind}.{name}")


# final_phase = "choose": what the optimiser reports of the design it fixed after the last prune
CHOICE = {"step": 184_320, "version": 90, "component": 3, "design": {"k": 0.61, "c": -0.2}, "eval_return": -12.5,
          "episodes": 3, "candidates": [{"design": {"k": 0.6, "c": -0.1}, "eval_return": -14.0, "mean": True},
                                        {"design": {"k": 0.61, "c": -0.2}, "eval_return": -12.5, "mean": False}]}


def test_round_trip_of_a_final_report_with_pruned_candidates(samples):
    """final_pruned: the pruned components' means flown in the final choice, each with its return."""
    pruned = [{"component": 5, "design": {"k": 0.3, "c": 0.1}, "eval_return": -20.5}]
    out = messages.decode("final_report", messages.encode("final_report", dict(samples["final_report"],
                                                                               pruned_candidates=pruned)))
    assert_same(out["pruned_candidates"], pruned, "final_report.pruned_candidates")


def test_round_trip_of_a_final_report_with_a_choice(samples):
    report = dict(samples["final_report"], choice=CHOICE)
    out = messages.decode("final_report", messages.encode("final_report", report))
    assert_same(out["choice"], CHOICE, "final_report.choice")


# the final phase (final_phase fix or choose): the one design trained on, in the space's order
FINAL_DESIGN = {"design": [0.61, -0.2], "source": "chosen", "since_step": 184_320}


def test_round_trip_of_a_distribution_in_the_final_phase(samples):
    state = dict(samples["distribution"], phase="final", final_design=FINAL_DESIGN)
    out = messages.decode("distribution", messages.encode("distribution", state))
    assert out["phase"] == "final"
    assert_same(out["final_design"], FINAL_DESIGN, "distribution.final_design")


def with_final(**changes):
    """A mutation putting the sample distribution in the final phase, its design changed by `changes`."""
    def mutate(m):
        m["phase"], m["final_design"] = "final", {**FINAL_DESIGN, **changes}
    return mutate


def test_round_trip_keeps_extreme_but_valid_values(samples):
    frag = dict(samples["fragment"])
    frag["designs"] = np.full_like(frag["designs"], -1.0)
    frag["rewards"] = np.full_like(frag["rewards"], -1e300)
    out = messages.decode("fragment", messages.encode("fragment", frag))
    assert_same(out["designs"], frag["designs"])
    assert_same(out["rewards"], frag["rewards"])


def test_round_trip_of_big_endian_and_non_contiguous_arrays(samples):
    ep = dict(samples["episode"])
    ep["design"] = np.array([0.25, -0.5, 0.75, 1.0])[::2].astype(">f8")
    out = messages.decode("episode", messages.encode("episode", ep))
    assert out["design"].dtype == np.float64 and out["design"].tolist() == [0.25, 0.75]


# --- malformed payloads ------------------------------------------------------------------

def unpacked(samples, kind) -> dict:
    return msgpack.unpackb(messages.encode(kind, samples[kind]), raw=False, strict_map_key=False)


def packed(m) -> bytes:
    return msgpack.packb(m, use_bin_type=True)


def get_array(m: dict, path: tuple) -> np.ndarray:
    for p in path:
        m = m[p]
    return np.frombuffer(m["data"], np.dtype(m["dtype"]).newbyteorder("<")).reshape(m["shape"]).copy()


def set_array(m: dict, path: tuple, a: np.ndarray) -> None:
    for p in path[:-1]:
        m = m[p]
    a = np.ascontiguousarray(a)  # packed by hand: pack_array itself refuses unsendable dtypes
    m[path[-1]] = {"dtype": a.dtype.name, "shape": list(a.shape), "data": a.astype(a.dtype.newbyteorder("<")).tobytes()}


def arr(path, fn):
    """A mutation replacing the array at `path` by fn(array)."""
    path = tuple(path.split(".")) if isinstance(path, str) else path

    def mutate(m):
        set_array(m, path, fn(get_array(m, path)))
    return mutate


def put(path, value):
    """A mutation setting the field at `path` ("a.b.c") to `value`."""
    parts = path.split(".")

    def mutate(m):
        for p in parts[:-1]:
            m = m[p]
        m[parts[-1]] = value(m[parts[-1]]) if callable(value) else value
    return mutate


def delete(field):
    def mutate(m):
        del m[field]
    return mutate


def at(index, value, dtype=None):
    """fn(array) setting one element (flat index) to `value`."""
    def fn(a):
        a = a.astype(dtype) if dtype else a.copy()
        a.flat[index] = value
        return a
    return fn


def first_tensor(fn):
    def mutate(m):
        name = sorted(m["tensors"])[0]
        set_array(m, ("tensors", name), fn(get_array(m, ("tensors", name))))
    return mutate


def first_worker(fn):
    """Mutate the slot / item list of the first worker of an assignment map."""
    def mutate(m):
        w = sorted(m["assignment"])[0]
        set_array(m, ("assignment", w), fn(get_array(m, ("assignment", w))))
    return mutate


def raw_field(path, key, value):
    """Change one entry of the raw array map at `path` (dtype, shape, data)."""
    def mutate(m):
        for p in path.split("."):
            m = m[p]
        m[key] = value(m[key]) if callable(value) else value
    return mutate


def drop_done_flag(m):
    """Clear the episode end of a slot whose episode is reported."""
    slot = int(get_array(m, ("episode_slots",))[0])
    column = int(np.flatnonzero(get_array(m, ("slots",)) == slot)[0])
    term, trunc = get_array(m, ("terminations",)), get_array(m, ("truncations",))
    term[:, column] = trunc[:, column] = False
    set_array(m, ("terminations",), term)
    set_array(m, ("truncations",), trunc)


def as_int_key(m):
    w = sorted(m["assignment"])[0]
    m["assignment"][7] = m["assignment"].pop(w)


def as_bytes_key(m):
    name = sorted(m["tensors"])[0]
    m["tensors"][name.encode()] = m["tensors"].pop(name)


def duplicate(a):
    a = a.copy()
    a[-1] = a[0]
    return a


C = pytest.param
MALFORMED = [
    # weights
    C("weights", first_tensor(at(0, NAN)), "non_finite", id="weights-tensor-nan"),
    C("weights", first_tensor(at(-1, -INF)), "non_finite", id="weights-tensor-neg-inf"),
    C("weights", arr("obs_mean", at(0, INF)), "non_finite", id="weights-obs_mean-inf"),
    C("weights", arr("obs_var", at(0, NAN)), "non_finite", id="weights-obs_var-nan"),
    C("weights", first_tensor(lambda a: a.astype(np.float64)), "bad_dtype", id="weights-tensor-float64"),
    C("weights", arr("obs_mean", lambda a: a.astype(np.float32)), "bad_dtype", id="weights-obs_mean-float32"),
    C("weights", arr("obs_var", lambda a: a[:-1]), "bad_shape", id="weights-obs_var-shorter-than-mean"),
    C("weights", arr("obs_var", lambda a: a[None]), "bad_shape", id="weights-obs_var-2d"),
    C("weights", lambda m: m["tensors"][sorted(m["tensors"])[0]].update(data=b"\0" * 3), "bad_shape",
      id="weights-tensor-data-length"),
    C("weights", arr("obs_var", at(0, -1.0)), "out_of_range", id="weights-negative-variance"),
    C("weights", arr("action_std", at(0, 0.0)), "out_of_range", id="weights-zero-action-std"),
    C("weights", arr("action_std", at(0, NAN)), "non_finite", id="weights-action-std-nan"),
    C("weights", arr("action_log_std", lambda a: np.concatenate([a, a], axis=1)), "bad_shape",
      id="weights-log-std-shape"),
    C("weights", arr("action_std", lambda a: a[0]), "bad_shape", id="weights-action-std-1d"),
    C("weights", put("tensors", {}), "bad_shape", id="weights-no-tensors"),
    C("weights", put("tensors", [1, 2]), "bad_type", id="weights-tensors-list"),
    C("weights", lambda m: m["tensors"].update(extra=[1.0, 2.0]), "bad_type", id="weights-tensor-not-array"),
    C("weights", as_bytes_key, "bad_type", id="weights-tensor-name-bytes"),
    C("weights", put("version", -1), "out_of_range", id="weights-negative-version"),
    C("weights", put("version", True), "bad_type", id="weights-version-bool"),
    C("weights", put("version", 1.0), "bad_type", id="weights-version-float"),
    C("weights", put("case", "smd"), "bad_type", id="weights-case-not-a-map"),
    C("weights", lambda m: m["case"].pop("origin"), "bad_type", id="weights-case-no-origin"),
    C("weights", lambda m: m["case"].update(obs_dim=4.0), "bad_type", id="weights-case-obs_dim-float"),
    C("weights", lambda m: m["case"].update(origin="x" * 513), "too_large", id="weights-case-origin-long"),
    C("weights", lambda m: m["case"].update(design_space=[]), "bad_shape", id="weights-case-no-design-space"),
    C("weights", lambda m: m["case"]["design_space"][0].__setitem__(2, INF), "bad_type",
      id="weights-case-bound-inf"),
    C("weights", lambda m: m["case"]["design_space"][0].pop(), "bad_type", id="weights-case-bound-missing"),
    # crash
    C("crash", put("signature", ""), "bad_type", id="crash-empty-signature"),
    C("crash", put("traceback", "x" * 20001), "bad_type", id="crash-traceback-too-long"),
    C("crash", put("worker", 3), "bad_type", id="crash-worker-int"),
    # round
    C("round", first_worker(lambda a: a + 100), "out_of_range", id="round-slot-beyond-n_env"),
    C("round", first_worker(at(0, -1)), "out_of_range", id="round-negative-slot"),
    C("round", first_worker(duplicate), "out_of_range", id="round-duplicate-slot"),
    C("round", first_worker(lambda a: a.astype(np.int64)), "bad_dtype", id="round-slots-int64"),
    C("round", first_worker(lambda a: a[None]), "bad_shape", id="round-slots-2d"),
    C("round", as_int_key, "bad_type", id="round-worker-id-int"),
    C("round", put("assignment", [[0, 1]]), "bad_type", id="round-assignment-list"),
    C("round", put("n_steps", 0), "out_of_range", id="round-zero-steps"),
    C("round", put("n_steps", True), "bad_type", id="round-n_steps-bool"),
    C("round", put("version", "3"), "bad_type", id="round-version-str"),
    C("round", arr("allocation.designs", at(0, NAN)), "non_finite", id="round-allocation-design-nan"),
    C("round", arr("allocation.designs", lambda a: a[:-1]), "bad_shape", id="round-allocation-rows"),
    C("round", put("allocation.n_env", -4), "out_of_range", id="round-allocation-negative-n_env"),
    C("round", put("allocation", b"x"), "bad_type", id="round-allocation-bytes"),
    # allocation
    C("allocation", arr("designs", lambda a: a[:-1]), "bad_shape", id="allocation-designs-rows"),
    C("allocation", arr("designs", lambda a: a.ravel()), "bad_shape", id="allocation-designs-1d"),
    C("allocation", arr("components", lambda a: a[:-1]), "bad_shape", id="allocation-components-length"),
    C("allocation", arr("designs", lambda a: a.astype(np.float32)), "bad_dtype", id="allocation-designs-float32"),
    C("allocation", arr("components", lambda a: a.astype(np.float64)), "bad_dtype",
      id="allocation-components-float"),
    C("allocation", arr("designs", at(1, INF)), "non_finite", id="allocation-designs-inf"),
    C("allocation", arr("designs", at(2, -INF)), "non_finite", id="allocation-designs-neg-inf"),
    C("allocation", put("n_env", 0), "out_of_range", id="allocation-zero-n_env"),
    C("allocation", put("epoch", -1), "out_of_range", id="allocation-negative-epoch"),
    C("allocation", put("epoch", False), "bad_type", id="allocation-epoch-bool"),
    C("allocation", put("valid_from_version", None), "bad_type", id="allocation-version-nil"),
    C("allocation", raw_field("designs", "dtype", "float16"), "bad_dtype", id="allocation-dtype-unknown"),
    # fragment
    C("fragment", arr("obs", lambda a: a[:-1]), "bad_shape", id="fragment-obs-T-mismatch"),
    C("fragment", arr("actions", lambda a: a[:, :1]), "bad_shape", id="fragment-actions-n-mismatch"),
    C("fragment", arr("obs", lambda a: a[..., :-1]), "bad_shape", id="fragment-obs-dim-mismatch"),
    C("fragment", arr("rewards", lambda a: a.T), "bad_shape", id="fragment-rewards-transposed"),
    C("fragment", arr("slots", lambda a: a[:-1]), "bad_shape", id="fragment-slots-length"),
    C("fragment", arr("last_values", lambda a: a[None]), "bad_shape", id="fragment-last_values-2d"),
    C("fragment", raw_field("obs", "data", lambda d: d[:-4]), "bad_shape", id="fragment-obs-data-short"),
    C("fragment", raw_field("rewards", "data", lambda d: d + b"\0"), "bad_shape", id="fragment-rewards-data-long"),
    C("fragment", raw_field("obs", "shape", lambda s: [-s[0]] + s[1:]), "bad_shape", id="fragment-shape-negative"),
    C("fragment", raw_field("obs", "shape", lambda s: [True] + s[1:]), "bad_shape", id="fragment-shape-bool"),
    C("fragment", raw_field("obs", "shape", "8x2x4"), "bad_shape", id="fragment-shape-str"),
    C("fragment", raw_field("obs", "data", lambda d: list(d[:8])), "bad_type", id="fragment-data-list"),
    C("fragment", lambda m: m["obs"].update(order="F"), "bad_type", id="fragment-array-extra-key"),
    C("fragment", arr("obs", lambda a: a.astype(np.float64)), "bad_dtype", id="fragment-obs-float64"),
    C("fragment", arr("rewards", lambda a: a.astype(np.float32)), "bad_dtype", id="fragment-rewards-float32"),
    C("fragment", arr("terminations", lambda a: a.astype(np.uint8)), "bad_dtype", id="fragment-terminations-uint8"),
    C("fragment", arr("slots", lambda a: a.astype(np.int64)), "bad_dtype", id="fragment-slots-int64"),
    C("fragment", arr("obs", at(5, NAN)), "non_finite", id="fragment-obs-nan"),
    C("fragment", arr("actions", at(0, INF)), "non_finite", id="fragment-actions-inf"),
    C("fragment", arr("logprobs", at(3, -INF)), "non_finite", id="fragment-logprobs-neg-inf"),
    C("fragment", arr("rewards", at(-1, NAN)), "non_finite", id="fragment-rewards-nan"),
    C("fragment", arr("values", at(0, INF)), "non_finite", id="fragment-values-inf"),
    C("fragment", arr("bootstrap_values", at(0, NAN)), "non_finite", id="fragment-bootstrap-nan"),
    C("fragment", arr("last_values", at(0, -INF)), "non_finite", id="fragment-last_values-neg-inf"),
    C("fragment", arr("episode_returns", at(0, NAN)), "non_finite", id="fragment-episode_returns-nan"),
    C("fragment", arr("designs", at(0, NAN)), "non_finite", id="fragment-designs-nan"),
    C("fragment", arr("designs", at(0, 1.5)), "out_of_range", id="fragment-design-above-1"),
    C("fragment", arr("designs", at(1, -1.01)), "out_of_range", id="fragment-design-below-minus-1"),
    C("fragment", arr("slots", at(0, -1)), "out_of_range", id="fragment-negative-slot"),
    C("fragment", arr("slots", duplicate), "out_of_range", id="fragment-duplicate-slots"),
    C("fragment", arr("episode_returns", lambda a: np.append(a, -1.0)), "bad_shape",
      id="fragment-episode_returns-extra"),
    C("fragment", arr("episode_returns", lambda a: a[:-1]), "bad_shape", id="fragment-episode_returns-missing"),
    C("fragment", drop_done_flag, "bad_shape", id="fragment-episode-without-an-end"),
    C("fragment", put("sim_s", NAN), "non_finite", id="fragment-sim_s-nan"),
    C("fragment", put("policy_s", INF), "non_finite", id="fragment-policy_s-inf"),
    C("fragment", put("timeline", {"bogus": 1.0}), "out_of_range", id="fragment-timeline-unknown-phase"),
    C("fragment", put("timeline", {"mujoco": -1.0}), "out_of_range", id="fragment-timeline-negative"),
    C("fragment", put("timeline", {"mujoco": NAN}), "non_finite", id="fragment-timeline-nan"),
    C("fragment", put("timeline", [1.0]), "bad_type", id="fragment-timeline-list"),
    C("fragment", put("n_steps", True), "bad_type", id="fragment-n_steps-bool"),
    C("fragment", put("n_slots", 2.0), "bad_type", id="fragment-n_slots-float"),
    C("fragment", put("n_steps", 0), "out_of_range", id="fragment-zero-steps"),
    C("fragment", put("version", -1), "out_of_range", id="fragment-negative-version"),
    C("fragment", put("epoch", 2**63), "out_of_range", id="fragment-huge-epoch"),
    C("fragment", put("worker", ""), "bad_type", id="fragment-worker-empty"),
    C("fragment", put("worker", 1), "bad_type", id="fragment-worker-int"),
    C("fragment", put("worker", "w" * 300), "bad_type", id="fragment-worker-too-long"),
    # episode
    C("episode", put("return", NAN), "non_finite", id="episode-return-nan"),
    C("episode", put("return", INF), "non_finite", id="episode-return-inf"),
    C("episode", put("return", -INF), "non_finite", id="episode-return-neg-inf"),
    C("episode", put("return", "-3.2"), "bad_type", id="episode-return-str"),
    C("episode", put("return", True), "bad_type", id="episode-return-bool"),
    C("episode", arr("design", at(0, NAN)), "non_finite", id="episode-design-nan"),
    C("episode", arr("design", lambda a: a.astype(np.float32)), "bad_dtype", id="episode-design-float32"),
    C("episode", arr("design", lambda a: a[None]), "bad_shape", id="episode-design-2d"),
    C("episode", put("slot", -1), "out_of_range", id="episode-negative-slot"),
    C("episode", put("slot", True), "bad_type", id="episode-slot-bool"),
    C("episode", put("index", -3), "out_of_range", id="episode-negative-index"),
    C("episode", put("component", -2), "out_of_range", id="episode-component-below-minus-1"),
    C("episode", put("length", 0), "out_of_range", id="episode-zero-length"),
    C("episode", put("length", False), "bad_type", id="episode-length-bool"),
    # eval_request
    C("eval_request", first_worker(lambda a: a + 1000), "out_of_range", id="eval_request-item-beyond-n_items"),
    C("eval_request", first_worker(at(0, -1)), "out_of_range", id="eval_request-negative-item"),
    C("eval_request", first_worker(duplicate), "out_of_range", id="eval_request-duplicate-item"),
    C("eval_request", as_int_key, "bad_type", id="eval_request-worker-id-int"),
    C("eval_request", arr("seeds", lambda a: a.astype(np.int64)), "bad_dtype", id="eval_request-seeds-int64"),
    C("eval_request", arr("seeds", lambda a: a[:-1]), "bad_shape", id="eval_request-seeds-length"),
    C("eval_request", arr("designs", lambda a: a[:-1]), "bad_shape", id="eval_request-designs-rows"),
    C("eval_request", arr("designs", at(0, NAN)), "non_finite", id="eval_request-designs-nan"),
    C("eval_request", arr("designs", at(0, -INF)), "non_finite", id="eval_request-designs-neg-inf"),
    C("eval_request", put("n_items", 0), "out_of_range", id="eval_request-zero-items"),
    C("eval_request", put("request", True), "bad_type", id="eval_request-request-bool"),
    # eval_result
    C("eval_result", arr("returns", at(0, NAN)), "non_finite", id="eval_result-returns-nan"),
    C("eval_result", arr("returns", at(-1, INF)), "non_finite", id="eval_result-returns-inf"),
    C("eval_result", arr("returns", lambda a: a.astype(np.float32)), "bad_dtype", id="eval_result-returns-float32"),
    C("eval_result", arr("lengths", lambda a: a.astype(np.int64)), "bad_dtype", id="eval_result-lengths-int64"),
    C("eval_result", arr("items", lambda a: a[:-1]), "bad_shape", id="eval_result-items-length"),
    C("eval_result", arr("returns", lambda a: a[:-1]), "bad_shape", id="eval_result-returns-length"),
    C("eval_result", arr("items", at(0, -5)), "out_of_range", id="eval_result-negative-item"),
    C("eval_result", arr("items", duplicate), "out_of_range", id="eval_result-duplicate-item"),
    C("eval_result", put("n_items", -1), "out_of_range", id="eval_result-negative-n_items"),
    C("eval_result", put("worker", None), "bad_type", id="eval_result-worker-nil"),
    # the two request messages
    C("allocation_request", put("version", -1), "out_of_range", id="allocation_request-negative-version"),
    C("allocation_request", put("step", True), "bad_type", id="allocation_request-step-bool"),
    C("allocation_request", put("epoch", 1.5), "bad_type", id="allocation_request-epoch-float"),
    C("allocation_request", put("incarnation", ""), "bad_type", id="allocation_request-empty-incarnation"),
    C("allocation_request", arr("episode_returns", at(0, np.nan)), "non_finite", id="allocation_request-nan-return"),
    C("allocation_request", arr("episode_slots", at(0, -1)), "out_of_range", id="allocation_request-negative-slot"),
    C("allocation_request", arr("episode_lengths", lambda a: a[:-1]), "bad_shape",
      id="allocation_request-lengths-short"),
    C("allocation_request", arr("episode_indices", lambda a: a.astype(np.int32)), "bad_dtype",
      id="allocation_request-indices-int32"),
    C("finish_request", put("step", -64), "out_of_range", id="finish_request-negative-step"),
    C("finish_request", put("version", False), "bad_type", id="finish_request-version-bool"),
    C("finish_request", put("epoch", "7"), "bad_type", id="finish_request-epoch-str"),
    # final_report
    C("final_report", put("best_eval_return", NAN), "non_finite", id="final_report-best-return-nan"),
    C("final_report", put("best_eval_return", INF), "non_finite", id="final_report-best-return-inf"),
    C("final_report", put("best_eval_return", -INF), "non_finite", id="final_report-best-return-neg-inf"),
    C("final_report", put("best_eval_return", True), "bad_type", id="final_report-best-return-bool"),
    C("final_report", put("components", {"0": 1}), "bad_type", id="final_report-components-map"),
    C("final_report", put("best_design", [0.1, 0.2]), "bad_type", id="final_report-best_design-list"),
    C("final_report", put("eval_steps", -1), "out_of_range", id="final_report-eval-steps-negative"),
    C("final_report", put("eval_steps", 2.5), "bad_type", id="final_report-eval-steps-float"),
    C("final_report", put("candidates", {"0": 1}), "bad_type", id="final_report-candidates-map"),
    C("final_report", put("candidates", [3]), "bad_type", id="final_report-candidate-not-map"),
    C("final_report", put("candidates", [{"component": 0, "design": {"k": NAN}, "eval_return": 1.0}]), "non_finite",
      id="final_report-candidate-design-nan"),
    C("final_report", put("candidates", [{"component": 0, "design": [0.5], "eval_return": 1.0}]), "bad_type",
      id="final_report-candidate-design-list"),
    C("final_report", put("candidates", [{"component": 0, "design": {"k": 0.5}, "eval_return": INF}]), "non_finite",
      id="final_report-candidate-return-inf"),
    C("final_report", put("candidates", [{"component": -1, "design": {"k": 0.5}, "eval_return": 1.0}]),
      "out_of_range", id="final_report-candidate-negative-component"),
    C("final_report", put("pruned_candidates", {"0": 1}), "bad_type", id="final_report-pruned-candidates-map"),
    C("final_report", put("pruned_candidates", [{"component": 2, "design": {"k": NAN}, "eval_return": 1.0}]),
      "non_finite", id="final_report-pruned-candidate-design-nan"),
    C("final_report", put("pruned_candidates", [{"component": 2, "design": {"k": 0.5}}]), "bad_type",
      id="final_report-pruned-candidate-no-return"),
    C("final_report", put("choice", [1]), "bad_type", id="final_report-choice-list"),
    C("final_report", put("choice", dict(CHOICE, eval_return=NAN)), "non_finite", id="final_report-choice-return-nan"),
    C("final_report", put("choice", dict(CHOICE, design={"k": INF})), "non_finite", id="final_report-choice-design-inf"),
    C("final_report", put("choice", dict(CHOICE, step=-1)), "out_of_range", id="final_report-choice-negative-step"),
    C("final_report", put("choice", dict(CHOICE, candidates=[2])), "bad_type", id="final_report-choice-candidate-int"),
    C("final_report", put("choice", dict(CHOICE, candidates=[{"design": {"k": 0.5}, "eval_return": NAN}])),
      "non_finite", id="final_report-choice-candidate-return-nan"),
    # distribution
    C("distribution", put("phase", "bogus"), "out_of_range", id="distribution-bad-phase"),
    C("distribution", put("phase", ""), "bad_type", id="distribution-empty-phase"),
    C("distribution", put("mode", "adam"), "out_of_range", id="distribution-bad-mode"),
    C("distribution", put("mode", 1), "bad_type", id="distribution-mode-int"),
    C("distribution", lambda m: m["components"][0].update(mean=[NAN, 0.0]), "non_finite",
      id="distribution-mean-nan"),
    C("distribution", lambda m: m["components"][0].update(mean=[0.0, INF]), "non_finite",
      id="distribution-mean-inf"),
    C("distribution", lambda m: m["components"][0].update(mean=[-INF, 0.0]), "non_finite",
      id="distribution-mean-neg-inf"),
    C("distribution", lambda m: m["components"][0].pop("mean"), "bad_type", id="distribution-component-no-mean"),
    C("distribution", lambda m: m["components"].append(3), "bad_type", id="distribution-component-not-map"),
    C("distribution", put("n_updates", -1), "out_of_range", id="distribution-negative-updates"),
    C("distribution", put("epoch", True), "bad_type", id="distribution-epoch-bool"),
    C("distribution", put("space", []), "bad_type", id="distribution-space-list"),
    C("distribution", put("phase", "final"), "missing", id="distribution-final-phase-without-design"),
    C("distribution", put("final_design", [0.5, 0.5]), "bad_type", id="distribution-final-design-list"),
    C("distribution", with_final(design=[0.5]), "bad_type", id="distribution-final-design-too-short"),
    C("distribution", with_final(design=[0.5, 0.5, 0.5]), "bad_type", id="distribution-final-design-too-long"),
    C("distribution", with_final(design=[0.5, True]), "bad_type", id="distribution-final-design-bool"),
    C("distribution", with_final(design=[NAN, 0.5]), "non_finite", id="distribution-final-design-nan"),
    C("distribution", with_final(source="median"), "out_of_range", id="distribution-final-design-bad-source"),
    C("distribution", with_final(since_step=-1), "out_of_range", id="distribution-final-design-negative-step"),
    C("distribution", put("n_prunes", -1), "out_of_range", id="distribution-negative-prune-count"),
    C("distribution", put("n_prunes", [{"step": 0}]), "bad_type", id="distribution-prune-history-for-count"),
    # prune_history
    C("prune_history", put("prunes", {"0": {}}), "bad_type", id="prune_history-map"),
    C("prune_history", lambda m: m["prunes"].append(3), "bad_type", id="prune_history-record-not-map"),
    C("prune_history", lambda m: m["prunes"][0].update(kind="state"), "bad_type", id="prune_history-wrong-kind"),
    C("prune_history", lambda m: m["prunes"][0].update(index=1), "out_of_range", id="prune_history-index-gap"),
    C("prune_history", lambda m: m["prunes"].append(dict(m["prunes"][0])), "out_of_range",
      id="prune_history-record-twice"),
    C("prune_history", lambda m: m["prunes"][0].update(step=-1), "out_of_range", id="prune_history-negative-step"),
    C("prune_history", lambda m: m["prunes"][0].update(pruned=["c1"]), "bad_type", id="prune_history-pruned-names"),
    C("prune_history", lambda m: m["prunes"][0].pop("survivors"), "bad_type", id="prune_history-no-survivors"),
    # metrics
    C("metrics", lambda m: m["values"].update(loss="high"), "bad_type", id="metrics-value-str"),
    C("metrics", lambda m: m["values"].update(done=True), "bad_type", id="metrics-value-bool"),
    C("metrics", put("values", [1.0]), "bad_type", id="metrics-values-list"),
    C("metrics", put("step", -1), "out_of_range", id="metrics-negative-step"),
    # control
    C("control", put("command", "restart"), "out_of_range", id="control-unknown-command"),
    C("control", put("command", None), "bad_type", id="control-command-nil"),
    C("control", put("reason", "x" * 2001), "bad_type", id="control-reason-too-long"),
]


@pytest.mark.parametrize("kind, mutate, reason", MALFORMED)
def test_malformed_is_rejected(samples, kind, mutate, reason):
    m = unpacked(samples, kind)
    mutate(m)
    with pytest.raises(MessageError) as exc:
        messages.decode(kind, packed(m))
    assert exc.value.reason == reason, str(exc.value)


def test_malformed_cases_cover_every_kind():
    assert {p.values[0] for p in MALFORMED} == set(messages.DECODERS)


def _two_workers_one_slot(m):
    workers = sorted(m["assignment"])
    a, b = get_array(m, ("assignment", workers[0])), get_array(m, ("assignment", workers[1]))
    set_array(m, ("assignment", workers[1]), np.concatenate([b, a[:1]]))


def _episode_of_a_foreign_slot(m):
    slots = get_array(m, ("episode_slots",))
    set_array(m, ("episode_slots",), np.full_like(slots, int(get_array(m, ("slots",)).max()) + 1))


def _many_tensors(m):
    name = sorted(m["tensors"])[0]
    for i in range(257):
        m["tensors"][f"extra{i}"] = m["tensors"][name]


# One case per rejection branch the table above reaches only by its reason, matched on the detail.
DETAILED = [
    C("round", _two_workers_one_slot, "out_of_range", "a slot is assigned to more than one worker",
      id="round-slot-given-to-two-workers"),
    C("round", put("waiting_for", ["w1", "stranger"]), "out_of_range", "waiting_for: each entry must be",
      id="round-waiting-for-a-worker-without-slots"),
    C("round", put("waiting_for", ["w1", "w1"]), "out_of_range", "waiting_for: each entry must be",
      id="round-waiting-for-one-worker-twice"),
    C("round", put("waiting_for", "w1"), "bad_type", "waiting_for: expected a list", id="round-waiting-for-str"),
    C("round", put("waiting_for", [1]), "out_of_range", "waiting_for: each entry must be",
      id="round-waiting-for-an-int"),
    C("round", arr("missing", lambda a: a + 100), "out_of_range", "missing: each slot must be one of the assignment",
      id="round-missing-a-slot-of-no-worker"),
    C("round", arr("missing", lambda a: np.concatenate([a, a[:1]])), "out_of_range", "missing: ids must be distinct",
      id="round-missing-one-slot-twice"),
    C("fragment", _episode_of_a_foreign_slot, "out_of_range", "an episode of a slot not in this fragment",
      id="fragment-episode-of-a-foreign-slot"),
    C("weights", _many_tensors, "bad_shape", "expected 1..256 named tensors", id="weights-257-tensors"),
    C("weights", put("incarnation", "x" * 65), "bad_type", "incarnation", id="weights-incarnation-too-long"),
    C("eval_result", arr("lengths", at(0, -3)), "out_of_range", "lengths: an episode shorter than one step",
      id="eval_result-negative-length"),
    C("eval_result", arr("lengths", at(0, 0)), "out_of_range", "lengths: an episode shorter than one step",
      id="eval_result-zero-length"),
    C("final_report", lambda m: m["best_design"].update(k=NAN), "non_finite", "best_design: k = nan",
      id="final_report-best-design-nan"),
    C("final_report", lambda m: m["best_design"].update(k="0.5"), "bad_type", "best_design: expected",
      id="final_report-best-design-str"),
    C("metrics", lambda m: m["values"].update(loss=INF), "non_finite", "values: loss = inf", id="metrics-inf"),
]


@pytest.mark.parametrize("kind, mutate, reason, detail", DETAILED)
def test_each_rejection_branch_names_what_is_wrong(samples, kind, mutate, reason, detail):
    m = unpacked(samples, kind)
    mutate(m)
    with pytest.raises(MessageError) as exc:
        messages.decode(kind, packed(m))
    assert exc.value.reason == reason and detail in str(exc.value), str(exc.value)


def test_a_metric_may_be_nan_meaning_no_value_this_round(samples):
    m = unpacked(samples, "metrics")
    m["values"]["mean_return_round"] = NAN
    assert math.isnan(messages.decode("metrics", packed(m))["values"]["mean_return_round"])


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("payload", [b"", b"\xc1", b"garbage\xff", bytes(range(256)),
                                     random.Random(7).randbytes(512)],
                         ids=["empty", "reserved-byte", "garbage", "all-bytes", "random"])
def test_random_bytes(kind, payload):
    with pytest.raises(MessageError) as exc:
        messages.decode(kind, payload)
    assert exc.value.reason in ("not_msgpack", "bad_type"), str(exc.value)


@pytest.mark.parametrize("kind", KINDS)
def test_trailing_bytes_after_a_valid_message(samples, kind):
    with pytest.raises(MessageError) as exc:
        messages.decode(kind, messages.encode(kind, samples[kind]) + b"\x00")
    assert exc.value.reason == "not_msgpack"


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("top", [[], ["schema", 1], 42, "fragment", None, b"\x81\xa1a\x01", 1.5],
                         ids=["empty-list", "list", "int", "str", "nil", "bin", "float"])
def test_top_level_not_a_map(kind, top):
    with pytest.raises(MessageError) as exc:
        messages.decode(kind, packed(top))
    assert exc.value.reason == "bad_type"


@pytest.mark.parametrize("kind", KINDS)
def test_map_with_only_the_header(kind):
    with pytest.raises(MessageError) as exc:
        messages.decode(kind, packed({"schema": kind, "v": messages.SCHEMA_VERSION}))
    assert exc.value.reason == "bad_type"


@pytest.mark.parametrize("kind", KINDS)
def test_each_missing_field(samples, kind):
    fields = [k for k in unpacked(samples, kind) if k not in ("schema", "v")]
    assert fields
    for field in fields:
        m = unpacked(samples, kind)
        del m[field]
        with pytest.raises(MessageError) as exc:
            messages.decode(kind, packed(m))
        assert exc.value.reason == "bad_type", f"without {field}: {exc.value}"


@pytest.mark.parametrize("kind", KINDS)
def test_wrong_schema(samples, kind):
    other = KINDS[(KINDS.index(kind) + 1) % len(KINDS)]
    for schema in (other, kind.upper(), "", None, 1, [kind]):
        m = unpacked(samples, kind)
        m["schema"] = schema
        with pytest.raises(MessageError) as exc:
            messages.decode(kind, packed(m))
        assert exc.value.reason == "wrong_schema", f"schema {schema!r}: {exc.value}"
    m = unpacked(samples, kind)
    del m["schema"]
    with pytest.raises(MessageError) as exc:
        messages.decode(kind, packed(m))
    assert exc.value.reason == "wrong_schema"


def test_a_valid_message_of_another_kind_is_wrong_schema(samples):
    with pytest.raises(MessageError) as exc:
        messages.decode("fragment", messages.encode("episode", samples["episode"]))
    assert exc.value.reason == "wrong_schema"


V = messages.SCHEMA_VERSION


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize("version", [V - 1, V + 1, -1, str(V), None, True, float(V), [V]],
                         ids=["older", "newer", "-1", "str", "nil", "bool", "float", "list"])
def test_wrong_version(samples, kind, version):
    m = unpacked(samples, kind)
    m["v"] = version
    with pytest.raises(MessageError) as exc:
        messages.decode(kind, packed(m))
    assert exc.value.reason == "wrong_version", str(exc.value)


@pytest.mark.parametrize("kind", KINDS)
def test_missing_version(samples, kind):
    m = unpacked(samples, kind)
    del m["v"]
    with pytest.raises(MessageError) as exc:
        messages.decode(kind, packed(m))
    assert exc.value.reason == "wrong_version"


@pytest.mark.parametrize("kind", KINDS)
def test_too_large(kind):
    with pytest.raises(MessageError) as exc:
        messages.decode(kind, b"\x00" * (MAX_PAYLOAD_BYTES + 1))
    assert exc.value.reason == "too_large"


def test_too_large_valid_looking_message(samples):
    m = unpacked(samples, "fragment")
    m["padding"] = b"\0" * MAX_PAYLOAD_BYTES
    with pytest.raises(MessageError) as exc:
        messages.decode("fragment", packed(m))
    assert exc.value.reason == "too_large"


def test_unknown_fields_are_ignored(samples):
    # Forward compatibility within one schema version: extra fields do not break a decoder.
    m = unpacked(samples, "episode")
    m["note"] = "extra"
    assert messages.decode("episode", packed(m))["slot"] == samples["episode"]["slot"]


# --- encode refuses what decode would reject ---------------------------------------------

def _with(fields: dict, **changes) -> dict:
    return {**fields, **changes}


ENCODE_INVALID = [
    C("fragment", lambda f: _with(f, obs=np.full_like(f["obs"], NAN)), "non_finite", id="fragment-nan-obs"),
    C("fragment", lambda f: _with(f, designs=f["designs"] * 3), "out_of_range", id="fragment-design-out-of-range"),
    C("fragment", lambda f: _with(f, obs=f["obs"][:-1]), "bad_shape", id="fragment-obs-T-mismatch"),
    C("fragment", lambda f: _with(f, rewards=f["rewards"].astype(np.float32)), "bad_dtype",
      id="fragment-rewards-float32"),
    C("fragment", lambda f: _with(f, episode_returns=f["episode_returns"][:-1]), "bad_shape",
      id="fragment-episode-count"),
    C("fragment", lambda f: _with(f, obs=f["obs"].astype(np.float16)), "bad_dtype", id="fragment-unsendable-dtype"),
    C("fragment", lambda f: {k: v for k, v in f.items() if k != "slots"}, "bad_type", id="fragment-missing-slots"),
    C("episode", lambda f: _with(f, **{"return": NAN}), "non_finite", id="episode-nan-return"),
    C("episode", lambda f: _with(f, slot=-1), "out_of_range", id="episode-negative-slot"),
    C("weights", lambda f: _with(f, obs_var=-f["obs_var"] - 1), "out_of_range", id="weights-negative-variance"),
    C("round", lambda f: _with(f, n_steps=True), "bad_type", id="round-n_steps-bool"),
    C("allocation", lambda f: _with(f, designs=f["designs"].astype(np.float32)), "bad_dtype",
      id="allocation-designs-float32"),
    C("eval_result", lambda f: _with(f, returns=np.full_like(f["returns"], INF)), "non_finite",
      id="eval_result-inf"),
    C("distribution", lambda f: _with(f, phase="bogus"), "out_of_range", id="distribution-bad-phase"),
    C("final_report", lambda f: _with(f, best_eval_return=NAN), "non_finite", id="final_report-nan"),
    C("control", lambda f: _with(f, command="reboot"), "out_of_range", id="control-unknown-command"),
    C("episode", lambda f: _with(f, schema="fragment"), "wrong_schema", id="episode-fields-override-schema"),
    C("episode", lambda f: _with(f, v=messages.SCHEMA_VERSION + 1), "wrong_version", id="episode-fields-override-version"),
]


@pytest.mark.parametrize("kind, change, reason", ENCODE_INVALID)
def test_encode_refuses_invalid(samples, kind, change, reason):
    with pytest.raises(MessageError) as exc:
        messages.encode(kind, change(samples[kind]))
    assert exc.value.reason == reason, str(exc.value)


def test_encode_refuses_oversized(samples, monkeypatch):
    payload = messages.encode("fragment", samples["fragment"])
    monkeypatch.setattr(messages, "MAX_PAYLOAD_BYTES", len(payload) - 1)
    with pytest.raises(MessageError) as exc:
        messages.encode("fragment", samples["fragment"])
    assert exc.value.reason == "too_large"


def test_encode_unknown_kind():
    with pytest.raises(ValueError):
        messages.encode("telemetry", {"x": 1})


# --- fuzz: nothing but MessageError ever escapes decode -----------------------------------

def _random_object(rng: random.Random, depth: int = 0):
    choices = ["int", "bigint", "neg", "float", "special", "bool", "nil", "str", "bytes", "array"]
    if depth < 3:
        choices += ["list", "map", "map"]
    c = rng.choice(choices)
    if c == "int":
        return rng.randint(-3, 300)
    if c == "bigint":
        return rng.choice([2**31, 2**32, 2**62, 2**63, 2**64 - 1, -(2**63)])
    if c == "neg":
        return -rng.randint(1, 10**6)
    if c == "float":
        return rng.uniform(-1e6, 1e6)
    if c == "special":
        return rng.choice([NAN, INF, -INF, 0.0, -0.0, 1e308, 5e-324])
    if c == "bool":
        return rng.random() < 0.5
    if c == "nil":
        return None
    if c == "str":
        return rng.choice(["", "w1", "fragment", "float32", "float64", "int32", "uint64", "bool", "stop", "gmm",
                           "codesign", "dtype", "shape", "data", "x" * 300])
    if c == "bytes":
        return rng.randbytes(rng.randint(0, 40))
    if c == "array":
        dtype = rng.choice(sorted(messages._DTYPES) + ["float16", "object"])
        shape = [rng.randint(0, 4) for _ in range(rng.randint(0, 3))]
        n = math.prod(shape) * (np.dtype(dtype).itemsize if dtype != "object" else 8) + rng.choice([0, 0, 0, -1, 1])
        return {"dtype": dtype, "shape": rng.choice([shape, [-1], [True], ["2"], 3]), "data": rng.randbytes(max(n, 0))}
    if c == "list":
        return [_random_object(rng, depth + 1) for _ in range(rng.randint(0, 4))]
    keys = ["schema", "v", "version", "n_env", "designs", "tensors", "assignment", "slots", "mean", "obs", "x"]
    odd_keys = [0, -1, 2**40, 1.5, None, True, b"slots", ""]
    return {rng.choice(keys) if rng.random() < 0.8 else rng.choice(odd_keys): _random_object(rng, depth + 1)
            for _ in range(rng.randint(0, 4))}


def _mutate_structure(rng: random.Random, m):
    """Replace one randomly chosen node of a decoded map tree by a random object."""
    if isinstance(m, dict) and m:
        key = rng.choice(list(m))
        if rng.random() < 0.5 and isinstance(m[key], (dict, list)) and m[key]:
            _mutate_structure(rng, m[key])
        elif rng.random() < 0.15:
            del m[key]
        else:
            m[key] = _random_object(rng)
    elif isinstance(m, list) and m:
        i = rng.randrange(len(m))
        if rng.random() < 0.5 and isinstance(m[i], (dict, list)) and m[i]:
            _mutate_structure(rng, m[i])
        else:
            m[i] = _random_object(rng)


def test_fuzz_only_message_error_escapes(samples):
    rng = random.Random(20240607)
    valid = {kind: messages.encode(kind, samples[kind]) for kind in KINDS}
    reasons, accepted = {}, 0
    for i in range(2000):
        kind = rng.choice(KINDS)
        base = valid[kind]
        how = i % 5
        if how == 0:  # byte flips
            data = bytearray(base)
            for _ in range(rng.randint(1, 8)):
                data[rng.randrange(len(data))] = rng.randrange(256)
            payload = bytes(data)
        elif how == 1:  # truncation
            payload = base[:rng.randrange(len(base))]
        elif how == 2:  # random bytes spliced in
            at_ = rng.randrange(len(base))
            payload = base[:at_] + rng.randbytes(rng.randint(1, 16)) + base[at_ + rng.randint(0, 16):]
        elif how == 3:  # a random msgpack object, sometimes dressed with the right header
            obj = _random_object(rng)
            if isinstance(obj, dict) and rng.random() < 0.7:
                obj.update(schema=kind, v=messages.SCHEMA_VERSION)
            payload = packed(obj)
        else:  # a structurally mutated valid message
            m = msgpack.unpackb(base, raw=False, strict_map_key=False)
            for _ in range(rng.randint(1, 3)):
                _mutate_structure(rng, m)
            try:
                payload = packed(m)
            except (TypeError, ValueError, OverflowError):
                continue
        try:
            out = messages.decode(kind, payload)
        except MessageError as exc:
            reasons[exc.reason] = reasons.get(exc.reason, 0) + 1
        else:
            accepted += 1
            assert isinstance(out, dict)
    # The fuzz must actually exercise the decoders, not only the msgpack layer.
    assert {"not_msgpack", "bad_type", "bad_shape"} <= set(reasons), reasons
    # "malformed" means a decoder crashed on input it should have checked; there should be none.
    assert "malformed" not in reasons, reasons
