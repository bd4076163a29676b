"""Learner core: paces the run, assembles each on-policy batch from fragments, runs PPO.

Pure: the service shell asks it for the round plan (given the live workers and the
allocation the optimiser returned), feeds it decoded fragments and calls `update` once the
batch is complete. Every batch holds exactly `n_steps x n_env` transitions of one policy
version, ordered by slot id, so the update does not depend on which worker sent what or when.

Workers may come and go: a round's assignment is revised when a worker holding unfinished
slots is lost (its slots go to the live workers and restart there), and fragments are
accepted per slot, first come first served, from any worker the slot was assigned to in
this round.
"""

from __future__ import annotations

import secrets
import time
from pathlib import Path

import numpy as np
import torch

from coaegis.common import messages
from coaegis.common import checkpoint
from coaegis.common.cases import CaseSpec
from coaegis.common.config import RunConfig
from coaegis.common.partition import rebalance
from coaegis.common.ppo import PPOLearner
from coaegis.common.rollout import ROLLOUT_ARRAYS, RolloutBatch

_EPISODE_FIELDS = ("episode_slots", "episode_indices", "episode_returns", "episode_lengths")


class FragmentRejected(Exception):
    def __init__(self, reason: str, detail: str):
        super().__init__(f"{reason}: {detail}")
        self.reason = reason


class LearnerCore:
    def __init__(self, config: RunConfig, case: CaseSpec):
        self.config, self.case = config, case
        self.ppo = PPOLearner(case.obs_dim, case.design_space.dim, case.act_dim, config.algorithm.n_env, config.ppo,
                              total_updates=config.num_rounds, seed=config.seed)
        self.incarnation = secrets.token_hex(4)  # new on every start, so workers notice a resume
        self.version = 0  # policy version = PPO updates done = index of the next round
        self.step = 0  # environment steps consumed by updates
        self.episodes = 0  # complete episodes seen in accepted fragments
        self.epoch_episodes: dict[str, list] = {f: [] for f in _EPISODE_FIELDS}
        self.episodes_epoch = -1  # allocation epoch the buffered episodes belong to
        self.assignment: dict[str, np.ndarray] = {}  # last round's, for sticky rebalancing
        self.plan: dict | None = None
        self.ever_assigned: dict[str, set[int]] = {}  # this round: worker -> every slot it was given
        self.pieces: list[dict] = []
        self.round_timelines: dict[str, dict[str, float]] = {}  # worker -> seconds per phase, last round
        self.done = np.zeros(config.algorithm.n_env, bool)
        self.recent_returns: list[float] = []
        self.started = time.monotonic()

    @property
    def finished(self) -> bool:
        return self.step >= self.config.algorithm.total_steps

    # --- a round ---------------------------------------------------------------------------
    def weights_message(self) -> dict:
        """The current policy version: weights and observation-normaliser statistics."""
        state = self.ppo.policy_state()
        return messages.weights(version=self.version, incarnation=self.incarnation, tensors=state["tensors"],
                                action_std=state["action_std"], action_log_std=state["action_log_std"],
                                obs_mean=state["obs_mean"], obs_var=state["obs_var"], case=self.case.identity())

    def episodes_message(self) -> dict:
        """Complete episodes of the current allocation epoch, for the optimiser's update."""
        return {"epoch": max(self.episodes_epoch, 0),
                **{f: np.array(v, dtype=np.int64 if f == "episode_indices" else
                               np.float64 if f == "episode_returns" else np.int32)
                   for f, v in self.epoch_episodes.items()}}

    def plan_round(self, workers: list[str], allocation: dict) -> dict:
        """The round message: steps per slot, the allocation in force, the slot assignment, and
        the workers it waits for (here all of them; see round_message)."""
        if not workers:
            raise ValueError("no live workers to assign slots to")
        if allocation["n_env"] != self.config.algorithm.n_env:
            raise ValueError(f"allocation has {allocation['n_env']} slots, run has n_env={self.config.algorithm.n_env}")
        if allocation["epoch"] != self.episodes_epoch:
            self.epoch_episodes = {f: [] for f in _EPISODE_FIELDS}
            self.episodes_epoch = allocation["epoch"]
        self.assignment = rebalance(self.assignment, workers, self.config.algorithm.n_env)
        self.plan = messages.round(
            version=self.version, incarnation=self.incarnation, revision=0,
            n_steps=self.config.round_steps(self.version),
            assignment=dict(self.assignment),
            waiting_for=sorted(self.assignment),
            missing=np.arange(self.config.algorithm.n_env, dtype=np.int32),
            allocation=messages.allocation(epoch=allocation["epoch"], valid_from_version=allocation["valid_from_version"],
                                           designs=allocation["designs"], components=allocation["components"]),
        )
        self.ever_assigned = {w: set(s.tolist()) for w, s in self.assignment.items()}
        self.pieces, self.done = [], np.zeros(self.config.algorithm.n_env, bool)
        return self.plan

    def reassign(self, workers: list[str]) -> dict | None:
        """A worker was lost: give every unfinished slot of a worker that is gone to the live
        ones (least loaded first) and return the revised round, or None if nothing changed."""
        plan = self.plan
        if plan is None or not workers:
            return None
        live = set(workers)
        orphaned = [s for w, slots in plan["assignment"].items() if w not in live
                    for s in slots.tolist() if not self.done[s]]
        if not orphaned:
            return None
        kept = {w: s for w, s in plan["assignment"].items() if w in live}
        revised = rebalance(kept, workers, self.config.algorithm.n_env) if kept else rebalance({}, workers,
                                                                                               self.config.algorithm.n_env)
        plan["assignment"] = revised
        plan["revision"] += 1
        self.assignment = revised
        for w, slots in revised.items():
            self.ever_assigned.setdefault(w, set()).update(slots.tolist())
        plan["waiting_for"], plan["missing"] = self.missing_workers(), self.missing_slots()
        return plan

    def round_message(self) -> dict:
        """The round in progress as it is put again while it waits: `waiting_for` names only the
        workers with a slot not yet in the batch and `missing` those slots, so no fragment that is
        in is sent again (the learner would reject every copy as a duplicate)."""
        if self.plan is None:
            raise RuntimeError("no round in progress")
        self.plan["waiting_for"], self.plan["missing"] = self.missing_workers(), self.missing_slots()
        return self.plan

    def add_fragment(self, frag: dict) -> None:
        """Accept a piece of the current round or raise FragmentRejected with a reason."""
        plan = self.plan
        if plan is None:
            raise FragmentRejected("no_round", "no round in progress")
        if frag["incarnation"] != self.incarnation:
            raise FragmentRejected("wrong_incarnation", f"fragment for learner {frag['incarnation']}")
        if frag["version"] != plan["version"]:
            reason = "stale_version" if frag["version"] < plan["version"] else "future_version"
            raise FragmentRejected(reason, f"version {frag['version']}, round is {plan['version']}")
        if frag["epoch"] != plan["allocation"]["epoch"]:
            raise FragmentRejected("wrong_epoch", f"epoch {frag['epoch']}, round uses {plan['allocation']['epoch']}")
        slots = frag["slots"]
        allowed = self.ever_assigned.get(frag["worker"], set())
        if not set(slots.tolist()) <= allowed:
            raise FragmentRejected("wrong_slots", f"worker {frag['worker']} sent slots {slots.tolist()}")
        if self.done[slots].any():
            raise FragmentRejected("duplicate", f"slots {slots[self.done[slots]].tolist()} already in the batch")
        shapes = (frag["obs"].shape[0], frag["obs"].shape[2], frag["actions"].shape[2], frag["designs"].shape[1])
        if shapes != (plan["n_steps"], self.case.obs_dim, self.case.act_dim, self.case.design_space.dim):
            raise FragmentRejected("bad_shape", f"fragment shapes do not match the round ({plan['n_steps']} steps)")
        expected = self.case.design_space.normalise(plan["allocation"]["designs"][slots]).astype(np.float32)
        if not np.allclose(frag["designs"], expected, atol=1e-5):
            raise FragmentRejected("wrong_design", f"designs of slots {slots.tolist()} differ from the allocation")
        self.pieces.append(frag)
        self.done[slots] = True

    @property
    def round_complete(self) -> bool:
        return self.plan is not None and bool(self.done.all())

    def missing_slots(self) -> np.ndarray:
        """The slots whose piece is not in the batch yet: a worker re-sends only the pieces that
        hold one, so a revised round does not bring back the pieces it already had."""
        return np.flatnonzero(~self.done).astype(np.int32) if self.plan is not None else np.zeros(0, np.int32)

    def missing_workers(self) -> list[str]:
        if self.plan is None:
            return []
        return sorted(w for w, s in self.plan["assignment"].items() if not self.done[s].all())

    def update(self) -> dict:
        """PPO on the completed batch; returns the metrics of this update."""
        if not self.round_complete:
            raise RuntimeError("round is not complete")
        slots = np.concatenate([p["slots"] for p in self.pieces])
        order = np.argsort(slots, kind="stable")  # the batch in slot order, however it arrived

        def cat(name: str, axis: int) -> np.ndarray:
            return np.take(np.concatenate([p[name] for p in self.pieces], axis=axis), order, axis=axis)

        batch = RolloutBatch(**{a.name: cat(a.name, a.slot_axis) for a in ROLLOUT_ARRAYS})
        stats = self.ppo.update(batch)
        stats["assigned_workers"] = float(len(self.plan["assignment"]))
        stats["fragments"] = float(len(self.pieces))
        pieces = self.pieces
        self.round_timelines = {}  # worker -> its seconds per phase (common.timeline) for this round
        for p in pieces:
            mine = self.round_timelines.setdefault(p["worker"], {})
            for phase, seconds in p.get("timeline", {}).items():
                mine[phase] = mine.get(phase, 0.0) + seconds
        # The round's episodes in (slot, episode index) order, whatever the worker split: the
        # last-100 window and its float sums then do not depend on how many workers there were.
        episodes = {f: np.concatenate([p[f] for p in pieces]) for f in _EPISODE_FIELDS}
        by_slot = np.lexsort((episodes["episode_indices"], episodes["episode_slots"]))
        for f in _EPISODE_FIELDS:
            self.epoch_episodes[f].extend(episodes[f][by_slot].tolist())
        round_returns = episodes["episode_returns"][by_slot].tolist()
        self.recent_returns = (self.recent_returns + round_returns)[-100:]
        self.episodes += len(round_returns)
        self.step += batch.num_steps * batch.num_slots
        self.version += 1
        self.plan, self.pieces = None, []
        elapsed = max(time.monotonic() - self.started, 1e-9)
        return {
            **stats,
            "episodes": float(self.episodes),
            "episodes_this_round": float(len(round_returns)),
            "mean_return_round": float(np.mean(round_returns)) if round_returns else float("nan"),
            "mean_return_100": float(np.mean(self.recent_returns)) if self.recent_returns else float("nan"),
            "mean_reward": float(batch.rewards.mean()),
            "worker_sim_s": float(sum(p["sim_s"] for p in pieces)),
            "worker_policy_s": float(sum(p["policy_s"] for p in pieces)),
            "steps_per_s": self.step / elapsed,
            "wall_time_s": elapsed,
        }

    # --- checkpoints -----------------------------------------------------------------------
    def checkpoint(self, path: Path) -> None:
        """Taken between rounds, at the start of an outer iteration (see the service)."""
        state = {"ppo": self.ppo.state_dict(), "version": self.version, "step": self.step,
                 "episodes": self.episodes, "recent_returns": self.recent_returns,
                 "assignment": {w: s.tolist() for w, s in self.assignment.items()},
                 "torch_rng": torch.get_rng_state(), "config": self.config.to_dict()}
        checkpoint.save(path, "learner", state)

    def load_checkpoint(self, path: Path) -> None:
        """Raises checkpoint.CheckpointError naming the file if it is not a learner checkpoint."""
        state = checkpoint.load(path, "learner")
        self.ppo.load_state_dict(state["ppo"])
        self.version, self.step, self.episodes = state["version"], state["step"], state["episodes"]
        self.recent_returns = list(state["recent_returns"])
        self.assignment = {w: np.array(s, np.int32) for w, s in state["assignment"].items()}
        torch.set_rng_state(state["torch_rng"])
        self.started = time.monotonic()
