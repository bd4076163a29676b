"""Where a rollout worker's and the learner's time goes, phase by phase.

A worker sends the seconds it spent in each of WORKER_PHASES since its previous fragment with
every fragment; the learner writes them, and its own LEARNER_PHASES per round, to the run's
timeline.csv (one row per round and process). benchmarks/glider_round_timeline.py reads it.
"""

from __future__ import annotations

import time
from contextlib import contextmanager
from typing import Iterator

WORKER_PHASES = (
    "mujoco",  # MuJoCo's physics steps (mj_step1 / mj_step2) of training steps
    "aero",  # the aerodynamic loads and the wind at the sections, before every physics step
    "env",  # the rest of the simulator's step: flight state, rewards, observations, waypoints
    "reset",  # episodes started inside the simulator (auto-resets included)
    "policy",  # the policy network: actions, values and bootstrap values
    "rollout",  # the worker's own bookkeeping of a round: noise, buffers, episode records
    "design",  # simulators made and designs applied for a new allocation epoch
    "eval",  # the design optimiser's evaluation episodes, all of it
    "send",  # encoding and putting fragments and episode records
    "wait",  # the rest: waiting for weights, the round and the allocation
)
LEARNER_PHASES = (
    "update",  # the PPO update
    "alloc_wait",  # waiting for the optimiser's allocation (its update, evaluation and pruning)
    "collect_wait",  # waiting for every fragment of the round (decoding them included)
    "ingest",  # decoding and checking fragments (part of collect_wait)
    "publish",  # encoding and putting weights and the round plan, checkpoints, records
)
# The simulator phases a batched simulator may report in `phase_seconds` (the rest of its step is "env").
SIM_PHASES = ("mujoco", "aero", "reset")


class PhaseClock:
    """Seconds accumulated per phase name since the last `take()`."""

    def __init__(self, phases: tuple[str, ...]):
        self.phases = phases
        self.seconds = dict.fromkeys(phases, 0.0)
        self.started = time.perf_counter()

    def add(self, phase: str, seconds: float) -> None:
        self.seconds[phase] += seconds

    @contextmanager
    def timing(self, phase: str) -> Iterator[None]:
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[phase] += time.perf_counter() - t0

    def take(self, rest: str | None = None) -> dict[str, float]:
        """The seconds per phase since the last take (or since the clock was made), and start
        again. With `rest`, that phase gets the wall time not accounted to any other."""
        now = time.perf_counter()
        out = dict(self.seconds)
        if rest is not None:
            out[rest] = max(0.0, (now - self.started) - sum(v for k, v in out.items() if k != rest))
        self.seconds = dict.fromkeys(self.phases, 0.0)
        self.started = now
        return out


def take_sim_seconds(sim) -> dict[str, float]:
    """The simulator phases (SIM_PHASES) a batched simulator accumulated in its `phase_seconds`
    dict since the last call, zeroing them; {} for a simulator that keeps none."""
    seconds = getattr(sim, "phase_seconds", None)
    if not seconds:
        return {}
    out = {k: seconds.get(k, 0.0) for k in SIM_PHASES}
    for k in seconds:
        seconds[k] = 0.0
    return out
