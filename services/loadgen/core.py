"""Synthetic rollout workers: the worker's side of the protocol without a simulator or a network.

A load generator stands in for many machines when measuring how one learner and one design
optimiser scale with the number of workers. Each synthetic worker answers a round with a
fragment for the slots assigned to it, shaped and bookkept exactly as a real worker's (the
learner validates it the same way), but filled with random transitions, so producing it costs
almost nothing and the measurement sees the learner, the optimiser and the transport.

Episodes have a known return: every slot ends an episode each `episode_steps` steps of its
epoch with return `synthetic_return(design)`, split evenly over the steps, and evaluation
requests are answered with the same function. The design optimiser therefore has a real,
smooth objective (peak at normalised design `PEAK`) and does real work on real episodes.
"""

from __future__ import annotations

import math

import numpy as np

from coaegis.common import messages
from coaegis.common.cases import CaseSpec
from coaegis.common.config import RunConfig

PEAK = 0.5  # the synthetic return peaks where every normalised design coordinate is 0.5
_LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)


def synthetic_return(designs_norm: np.ndarray) -> np.ndarray:
    """Episode return of normalised designs (k, d): 100 at PEAK, falling quadratically (max drop 225 per unit²)."""
    return 100.0 - 25.0 * np.sum((np.asarray(designs_norm, np.float64) - PEAK) ** 2, axis=-1)


class SyntheticWorker:
    """One synthetic worker's bookkeeping: slot clocks, episode counters, cached answers."""

    def __init__(self, worker_id: str, config: RunConfig, case: CaseSpec, seed: int):
        self.worker_id, self.config, self.case = worker_id, config, case
        self.space = case.design_space
        self.episode_steps = case.episode_steps
        self.rng = np.random.default_rng(seed)
        self.incarnation = ""
        self.epoch = -1
        self.slot_clock: dict[int, int] = {}  # steps since the slot's episode started
        self.slot_return: dict[int, float] = {}
        self.episode_index: dict[int, int] = {}
        self.version = -1
        self.done: set[int] = set()  # slots answered for `version`
        self.answers: list[dict] = []  # fragments of `version`, for repeated rounds
        self.eval_answer: dict | None = None

    def handle_round(self, msg: dict) -> list[dict]:
        """Fragments for this round: new pieces for slots not answered yet, plus (for a repeated
        round) the ones already sent that hold a missing slot, as a real worker re-sends them."""
        if msg["incarnation"] != self.incarnation:
            self.incarnation, self.epoch, self.version = msg["incarnation"], -1, -1
            self.slot_clock, self.slot_return, self.done, self.answers = {}, {}, set(), []
        version, alloc = msg["version"], msg["allocation"]
        if version < self.version:
            return []
        if version > self.version:
            self.version, self.done, self.answers = version, set(), []
        if alloc["epoch"] != self.epoch:  # every slot restarts at an epoch start
            self.epoch, self.slot_clock, self.slot_return = alloc["epoch"], {}, {}
        missing = {int(s) for s in msg["missing"]}
        target = sorted(int(s) for s in msg["assignment"].get(self.worker_id, ()) if int(s) not in self.done
                        and int(s) in missing)
        if target:
            self.answers.append(self._fragment(np.array(target, np.int32), alloc, msg["n_steps"]))
            self.done.update(target)
        return [a for a in self.answers if not missing.isdisjoint(a["slots"].tolist())]

    def _fragment(self, slots: np.ndarray, alloc: dict, T: int) -> dict:
        n, obs_dim, act_dim, L = len(slots), self.case.obs_dim, self.case.act_dim, self.episode_steps
        designs_norm = self.space.normalise(alloc["designs"][slots]).astype(np.float32)
        per_step = synthetic_return(designs_norm) / L  # (n,)
        clock = np.array([self.slot_clock.get(int(s), 0) for s in slots], np.int64)
        # Step t of the round ends an episode of slot i when its clock reaches L.
        ends = ((clock[None, :] + np.arange(1, T + 1)[:, None]) % L) == 0  # (T, n)
        actions = self.rng.standard_normal((T, n, act_dim), dtype=np.float32)
        obs = self.rng.standard_normal((T, n, obs_dim), dtype=np.float32)
        ep_t, ep_i = np.nonzero(ends)
        order = np.lexsort((ep_t, ep_i))  # by slot, then time: each slot's counter in order
        ep_slots, ep_indices, ep_returns, ep_lengths = [], [], [], []
        for t, i in zip(ep_t[order], ep_i[order]):
            slot = int(slots[i])
            index = self.episode_index.get(slot, 0)
            self.episode_index[slot] = index + 1
            ep_slots.append(slot), ep_indices.append(index)
            ep_returns.append(float(per_step[i] * L)), ep_lengths.append(L)
        for i, slot in enumerate(slots.tolist()):
            self.slot_clock[slot] = int((clock[i] + T) % L)
        return messages.fragment(
            worker=self.worker_id, incarnation=self.incarnation, version=self.version, epoch=alloc["epoch"],
            slots=slots, designs=designs_norm, last_values=np.zeros(n, np.float32), obs=obs, actions=actions,
            # log-density of the actions under the standard normal a fresh policy starts near
            logprobs=(-0.5 * np.sum(actions * actions, axis=2) - act_dim * _LOG_SQRT_2PI).astype(np.float32),
            rewards=np.broadcast_to(per_step, (T, n)).copy(), terminations=ends, truncations=np.zeros((T, n), bool),
            values=np.zeros((T, n), np.float32), bootstrap_values=np.zeros((T, n), np.float32),
            episode_slots=ep_slots, episode_indices=ep_indices, episode_returns=ep_returns, episode_lengths=ep_lengths,
            sim_s=0.0, policy_s=0.0, timeline={})

    def handle_eval(self, request: dict) -> dict | None:
        """This worker's share of an evaluation request, answered with the synthetic return."""
        if self.eval_answer is not None and self.eval_answer["request"] == request["request"]:
            return self.eval_answer
        items = request["assignment"].get(self.worker_id)
        if items is None or len(items) == 0:
            return None
        designs_norm = self.space.normalise(request["designs"][items])
        self.eval_answer = messages.eval_result(request=request["request"], worker=self.worker_id, items=items,
                                                returns=synthetic_return(designs_norm),
                                                lengths=np.full(len(items), self.episode_steps, np.int32))
        return self.eval_answer
