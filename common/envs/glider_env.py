"""Single-mission Gymnasium view of the thermal-soaring glider case.

Wraps a one-slot `ThermalGliderBatch`, so the physics is not duplicated. The design is set per
episode with reset(options={"design": ...}) (a mapping, a vector [S_ref, AR] or a named
design such as "feather"); without one a design is drawn uniformly from the design space.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from gymnasium import spaces

from coaegis.common.cases.glider import (GLIDER_DESIGN_SPACE, NAMED_DESIGNS, TERM_NAMES, GliderParams, ThermalGliderBatch,
                                 observation_bounds)
from coaegis.common.envs.headless_gl import offscreen_context
from coaegis.common.envs.single_slot import SingleSlotEnv

_OPTIONS = ("design",)


class ThermalGliderEnv(SingleSlotEnv):
    """A flexible flying-wing glider on a thermal-soaring waypoint mission.

    Observation (float32, 16; see common.cases.glider.OBS_NAMES): airspeed (m/s), alpha, beta,
    roll, pitch (rad), body rates p, q, r (rad/s), altitude (m), climb rate (m/s), distance to
    the next waypoint (m), sin and cos of its relative bearing, the two elevon deflections
    (rad) and the fraction of mission time left. The thermal field is not observed.
    Action (float32, 2): port and starboard elevon commands in [-1, 1].
    Reward: the nine shaped terms of the paper's appendix (info["reward_terms"] per step).
    Termination: crash (altitude <= 0, the wing coming apart, overspeed) or stall (the wing's
    mean effective angle of attack beyond stall for params.stall_time); truncation at the
    mission time.
    info: design, waypoints reached, reward_terms (this step, weighted), and at the end of an
    episode episode_terms (weighted sums) and outcome ("crash", "stall" or "time").
    """

    metadata = {"render_modes": ["rgb_array"]}

    def __init__(self, params: GliderParams | None = None, render_mode: str | None = None,
                 width: int = 480, height: int = 360):
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode {render_mode!r} is not supported (use None or 'rgb_array')")
        self.render_mode = render_mode
        self.params = params if params is not None else GliderParams()
        self.design_space = GLIDER_DESIGN_SPACE
        self.sim = ThermalGliderBatch(1, seeds=[0], params=self.params)
        self.metadata = {**self.metadata, "render_fps": round(1.0 / self.params.control_dt)}
        low, high = observation_bounds(self.params)
        self.observation_space = spaces.Box(low.astype(np.float32), high.astype(np.float32), dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float32)
        self._design: np.ndarray | None = None
        self._ended = True
        self._size = (int(height), int(width))
        self._renderer = None

    def _info(self, obs: np.ndarray) -> dict[str, Any]:
        sim = self.sim
        info: dict[str, Any] = {
            "design": self._design.copy(),
            "waypoints_reached": int(sim.waypoints_reached[0]),
            "reward_terms": dict(zip(TERM_NAMES, sim.last_terms[0].tolist())),
        }
        if self._ended:
            info["waypoints_reached"] = int(sim.final_waypoints[0])
            info["episode_terms"] = dict(zip(TERM_NAMES, sim.final_episode_terms[0].tolist()))
            info["outcome"] = str(sim.final_outcome[0])
        return info

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None):
        super().reset(seed=seed)
        options = self._check_options(options, _OPTIONS)
        design = options.get("design")
        if design is None:
            design = self.design_space.sample_uniform(self.np_random)
        elif isinstance(design, str):
            key = design.strip().lower()
            if key not in NAMED_DESIGNS:
                raise ValueError(f"unknown named design {design!r}; known: {sorted(NAMED_DESIGNS)}")
            design = NAMED_DESIGNS[key]
        self._design = self.design_space.validate(design)
        self.sim.last_terms[:] = 0.0
        return self._start_episode(self._design)

    # -- rendering -----------------------------------------------------------

    def render(self):
        if self.render_mode != "rgb_array":
            return None
        import mujoco

        if self._renderer is None:
            offscreen_context()  # a headless machine: EGL or OSMesa instead of GLFW
            try:
                self._renderer = mujoco.Renderer(self.sim.model, height=self._size[0], width=self._size[1])
            except Exception as exc:  # no OpenGL context: EGL/OSMesa missing or MUJOCO_GL unset
                raise RuntimeError(
                    "rgb_array rendering needs an OpenGL backend: install EGL (apt install libegl1) or OSMesa "
                    "(apt install libosmesa6), or set MUJOCO_GL=egl or MUJOCO_GL=osmesa to the one you have "
                    f"({type(exc).__name__}: {exc})") from exc
        mujoco.mj_kinematics(self.sim.model, self.sim.data)  # body poses of the current qpos (a step leaves
        # them one physics step behind, and an auto-reset does not recompute them)
        camera = mujoco.MjvCamera()
        camera.lookat[:] = self.sim.data.qpos[0:3]
        camera.distance = max(3.0, 2.0 * self.sim.layouts[0].span)
        camera.azimuth, camera.elevation = 200.0, -20.0
        self._renderer.update_scene(self.sim.data, camera)
        return self._renderer.render()

    def close(self):
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
