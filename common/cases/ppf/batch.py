"""Batched simulator of the pitch-plunge-flap case: n env slots, each with its own design,
airspeed and random stream, stepped by one vectorised product per step.

Per step and slot: s_{n+1} = Ad s_n + Bd a_n with the exact zero-order-hold matrices of the
slot's (design, airspeed), computed when an episode starts (the airspeed is drawn per
episode) or when the design changes mid-episode. Internally the matrices are stored slot-last,
G[i, j, slot] = [Ad | Bd][i, j], and the state with the action appended, S[:, slot] = [s, a],
so that the product is one einsum whose innermost loop runs over contiguous slots.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

from common.cases.ppf.model import N_STATE, PPF_DESIGN_SPACE, PPFParams, check_designs, zoh_matrices
from common.cases.smd import sample_reference_schedule
from common.design_space import DesignSpace

OBS_NAMES = ("h", "alpha", "beta", "h_dot", "alpha_dot", "beta_dot", "h_ref", "airspeed", "h_err")


def observation_bounds(params: PPFParams) -> tuple[np.ndarray, np.ndarray]:
    """(low, high) float64 (9,) of the observation [h, alpha, beta, h', alpha', beta', h_ref, U, h_ref - h].

    Observations are clipped to these bounds (the simulated state is not). Displacements are
    only clipped one step past termination (twice the termination limits); rates by
    params.obs_rate_bounds, which only violent flutter reaches.
    """
    p = params
    hi = np.array([2 * p.h_limit, 2 * p.angle_limit, 2 * p.angle_limit, *p.obs_rate_bounds,
                   p.h_ref_max, p.u_max, 2 * p.h_limit + p.h_ref_max])
    lo = -hi
    lo[7] = p.u_min
    return lo, hi


class PitchPlungeFlapBatch:
    """n_slots independent pitch-plunge-flap episodes stepped together.

    Shared case interface (see common.cases.BatchedSim):
      obs_dim, act_dim, design_space, episode_steps
      set_designs(slots, designs)   physical [x_cg_w, k_alpha, k_beta], (len(slots), 3)
      set_airspeeds(slots, speeds)  fix the airspeed of later episodes (NaN: draw U(u_min, u_max))
      reset(slots) -> obs           (len(slots), 9) float32
      step(actions) -> obs, rewards, terminated, truncated, final_obs
      reseed(slots, seeds)
    Observation: [h (m, down), alpha, beta (rad), h', alpha', beta' (m/s, rad/s), h_ref (m),
    U (m/s), h_ref - h (m)]; the six aerodynamic lag states are hidden. Each slot owns a
    Generator seeded from SeedSequence([seed]): a slot's trajectory depends only on its seed,
    design, fixed airspeed and actions, never on the other slots.
    """

    obs_dim = 9
    act_dim = 1
    design_space: DesignSpace = PPF_DESIGN_SPACE
    episode_steps: int = PPFParams.episode_steps

    def __init__(self, n_slots: int, seeds: Sequence[int] | None = None, params: PPFParams | None = None):
        if int(n_slots) != n_slots or n_slots < 1:
            raise ValueError(f"n_slots must be a positive int, got {n_slots!r}")
        self.n_slots = n = int(n_slots)
        self.params = params if params is not None else PPFParams()
        self.episode_steps = int(self.params.episode_steps)
        self.rngs: list[np.random.Generator] = [None] * n  # type: ignore[list-item]
        if seeds is None:
            for i, ss in enumerate(np.random.SeedSequence().spawn(n)):
                self.rngs[i] = np.random.Generator(np.random.PCG64(ss))
        else:
            if len(seeds) != n:
                raise ValueError(f"expected {n} seeds, got {len(seeds)}")
            self.reseed(np.arange(n), seeds)

        T = self.episode_steps
        self.designs = np.full((n, 3), np.nan)
        self.fixed_airspeed = np.full(n, np.nan)  # NaN: draw the airspeed at each reset
        self.airspeed = np.full(n, np.nan)  # airspeed of the running episode, m/s
        self.h_ref = np.zeros((n, T + 1))  # reference at t_k = k dt for the running episode
        self.t = np.zeros(n, dtype=np.int64)
        self._G = np.zeros((N_STATE, N_STATE + 1, n))  # [Ad | Bd], slot-last
        self._S = np.zeros((N_STATE + 1, n))  # [s; a], slot-last
        self._S_next = np.zeros((N_STATE + 1, n))
        self._ready = np.zeros(n, dtype=bool)  # reset since construction
        self._stale = np.zeros(n, dtype=bool)  # design changed mid-episode, matrices not yet rebuilt
        self._rows = np.arange(n)
        self._obs_low, self._obs_high = (b.astype(np.float32) for b in observation_bounds(self.params))

    # -- configuration -----------------------------------------------------

    def _check_slots(self, slots) -> np.ndarray:
        slots = np.asarray(slots).reshape(-1)
        if slots.size and not np.issubdtype(slots.dtype, np.integer):
            raise ValueError(f"slots must be integers, got dtype {slots.dtype}")
        slots = slots.astype(np.int64)
        if np.any((slots < 0) | (slots >= self.n_slots)):
            raise ValueError(f"slots must be in [0, {self.n_slots}), got {slots.tolist()}")
        if len(np.unique(slots)) != len(slots):
            raise ValueError(f"slots must be unique, got {slots.tolist()}")
        return slots

    def reseed(self, slots, seeds: Sequence[int]) -> None:
        """Replace the RNG of each slot with one seeded from SeedSequence([seed])."""
        slots = self._check_slots(slots)
        if len(seeds) != len(slots):
            raise ValueError(f"expected {len(slots)} seeds, got {len(seeds)}")
        for slot, seed in zip(slots, seeds):
            self.rngs[slot] = np.random.Generator(np.random.PCG64(np.random.SeedSequence([int(seed)])))

    def set_designs(self, slots, designs) -> None:
        """Set physical designs [x_cg_w, k_alpha, k_beta] for slots.

        Takes effect from the next step (at the running episode's airspeed); the episode is not reset.
        """
        slots = self._check_slots(slots)
        designs = np.asarray(designs, dtype=np.float64)
        if designs.ndim == 1 and len(slots) == 1:
            designs = designs[None, :]
        designs = check_designs(designs, self.design_space)
        if len(designs) != len(slots):
            raise ValueError(f"got {len(designs)} designs for {len(slots)} slots")
        self.designs[slots] = designs
        # Rebuilt lazily (next step), so set_designs followed by reset computes them once.
        self._stale[slots] = self._ready[slots]

    def set_airspeeds(self, slots, airspeeds) -> None:
        """Fix the airspeed (m/s, within [u_min, u_max]) of the slots' next episodes; NaN restores drawing.

        Takes effect at the next reset. The slot still draws (and discards) a speed at each reset,
        so fixing it does not shift the rest of the slot's random stream.
        """
        slots = self._check_slots(slots)
        speeds = np.broadcast_to(np.asarray(airspeeds, dtype=np.float64), slots.shape)
        p = self.params
        bad = ~np.isnan(speeds) & ~((speeds >= p.u_min) & (speeds <= p.u_max))
        if bad.any():
            raise ValueError(f"airspeed {speeds[bad][0]!r} is outside [{p.u_min}, {p.u_max}] m/s")
        self.fixed_airspeed[slots] = speeds

    def _rebuild(self, slots: np.ndarray) -> None:
        Ad, Bd = zoh_matrices(self.designs[slots], self.airspeed[slots], self.params)
        self._G[:, :N_STATE, slots] = Ad.transpose(1, 2, 0)
        self._G[:, N_STATE, slots] = Bd.T
        self._stale[slots] = False

    # -- state access ------------------------------------------------------

    @property
    def state(self) -> np.ndarray:
        """Copy of the states (n_slots, 12): [h, alpha, beta, h', alpha', beta', w1..w6]."""
        return self._S[:N_STATE].T.copy()

    def transition_matrices(self, slots) -> tuple[np.ndarray, np.ndarray]:
        """(Ad (k, 12, 12), Bd (k, 12)) currently used by slots (rebuilding stale ones first)."""
        slots = self._check_slots(slots)
        stale = slots[self._stale[slots]]
        if stale.size:
            self._rebuild(stale)
        return self._G[:, :N_STATE, slots].transpose(2, 0, 1).copy(), self._G[:, N_STATE, slots].T.copy()

    # -- episodes ----------------------------------------------------------

    def _observe(self, rows) -> np.ndarray:
        S = self._S[:, rows]
        ref = self.h_ref[rows, self.t[rows]]
        obs = np.empty((S.shape[1], self.obs_dim), dtype=np.float32)
        obs[:, :6] = S[:6].T
        obs[:, 6] = ref
        obs[:, 7] = self.airspeed[rows]
        obs[:, 8] = ref - S[0]
        return np.clip(obs, self._obs_low, self._obs_high, out=obs)

    def reset(self, slots) -> np.ndarray:
        """Start new episodes in slots: airspeed, initial state and reference schedule from each slot's RNG."""
        slots = self._check_slots(slots)
        p = self.params
        missing = slots[np.isnan(self.designs[slots, 0])]
        if missing.size:
            raise RuntimeError(f"set_designs before reset; slots without a design: {missing.tolist()}")
        init = np.zeros((N_STATE, len(slots)))
        for k, slot in enumerate(slots):  # per-slot loop only at reset: each slot draws from its own stream
            rng = self.rngs[slot]
            drawn = rng.uniform(p.u_min, p.u_max)
            fixed = self.fixed_airspeed[slot]
            self.airspeed[slot] = drawn if math.isnan(fixed) else fixed
            if p.init_noise > 0:
                init[:6, k] = rng.uniform(-p.init_noise, p.init_noise, 6)
            self.h_ref[slot], _, _ = sample_reference_schedule(
                rng, self.episode_steps, p.dt, p.h_ref_max, p.tau_min, p.tau_max
            )
        self._rebuild(slots)
        self._S[:N_STATE, slots] = init
        self._S[N_STATE, slots] = 0.0
        self.t[slots] = 0
        self._ready[slots] = True
        return self._observe(slots)

    def step(self, actions):
        """Advance every slot by dt with the hinge torque T_max a held (zero-order hold).

        actions: (n_slots, 1) or (n_slots,), clipped to [-1, 1].
        Returns obs (n, 9) float32, rewards (n,) float64, terminated (n,) bool, truncated (n,)
        bool, final_obs (n, 9) float32. Finished slots are auto-reset: obs holds their reset
        observation, final_obs the observation at the end of the step.
        """
        if not self._ready.all():
            raise RuntimeError(f"reset slots {np.flatnonzero(~self._ready).tolist()} before step")
        u = np.asarray(actions, dtype=np.float64).reshape(self.n_slots)
        if not np.all(np.isfinite(u)):
            raise ValueError("actions must be finite")
        if self._stale.any():
            self._rebuild(np.flatnonzero(self._stale))
        p = self.params

        S = self._S
        np.clip(u, -1.0, 1.0, out=S[N_STATE])
        np.einsum("ijn,jn->in", self._G, S, out=self._S_next[:N_STATE])
        self._S, self._S_next = self._S_next, S
        S = self._S
        h, alpha, beta, beta_dot = S[0], S[1], S[2], S[5]

        # The post-transition plunge is charged against the reference in force during the
        # step, the one the policy saw when choosing a.
        err = np.abs(self.h_ref[self._rows, self.t] - h)
        self.t += 1
        rewards = p.reward_offset - err - p.beta_dot_weight * beta_dot * beta_dot

        inside = (np.abs(h) <= p.h_limit) & (np.abs(alpha) <= p.angle_limit) & (np.abs(beta) <= p.angle_limit)
        terminated = ~inside  # NaN counts as outside
        truncated = (self.t >= self.episode_steps) & inside

        obs = self._observe(self._rows)
        final_obs = obs.copy()
        done = terminated | truncated
        if done.any():
            done_slots = np.flatnonzero(done)
            obs[done_slots] = self.reset(done_slots)
        return obs, rewards, terminated, truncated, final_obs
