"""Rollout worker core: steps this worker's env slots with a given policy version.

Pure: it takes decoded weights messages and evaluation requests and returns the fields of
the fragment, episode and evaluation-result messages to publish. The Zenoh shell in
`service.py` only moves bytes.
"""

from __future__ import annotations

import time
from collections.abc import Iterator

import numpy as np

from coaegis.common import messages
from coaegis.common.cases import ENV_STREAM, NOISE_STREAM, CaseSpec, identity_differences, slot_seed
from coaegis.common.config import RunConfig
from coaegis.common.numpy_policy import Policy, policy_from_state
from coaegis.common.rollout import ROLLOUT_ARRAYS
from coaegis.common.timeline import WORKER_PHASES, PhaseClock, take_sim_seconds


class CaseMismatch(ValueError):
    """The learner's case differs from this worker's (another plugin version, design space, ...)."""


class SimPool:
    """Batched simulators kept for reuse, by slot count, so that a worker builds a case's model
    once per batch size instead of once per allocation epoch and evaluation (a glider model takes
    seconds to compile from MJCF; reused, its designs are written in place).

    Only simulators whose class sets `reusable = True` are kept: their contract is that
    reseeding every slot and setting every slot's design before a reset leaves them exactly as
    a fresh batch with those seeds and designs (tests/test_glider_model.py holds the glider to it).
    """

    def __init__(self, case: CaseSpec, reuse: bool = True, max_spare: int = 4):
        self.case, self.reuse, self.max_spare = case, reuse, max_spare
        self.spare: list = []  # most recently returned last
        self.built = 0  # simulators made from scratch

    def take(self, n: int, seeds: list[int]):
        """A simulator of n slots seeded with `seeds` (one per slot); set every slot's design next."""
        for i in range(len(self.spare) - 1, -1, -1):
            if self.spare[i].n_slots == n:
                sim = self.spare.pop(i)
                sim.reseed(np.arange(n), seeds)
                return sim
        self.built += 1
        return self.case.make_batch(n, seeds)

    def give(self, sim) -> None:
        """Return a simulator no longer stepped."""
        if self.reuse and getattr(sim, "reusable", False):
            self.spare.append(sim)
            del self.spare[:-self.max_spare]


class SlotGroup:
    """Slots that joined this worker together, stepped by one batched simulator.

    Every slot of a group starts a fresh episode when the group is made, from a seed that
    depends only on (run seed, slot, epoch, the version it was made at), so where a slot runs
    never changes what it does. Rows that leave the worker mid-epoch stay in the simulator but
    are no longer stepped for a round or reported (they end with the epoch).

    `reported` says, per row, whether the running episode will be reported when it ends: only
    episodes that start with at least the episode limit left in the epoch are, so whether one
    is reported is settled before its outcome is known (see `WorkerCore._rollout`).
    """

    def __init__(self, worker: "WorkerCore", slots: np.ndarray, alloc: dict, version: int, steps_left: int):
        case, seed = worker.case, worker.config.seed
        generation = alloc["epoch"] if version == alloc["valid_from_version"] else 1_000_000 + version
        self.slots = np.array(sorted(int(x) for x in slots), np.int32)
        n = len(self.slots)
        self.sim = worker.sims.take(n, [slot_seed(seed, int(x), ENV_STREAM, generation) for x in self.slots])
        self.designs = alloc["designs"][self.slots].astype(np.float64)
        self.components = alloc["components"][self.slots].astype(np.int32)
        rows = np.arange(n)
        self.sim.set_designs(rows, self.designs)
        self.obs = self.sim.reset(rows)
        self.designs_norm = worker.space.normalise(self.designs).astype(np.float32)
        self.episode_return = np.zeros(n)
        self.episode_length = np.zeros(n, np.int64)
        self.active = np.ones(n, bool)
        self.reported = np.full(n, steps_left >= case.episode_steps)


class WorkerCore:
    def __init__(self, worker_id: str, config: RunConfig, case: CaseSpec, reuse_sims: bool = True):
        self.worker_id, self.config, self.case = worker_id, config, case
        self.space = case.design_space
        self.sims = SimPool(case, reuse=reuse_sims)
        self._groups: list[SlotGroup] = []
        self.epoch = -1
        self.incarnation = ""  # the learner process whose versions we follow
        self.done: dict[int, set[int]] = {}  # version -> slots already stepped for it
        self.outputs: dict[tuple[int, tuple[int, ...]], tuple[dict, list[dict]]] = {}
        self.episode_index: dict[int, int] = {}
        self.policy: Policy | None = None
        self.policy_version = -1
        self.eval_cache: dict[int, dict] = {}
        self.clock = PhaseClock(WORKER_PHASES)  # sent with every fragment, see common.timeline

    @property
    def groups(self) -> list[SlotGroup]:
        return self._groups

    @groups.setter
    def groups(self, groups: list[SlotGroup]) -> None:
        """Replacing the groups hands the simulators of those dropped back to the pool."""
        kept = {id(g) for g in groups}
        for g in self._groups:
            if id(g) not in kept:
                self.sims.give(g.sim)
        self._groups = groups

    @property
    def slots(self) -> np.ndarray:
        """Global slot ids this worker currently steps."""
        active = [g.slots[g.active] for g in self.groups]
        return np.sort(np.concatenate(active)) if active else np.zeros(0, np.int32)

    def _follow(self, incarnation: str) -> None:
        """A restarted learner (resumed from a checkpoint) counts versions again from there."""
        if incarnation != self.incarnation:
            self.incarnation, self.policy_version, self.policy = incarnation, -1, None
            self.groups, self.epoch, self.done, self.outputs = [], -1, {}, {}

    # --- weights and rounds ----------------------------------------------------------------
    def handle_weights(self, msg: dict) -> None:
        """Adopt a newer policy version; raises CaseMismatch when the learner runs another case (or
        another version of it) than this worker, ValueError when the tensors do not fit our network."""
        differences = identity_differences(msg["case"], self.case.identity())
        if differences:
            raise CaseMismatch(f"this worker's case is not the run's: {'; '.join(differences)}")
        self._follow(msg["incarnation"])
        if msg["version"] <= self.policy_version:
            return
        try:
            self.policy = policy_from_state(msg, self.case.obs_dim, self.space.dim, self.case.act_dim,
                                            self.config.ppo)
        except (RuntimeError, KeyError, ValueError) as exc:
            raise ValueError(f"weights v{msg['version']} do not fit this case's network: {exc}") from None
        self.policy_version = msg["version"]

    def handle_round(self, msg: dict) -> list[tuple[dict, list[dict]]] | None:
        """Step the slots this round assigns to us and names missing that we have not stepped for
        its version yet. (A slot of a lost worker may come to us already in the batch; stepping
        it again would make our piece a duplicate the learner rejects, and the round would stall.)

        Returns a list of (fragment, episodes) — one per piece of work, a repeated round gives
        again the cached pieces that hold a slot it names missing — or None while the round's
        weights have not arrived (the caller keeps the round and retries)."""
        if msg["incarnation"] != self.incarnation or msg["version"] != self.policy_version:
            return None
        version, alloc = msg["version"], msg["allocation"]
        target = {int(x) for x in msg["assignment"].get(self.worker_id, ())}
        missing = {int(x) for x in msg["missing"]}
        done = self.done.setdefault(version, set())
        for old in [v for v in self.done if v < version]:
            del self.done[old]
            self.outputs = {k: o for k, o in self.outputs.items() if k[0] >= version}
        if alloc["epoch"] != self.epoch or (version == alloc["valid_from_version"] and not done):
            self.groups, self.epoch = [], alloc["epoch"]  # every slot restarts at an epoch start
        todo = sorted((target - done) & missing)
        if todo:
            steps_left = self.config.epoch_steps_left(alloc["valid_from_version"], version)
            with self.clock.timing("design"):
                self._regroup(np.array(todo, np.int32), alloc, version, steps_left, first_piece=not done)
            output = self._rollout(version, alloc["epoch"], msg["n_steps"], np.array(todo, np.int32), steps_left)
            self.outputs[(version, tuple(todo))] = output
            done.update(todo)
        return [o for k, o in sorted(self.outputs.items())
                if k[0] == version and set(k[1]) <= target and not missing.isdisjoint(k[1])]

    def _regroup(self, todo: np.ndarray, alloc: dict, version: int, steps_left: int, first_piece: bool) -> None:
        """Make every slot in `todo` an active row of some group; deactivate rows no longer ours."""
        wanted = set(todo.tolist())
        if first_piece:  # a normal round: what we hold and what we are given must match
            for g in self.groups:
                g.active &= np.isin(g.slots, todo)
        held = {int(x) for g in self.groups for x in g.slots[g.active]}
        new = sorted(wanted - held)
        if new:
            group = SlotGroup(self, np.array(new, np.int32), alloc, version, steps_left)
            take_sim_seconds(group.sim)  # its first resets are part of making it
            self.groups.append(group)

    def _rollout(self, version: int, epoch: int, T: int, todo: np.ndarray,
                 steps_left: int) -> tuple[dict, list[dict]]:
        """Step every active row of the groups holding `todo` for T steps with policy `version`.

        `steps_left` counts the epoch's steps from this round's first. An episode still running
        when the epoch ends is cut (the learner bootstraps it) and never reported, so reporting
        every episode that ends would over-represent short ones, such as early crashes, among
        those that start mid-epoch. An episode is reported only if it started with at least the
        episode limit left in the epoch, which it then certainly finishes."""
        groups = [g for g in self.groups if np.isin(g.slots[g.active], todo).any()]
        order = np.concatenate([g.slots[g.active] for g in groups])
        if not np.array_equal(np.sort(order), todo):
            raise RuntimeError(f"worker groups {order.tolist()} do not match the work {todo.tolist()}")
        n, obs_dim, act_dim = len(order), self.case.obs_dim, self.case.act_dim
        # Action noise per (slot, version): a slot's actions do not depend on the worker it runs on.
        noise = np.stack([np.random.default_rng(slot_seed(self.config.seed, int(x), NOISE_STREAM, version))
                          .standard_normal((T, act_dim)) for x in order], axis=1)
        designs_norm = np.concatenate([g.designs_norm[g.active] for g in groups])
        sizes = {"T": T, "n": n, "obs_dim": obs_dim, "act_dim": act_dim, "design_dim": self.space.dim}
        buf = {a.name: np.zeros(a.resolve(sizes), a.dtype) for a in ROLLOUT_ARRAYS if a.per_step}
        episodes = []  # the episode messages; the fragment's episode arrays are read off them
        bounds = np.cumsum([0] + [int(g.active.sum()) for g in groups])
        policy_s = sim_s = 0.0
        clock = time.perf_counter
        started = clock()
        for t in range(T):
            t0 = clock()
            obs = np.concatenate([g.obs[g.active] for g in groups])
            actions, logprobs, values = self._act(order, obs, designs_norm, noise[t])
            policy_s += clock() - t0
            buf["obs"][t], buf["actions"][t], buf["logprobs"][t], buf["values"][t] = obs, actions, logprobs, values
            finals = []
            for g, lo, hi in zip(groups, bounds[:-1], bounds[1:]):
                full = np.zeros((len(g.slots), act_dim))
                full[g.active] = np.clip(actions[lo:hi], -1.0, 1.0)
                t1 = clock()
                g.obs, rewards, terminated, truncated, final_obs = g.sim.step(full)
                sim_s += clock() - t1
                buf["rewards"][t, lo:hi] = rewards[g.active]
                buf["terminations"][t, lo:hi] = terminated[g.active]
                buf["truncations"][t, lo:hi] = truncated[g.active]
                finals.append(final_obs[g.active])
                g.episode_return += rewards
                g.episode_length += 1
                ended = terminated | truncated
                for i in np.flatnonzero(ended & g.active & g.reported):
                    slot = int(g.slots[i])
                    index = self.episode_index.get(slot, 0)
                    self.episode_index[slot] = index + 1
                    episodes.append(messages.episode(
                        worker=self.worker_id, slot=slot, index=index, epoch=epoch, version=version,
                        component=int(g.components[i]), design=g.designs[i].astype(np.float64),
                        return_=float(g.episode_return[i]), length=int(g.episode_length[i])))
                g.episode_return[ended] = 0.0
                g.episode_length[ended] = 0
                g.reported[ended] = steps_left - (t + 1) >= self.case.episode_steps
            cut = buf["truncations"][t] & ~buf["terminations"][t]
            if cut.any():  # time limit: bootstrap from where the episode would have continued
                t0 = clock()
                buf["bootstrap_values"][t, cut] = self._value(order, np.concatenate(finals), designs_norm)[cut]
                policy_s += clock() - t0
        t0 = clock()
        last_obs = np.concatenate([g.obs[g.active] for g in groups])
        last_values = self._value(order, last_obs, designs_norm).astype(np.float32)
        policy_s += clock() - t0
        self._account_rollout(groups, clock() - started, sim_s, policy_s)
        # Ship the slots in ascending order.
        perm = np.argsort(order, kind="stable")
        fragment = messages.fragment(
            worker=self.worker_id, incarnation=self.incarnation, version=version, epoch=epoch,
            slots=order[perm].astype(np.int32), designs=designs_norm[perm], last_values=last_values[perm],
            **{name: a[:, perm] for name, a in buf.items()},
            episode_slots=[e["slot"] for e in episodes], episode_indices=[e["index"] for e in episodes],
            episode_returns=[e["return"] for e in episodes], episode_lengths=[e["length"] for e in episodes],
            sim_s=sim_s, policy_s=policy_s, timeline=self.clock.take(rest="wait"))
        return fragment, episodes

    def _account_rollout(self, groups: list[SlotGroup], wall_s: float, sim_s: float, policy_s: float) -> None:
        """Split a rollout's wall time into the clock's phases: the simulators' own (MuJoCo,
        aerodynamics, resets), the rest of their steps (env), the policy and our bookkeeping."""
        inside = {}
        for g in groups:
            for phase, seconds in take_sim_seconds(g.sim).items():
                inside[phase] = inside.get(phase, 0.0) + seconds
        for phase, seconds in inside.items():
            self.clock.add(phase, seconds)
        self.clock.add("env", max(0.0, sim_s - sum(inside.values())))
        self.clock.add("policy", policy_s)
        self.clock.add("rollout", max(0.0, wall_s - sim_s - policy_s))

    # Network passes are padded to all n_env slots, each at its global index (see _pad).
    def _act(self, slots, obs, designs_norm, noise):
        n = self.config.algorithm.n_env
        a, lp, v = self.policy.act(_pad(slots, obs, n), _pad(slots, designs_norm, n), _pad(slots, noise, n))
        return a[slots], lp[slots], v[slots]

    def _value(self, slots, obs, designs_norm):
        n = self.config.algorithm.n_env
        return self.policy.value(_pad(slots, obs, n), _pad(slots, designs_norm, n))[slots]

    # --- evaluation ------------------------------------------------------------------------
    def handle_eval(self, request: dict) -> Iterator[dict]:
        """Run this worker's share of an evaluation with deterministic actions (the policy mean),
        yielding a result per block of the request as soon as it is flown, so that the optimiser
        and the learner see a long evaluation progress. Block b holds the request's items
        b*B .. (b+1)*B - 1 (B = eval_block(n_env)), and the network sees each at its row of a
        B-row batch: an item's result then depends neither on the worker count nor on the
        request's size.
        Yields nothing when the share is not ours or our weights are not that version yet (the
        caller retries); a request asked again yields the results it gave."""
        if request["request"] in self.eval_cache:
            yield from self.eval_cache[request["request"]]
            return
        items = request["assignment"].get(self.worker_id)
        if items is None or len(items) == 0 or self.policy_version != request["version"] \
                or request["incarnation"] != self.incarnation:
            return
        n = eval_block(self.config.algorithm.n_env)
        results = []
        for block in np.unique(items // n):
            chunk = items[items // n == block]
            with self.clock.timing("eval"):
                returns, lengths = evaluate_designs(self.case, self.policy, request["designs"][chunk],
                                                    request["seeds"][chunk], rows=chunk - block * n, n_rows=n,
                                                    sims=self.sims)
            results.append(messages.eval_result(request=request["request"], worker=self.worker_id,
                                                items=chunk.astype(np.int32), returns=returns, lengths=lengths))
            yield results[-1]
        self.eval_cache = {request["request"]: results}


def _pad(rows: np.ndarray, x: np.ndarray, n_rows: int) -> np.ndarray:
    """x's rows placed at `rows` of an n_rows batch of zeros. A network pass sees the same batch
    shape whatever share of it is ours, so a row's floats do not depend on how many workers share
    the run or how big a request is (a matrix product's rounding can depend on its row count)."""
    full = np.zeros((n_rows, *x.shape[1:]), x.dtype)
    full[rows] = x
    return full


EVAL_BLOCK_MIN = 128  # items: in smaller blocks the per-step overhead of the network pass and the simulator dominates


def eval_block(n_env: int) -> int:
    """Items per block of an evaluation request: a training batch (n_env), and at least
    EVAL_BLOCK_MIN. A glider block of 128 missions takes about half a minute on one core."""
    return max(n_env, EVAL_BLOCK_MIN)


def evaluate_designs(case: CaseSpec, policy: Policy, designs: np.ndarray, seeds: np.ndarray,
                     rows: np.ndarray | None = None, n_rows: int | None = None, sims: SimPool | None = None):
    """One deterministic episode per (design, seed); returns (returns, lengths). With `rows`, the
    network sees a batch of `n_rows` with these designs at those rows (see _pad).
    With `sims`, the simulator comes from (and goes back to) that pool."""
    k = len(designs)
    rows = np.arange(k) if rows is None else rows
    n_rows = k if n_rows is None else n_rows

    sim = sims.take(k, [int(s) for s in seeds]) if sims is not None else case.make_batch(k, [int(s) for s in seeds])
    idx = np.arange(k)
    sim.set_designs(idx, designs)
    obs = sim.reset(idx)
    designs_norm = case.design_space.normalise(designs).astype(np.float32)
    returns, lengths = np.zeros(k), np.zeros(k, np.int32)
    running = np.ones(k, bool)
    for _ in range(case.episode_steps):
        actions = policy.act(_pad(rows, obs, n_rows), _pad(rows, designs_norm, n_rows), None)[0][rows]
        obs, rewards, terminated, truncated, _ = sim.step(np.clip(actions, -1.0, 1.0))
        returns += np.where(running, rewards, 0.0)
        lengths += running
        running &= ~(terminated | truncated)
        if not running.any():
            break
    if sims is not None:
        sims.give(sim)
    return returns, lengths
