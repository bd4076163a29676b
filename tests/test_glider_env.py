"""Glider case: flight (steady glide, thermal climb), mission and reward, the batched simulator
against single gliders, stability over the design space, and the Gymnasium env."""

import math
import os
import subprocess
import sys
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import coaegis.common.envs  # noqa: F401  (registers the env ids)
from coaegis.common.cases import get_case
from coaegis.common.distribution_log import read_log
from coaegis.common.cases.glider import TERM_NAMES, GliderParams, ThermalGliderBatch
from coaegis.common.cases.glider.lifting_line import rectangular_wing
from coaegis.common.cases.glider.mission import FAILURE_PENALTY, WAYPOINT_REWARD
from coaegis.common.envs import GLIDER_ENV_ID

FEATHER = (0.24, 17.25)
TRIM = -0.1  # elevon command of a trimmed hands-off glide (up elevon: the wing is tailless)
STILL = dict(n_updrafts=0, n_sinks=0)


def _batch(designs, params, seeds=None):
    b = ThermalGliderBatch(len(designs), seeds=seeds or list(range(len(designs))), params=params)
    b.set_designs(np.arange(len(designs)), np.asarray(designs, dtype=float))
    b.reset(np.arange(len(designs)))
    return b


@pytest.mark.integration
def test_trimmed_glide_settles_at_the_wing_polars_glide_ratio():
    # Started near the trim speed so the lightly damped phugoid dies out within the run.
    p = GliderParams(mission_time=1000.0, start_altitude=2000.0, start_airspeed=8.0, **STILL)
    b = _batch([FEATHER], p)
    history = np.array([b.step(np.full((1, 2), TRIM))[4][0] for _ in range(2000)])
    last = history[-300:]  # the last 30 s
    assert last[:, 9].std() < 0.01  # settled: the phugoid has died out
    airspeed, sink = last[:, 0].mean(), -last[:, 9].mean()
    assert sink > 0 and airspeed > 3.0
    gamma = math.asin(sink / airspeed)
    L = b.layouts[0]
    cl = L.total_mass * p.gravity * math.cos(gamma) / (0.5 * p.rho_air * airspeed**2 * L.s_ref)
    assert p.aerofoil.alpha_stall_neg < b.mean_alpha_e[0] < p.aerofoil.alpha_stall  # linear range
    # the profile drag and the lifting line's induced drag (1 + delta) C_L^2 / (pi AR)
    delta, _ = rectangular_wing(FEATHER[1], p.aerofoil.cl_alpha)
    induced = (1 + delta) * cl * cl / (math.pi * FEATHER[1])
    assert 1 / math.tan(gamma) == pytest.approx(cl / (p.aerofoil.linear_cd(cl) + induced), rel=1e-2)


@pytest.mark.integration
def test_a_thermal_core_climbs_a_circling_glider():
    # One wide updraft on a large field, centred on the start; the same circling glider with
    # the updraft switched off is the reference. In air rising at w the glider's motion relative
    # to the air is unchanged, so the altitude difference is the integral of w along its path.
    base = dict(n_sinks=0, n_updrafts=1, field_size=20_000.0, thermal_radius=(300.0, 300.0), mission_time=200.0,
                start_altitude=100.0)
    circling = np.array([[TRIM + 0.02, TRIM - 0.02]])
    runs = {}
    for w in (2.0, 0.0):
        p = GliderParams(updraft_strength=(w, w), **base)
        b = _batch([FEATHER], p)
        b.thermals[:, 0, :2] = 0.0
        b.prev_distance[:] = np.hypot(*b.waypoint[0])
        heading, z, lift = [], [], 0.0
        for _ in range(1200):
            b.step(circling)
            s = b.nose_state()
            heading.append(s["yaw"][0]), z.append(s["altitude"][0])
            lift += s["wind"][0] * p.control_dt
            assert np.hypot(s["north"][0], s["west"][0]) < 150.0  # stays in the core
        turns = np.abs(np.sum(np.diff(np.unwrap(heading)))) / (2 * math.pi)
        runs[w] = (z[-1] - z[0], lift, turns)
    (climb, lift, turns), (glide, _, turns0) = runs[2.0], runs[0.0]
    assert turns > 3 and turns0 > 3  # it circles
    assert climb > 50.0 and glide < 0.0  # the thermal lifts it; still air does not
    assert climb - glide == pytest.approx(lift, rel=0.05)


@pytest.mark.integration
def test_design_space_is_stable_at_rest_in_a_glide_and_under_random_commands():
    s, ar = np.meshgrid(np.linspace(0.04, 0.3, 4), np.linspace(4, 24, 4))
    designs = np.c_[s.ravel(), ar.ravel()]
    rng = np.random.default_rng(0)
    for start_airspeed, commands in [(1e-3, "trim"), (3.5, "trim"), (3.5, "random")]:
        p = GliderParams(start_airspeed=start_airspeed, mission_time=20.0, start_altitude=200.0, **STILL)
        b = _batch(designs, p)
        for _ in range(p.episode_steps - 1):
            a = rng.uniform(-1, 1, (len(designs), 2)) if commands == "random" else np.full((len(designs), 2), TRIM)
            obs, rewards, _, _, final = b.step(a)
            assert np.all(np.isfinite(obs)) and np.all(np.isfinite(rewards)) and np.all(np.isfinite(b.data.qpos))
        assert b.broken_count == 0, (start_airspeed, commands)


def test_batch_equals_single_gliders():
    p = GliderParams()
    designs = [[0.24, 17.25], [0.05, 5.0], [0.3, 24.0]]
    seeds = [11, 12, 13]
    batch = _batch(designs, p, seeds)
    singles = [_batch([d], p, [s]) for d, s in zip(designs, seeds)]
    rng = np.random.default_rng(1)
    for _ in range(60):
        a = rng.uniform(-1, 1, (3, 2))
        out = batch.step(a)
        for i, single in enumerate(singles):
            one = single.step(a[i : i + 1])
            for x, y in zip(out, one):
                assert np.array_equal(x[i], y[0])  # bit for bit
            assert np.array_equal(batch.last_terms[i], single.last_terms[0])


def test_reward_terms_follow_the_appendix_and_sum_to_the_reward():
    p = GliderParams()
    b = _batch([FEATHER, (0.1, 8.0)], p, [3, 4])
    w = p.weights
    for _ in range(30):
        prev = b.prev_distance.copy()
        obs, rewards, terminated, _, final = b.step(np.full((2, 2), TRIM))
        s = b.nose_state()
        terms = dict(zip(TERM_NAMES, b.last_terms.T))
        assert np.allclose(rewards, b.last_terms.sum(axis=1))
        assert np.allclose(terms["alpha"], -w.alpha * s["alpha"] ** 2)
        assert np.allclose(terms["theta"], -w.theta * s["pitch"] ** 2)
        assert np.allclose(terms["beta"], -w.beta * np.abs(s["beta"]))
        assert np.allclose(terms["pitch_rate"], -w.pitch_rate * np.abs(s["q"]))
        assert np.allclose(terms["thermal"], w.thermal * s["wind"])
        assert np.allclose(terms["sink"], w.sink * np.minimum(s["climb_rate"], 0.0))
        assert np.allclose(terms["closure"], w.closure * (prev - final[:, 10]), atol=1e-4)
        bearing = np.arctan2(final[:, 11], final[:, 12])
        assert np.allclose(terms["heading"], -w.heading * np.abs(bearing), atol=1e-5)
        assert np.all(terms["end"] == 0.0) and not terminated.any()


def test_reaching_a_waypoint_pays_and_draws_the_next_one():
    p = GliderParams()
    b = _batch([FEATHER], p)
    s = b.nose_state()
    b.waypoint[0] = (s["north"][0] + 1.0, s["west"][0])  # just ahead
    b.prev_distance[0] = 1.0
    _, reward, terminated, _, final = b.step(np.full((1, 2), TRIM))
    assert b.last_terms[0, 0] == WAYPOINT_REWARD * p.weights.end and not terminated[0]
    assert b.waypoints_reached[0] == 1
    lo, hi = p.waypoint_distance
    assert lo - 1.0 <= final[0, 10] <= hi + 1.0  # the next one, from where the glider is
    assert reward[0] > 250.0


def test_crash_and_stall_end_the_episode_with_the_penalty():
    p = GliderParams(start_altitude=0.3, **STILL)
    b = _batch([FEATHER], p)
    for _ in range(50):
        _, reward, terminated, truncated, _ = b.step(np.full((1, 2), TRIM))
        if terminated[0]:
            break
    assert terminated[0] and not truncated[0] and b.final_outcome[0] == "crash"
    assert b.final_episode_terms[0, 0] == -FAILURE_PENALTY and reward[0] < -1000
    assert b.t[0] == 0 and b.nose_state()["altitude"][0] == pytest.approx(0.3)  # auto-reset
    # Full down elevon pitches a tailless wing over into a tumble: a stall.
    b = _batch([FEATHER], GliderParams(start_altitude=200.0, **STILL))
    for _ in range(100):
        _, reward, terminated, _, _ = b.step(np.ones((1, 2)))
        if terminated[0]:
            break
    assert terminated[0] and b.final_outcome[0] == "stall" and reward[0] < -1000


def test_design_changes_rebuild_the_model_and_keep_the_other_gliders_state():
    p = GliderParams()
    b = _batch([FEATHER, FEATHER], p, [5, 6])
    ref = _batch([FEATHER], p, [6])
    for _ in range(5):
        b.step(np.full((2, 2), TRIM)), ref.step(np.full((1, 2), TRIM))
    b.set_designs([0], [[0.1, 6.0]])
    b.reset([0])
    assert b.layouts[0].aspect_ratio == 6.0 and b.model.body_subtreemass[1] < ref.model.body_subtreemass[1]
    for _ in range(5):
        out, one = b.step(np.full((2, 2), TRIM)), ref.step(np.full((1, 2), TRIM))
        assert np.array_equal(out[4][1], one[4][0])  # glider 1 never noticed


def test_bad_input_is_refused():
    b = ThermalGliderBatch(2, seeds=[0, 1])
    with pytest.raises(RuntimeError, match="set_designs"):
        b.reset([0])
    with pytest.raises(ValueError, match="outside the design space"):
        b.set_designs([0], [[0.5, 10.0]])
    with pytest.raises(ValueError, match="shape"):
        b.set_designs([0], [[0.2, 10.0, 1.0]])
    b.set_designs([0, 1], [FEATHER, FEATHER])
    b.reset([0, 1])
    with pytest.raises(ValueError, match="finite"):
        b.step(np.array([[np.nan, 0.0], [0.0, 0.0]]))
    with pytest.raises(ValueError, match="GliderParams.dt"):
        GliderParams(dt=0.0)
    with pytest.raises(ValueError, match="stiffness_model"):
        GliderParams(stiffness_model="stiff")


def test_case_registry_names_the_feather_and_shortens_episodes():
    case = get_case("glider")
    assert case.obs_dim == 16 and case.act_dim == 2 and case.episode_steps == GliderParams().episode_steps
    assert np.allclose(case.parse_design("feather"), FEATHER)
    assert np.allclose(case.parse_design("s_ref=0.1,aspect_ratio=5"), [0.1, 5.0])
    with pytest.raises(ValueError, match="feather"):
        case.parse_design("albatross")
    short = get_case("glider", episode_steps=30)
    sim = short.make_batch(1, [0])
    assert short.episode_steps == 30 and sim.episode_steps == 30


def test_gymnasium_env_passes_check_env_and_reports_the_terms():
    env = gym.make(GLIDER_ENV_ID)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped, skip_render_check=True)
    assert [str(w.message) for w in caught] == []
    obs, info = env.reset(seed=0, options={"design": "feather"})
    assert obs.shape == (16,) and obs.dtype == np.float32 and np.allclose(info["design"], FEATHER)
    assert obs[0] == pytest.approx(3.5) and obs[8] == pytest.approx(20.0)
    total = 0.0
    while True:
        obs, reward, terminated, truncated, info = env.step(np.full(2, TRIM, dtype=np.float32))
        assert env.observation_space.contains(obs)
        total += reward
        if terminated or truncated:
            break
    assert set(info["episode_terms"]) == set(TERM_NAMES) and info["outcome"] in ("crash", "stall", "time")
    assert sum(info["episode_terms"].values()) == pytest.approx(total, rel=1e-9, abs=1e-6)
    with pytest.raises(RuntimeError, match="reset"):
        env.step(np.zeros(2, dtype=np.float32))
    with pytest.raises(ValueError, match="named design"):
        env.reset(options={"design": "albatross"})
    from coaegis.common.envs.glider_env import ThermalGliderEnv

    with pytest.raises(ValueError, match="render_mode"):
        ThermalGliderEnv(render_mode="human")


_RENDER = """
import os, sys
if sys.argv[1] == "mujoco-first":
    import mujoco  # settles on GLFW: no MUJOCO_GL, no display
before = dict(os.environ)
import numpy as np, gymnasium as gym, coaegis
assert dict(os.environ) == before, "importing coaegis changed the environment"
env = gym.make("coaegis/ThermalGlider-v0", render_mode="rgb_array")
env.reset(seed=0, options={"design": "feather"})
try:
    frame = env.render()
except RuntimeError as err:
    print("ERROR", err); sys.exit(3)
assert frame.shape == (360, 480, 3) and frame.dtype == np.uint8
print("OK", os.environ.get("MUJOCO_GL"), float(frame.std()))
"""


@pytest.mark.integration
@pytest.mark.parametrize("order", ["package-first", "mujoco-first"])
def test_rgb_array_renders_on_a_headless_machine_with_no_variables_set(order):
    """As an outside user runs it: no MUJOCO_GL, no display. Importing coaegis changes no
    environment variable, whichever of coaegis and mujoco comes first; the env gives its renderer
    an EGL context itself (Mesa's EGL: CI installs it with chromium's dependencies). A real frame
    comes back."""
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM", "DISPLAY",
                                                              "WAYLAND_DISPLAY")}
    out = subprocess.run([sys.executable, "-c", _RENDER, order], env=env, capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stdout + out.stderr
    words = out.stdout.split()
    assert words[1] == "None"  # MUJOCO_GL is left as the user had it
    assert float(words[-1]) > 5.0  # not a blank image
    check = ("import gymnasium as gym, coaegis\nfrom gymnasium.utils.env_checker import check_env\n"
             "check_env(gym.make('coaegis/ThermalGlider-v0', render_mode='rgb_array').unwrapped)\nprint('checked')")
    if order == "package-first":  # and gymnasium's own checker, render check included
        out = subprocess.run([sys.executable, "-c", check], env=env, capture_output=True, text=True, timeout=300)
        assert out.returncode == 0 and "checked" in out.stdout, out.stdout + out.stderr[-3000:]


@pytest.mark.integration
def test_a_users_own_gl_choice_is_kept_and_its_failure_says_what_to_do():
    env = {k: v for k, v in os.environ.items() if k not in ("PYOPENGL_PLATFORM", "DISPLAY", "WAYLAND_DISPLAY")}
    out = subprocess.run([sys.executable, "-c", _RENDER, "package-first"], env={**env, "MUJOCO_GL": "glfw"},
                         capture_output=True, text=True, timeout=120)
    assert out.returncode == 3 and "MUJOCO_GL=egl" in out.stdout and "libegl1" in out.stdout, out.stdout + out.stderr


@pytest.mark.integration
@pytest.mark.timeout(600)  # its waits: the run 300 s, the report 120 s, the flight; each names what it waited for
def test_coaegis_run_glider_finishes_over_zenoh(tmp_path):
    """A shortened co-design run of the glider case through the real processes and topics:
    16-step missions so episodes finish, two components, one prune."""
    import json

    from runs import coaegis

    run_dir = tmp_path / "glider"
    result = coaegis("run", "glider", "--workers", "2", "--seed", "0", "--run-dir", str(run_dir), "--no-progress",
                     "--set", "algorithm.n_env=4", "--set", "algorithm.n_step=16", "--set", "algorithm.n_design=2",
                     "--set", "algorithm.n_inner=1", "--set", "algorithm.n_freeze=1", "--set", "algorithm.n_prune=2",
                     "--set", "evaluation.n_eval=1", "--set", "episode_steps=16",
                     "--total-steps", "384", timeout=300)
    assert result.returncode == 0, result.stderr[-3000:]
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["case"] == "glider" and summary["total_steps"] == 384
    assert set(summary["best_design"]) == {"s_ref", "aspect_ratio"}
    space = get_case("glider").design_space
    assert space.contains(space.from_mapping(summary["best_design"]))
    log = read_log(run_dir / "distribution.jsonl")
    assert log.states[-1]["phase"] == "finished" and log.states[-1]["n_prunes"] == len(log.prunes) >= 1
    # The report flies the final policy with the best design and draws the flight path.
    out = tmp_path / "report"
    result = coaegis("report", str(run_dir), "--out", str(out), timeout=120)
    assert result.returncode == 0, result.stderr[-3000:]
    figure = out / f"flight_path_{summary['run']}.png"
    assert figure.stat().st_size > 10_000 and figure.name in (out / "report.md").read_text()
    from coaegis.services.report.flight import fly

    flight = fly(run_dir, summary["best_design"])
    assert flight.path.shape[1] == 3 and abs(flight.path[0, 2] - 20.0) < 1e-9  # starts at 20 m
    assert 1 <= len(flight.path) <= 17 and flight.outcome in ("crash", "stall", "time")
