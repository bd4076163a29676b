"""Wire messages: msgpack maps with an explicit schema name and version.

Every message is a msgpack map ``{"schema": <kind>, "v": SCHEMA_VERSION, ...fields}``.
Arrays travel as ``{"dtype": str, "shape": [..], "data": bytes}`` (C order, little endian).

A kind's constructor, named for it (`fragment(...)`, `round(...)`, ...; CONSTRUCTORS), builds
its fields from keyword arguments, next to the decoder that checks them; the distribution state
is the one kind its producer (the design optimiser's records) builds itself.
`encode(kind, fields)` checks what we send; `decode(kind, payload)` checks what we receive:
types, array dtypes and shapes (against each other and against the declared sizes), value
ranges and finiteness. Anything wrong raises `MessageError` whose `reason` is a short,
stable tag suitable for a per-topic rejection counter, and whose text says what was wrong.
Decoding never returns a half-checked message.
"""

from __future__ import annotations

import math
from typing import Any, Callable

import msgpack
import numpy as np

from coaegis.common.rollout import ROLLOUT_ARRAYS
from coaegis.common.timeline import WORKER_PHASES

SCHEMA_VERSION = 3  # the wire format of every kind; a process of another version reads none of them
MAX_PAYLOAD_BYTES = 32 * 1024 * 1024
"""Hard cap on any message. The largest legitimate ones, glider fragments of 128 slots x 512 steps,
are about 10 MiB; Zenoh itself silently drops messages somewhere above 50 MiB."""

_DTYPES = {"float32", "float64", "int32", "int64", "uint64", "bool"}


class MessageError(ValueError):
    """A message failed validation; `reason` is a short tag for counters."""

    def __init__(self, reason: str, detail: str):
        super().__init__(f"{reason}: {detail}")
        self.reason, self.detail = reason, detail


# --- arrays ------------------------------------------------------------------------------

def pack_array(a: np.ndarray) -> dict:
    a = np.ascontiguousarray(a)
    if a.dtype.name not in _DTYPES:
        raise MessageError("bad_dtype", f"cannot send dtype {a.dtype}")
    return {"dtype": a.dtype.name, "shape": list(a.shape), "data": a.astype(a.dtype.newbyteorder("<")).tobytes()}


def unpack_array(obj: Any, field: str, dtype: str, shape: tuple, finite: bool = True) -> np.ndarray:
    """Decode and check an array; `shape` entries may be None (any size) and are filled in place."""
    if not isinstance(obj, dict) or set(obj) != {"dtype", "shape", "data"}:
        raise MessageError("bad_type", f"{field}: expected an array map")
    if obj["dtype"] != dtype:
        raise MessageError("bad_dtype", f"{field}: dtype {obj['dtype']!r}, expected {dtype}")
    got = obj["shape"]
    if not isinstance(got, list) or not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in got):
        raise MessageError("bad_shape", f"{field}: malformed shape {got!r}")
    if len(got) != len(shape) or any(e is not None and e != g for e, g in zip(shape, got)):
        raise MessageError("bad_shape", f"{field}: shape {tuple(got)}, expected {shape}")
    data = obj["data"]
    if not isinstance(data, bytes):
        raise MessageError("bad_type", f"{field}: data is not bytes")
    np_dtype = np.dtype(dtype).newbyteorder("<")
    if len(data) != math.prod(got) * np_dtype.itemsize:
        raise MessageError("bad_shape", f"{field}: {len(data)} bytes do not match shape {tuple(got)}")
    arr = np.frombuffer(data, dtype=np_dtype).reshape(got).astype(np.dtype(dtype))
    if finite and arr.dtype.kind == "f" and not np.isfinite(arr).all():
        raise MessageError("non_finite", f"{field}: contains NaN or inf")
    return arr


# --- scalar field checks -----------------------------------------------------------------

def _int(obj: dict, field: str, lo: int = 0, hi: int = 2**62) -> int:
    v = obj.get(field)
    if not isinstance(v, int) or isinstance(v, bool):
        raise MessageError("bad_type", f"{field}: expected an integer, got {type(v).__name__}")
    if not lo <= v <= hi:
        raise MessageError("out_of_range", f"{field}: {v} not in [{lo}, {hi}]")
    return v


def _float(obj: dict, field: str) -> float:
    v = obj.get(field)
    if not isinstance(v, (int, float)) or isinstance(v, bool):
        raise MessageError("bad_type", f"{field}: expected a number, got {type(v).__name__}")
    if not math.isfinite(v):
        raise MessageError("non_finite", f"{field}: {v}")
    return float(v)


def _str(obj: dict, field: str, choices: set[str] | None = None, max_len: int = 256) -> str:
    v = obj.get(field)
    if not isinstance(v, str) or not v or len(v) > max_len:
        raise MessageError("bad_type", f"{field}: expected a non-empty string")
    if choices is not None and v not in choices:
        raise MessageError("out_of_range", f"{field}: {v!r} not one of {sorted(choices)}")
    return v


def _bool(obj: dict, field: str) -> bool:
    v = obj.get(field)
    if not isinstance(v, bool):
        raise MessageError("bad_type", f"{field}: expected a boolean")
    return v


def _list(obj: dict, field: str, max_len: int = 100_000) -> list:
    v = obj.get(field)
    if not isinstance(v, list) or len(v) > max_len:
        raise MessageError("bad_type", f"{field}: expected a list")
    return v


def _map(obj: dict, field: str) -> dict:
    v = obj.get(field)
    if not isinstance(v, dict):
        raise MessageError("bad_type", f"{field}: expected a map")
    return v


def _slot_ids(obj: dict, field: str, n: int | None = None) -> np.ndarray:
    ids = unpack_array(obj.get(field), field, "int32", (n,))
    if ids.size and (ids.min() < 0 or len(np.unique(ids)) != ids.size):
        raise MessageError("out_of_range", f"{field}: ids must be distinct and non-negative")
    return ids


def _arrays(values: dict, dtype: str) -> dict:
    """A map of names to arrays, each as `dtype`."""
    return {k: np.asarray(v, dtype) for k, v in values.items()}


# --- message kinds -------------------------------------------------------------------------
# Each kind has a constructor, named for it, that its producers call, and beside it the decoder
# that takes the raw map and returns a plain dict with numpy arrays in place. A constructor only
# arranges its fields (arrays as the wire's dtypes, the sizes the decoder checks them against
# taken from the arrays); `encode` still checks them. Its key order is the order on the wire
# (msgpack keeps a map's order), so it stays fixed.

def weights(*, version: int, incarnation: str, tensors: dict, action_std, action_log_std, obs_mean, obs_var,
            case: dict) -> dict:
    """A policy version for the workers.

    version: PPO updates done; incarnation: the learner process (new on every start);
    tensors: parameter name -> float32 array, as the learner's state_dict; action_std and
    action_log_std: float32 (1, act_dim), the std positive; obs_mean and obs_var: float64
    (obs_dim,), the observation normaliser's raw-observation statistics; case: CaseSpec.identity()."""
    return {"version": version, "incarnation": incarnation, "tensors": _arrays(tensors, "float32"),
            "action_std": np.asarray(action_std, np.float32), "action_log_std": np.asarray(action_log_std, np.float32),
            "obs_mean": np.asarray(obs_mean, np.float64), "obs_var": np.asarray(obs_var, np.float64), "case": case}


def _decode_weights(m: dict) -> dict:
    tensors_in = _map(m, "tensors")
    if not tensors_in or len(tensors_in) > 256:
        raise MessageError("bad_shape", "tensors: expected 1..256 named tensors")
    tensors = {}
    for name, arr in tensors_in.items():
        if not isinstance(name, str):
            raise MessageError("bad_type", "tensors: names must be strings")
        shape = tuple(arr.get("shape", [])) if isinstance(arr, dict) and isinstance(arr.get("shape"), list) else ()
        tensors[name] = unpack_array(arr, f"tensors.{name}", "float32", shape)
    obs_mean = unpack_array(m.get("obs_mean"), "obs_mean", "float64", (None,))
    obs_var = unpack_array(m.get("obs_var"), "obs_var", "float64", obs_mean.shape)
    if (obs_var < 0).any():
        raise MessageError("out_of_range", "obs_var: negative variance")
    # The action std and its log as the learner's torch computes them (workers have no torch).
    std = unpack_array(m.get("action_std"), "action_std", "float32", (1, None))
    log_std = unpack_array(m.get("action_log_std"), "action_log_std", "float32", std.shape)
    if not (std > 0).all():
        raise MessageError("out_of_range", "action_std: must be positive")
    return {"version": _int(m, "version"), "incarnation": _str(m, "incarnation", max_len=64), "tensors": tensors,
            "action_std": std, "action_log_std": log_std, "obs_mean": obs_mean, "obs_var": obs_var,
            "case": _case_identity(_map(m, "case"))}


_IDENTITY_FIELDS = {"case": str, "origin": str, "env": str, "obs_dim": int, "act_dim": int, "episode_steps": int}


def _case_identity(m: dict) -> dict:
    """The learner's case (CaseSpec.identity): each field of the right type, the design space as
    [name, lower, upper] triples; a worker compares it with its own before it adopts the weights."""
    out = {}
    for name, kind in _IDENTITY_FIELDS.items():
        value = m.get(name)
        if not isinstance(value, kind) or isinstance(value, bool):
            raise MessageError("bad_type", f"case.{name}: expected {kind.__name__}")
        if kind is str and len(value) > 512:
            raise MessageError("too_large", f"case.{name}: longer than 512 characters")
        out[name] = value
    space = m.get("design_space")
    if not isinstance(space, list) or not 1 <= len(space) <= 64:
        raise MessageError("bad_shape", "case.design_space: expected 1..64 [name, lower, upper] triples")
    for p in space:
        if not (isinstance(p, list) and len(p) == 3 and isinstance(p[0], str) and len(p[0]) <= 128
                and all(isinstance(b, (int, float)) and not isinstance(b, bool) and math.isfinite(b) for b in p[1:])):
            raise MessageError("bad_type", "case.design_space: expected [name, lower, upper] with finite bounds")
    out["design_space"] = [[p[0], float(p[1]), float(p[2])] for p in space]
    return out


# `round` names the kind; within this module it hides the builtin, which nothing here uses.
def round(*, version: int, incarnation: str, revision: int, n_steps: int, assignment: dict, waiting_for: list,
          missing, allocation: dict) -> dict:
    """A round of rollouts: every slot steps n_steps steps with policy `version`.

    revision: 0, then one more each time lost workers' slots are reassigned; assignment: worker
    id -> int32 slot ids (each slot to one worker); waiting_for: the workers that still owe a
    fragment; missing: int32 slot ids not yet in the batch; allocation: an `allocation` message."""
    return {"version": version, "incarnation": incarnation, "revision": revision, "n_steps": n_steps,
            "assignment": _arrays(assignment, "int32"), "waiting_for": waiting_for,
            "missing": np.asarray(missing, np.int32), "allocation": allocation}


def _decode_round(m: dict) -> dict:
    allocation = _decode_allocation(_map(m, "allocation"))
    assignment = {}
    for worker, slots in _map(m, "assignment").items():
        if not isinstance(worker, str):
            raise MessageError("bad_type", "assignment: worker ids must be strings")
        ids = _slot_ids({"s": slots}, "s")
        if ids.size and ids.max() >= allocation["n_env"]:
            raise MessageError("out_of_range", f"assignment: slot {ids.max()} beyond n_env={allocation['n_env']}")
        assignment[worker] = ids
    assigned = np.concatenate(list(assignment.values())) if assignment else np.zeros(0, np.int32)
    if len(np.unique(assigned)) != assigned.size:
        raise MessageError("out_of_range", "assignment: a slot is assigned to more than one worker")
    waiting_for = _list(m, "waiting_for", max_len=len(assignment))
    if not all(isinstance(w, str) and w in assignment for w in waiting_for) or len(set(waiting_for)) != len(waiting_for):
        raise MessageError("out_of_range", "waiting_for: each entry must be a distinct worker of the assignment")
    missing = _slot_ids(m, "missing")
    if not np.isin(missing, assigned).all():
        raise MessageError("out_of_range", "missing: each slot must be one of the assignment")
    return {
        "version": _int(m, "version"),
        "incarnation": _str(m, "incarnation", max_len=64),
        "revision": _int(m, "revision"),
        "n_steps": _int(m, "n_steps", 1, 1_000_000),
        "assignment": assignment,
        "waiting_for": waiting_for,
        "missing": missing,
        "allocation": allocation,
    }


def allocation(*, epoch: int, valid_from_version: int, designs, components) -> dict:
    """The designs of an allocation epoch, from policy version valid_from_version on.

    designs: float64 (n_env, design_dim), one per slot in the case's units (not normalised);
    components: int32 (n_env,), the mixture component each was drawn from (-1: none). n_env is
    the designs' row count."""
    designs = np.asarray(designs, np.float64)
    return {"epoch": epoch, "valid_from_version": valid_from_version, "n_env": len(designs), "designs": designs,
            "components": np.asarray(components, np.int32)}


def _decode_allocation(m: dict) -> dict:
    n = _int(m, "n_env", 1, 1_000_000)
    designs = unpack_array(m.get("designs"), "designs", "float64", (n, None))
    return {
        "epoch": _int(m, "epoch"),
        "valid_from_version": _int(m, "valid_from_version"),
        "n_env": n,
        "designs": designs,
        "components": unpack_array(m.get("components"), "components", "int32", (n,)),
    }


def fragment(*, worker: str, incarnation: str, version: int, epoch: int, slots, designs, last_values,
             obs, actions, logprobs, rewards, terminations, truncations, values, bootstrap_values,
             episode_slots, episode_indices, episode_returns, episode_lengths,
             sim_s: float, policy_s: float, timeline: dict) -> dict:
    """A worker's T steps of n slots under policy `version` (common.rollout.RolloutBatch).

    slots: int32 (n,), ascending; designs: float32 (n, design_dim), normalised to [-1, 1];
    last_values: float32 (n,). Time-major, (T, n, ...): obs float32 (.., obs_dim) raw, actions
    float32 (.., act_dim) unclipped, logprobs float32, rewards float64, terminations and
    truncations bool, values and bootstrap_values float32. The episodes that ended and are
    reported, one entry each: episode_slots int32, episode_indices int64 (per slot),
    episode_returns float64, episode_lengths int32 (steps). sim_s and policy_s: seconds in the
    simulator and the policy; timeline: seconds per worker phase since the previous fragment.
    The sizes n_steps, n_slots, obs_dim, act_dim and design_dim are read off the arrays."""
    given = {"obs": obs, "designs": designs, "actions": actions, "logprobs": logprobs, "rewards": rewards,
             "terminations": terminations, "truncations": truncations, "values": values,
             "bootstrap_values": bootstrap_values, "last_values": last_values}
    arrays = {a.name: np.asarray(given[a.name], a.dtype) for a in ROLLOUT_ARRAYS}
    T, n, obs_dim = arrays["obs"].shape
    return {
        **{a.name: arrays[a.name] for a in ROLLOUT_ARRAYS if a.per_step},
        "worker": worker, "incarnation": incarnation, "version": version, "epoch": epoch,
        "n_steps": T, "n_slots": n, "obs_dim": obs_dim, "act_dim": arrays["actions"].shape[2],
        "design_dim": arrays["designs"].shape[1], "slots": np.asarray(slots, np.int32),
        "designs": arrays["designs"], "last_values": arrays["last_values"],
        **_episodes(episode_slots, episode_indices, episode_returns, episode_lengths),
        "sim_s": sim_s, "policy_s": policy_s, "timeline": timeline,
    }


def _episodes(slots, indices, returns, lengths) -> dict:
    """Complete episodes as the parallel arrays `_episode_arrays` reads."""
    return {"episode_slots": np.asarray(slots, np.int32), "episode_indices": np.asarray(indices, np.int64),
            "episode_returns": np.asarray(returns, np.float64), "episode_lengths": np.asarray(lengths, np.int32)}


def _decode_fragment(m: dict) -> dict:
    T = _int(m, "n_steps", 1, 1_000_000)
    n = _int(m, "n_slots", 1, 1_000_000)
    obs_dim = _int(m, "obs_dim", 1, 10_000)
    act_dim = _int(m, "act_dim", 1, 10_000)
    design_dim = _int(m, "design_dim", 1, 10_000)
    sizes = {"T": T, "n": n, "obs_dim": obs_dim, "act_dim": act_dim, "design_dim": design_dim}
    out = {
        "worker": _str(m, "worker"),
        "incarnation": _str(m, "incarnation", max_len=64),
        "version": _int(m, "version"),
        "epoch": _int(m, "epoch"),
        "slots": _slot_ids(m, "slots", n),
        **{a.name: unpack_array(m.get(a.name), a.name, a.dtype, a.resolve(sizes)) for a in ROLLOUT_ARRAYS},
        **_episode_arrays(m),
        "sim_s": _float(m, "sim_s"),  # the worker's time in the simulator and in the policy this round
        "policy_s": _float(m, "policy_s"),
        "timeline": _timeline(m),
    }
    if (np.abs(out["designs"]) > 1.0 + 1e-6).any():
        raise MessageError("out_of_range", "designs: normalised design outside [-1, 1]")
    if not np.isin(out["episode_slots"], out["slots"]).all():
        raise MessageError("out_of_range", "episode_slots: an episode of a slot not in this fragment")
    # A worker reports only some of the episodes that end (those that started with room to
    # finish in their epoch), never more than a slot's episode ends.
    ends = (out["terminations"] | out["truncations"]).sum(axis=0)
    order = np.argsort(out["slots"], kind="stable")
    column = order[np.searchsorted(out["slots"], out["episode_slots"], sorter=order)]
    reported = np.bincount(column, minlength=n)
    if (reported > ends).any():
        slot = int(out["slots"][np.flatnonzero(reported > ends)[0]])
        raise MessageError("bad_shape", f"episode_returns: more episodes than episode ends for slot {slot}")
    return out


def _timeline(m: dict) -> dict[str, float]:
    """The worker's seconds per phase since its previous fragment (common.timeline); a map,
    possibly empty (a sender that keeps no timeline)."""
    phases = _map(m, "timeline")
    unknown = sorted(str(k) for k in phases if k not in WORKER_PHASES)
    if unknown:
        raise MessageError("out_of_range", f"timeline: unknown phase {unknown[0][:40]!r}")
    out = {k: _float(phases, k) for k in WORKER_PHASES if k in phases}
    if any(v < 0 for v in out.values()):
        raise MessageError("out_of_range", "timeline: negative seconds")
    return out


def _episode_arrays(m: dict) -> dict:
    """Complete episodes as parallel arrays: slot, per-slot index, return, length."""
    returns = unpack_array(m.get("episode_returns"), "episode_returns", "float64", (None,))
    k = returns.shape[0]
    out = {
        "episode_slots": unpack_array(m.get("episode_slots"), "episode_slots", "int32", (k,)),
        "episode_indices": unpack_array(m.get("episode_indices"), "episode_indices", "int64", (k,)),
        "episode_returns": returns,
        "episode_lengths": unpack_array(m.get("episode_lengths"), "episode_lengths", "int32", (k,)),
    }
    if k and (out["episode_slots"].min() < 0 or out["episode_indices"].min() < 0 or out["episode_lengths"].min() < 1):
        raise MessageError("out_of_range", "episodes: negative slot or index, or a length below 1")
    return out


def episode(*, worker: str, slot: int, index: int, epoch: int, version: int, component: int, design,
            return_: float, length: int) -> dict:
    """One complete episode, for monitors. slot and index: the slot and its episode count;
    component: the mixture component of its design (-1: none); design: float64 (design_dim,) in
    the case's units; return_ (the field `return`): its undiscounted return; length: its steps."""
    return {"worker": worker, "slot": slot, "index": index, "epoch": epoch, "version": version,
            "component": component, "design": np.asarray(design, np.float64), "return": return_, "length": length}


def _decode_episode(m: dict) -> dict:
    return {
        "worker": _str(m, "worker"),
        "slot": _int(m, "slot"),
        "index": _int(m, "index"),
        "epoch": _int(m, "epoch"),
        "version": _int(m, "version"),
        "component": _int(m, "component", -1),
        "design": unpack_array(m.get("design"), "design", "float64", (None,)),
        "return": _float(m, "return"),
        "length": _int(m, "length", 1),
    }


def eval_request(*, request: int, version: int, incarnation: str, designs, seeds, assignment: dict) -> dict:
    """An evaluation: one deterministic episode of policy `version` per item.

    request: its number; designs: float64 (n_items, design_dim) in the case's units; seeds:
    uint64 (n_items,), one episode seed each; assignment: worker id -> int32 item indices."""
    designs = np.asarray(designs, np.float64)
    return {"request": request, "version": version, "incarnation": incarnation, "n_items": len(designs),
            "designs": designs, "seeds": np.asarray(seeds, np.uint64), "assignment": _arrays(assignment, "int32")}


def _decode_eval_request(m: dict) -> dict:
    k = _int(m, "n_items", 1, 1_000_000)
    designs = unpack_array(m.get("designs"), "designs", "float64", (k, None))
    assignment = {}
    for worker, items in _map(m, "assignment").items():
        if not isinstance(worker, str):
            raise MessageError("bad_type", "assignment: worker ids must be strings")
        idx = _slot_ids({"s": items}, "s")
        if idx.size and idx.max() >= k:
            raise MessageError("out_of_range", "assignment: item index beyond n_items")
        assignment[worker] = idx
    return {
        "request": _int(m, "request"),
        "version": _int(m, "version"),
        "incarnation": _str(m, "incarnation", max_len=64),
        "designs": designs,
        "seeds": unpack_array(m.get("seeds"), "seeds", "uint64", (k,)),
        "assignment": assignment,
    }


def eval_result(*, request: int, worker: str, items, returns, lengths) -> dict:
    """Results of some items of evaluation `request`: items int32 (n_items,), their episodes'
    returns float64 and lengths int32 (steps, at least 1)."""
    items = np.asarray(items, np.int32)
    return {"request": request, "worker": worker, "n_items": len(items), "items": items,
            "returns": np.asarray(returns, np.float64), "lengths": np.asarray(lengths, np.int32)}


def _decode_eval_result(m: dict) -> dict:
    k = _int(m, "n_items", 0, 1_000_000)
    return {
        "request": _int(m, "request"),
        "worker": _str(m, "worker"),
        "items": _slot_ids(m, "items", k),
        "returns": unpack_array(m.get("returns"), "returns", "float64", (k,)),
        "lengths": _positive(unpack_array(m.get("lengths"), "lengths", "int32", (k,)), "lengths"),
    }


def _positive(lengths: np.ndarray, field: str) -> np.ndarray:
    """Episode lengths: every episode lasts at least one step."""
    if lengths.size and lengths.min() < 1:
        raise MessageError("out_of_range", f"{field}: an episode shorter than one step")
    return lengths


def allocation_request(*, version: int, step: int, incarnation: str, epoch: int, episode_slots, episode_indices,
                       episode_returns, episode_lengths) -> dict:
    """The learner asks for the allocation of policy `version` (at environment step `step`),
    carrying the complete episodes of allocation epoch `epoch` so far as parallel arrays:
    slots int32, per-slot indices int64, returns float64, lengths int32 (steps)."""
    return {"version": version, "step": step, "incarnation": incarnation, "epoch": epoch,
            **_episodes(episode_slots, episode_indices, episode_returns, episode_lengths)}


finish_request = allocation_request  # the same fields: the final report's question


def _decode_allocation_request(m: dict) -> dict:
    """The learner's question; it carries the complete episodes of the current epoch so far."""
    return {"version": _int(m, "version"), "step": _int(m, "step"), "incarnation": _str(m, "incarnation", max_len=64),
            "epoch": _int(m, "epoch"), **_episode_arrays(m)}


_decode_finish_request = _decode_allocation_request


def _design_map(obj: dict, field: str) -> dict:
    """A design as {parameter name: finite number}."""
    design = _map(obj, field)
    for k, v in design.items():
        if not isinstance(k, str) or not isinstance(v, (int, float)) or isinstance(v, bool):
            raise MessageError("bad_type", f"{field}: expected parameter name -> number")
        if not math.isfinite(v):
            raise MessageError("non_finite", f"{field}: {k[:40]} = {v}")
    return design


def final_report(*, components: list, best_design: dict, best_eval_return: float, eval_steps: int,
                 candidates: list | None = None, pruned_candidates: list | None = None,
                 choice: dict | None = None) -> dict:
    """The end of a run: the live components (maps with their evaluated returns), the best
    design as {parameter: value} and its evaluation return, and the evaluation episodes' steps.
    Given only when the run has them: candidates, the designs drawn for the final choice, and
    pruned_candidates, the pruned components' means, each {component, design, eval_return};
    choice, the design fixed after the last prune (final_phase = "choose")."""
    report = {"components": components, "best_design": best_design, "best_eval_return": best_eval_return,
              "eval_steps": eval_steps}
    optional = {"candidates": candidates, "pruned_candidates": pruned_candidates, "choice": choice}
    report.update({k: v for k, v in optional.items() if v is not None})
    return report


def _decode_final_report(m: dict) -> dict:
    report = {"components": _list(m, "components"), "best_design": _design_map(m, "best_design"),
              "best_eval_return": _float(m, "best_eval_return"), "eval_steps": _int(m, "eval_steps")}
    # the designs drawn for the final choice (final_candidates), the pruned components' means (final_pruned)
    for field in ("candidates", "pruned_candidates"):
        if field in m:
            candidates = _list(m, field, 10_000)
            for c in candidates:
                if not isinstance(c, dict):
                    raise MessageError("bad_type", f"{field}: each must be a map")
                _design_map(c, "design"), _int(c, "component"), _float(c, "eval_return")
            report[field] = candidates
    if "choice" in m:  # final_phase = "choose": the design fixed after the last prune, and what it was chosen from
        choice = _map(m, "choice")
        _design_map(choice, "design"), _float(choice, "eval_return"), _int(choice, "step")
        for c in _list(choice, "candidates", 10_000):
            if not isinstance(c, dict):
                raise MessageError("bad_type", "choice.candidates: each must be a map")
            _design_map(c, "design"), _float(c, "eval_return")
        report["choice"] = choice
    return report


def _final_design(m: dict, n_params: int) -> dict:
    """The final phase's one design: a finite point of the space (in its parameter order), whether
    it is the survivor's mean or the chosen design, and the step it has been trained on alone since."""
    final = _map(m, "final_design")
    design = _list(final, "design", n_params)
    if len(design) != n_params or not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in design):
        raise MessageError("bad_type", f"final_design.design: expected {n_params} numbers, one per parameter")
    if not all(math.isfinite(x) for x in design):
        raise MessageError("non_finite", "final_design.design: must be finite numbers")
    return {"design": list(design), "source": _str(final, "source", {"mean", "chosen"}),
            "since_step": _int(final, "since_step")}


def distribution(*, step: int, version: int, epoch: int, phase: str, mode: str, space: dict,
                 components: list[dict], ranking: list[dict], n_prunes: int, postponed_prunes: list[dict],
                 recent_designs: list[dict], n_updates: int, final_design: dict | None = None,
                 new_prunes: list[dict] | None = None) -> dict:
    """The design optimiser's state of the design distribution at environment step `step`:
    `space` its names, bounds and units; `components` each with id, live, mean, cov, scale_tril
    (physical units) and pruned_at; `ranking` the last evaluation's components by return;
    `n_prunes` the prunes so far (their records answer a prunes query); `recent_designs` the
    designs and returns observed since the last state; `final_design` once one is chosen;
    `new_prunes` the records of the prunes this state is the first to count, so that a
    subscriber shows a prune with the state it changes (a joiner asks for the rest)."""
    return {"step": step, "version": version, "epoch": epoch, "phase": phase, "mode": mode, "space": space,
            "components": components, "ranking": ranking, "n_prunes": n_prunes,
            "postponed_prunes": postponed_prunes, "recent_designs": recent_designs, "n_updates": n_updates,
            **({"final_design": final_design} if final_design is not None else {}),
            **({"new_prunes": new_prunes} if new_prunes else {})}


def _decode_distribution(m: dict) -> dict:
    comps = _list(m, "components", 10_000)
    for c in comps:
        if not isinstance(c, dict) or not isinstance(c.get("mean"), list):
            raise MessageError("bad_type", "components: each needs a mean list")
        if not all(isinstance(x, (int, float)) and math.isfinite(x) for x in c["mean"]):
            raise MessageError("non_finite", "components: mean must be finite numbers")
    space = _map(m, "space")
    phase = _str(m, "phase", {"freeze", "codesign", "final", "evaluating", "finished"})
    if phase == "final" and "final_design" not in m:
        raise MessageError("missing", "final_design: the final phase names its design")
    final = {"final_design": _final_design(m, len(_list(space, "names", 64)))} if "final_design" in m else {}
    return {
        "step": _int(m, "step"),
        "version": _int(m, "version"),
        "epoch": _int(m, "epoch"),
        "phase": phase,
        "mode": _str(m, "mode", {"gmm", "uniform", "fixed"}),
        "space": space,
        "components": comps,
        "ranking": _list(m, "ranking"),
        "n_prunes": _int(m, "n_prunes"),  # the records themselves: a prune_history query
        "postponed_prunes": _list(m, "postponed_prunes"),
        "recent_designs": _list(m, "recent_designs"),
        "n_updates": _int(m, "n_updates"),
        **final,
        **({"new_prunes": _new_prunes(m)} if "new_prunes" in m else {}),
    }


def _new_prunes(m: dict) -> list[dict]:
    """The records of the last prunes a state counts: indices n_prunes - len, ..., n_prunes - 1."""
    records, n = _list(m, "new_prunes", 10_000), _int(m, "n_prunes")
    if len(records) > n:
        raise MessageError("out_of_range", f"new_prunes: {len(records)} records, the state counts {n} prunes")
    return [_prune_record(r, i) for i, r in enumerate(records, start=n - len(records))]


def _prune_record(r: Any, index: int) -> dict:
    """One prune record as distribution.jsonl holds it: {"kind": "prune", "index", "step",
    "version", "pruned", "survivors", ...the rest of the prune event}."""
    if not isinstance(r, dict) or r.get("kind") != "prune":
        raise MessageError("bad_type", f"prunes[{index}]: expected a prune record")
    if _int(r, "index") != index:
        raise MessageError("out_of_range", f"prunes[{index}]: index {r['index']}, the records go 0, 1, 2, ...")
    _int(r, "step"), _int(r, "version")
    for field in ("pruned", "survivors"):
        ids = _list(r, field, 10_000)
        if not all(isinstance(c, int) and not isinstance(c, bool) and c >= 0 for c in ids):
            raise MessageError("bad_type", f"prunes[{index}].{field}: expected component ids")
    return r


def _decode_prune_history(m: dict) -> dict:
    """The optimiser's answer to a prunes query: every prune record so far, in index order."""
    return {"prunes": [_prune_record(r, i) for i, r in enumerate(_list(m, "prunes", 10_000))]}


def prune_history(*, prunes: list[dict]) -> dict:
    """The optimiser's answer to a prunes query: every prune record so far, in index order (the
    records distribution.jsonl holds, `{"kind": "prune", "index": i, ...}`)."""
    return {"prunes": prunes}


def metrics(*, step: int, version: int, values: dict) -> dict:
    """The learner's statistics of the update that reached environment step `step`: name ->
    number (NaN: no value this round)."""
    return {"step": step, "version": version, "values": values}


def _decode_metrics(m: dict) -> dict:
    """A metric may be NaN, meaning no value this round (a round without a finished episode has
    no mean return); an infinite one is a fault and is rejected."""
    values = _map(m, "values")
    for k, v in values.items():
        if not isinstance(k, str) or not isinstance(v, (int, float)) or isinstance(v, bool):
            raise MessageError("bad_type", "values: expected name -> number")
        if math.isinf(v):
            raise MessageError("non_finite", f"values: {k[:40]} = {v}")
    return {"step": _int(m, "step"), "version": _int(m, "version"), "values": dict(values)}


def control(*, command: str, reason: str) -> dict:
    """A command to every service of the run ("stop"), with why (its first 2000 characters)."""
    return {"command": command, "reason": reason[:2000]}


def _decode_control(m: dict) -> dict:
    return {"command": _str(m, "command", {"stop"}), "reason": _str(m, "reason", max_len=2000)}


def crash(*, worker: str, signature: str, traceback: str) -> dict:
    """A worker's crash report: the error's signature (its first 2000 characters) and the
    traceback (its last 20000, where the error is)."""
    return {"worker": worker, "signature": signature[:2000], "traceback": traceback[-20000:]}


def _decode_crash(m: dict) -> dict:
    """A worker's last words: the error that is taking it down, where it was raised (the
    signature the learner compares across workers) and the traceback."""
    return {"worker": _str(m, "worker"), "signature": _str(m, "signature", max_len=2000),
            "traceback": _str(m, "traceback", max_len=20000)}


DECODERS: dict[str, Callable[[dict], dict]] = {
    "weights": _decode_weights,
    "round": _decode_round,
    "allocation": _decode_allocation,
    "fragment": _decode_fragment,
    "episode": _decode_episode,
    "eval_request": _decode_eval_request,
    "eval_result": _decode_eval_result,
    "allocation_request": _decode_allocation_request,
    "finish_request": _decode_finish_request,
    "final_report": _decode_final_report,
    "distribution": _decode_distribution,
    "prune_history": _decode_prune_history,
    "metrics": _decode_metrics,
    "control": _decode_control,
    "crash": _decode_crash,
}


CONSTRUCTORS: dict[str, Callable[..., dict]] = {
    "weights": weights,
    "round": round,
    "allocation": allocation,
    "fragment": fragment,
    "episode": episode,
    "eval_request": eval_request,
    "eval_result": eval_result,
    "allocation_request": allocation_request,
    "finish_request": finish_request,
    "final_report": final_report,
    "distribution": distribution,
    "prune_history": prune_history,
    "metrics": metrics,
    "control": control,
    "crash": crash,
}
"""One constructor per message kind (DECODERS holds the same kinds)."""


def _to_wire(value: Any) -> Any:
    if isinstance(value, np.ndarray):
        return pack_array(value)
    if isinstance(value, dict):
        return {k: _to_wire(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_to_wire(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    return value


def encode(kind: str, fields: dict, check: bool = True) -> bytes:
    """Serialise a message; it is decoded once locally so we never send what we would reject.
    `check=False` skips that decode (the receiver still checks everything), for senders whose
    messages are made by code already checked, such as the synthetic workers of a load test."""
    if kind not in DECODERS:
        raise ValueError(f"unknown message kind {kind!r}")
    wire = {"schema": kind, "v": SCHEMA_VERSION, **_to_wire(fields)}
    payload = msgpack.packb(wire, use_bin_type=True)
    if check:
        decode(kind, payload)  # the receivers' full check: size, schema header (fields may not override it), fields
    return payload


def decode(kind: str, payload: bytes) -> dict:
    """Parse and validate a message of `kind`; raises MessageError on anything malformed."""
    if len(payload) > MAX_PAYLOAD_BYTES:
        raise MessageError("too_large", f"{len(payload)} bytes exceeds {MAX_PAYLOAD_BYTES}")
    try:
        raw = msgpack.unpackb(payload, raw=False, strict_map_key=False, max_bin_len=MAX_PAYLOAD_BYTES)
    except Exception as exc:  # msgpack raises several unrelated types
        raise MessageError("not_msgpack", f"cannot unpack: {exc.__class__.__name__}") from None
    if not isinstance(raw, dict):
        raise MessageError("bad_type", "top level is not a map")
    if raw.get("schema") != kind:
        raise MessageError("wrong_schema", f"schema {raw.get('schema')!r}, expected {kind!r}")
    if type(raw.get("v")) is not int or raw["v"] != SCHEMA_VERSION:  # True == 1 == 1.0 in Python
        raise MessageError("wrong_version", f"schema version {raw.get('v')!r}, expected {SCHEMA_VERSION}")
    try:
        return DECODERS[kind](raw)
    except MessageError:
        raise
    except Exception as exc:  # a decoder bug must still reject, never crash a service
        raise MessageError("malformed", f"{exc.__class__.__name__}: {exc}") from None
