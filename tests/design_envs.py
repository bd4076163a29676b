"""Small design-conditioned Gymnasium envs that the adapter's tests run (importing registers them).

The crashing ones fail at step 35 or 36. The adapter's design probe stops at the first step where
the design shows (step 1 here), so the failure happens in a rollout worker, not when the run is
checked before it starts.

They know nothing of coaegis, as a user's envs would not. Subprocesses get them with
PYTHONPATH=tests; in-process tests import this module as `design_envs` (pytest puts tests/ on the path).
"""

from __future__ import annotations

import os

import gymnasium as gym
import numpy as np
from gymnasium import spaces


class Spring(gym.Env):
    """x'' = -k x + u, u the action in [-2, 3] N/kg (an asymmetric Box, to see the adapter's scaling);
    the observation is [x (m), x' (m/s), u (the action applied)]; |x| > 4 m terminates.

    Options: {"design": {"k": stiffness in 1/s^2}}; any other name is refused."""

    metadata = {"render_modes": []}
    dt = 0.05

    def __init__(self, ignore_design: bool = False, crash_at: int = 0, crash_once_file: str = "",
                 design_from: int = 0):
        self.observation_space = spaces.Box(-np.inf, np.inf, (3,), np.float64)
        self.action_space = spaces.Box(np.array([-2.0], np.float32), np.array([3.0], np.float32))
        self.k, self.ignore_design = 1.0, ignore_design
        self.crash_at, self.crash_once_file = crash_at, crash_once_file
        self.design_from = design_from  # steps before this one fly k = 1 whatever the design
        self.t = 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        design = (options or {}).get("design")
        if design is not None:
            if set(design) != {"k"}:
                raise ValueError(f"design names {sorted(design)}: this env takes exactly ['k']")
            self.k = float(design["k"])
        self.x, self.v, self.t = float(self.np_random.uniform(-1.0, 1.0)), 0.0, 0
        return np.array([self.x, self.v, 0.0]), {}

    def step(self, action):
        u = float(np.asarray(action).reshape(-1)[0])
        self.t += 1
        if self.crash_at and self.t == self.crash_at:
            raise RuntimeError(f"a deterministic bug at step {self.crash_at}")
        if self.crash_once_file and self.t == 36:
            try:  # the first env anywhere to get here claims the file and crashes; no other does
                os.rename(self.crash_once_file, self.crash_once_file + ".claimed")
            except OSError:
                pass
            else:
                raise RuntimeError("a one-off failure")
        k = 1.0 if self.ignore_design or self.t < self.design_from else self.k
        self.v += self.dt * (-k * self.x + u)
        self.x += self.dt * self.v
        return np.array([self.x, self.v, u]), -self.x * self.x, abs(self.x) > 4.0, False, {}


class DictObs(Spring):
    def __init__(self):
        super().__init__()
        self.observation_space = spaces.Dict({"x": spaces.Box(-np.inf, np.inf, (1,))})


def _register(env_id: str, **kwargs) -> None:
    if env_id not in gym.registry:
        gym.register(env_id, **kwargs)


_register("Spring-v0", entry_point="design_envs:Spring", max_episode_steps=40)
_register("SpringNoLimit-v0", entry_point="design_envs:Spring")
_register("SpringIgnores-v0", entry_point="design_envs:Spring", kwargs={"ignore_design": True}, max_episode_steps=40)
_register("SpringLate-v0", entry_point="design_envs:Spring", kwargs={"design_from": 60}, max_episode_steps=80)
_register("SpringLateIgnored-v0", entry_point="design_envs:Spring", kwargs={"design_from": 60},
          max_episode_steps=50)
_register("SpringCrashes-v0", entry_point="design_envs:Spring", kwargs={"crash_at": 35}, max_episode_steps=40)
_register("SpringCrashesOnce-v0", entry_point="design_envs:Spring", max_episode_steps=40,
          kwargs={"crash_once_file": os.environ.get("DESIGN_ENVS_CRASH_FILE", "")})
_register("DictObs-v0", entry_point="design_envs:DictObs", max_episode_steps=40)
