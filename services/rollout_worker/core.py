"""Rollout worker core: steps this worker's env slots with a given policy version.

Pure: it takes decoded weights messages and evaluation requests and returns the fields of
the fragment, episode and evaluation-result messages to publish. The Zenoh shell in
`service.py` only moves bytes.
"""

from __future__ import annotations

import time

import numpy as np

from common.cases import CaseSpec, slot_seed
from common.config import RunConfig
from common.ppo import Policy, policy_from_state

ENV_STREAM, NOISE_STREAM = 0, 1


class WorkerCore:
    def __init__(self, worker_id: str, config: RunConfig, case: CaseSpec):
        self.worker_id, self.config, self.case = worker_id, config, case
        self.space = case.design_space
        self.slots = np.zeros(0, np.int32)  # global slot ids this worker steps, ascending
        self.sim = None
        self.generation = -1  # version at which the current slot set was assigned
        self.last_version = -1  # last round stepped
        self.last_output: tuple[dict, list[dict]] | None = None
        self.policy: Policy | None = None
        self.policy_version = -1
        self.eval_cache: dict[int, dict] = {}

    # --- slots -----------------------------------------------------------------------------
    def _take_slots(self, slots: np.ndarray, version: int) -> None:
        """(Re)build the simulator for a new slot set; every slot starts a fresh episode."""
        self.slots = np.array(sorted(int(s) for s in slots), np.int32)
        self.generation = version
        seed = self.config.seed
        env_seeds = [slot_seed(seed, int(s), ENV_STREAM, version) for s in self.slots]
        self.sim = self.case.make_batch(len(self.slots), env_seeds)
        self.noise_rngs = [np.random.default_rng(slot_seed(seed, int(s), NOISE_STREAM, version)) for s in self.slots]
        n = len(self.slots)
        self.slot_epoch = np.full(n, -1)
        self.designs = np.zeros((n, self.space.dim))
        self.components = np.full(n, -1, np.int32)
        self.obs = np.zeros((n, self.case.obs_dim), np.float32)
        self.episode_return = np.zeros(n)
        self.episode_length = np.zeros(n, np.int64)
        self.episode_index = np.zeros(n, np.int64)

    def _apply_allocation(self, epoch: int, designs: np.ndarray, components: np.ndarray) -> None:
        """Slots whose design changed reset; their in-flight episodes are dropped (never reported)."""
        mine_designs, mine_components = designs[self.slots], components[self.slots]
        changed = np.flatnonzero((self.slot_epoch < 0) | (mine_designs != self.designs).any(axis=1)
                                 | (mine_components != self.components))
        self.slot_epoch[:] = epoch
        if changed.size == 0:
            return
        self.designs[changed] = mine_designs[changed]
        self.components[changed] = mine_components[changed]
        self.sim.set_designs(changed, self.designs[changed])
        self.obs[changed] = self.sim.reset(changed)
        self.episode_return[changed] = 0.0
        self.episode_length[changed] = 0

    # --- weights and rounds ----------------------------------------------------------------
    def handle_weights(self, msg: dict) -> None:
        """Adopt a newer policy version; raises ValueError when the tensors do not fit our network."""
        if msg["version"] <= self.policy_version:
            return
        try:
            self.policy = policy_from_state(msg, self.case.obs_dim, self.space.dim, self.case.act_dim,
                                            self.config.ppo)
        except (RuntimeError, KeyError, ValueError) as exc:
            raise ValueError(f"weights v{msg['version']} do not fit this case's network: {exc}") from None
        self.policy_version = msg["version"]

    def handle_round(self, msg: dict) -> tuple[dict, list[dict]] | None:
        """Step this worker's slots for the round in `msg`; returns (fragment, episodes), or None
        when the round does not involve this worker or its weights have not arrived yet (the
        caller keeps the round and retries). A repeated round returns the cached output."""
        version = msg["version"]
        if version == self.last_version:
            return self.last_output
        if version < self.last_version or version != self.policy_version:
            return None
        slots = msg["assignment"].get(self.worker_id)
        if slots is None or len(slots) == 0:
            self.last_version, self.last_output = version, None
            return None
        if self.sim is None or not np.array_equal(np.sort(slots), self.slots):
            self._take_slots(slots, version)
        alloc = msg["allocation"]
        self._apply_allocation(alloc["epoch"], alloc["designs"], alloc["components"])
        output = self._rollout(version, alloc["epoch"], msg["n_steps"])
        self.last_version, self.last_output = version, output
        return output

    def _rollout(self, version: int, epoch: int, T: int) -> tuple[dict, list[dict]]:
        n, obs_dim, act_dim = len(self.slots), self.case.obs_dim, self.case.act_dim
        designs_norm = self.space.normalise(self.designs).astype(np.float32)
        noise = np.stack([rng.standard_normal((T, act_dim)) for rng in self.noise_rngs], axis=1)
        buf_obs = np.zeros((T, n, obs_dim), np.float32)
        buf_actions = np.zeros((T, n, act_dim), np.float32)
        buf_logprobs = np.zeros((T, n), np.float32)
        buf_rewards = np.zeros((T, n), np.float64)
        buf_term = np.zeros((T, n), bool)
        buf_trunc = np.zeros((T, n), bool)
        buf_values = np.zeros((T, n), np.float32)
        buf_bootstrap = np.zeros((T, n), np.float32)
        episode_returns: list[float] = []
        episodes: list[dict] = []
        policy_s = sim_s = 0.0
        for t in range(T):
            t0 = time.perf_counter()
            actions, logprobs, values = self._act(self.obs, designs_norm, noise[t])
            t1 = time.perf_counter()
            buf_obs[t], buf_actions[t], buf_logprobs[t], buf_values[t] = self.obs, actions, logprobs, values
            next_obs, rewards, terminated, truncated, final_obs = self.sim.step(np.clip(actions, -1.0, 1.0))
            t2 = time.perf_counter()
            policy_s, sim_s = policy_s + (t1 - t0), sim_s + (t2 - t1)
            buf_rewards[t], buf_term[t], buf_trunc[t] = rewards, terminated, truncated
            if truncated.any():  # time limit: bootstrap from where the episode would have continued
                cut = np.flatnonzero(truncated & ~terminated)
                buf_bootstrap[t, cut] = self._value(final_obs, designs_norm)[cut]
            self.episode_return += rewards
            self.episode_length += 1
            for i in np.flatnonzero(terminated | truncated):
                episode_returns.append(float(self.episode_return[i]))
                episodes.append({
                    "worker": self.worker_id, "slot": int(self.slots[i]), "index": int(self.episode_index[i]),
                    "epoch": epoch, "version": version, "component": int(self.components[i]),
                    "design": self.designs[i].astype(np.float64), "return": float(self.episode_return[i]),
                    "length": int(self.episode_length[i]),
                })
                self.episode_index[i] += 1
                self.episode_return[i], self.episode_length[i] = 0.0, 0
            self.obs = next_obs
        fragment = {
            "worker": self.worker_id, "version": version, "epoch": epoch,
            "n_steps": T, "n_slots": n, "obs_dim": obs_dim, "act_dim": act_dim, "design_dim": self.space.dim,
            "slots": self.slots, "designs": designs_norm, "obs": buf_obs, "actions": buf_actions,
            "logprobs": buf_logprobs, "rewards": buf_rewards, "terminations": buf_term, "truncations": buf_trunc,
            "values": buf_values, "bootstrap_values": buf_bootstrap,
            "last_values": self._value(self.obs, designs_norm).astype(np.float32),
            "episode_returns": np.array(episode_returns, np.float64),
            "sim_s": sim_s, "policy_s": policy_s,
        }
        return fragment, episodes

    # Network passes are padded to all n_env slots, each at its global index: the batch then has
    # the same shape on every worker, so a slot's floats do not depend on how many workers share
    # the run (a matrix product's rounding can depend on its row count).
    def _pad(self, rows: np.ndarray) -> np.ndarray:
        full = np.zeros((self.config.n_env, *rows.shape[1:]), rows.dtype)
        full[self.slots] = rows
        return full

    def _act(self, obs, designs_norm, noise):
        a, lp, v = self.policy.act(self._pad(obs), self._pad(designs_norm), self._pad(noise))
        return a[self.slots], lp[self.slots], v[self.slots]

    def _value(self, obs, designs_norm):
        return self.policy.value(self._pad(obs), self._pad(designs_norm))[self.slots]

    # --- evaluation ------------------------------------------------------------------------
    def handle_eval(self, request: dict) -> dict | None:
        """Run this worker's share of an evaluation with deterministic actions (the policy mean)."""
        if request["request"] in self.eval_cache:
            return self.eval_cache[request["request"]]
        items = request["assignment"].get(self.worker_id)
        if items is None or len(items) == 0 or self.policy_version != request["version"]:
            return None  # not ours, or our weights are not that version yet (the caller retries)
        returns, lengths = evaluate_designs(self.case, self.policy, request["designs"][items], request["seeds"][items],
                                            rows=items, n_rows=len(request["designs"]))
        result = {"request": request["request"], "worker": self.worker_id, "n_items": len(items),
                  "items": items.astype(np.int32), "returns": returns, "lengths": lengths}
        self.eval_cache = {request["request"]: result}
        return result


def evaluate_designs(case: CaseSpec, policy: Policy, designs: np.ndarray, seeds: np.ndarray,
                     rows: np.ndarray | None = None, n_rows: int | None = None):
    """One deterministic episode per (design, seed); returns (returns, lengths). With `rows`, the
    network sees a batch of `n_rows` with these designs at those rows (see WorkerCore._pad)."""
    k = len(designs)
    rows = np.arange(k) if rows is None else rows
    n_rows = k if n_rows is None else n_rows

    def pad(x):
        full = np.zeros((n_rows, *x.shape[1:]), x.dtype)
        full[rows] = x
        return full

    sim = case.make_batch(k, [int(s) for s in seeds])
    idx = np.arange(k)
    sim.set_designs(idx, designs)
    obs = sim.reset(idx)
    designs_norm = case.design_space.normalise(designs).astype(np.float32)
    returns, lengths = np.zeros(k), np.zeros(k, np.int32)
    running = np.ones(k, bool)
    for _ in range(case.episode_steps):
        actions = policy.act(pad(obs), pad(designs_norm), None)[0][rows]
        obs, rewards, terminated, truncated, _ = sim.step(np.clip(actions, -1.0, 1.0))
        returns += np.where(running, rewards, 0.0)
        lengths += running
        running &= ~(terminated | truncated)
        if not running.any():
            break
    return returns, lengths
