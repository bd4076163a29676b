"""Simulated case studies: physics as plain functions plus batched simulators.

Every case exposes a batched simulator with the same surface (see `BatchedSim`) and is
registered here by name, so workers, the optimiser and the CLI never import a case directly.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Protocol, Sequence

import numpy as np

from common.design_space import DesignSpace


class BatchedSim(Protocol):
    """n env slots stepped together, each with its own design and its own random stream."""

    obs_dim: int
    act_dim: int
    episode_steps: int

    def set_designs(self, slots: np.ndarray, designs: np.ndarray) -> None: ...
    def reset(self, slots: np.ndarray) -> np.ndarray: ...
    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]: ...


@dataclass(frozen=True)
class CaseSpec:
    name: str
    title: str
    design_space: DesignSpace
    obs_dim: int
    act_dim: int
    episode_steps: int
    make_batch: Callable[[int, Sequence[int]], BatchedSim]
    """make_batch(n_slots, seeds) -> a batched simulator with one seed per slot."""


def _smd() -> CaseSpec:
    from common.cases import smd

    return CaseSpec(
        name="smd", title="spring-mass-damper", design_space=smd.SMD_DESIGN_SPACE,
        obs_dim=smd.SpringMassDamperBatch.obs_dim, act_dim=smd.SpringMassDamperBatch.act_dim,
        episode_steps=smd.SpringMassDamperBatch.episode_steps,
        make_batch=lambda n, seeds: smd.SpringMassDamperBatch(n, seeds=list(seeds)),
    )


def _ppf() -> CaseSpec:
    from common.cases import ppf

    batch = ppf.PitchPlungeFlapBatch
    return CaseSpec(
        name="ppf", title="pitch-plunge-flap aerofoil", design_space=ppf.PPF_DESIGN_SPACE,
        obs_dim=batch.obs_dim, act_dim=batch.act_dim, episode_steps=batch.episode_steps,
        make_batch=lambda n, seeds: batch(n, seeds=list(seeds)),
    )


_REGISTRY: dict[str, Callable[[], CaseSpec]] = {"smd": _smd, "ppf": _ppf}


def available_cases() -> list[str]:
    return sorted(_REGISTRY)


def get_case(name: str) -> CaseSpec:
    if name not in _REGISTRY:
        raise ValueError(f"case {name!r} is not implemented yet (available: {', '.join(available_cases())})")
    return _REGISTRY[name]()


def slot_seed(run_seed: int, slot: int, stream: int, generation: int = 0) -> int:
    """A 63-bit seed for one slot's stream (0: env, 1: action noise) that depends on nothing
    but the run seed and the slot, so a slot behaves the same whichever worker steps it."""
    return int(np.random.SeedSequence([run_seed, slot, stream, generation]).generate_state(1, np.uint64)[0] >> 1)
