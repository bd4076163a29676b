"""Any design-conditioned Gymnasium env as a coaegis case: the adapter behind `coaegis run --env`.

The env needs no coaegis code. Its contract:
  * flat (1-D) `Box` observation and action spaces;
  * `reset(seed=..., options={"design": {name: value, ...}})` builds the system for that design,
    and the seed and the design determine the episode (so a worker may reuse an env object for
    another slot: `GymEnvBatch.reusable`).

`GymEnvBatch` steps one env per slot with the shared `BatchedSim` surface: each slot's resets are
seeded from that slot's own stream (seeded by `slot_seed`, so a slot does the same on any
worker), finished slots are reset at once, and the env's termination stays apart from the time
limit's truncation (the learner bootstraps only on truncation). The policy acts in [-1, 1]; the
adapter maps that linearly onto the action Box, as Stable-Baselines3 does.

`gym_case` builds the CaseSpec after refusing, with the rule named, what cannot work: an env id
that does not import or is not registered, non-Box or non-flat spaces, a design space with
LO >= HI or a repeated name, an env that rejects the design's names, and an env that ignores the
design (the probe below).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from typing import Sequence

import numpy as np

from coaegis.common.cases import algorithm_preset
from coaegis.common.cases.env_import import import_env_module, installed_only
from coaegis.common.cases.slots import SlotBatch
from coaegis.common.design_space import DesignParameter, DesignSpace

PROBE_MAX_STEPS = 10_000  # the design probe runs one episode, cut to this (see probe_design_effect)
_SEED_LIMIT = 2**63 - 1


@dataclass(frozen=True)
class GymEnvParams:
    """What `coaegis run --env ENV --design-space SPACE` stores in a run's case_params.

    env           "PKG.MODULE:ENV_ID" (the module is imported first, as gymnasium.make does)
                  or a bare id already registered, e.g. "coaegis/ThermalGlider-v0"
    design_space  "NAME=LO:HI[,NAME=LO:HI...]", each in the env's own units
    """

    env: str = ""
    design_space: str = ""

    def __post_init__(self):
        for name in ("env", "design_space"):
            if not isinstance(getattr(self, name), str):
                raise ValueError(f"case_params.{name}: expected a string, got {getattr(self, name)!r}")


class GymEnvRefused(ValueError):
    """The env or the design space breaks a rule of the adapter; the message names the rule."""


def parse_design_space(text: str) -> DesignSpace:
    """"length=0.3:1.5,mass=0.2:2" -> a DesignSpace; GymEnvRefused naming the bad entry."""
    if not isinstance(text, str) or not text.strip():
        raise GymEnvRefused("--design-space: give NAME=LO:HI[,NAME=LO:HI...], e.g. length=0.3:1.5,mass=0.2:2.0")
    params, seen = [], set()
    for entry in text.split(","):
        entry = entry.strip()
        name, eq, bounds = entry.partition("=")
        name = name.strip()
        lo_text, colon, hi_text = bounds.partition(":")
        if not eq or not colon:
            raise GymEnvRefused(f"--design-space: {entry!r} is not NAME=LO:HI")
        if name in seen:
            raise GymEnvRefused(f"--design-space: the name {name!r} appears twice")
        seen.add(name)
        try:
            lo, hi = float(lo_text), float(hi_text)
        except ValueError:
            raise GymEnvRefused(f"--design-space: {entry!r}: LO and HI must be numbers") from None
        if not (math.isfinite(lo) and math.isfinite(hi)):
            raise GymEnvRefused(f"--design-space: {entry!r}: LO and HI must be finite")
        if not lo < hi:
            raise GymEnvRefused(f"--design-space: {entry!r}: LO must be below HI")
        try:
            params.append(DesignParameter(name, lo, hi))
        except ValueError as exc:
            raise GymEnvRefused(f"--design-space: {exc}") from None
    return DesignSpace(params)


def _import_and_spec(env: str):
    """gymnasium's EnvSpec of "PKG.MODULE:ENV_ID" (importing PKG.MODULE) or of a registered id."""
    import gymnasium as gym

    module, sep, env_id = env.rpartition(":")
    if not env_id:
        raise GymEnvRefused(f"--env {env!r}: give PKG.MODULE:ENV_ID")
    if sep:
        try:
            import_env_module(module)
        except Exception as exc:  # noqa: BLE001 - the user's module may fail in any way: say how
            raise GymEnvRefused(f"--env {env!r}: cannot import {module!r}: {type(exc).__name__}: {exc}") from None
    try:
        with installed_only():
            return gym.spec(env_id)
    except Exception as exc:  # noqa: BLE001 - gymnasium raises several error types for unknown ids
        raise GymEnvRefused(f"--env {env!r}: {env_id!r} is not a registered Gymnasium env "
                            f"({type(exc).__name__}: {exc})") from None


def make_env(env: str):
    """One env of `env` without gymnasium's standard wrappers (the adapter keeps the time limit and
    checks the order itself; the passive checker costs microseconds a step). Other wrappers stay."""
    import gymnasium as gym
    from gymnasium.wrappers import OrderEnforcing, PassiveEnvChecker, TimeLimit

    spec = _import_and_spec(env)
    with installed_only():  # gym.make imports the spec's entry point
        made = gym.make(spec, disable_env_checker=True)
    while isinstance(made, (TimeLimit, OrderEnforcing, PassiveEnvChecker)):
        made = made.env
    return made


def _flat_box(space, what: str, env: str):
    from gymnasium.spaces import Box

    if not isinstance(space, Box):
        raise GymEnvRefused(f"--env {env!r}: its {what} space is {type(space).__name__}; coaegis needs a flat Box "
                            f"(for Dict or Tuple spaces, register the env wrapped in gymnasium's Flatten{what.title()})")
    if len(space.shape) != 1:
        raise GymEnvRefused(f"--env {env!r}: its {what} space has shape {space.shape}; coaegis needs a flat (1-D) Box")
    return space


def action_map(space) -> tuple[np.ndarray, np.ndarray]:
    """(centre, half-width) taking the policy's [-1, 1] onto the action Box; an unbounded
    coordinate passes through unchanged (centre 0, half-width 1)."""
    low, high = space.low.astype(np.float64), space.high.astype(np.float64)
    bounded = np.isfinite(low) & np.isfinite(high)
    centre = np.where(bounded, 0.5 * (low + high), 0.0)
    half = np.where(bounded, 0.5 * (high - low), 1.0)
    return centre, half


class GymEnvBatch(SlotBatch):
    """n_slots copies of one Gymnasium env, stepped in a loop, with the BatchedSim surface
    (see coaegis.common.cases.smd.SpringMassDamperBatch for the members every case shares).

    A slot's episode is reset with a seed drawn from that slot's own Generator, so it depends
    only on the slot's seed and design and on the actions, never on the other slots."""

    reusable = True  # the contract: the seed and the design determine an episode

    def __init__(self, n_slots: int, seeds: Sequence[int] | None, env: str, design_space: DesignSpace,
                 episode_steps: int):
        self._init_slots(n_slots, seeds)
        self.design_space, self.episode_steps, self.env_name = design_space, int(episode_steps), env
        self.envs = [make_env(env) for _ in range(self.n_slots)]
        first = self.envs[0]
        self.obs_dim = int(first.observation_space.shape[0])
        self.act_dim = int(first.action_space.shape[0])
        self.centre, self.half = action_map(first.action_space)
        self.designs = np.full((self.n_slots, design_space.dim), np.nan)
        self._options: list[dict | None] = [None] * self.n_slots
        self.identity_map = bool(np.all(self.centre == 0.0) and np.all(self.half == 1.0))
        self._t = [0] * self.n_slots  # steps into each slot's episode
        self._ready = np.zeros(self.n_slots, bool)
        self._all_ready = False

    def set_designs(self, slots, designs) -> None:
        """Physical designs (len(slots), dim); they take effect at each slot's next reset."""
        slots, designs = self._slots_and_designs(slots, designs, _check_designs)
        names = self.design_space.names
        for slot, design in zip(slots, designs):
            self.designs[slot] = design
            self._options[slot] = {"design": {n: float(v) for n, v in zip(names, design)}}

    def _reset_one(self, slot: int) -> np.ndarray:
        seed = int(self.rngs[slot].integers(0, _SEED_LIMIT))
        obs, _ = self.envs[slot].reset(seed=seed, options=self._options[slot])
        self._t[slot] = 0
        return obs

    def reset(self, slots) -> np.ndarray:
        slots = self._check_slots(slots)
        missing = [int(s) for s in slots if self._options[s] is None]
        if missing:
            raise RuntimeError(f"set_designs before reset; slots without a design: {missing}")
        out = np.empty((len(slots), self.obs_dim), np.float32)
        for i, slot in enumerate(slots):
            out[i] = self._reset_one(int(slot))
        self._ready[slots] = True
        return out

    def step(self, actions):
        """actions (n_slots, act_dim) in [-1, 1] (clipped). Returns obs, rewards, terminated,
        truncated, final_obs; finished slots are reset: obs holds their reset observation."""
        if not self._all_ready:
            if not self._ready.all():
                raise RuntimeError(f"reset slots {np.flatnonzero(~self._ready).tolist()} before step")
            self._all_ready = True
        # Few numpy calls: each costs about a microsecond whatever the batch size, which is what
        # a worker stepping one or two slots pays (benchmarks/gym_adapter.py).
        a = np.asarray(actions, np.float64).reshape(self.n_slots, self.act_dim)
        if not math.isfinite(a.sum()):
            raise ValueError("actions must be finite")
        a = np.maximum(np.minimum(a, 1.0), -1.0)
        env_actions = (a if self.identity_map else self.centre + self.half * a).astype(np.float32)
        n, limit, t = self.n_slots, self.episode_steps, self._t
        obs = np.empty((n, self.obs_dim), np.float32)
        rewards = np.empty(n)
        terminated = np.zeros(n, bool)
        truncated = np.zeros(n, bool)
        done = []
        for i, env in enumerate(self.envs):
            o, r, term, trunc, _ = env.step(env_actions[i])
            obs[i] = o
            rewards[i] = r
            t[i] += 1
            if term:
                terminated[i] = True
                done.append(i)
            elif trunc or t[i] >= limit:
                truncated[i] = True
                done.append(i)
        final_obs = obs.copy()
        for i in done:
            obs[i] = self._reset_one(i)
        return obs, rewards, terminated, truncated, final_obs


def _check_designs(designs: np.ndarray, space: DesignSpace) -> np.ndarray:
    if designs.ndim != 2 or designs.shape[1] != space.dim:
        raise ValueError(f"designs must have shape (n, {space.dim}) ordered {list(space.names)}, got {designs.shape}")
    if not space.contains(designs):
        raise ValueError(f"designs must be finite and inside {space.describe()}")
    return designs


def probe_design_effect(env: str, space: DesignSpace, steps: int) -> None:
    """Refuse an env that rejects the design's names or ignores the design: reset it at the lower
    and at the upper corner of the design space with the same seed, step both with the same fixed
    non-zero actions, and refuse if the two runs give bit-identical observations and rewards for
    `steps` steps (or until the episode ends). The two runs go in lockstep and the probe stops at
    their first difference, so an env that shows its design at once costs one step, and one that
    shows it late in the episode is still accepted."""
    actions = np.random.default_rng(12345).uniform(-1.0, 1.0, steps)  # the same for both corners
    corners = [{n: float(v) for n, v in zip(space.names, corner)} for corner in (space.lower, space.upper)]
    batches: list[GymEnvBatch] = []
    current, n_steps = corners[0], 0  # the corner being run, for the error; the steps run
    try:
        traces = []
        for corner, design in zip((space.lower, space.upper), corners):
            current = design
            batch = GymEnvBatch(1, [0], env, space, episode_steps=steps)
            batches.append(batch)
            batch.set_designs([0], corner[None, :])
            traces.append(batch.reset([0])[0].tobytes())
        if traces[0] != traces[1]:
            return
        for n_steps, a in enumerate(actions, start=1):
            traces, ended = [], []
            for batch, design in zip(batches, corners):
                current = design
                _, reward, terminated, truncated, final = batch.step(np.full((1, batch.act_dim), a))
                traces.append((final[0].tobytes(), reward.tobytes(), bool(terminated[0]), bool(truncated[0])))
                ended.append(bool(terminated[0] or truncated[0]))
            if traces[0] != traces[1]:
                return
            if all(ended):
                break
    except Exception as exc:  # noqa: BLE001 - the env rejects the design, or breaks on it
        raise GymEnvRefused(f"--env {env!r}: reset(options={{'design': {current}}}) or the steps after it "
                            f"failed: {type(exc).__name__}: {exc} (rule: the env must accept the design "
                            f"space's names {list(space.names)})") from None
    finally:
        for batch in batches:
            for made in batch.envs:
                made.close()
    raise GymEnvRefused(f"--env {env!r} ignores the design: from the same seed and the same actions, the design "
                        f"space's two corners gave bit-identical observations and rewards over {n_steps} steps "
                        f"(the episode, up to {steps}) (rule: reset(options={{'design': {{...}}}}) must build "
                        f"the system for that design)")


def _distribution_of(module: str) -> str:
    """"DIST VERSION" of the installed distribution providing the top-level package of `module`."""
    from importlib.metadata import packages_distributions, version

    top = module.split(".")[0]
    dists = packages_distributions().get(top, [])
    if not dists:
        return f"module {top}, not an installed distribution"
    return f"{dists[0]} {version(dists[0])}"


@lru_cache(maxsize=16)
def describe_env(env: str, design_space: str, episode_steps: int) -> tuple[DesignSpace, int, int, int, str]:
    """(design space, obs_dim, act_dim, episode limit, origin) of `env`, after every refusal rule;
    cached, since every process builds the run's case more than once."""
    space = parse_design_space(design_space)
    spec = _import_and_spec(env)
    limit = episode_steps or spec.max_episode_steps or 0
    if limit <= 0:
        raise GymEnvRefused(f"--env {env!r}: its spec has no max_episode_steps; give --episode-steps N")
    made = make_env(env)
    obs_space = _flat_box(made.observation_space, "observation", env)
    act_space = _flat_box(made.action_space, "action", env)
    made.close()
    probe_design_effect(env, space, min(int(limit), PROBE_MAX_STEPS))
    module = env.rpartition(":")[0] or type(made.unwrapped).__module__
    return space, int(obs_space.shape[0]), int(act_space.shape[0]), int(limit), \
        f"gym env {spec.id} ({_distribution_of(module)})"


def generic_preset(episode_steps: int) -> dict:
    """The preset of a Gymnasium env: the paper's smallest case's schedule (its spring-mass-damper
    row), with N_step raised, if need be, so that one episode fits in an allocation epoch of
    N_inner rounds (co-design learns only from episodes that finish inside one)."""
    n_inner = 3
    per_round = -(-episode_steps // n_inner)
    n_step = max(256, -(-per_round // 64) * 64)
    return algorithm_preset(total_steps=300_000, n_env=16, n_design=8, n_freeze=10, n_inner=n_inner, n_prune=5,
                            prune_fraction=0.5, n_step=n_step)
