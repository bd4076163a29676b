"""Learner core: paces the run, assembles each on-policy batch from fragments, runs PPO.

Pure: the service shell asks it for the round plan (given the live workers and the
allocation the optimiser returned), feeds it decoded fragments and calls `update` once the
batch is complete. Every batch holds exactly `n_steps x n_env` transitions of one policy
version, ordered by slot id, so the update does not depend on which worker sent what or when.
"""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import torch

from common.atomic_io import atomic_torch_save
from common.cases import CaseSpec
from common.config import RunConfig
from common.partition import assign_slots
from common.ppo import PPOLearner, RolloutBatch


class FragmentRejected(Exception):
    def __init__(self, reason: str, detail: str):
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


class LearnerCore:
    def __init__(self, config: RunConfig, case: CaseSpec):
        self.config, self.case = config, case
        self.ppo = PPOLearner(case.obs_dim, case.design_space.dim, case.act_dim, config.n_env, config.ppo,
                              total_updates=config.num_rounds, seed=config.seed)
        self.version = 0  # policy version = PPO updates done = index of the next round
        self.step = 0  # environment steps consumed by updates
        self.episodes = 0  # complete episodes seen in fragments
        self.plan: dict | None = None
        self.fragments: dict[str, dict] = {}
        self.recent_returns: list[float] = []
        self.started = time.monotonic()

    @property
    def finished(self) -> bool:
        return self.step >= self.config.total_steps

    # --- a round ---------------------------------------------------------------------------
    def weights_message(self) -> dict:
        """The current policy version: weights and observation-normaliser statistics."""
        state = self.ppo.policy_state()
        return {"version": self.version, "tensors": {k: v.astype(np.float32) for k, v in state["tensors"].items()},
                "obs_mean": state["obs_mean"], "obs_var": state["obs_var"]}

    def plan_round(self, workers: list[str], allocation: dict) -> dict:
        """The round message: steps per slot, the allocation in force, the slot assignment."""
        if not workers:
            raise ValueError("no live workers to assign slots to")
        if allocation["n_env"] != self.config.n_env:
            raise ValueError(f"allocation has {allocation['n_env']} slots, run has n_env={self.config.n_env}")
        self.plan = {
            "version": self.version,
            "n_steps": self.config.round_steps(self.version),
            "assignment": assign_slots(workers, self.config.n_env),
            "allocation": {"epoch": allocation["epoch"], "valid_from_version": allocation["valid_from_version"],
                           "n_env": allocation["n_env"], "designs": allocation["designs"],
                           "components": allocation["components"]},
        }
        self.fragments = {}
        return self.plan

    def add_fragment(self, frag: dict) -> None:
        """Accept a fragment of the current round or raise FragmentRejected with a reason."""
        plan = self.plan
        if plan is None:
            raise FragmentRejected("no_round", "no round in progress")
        if frag["version"] != plan["version"]:
            reason = "stale_version" if frag["version"] < plan["version"] else "future_version"
            raise FragmentRejected(reason, f"version {frag['version']}, round is {plan['version']}")
        if frag["epoch"] != plan["allocation"]["epoch"]:
            raise FragmentRejected("wrong_epoch", f"epoch {frag['epoch']}, round uses {plan['allocation']['epoch']}")
        expected = plan["assignment"].get(frag["worker"])
        if expected is None or not np.array_equal(frag["slots"], expected):
            raise FragmentRejected("wrong_slots", f"worker {frag['worker']} sent slots {frag['slots'].tolist()}")
        if frag["worker"] in self.fragments:
            raise FragmentRejected("duplicate", f"second fragment from {frag['worker']} for version {frag['version']}")
        shapes = (frag["obs"].shape[0], frag["obs"].shape[2], frag["actions"].shape[2], frag["designs"].shape[1])
        if shapes != (plan["n_steps"], self.case.obs_dim, self.case.act_dim, self.case.design_space.dim):
            raise FragmentRejected("bad_shape", f"fragment shapes do not match the round ({plan['n_steps']} steps)")
        self.fragments[frag["worker"]] = frag

    @property
    def round_complete(self) -> bool:
        return self.plan is not None and set(self.fragments) == set(self.plan["assignment"])

    def missing_workers(self) -> list[str]:
        return sorted(set(self.plan["assignment"]) - set(self.fragments)) if self.plan else []

    def update(self) -> dict:
        """PPO on the completed batch; returns the metrics of this update."""
        if not self.round_complete:
            raise RuntimeError("round is not complete")
        frags = sorted(self.fragments.values(), key=lambda f: int(f["slots"][0]))
        cat = lambda name, axis: np.concatenate([f[name] for f in frags], axis=axis)  # noqa: E731
        batch = RolloutBatch(
            obs=cat("obs", 1), designs=cat("designs", 0), actions=cat("actions", 1), logprobs=cat("logprobs", 1),
            rewards=cat("rewards", 1), terminations=cat("terminations", 1), truncations=cat("truncations", 1),
            values=cat("values", 1), bootstrap_values=cat("bootstrap_values", 1), last_values=cat("last_values", 0))
        stats = self.ppo.update(batch)
        round_returns = [r for f in frags for r in f["episode_returns"].tolist()]
        self.recent_returns = (self.recent_returns + round_returns)[-100:]
        self.episodes += len(round_returns)
        self.step += batch.num_steps * batch.num_slots
        self.version += 1
        self.plan, self.fragments = None, {}
        elapsed = max(time.monotonic() - self.started, 1e-9)
        return {
            **stats,
            "episodes": float(self.episodes),
            "episodes_this_round": float(len(round_returns)),
            "mean_return_round": float(np.mean(round_returns)) if round_returns else float("nan"),
            "mean_return_100": float(np.mean(self.recent_returns)) if self.recent_returns else float("nan"),
            "mean_reward": float(batch.rewards.mean()),
            "worker_sim_s": float(sum(f["sim_s"] for f in frags)),
            "worker_policy_s": float(sum(f["policy_s"] for f in frags)),
            "steps_per_s": self.step / elapsed,
            "wall_time_s": elapsed,
        }

    # --- checkpoints -----------------------------------------------------------------------
    def checkpoint(self, path: Path) -> None:
        state = {"ppo": self.ppo.state_dict(), "version": self.version, "step": self.step,
                 "episodes": self.episodes, "recent_returns": self.recent_returns,
                 "torch_rng": torch.get_rng_state(), "config": self.config.to_dict()}
        atomic_torch_save(state, path)

    def load_checkpoint(self, path: Path) -> None:
        state = torch.load(path, weights_only=False)
        self.ppo.load_state_dict(state["ppo"])
        self.version, self.step, self.episodes = state["version"], state["step"], state["episodes"]
        self.recent_returns = list(state["recent_returns"])
        torch.set_rng_state(state["torch_rng"])

