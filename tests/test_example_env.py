"""The stand-alone example package examples/coaegis-pendulum (DesignPendulum-v0), which uses no coaegis code.

It is imported from the source tree, uninstalled: one subprocess with PYTHONPATH=examples/coaegis-pendulum
(this suite does not edit sys.path) runs every measurement in CHECKS and prints them as JSON; the tests
below assert on them. A check that raises in the subprocess fails only its own test.
"""

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = pytest.mark.integration

EXAMPLE_DIR = Path(__file__).resolve().parent.parent / "examples" / "coaegis-pendulum"
G = 9.81  # m/s^2, PendulumParams.gravity

CHECKS = r'''
import json, math, sys, traceback, warnings

imported_before_make = "coaegis_pendulum" in sys.modules
import gymnasium
import numpy as np
from gymnasium.utils.env_checker import check_env

ZERO = np.zeros(1, dtype=np.float32)


def hexes(obs, reward=None):
    return [float(x).hex() for x in obs] + ([] if reward is None else [float(reward).hex()])


def check_make():
    env = gymnasium.make("coaegis_pendulum:DesignPendulum-v0")  # "module:EnvId" imports the module first
    import coaegis_pendulum
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
    obs, info = env.reset(seed=0)
    steps, terminated, truncated, inside = 0, False, False, env.observation_space.contains(obs)
    while not (terminated or truncated):
        obs, reward, terminated, truncated, _ = env.step(np.ones(1, dtype=np.float32))
        inside = inside and env.observation_space.contains(obs) and isinstance(reward, float)
        steps += 1
    return {"imported_before_make": imported_before_make, "warnings": [str(w.message) for w in caught],
            "max_episode_steps": env.spec.max_episode_steps, "steps": steps, "terminated": terminated,
            "truncated": truncated, "inside": bool(inside), "version": coaegis_pendulum.__version__,
            "file": coaegis_pendulum.__file__, "coaegis_modules": sorted(m for m in sys.modules
                                                                         if m == "coaegis" or m.startswith("coaegis."))}


def trace(env, steps, what=0):
    """theta (what=0) after each zero-torque step, starting from the state set before."""
    out = [env.state[what]]
    for _ in range(steps):
        env.step(ZERO)
        out.append(env.state[what])
    return out


def check_period():
    from coaegis_pendulum import DesignPendulumEnv, PendulumParams
    result = {}
    for length, mass in ((0.3, 0.2), (1.5, 2.0)):
        env = DesignPendulumEnv(PendulumParams(damping=0.0))
        env.reset(seed=0, options={"design": {"length": length, "mass": mass}})
        env.set_state(0.02, 0.0)
        period = 2 * math.pi * math.sqrt(length / env.params.gravity)
        result[str(length)] = {"dt": env.params.dt, "theta": trace(env, round(5.3 * period / env.params.dt))}
    return result


def check_damped():
    from coaegis_pendulum import DesignPendulumEnv, PendulumParams
    result = []
    for length, mass, damping in ((0.5, 0.4, 0.05), (0.5, 2.0, 0.05), (1.0, 1.0, 0.2)):
        env = DesignPendulumEnv(PendulumParams(damping=damping))
        env.reset(seed=0, options={"design": {"length": length, "mass": mass}})
        env.set_state(0.02, 0.0)
        result.append({"length": length, "mass": mass, "damping": damping, "dt": env.params.dt,
                       "theta": trace(env, round(10.5 / env.params.dt))})
    return result


def rollout(env, seed, design, actions):
    options = None if design is None else {"design": design}
    obs, info = env.reset(seed=seed, options=options)
    out = [hexes(obs)]
    for a in actions:
        obs, reward, terminated, truncated, _ = env.step(np.array([a], dtype=np.float32))
        out.append(hexes(obs, reward))
    return info["design"], out


def check_design_matters():
    from coaegis_pendulum import DesignPendulumEnv
    actions = [1.0] + np.random.default_rng(0).uniform(-1, 1, 49).tolist()
    out = {}
    for name, design in (("short", {"length": 0.3, "mass": 1.0}), ("long", {"length": 1.5, "mass": 1.0}),
                         ("light", {"length": 0.9, "mass": 0.2}), ("heavy", {"length": 0.9, "mass": 2.0})):
        out[name] = rollout(DesignPendulumEnv(), 7, design, actions)[1]
    return out


def check_bad_designs():
    from coaegis_pendulum import DesignPendulumEnv
    good = {"length": 1.0, "mass": 1.0}
    cases = {"unknown": {**good, "width": 0.1}, "missing": {"length": 1.0},
             "too_long": {"length": 1.6, "mass": 1.0}, "too_light": {"length": 1.0, "mass": 0.1},
             "nan": {"length": 1.0, "mass": float("nan")}, "inf": {"length": float("inf"), "mass": 1.0},
             "not_a_number": {"length": "long", "mass": 1.0}}
    out = {}
    for name, design in cases.items():
        env = DesignPendulumEnv()
        env.reset(seed=0, options={"design": good})
        try:
            env.reset(seed=0, options={"design": design})
            out[name] = {"raised": None}
        except Exception as exc:
            out[name] = {"raised": type(exc).__name__, "message": str(exc)}
        out[name]["design_after"] = env.design
    for name, action in (("nan_action", float("nan")), ("inf_action", float("inf"))):
        env = DesignPendulumEnv()
        env.reset(seed=0)
        try:
            env.step(np.array([action], dtype=np.float32))
            out[name] = {"raised": None}
        except Exception as exc:
            out[name] = {"raised": type(exc).__name__, "message": str(exc)}
    return out


def check_determinism():
    from coaegis_pendulum import DesignPendulumEnv
    actions = np.random.default_rng(1).uniform(-1.2, 1.2, 200).tolist()
    design = {"length": 0.42, "mass": 1.7}
    first = rollout(DesignPendulumEnv(), 3, design, actions)[1]
    env = DesignPendulumEnv()
    default = env.reset(seed=0)[1]["design"]
    second = rollout(env, 3, design, actions)[1]
    kept_design, kept = rollout(env, 3, None, actions)  # reset without a design keeps the last one
    kept_empty_options = env.reset(seed=5, options={})[1]["design"]
    other = rollout(DesignPendulumEnv(), 4, design, actions)[1]
    return {"first": first, "second": second, "kept": kept, "kept_design": kept_design, "default": default,
            "kept_empty_options": kept_empty_options, "other_seed": other}


results = {}
for name, check in [(k, v) for k, v in globals().items() if k.startswith("check_") and k != "check_env"]:
    try:
        results[name] = check()
    except Exception:
        results[name] = {"error": traceback.format_exc()}
print(json.dumps(results))
'''


@pytest.fixture(scope="module")
def results(tmp_path_factory):
    # cwd is an empty directory, so only PYTHONPATH can supply coaegis_pendulum
    proc = subprocess.run([sys.executable, "-c", CHECKS], cwd=tmp_path_factory.mktemp("pendulum"),
                          env={**os.environ, "PYTHONPATH": str(EXAMPLE_DIR)}, capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout.splitlines()[-1])


def measured(results, name):
    result = results[f"check_{name}"]
    if isinstance(result, dict) and "error" in result:
        pytest.fail(f"check_{name} raised in the subprocess:\n{result['error']}")
    return result


def zero_crossings(theta, dt):
    """Times (s) where theta changes sign, linearly interpolated between samples dt apart."""
    times = []
    for i in range(1, len(theta)):
        a, b = theta[i - 1], theta[i]
        if (a < 0 <= b) or (a > 0 >= b):
            times.append((i - 1 + a / (a - b)) * dt)
    return times


def maxima(theta, dt):
    """(time (s), value) of each local maximum of theta, refined by a parabola through three samples."""
    out = []
    for i in range(1, len(theta) - 1):
        y0, y1, y2 = theta[i - 1], theta[i], theta[i + 1]
        if y0 < y1 >= y2:
            x = 0.5 * (y0 - y2) / (y0 - 2 * y1 + y2)
            out.append(((i + x) * dt, y1 - 0.25 * (y0 - y2) * x))
    return out


def test_check_env_passes_and_make_imports_the_package_without_coaegis(results):
    r = measured(results, "make")
    assert not r["imported_before_make"]  # so gymnasium.make's "module:EnvId" form did the import
    assert r["warnings"] == []
    assert Path(r["file"]).resolve().parent == EXAMPLE_DIR / "coaegis_pendulum"  # the source tree, not an install
    assert r["version"] == "0.1.0"
    assert r["coaegis_modules"] == []  # the example needs no coaegis code
    assert r["max_episode_steps"] == 200
    assert (r["steps"], r["terminated"], r["truncated"]) == (200, False, True)
    assert r["inside"]  # every observation lay in observation_space, every reward was a float


@pytest.mark.parametrize("length", [0.3, 1.5])
def test_undamped_small_swing_period_matches_closed_form(results, length):
    r = measured(results, "period")[str(length)]
    crossings = zero_crossings(r["theta"], r["dt"])
    assert len(crossings) >= 9  # at least four whole periods
    period = 2 * (crossings[-1] - crossings[0]) / (len(crossings) - 1)
    # Error budget at the env's own dt = 0.05 s: RK4's period error ~ (omega dt)^4 / 120 = 6e-5 at L = 0.3
    # (omega = 5.7 rad/s), 2e-6 at L = 1.5; the 0.02 rad amplitude lengthens the true period by
    # theta0^2 / 16 = 2.5e-5; linear interpolation of a crossing, where theta'' = 0, errs by
    # ~(omega dt)^3 / 24 of a radian-time unit, a few 1e-5 of a period over four periods. 1e-3 leaves a
    # margin of 10, yet is a third of the (omega dt)^2 / 24 = 3.4e-3 error semi-implicit Euler would make.
    assert period == pytest.approx(2 * math.pi * math.sqrt(length / G), rel=1e-3)


def test_damped_amplitude_decays_like_exp_minus_b_t_over_2_m_l2(results):
    rates = []
    for r in measured(results, "damped"):
        rate = r["damping"] / (2 * r["mass"] * r["length"] ** 2)  # 1/s
        peaks = maxima(r["theta"], r["dt"])
        assert len(peaks) >= 4
        (t0, a0), (t_last, a_last) = peaks[0], peaks[-1]
        rates.append(math.log(a0 / a_last) / (t_last - t0))  # the measured decay rate (1/s)
        for t, a in peaks[1:]:
            # a linear damped oscillator's successive maxima fall exactly as exp(-rate t); RK4 and the
            # parabolic refinement of the peaks err by O((omega dt)^4) ~ 1e-4, and the 0.02 rad amplitude's
            # nonlinearity by theta0^2 / 6 ~ 1e-4
            assert a / a0 == pytest.approx(math.exp(-rate * (t - t0)), rel=1e-3)
    # the decay is real (0.25, 0.05 and 0.1 1/s expected) and the bob mass, a design variable, sets it:
    # five times the mass on the same pole, a fifth of the rate
    assert min(rates) > 0.04
    assert rates[0] / rates[1] == pytest.approx(5.0, rel=1e-2)


def test_the_design_changes_the_dynamics(results):
    r = measured(results, "design_matters")
    for a, b in (("short", "long"), ("light", "heavy")):
        assert r[a][0] == r[b][0]  # same seed: the same initial observation whatever the design
        assert sum(x != y for x, y in zip(r[a][1:], r[b][1:])) == len(r[a]) - 1  # every step then differs
    # the first action is +1 from the same state near the bottom: tau / (m L^2) is 25 times larger for the
    # short pole and 10 times for the light bob (gravity's pull back, g theta / L, is smaller than either
    # torque term at |theta| <= 0.1), so they gain more angular velocity (obs[2]) in one step
    for fast, slow in (("short", "long"), ("light", "heavy")):
        gain = {name: float.fromhex(r[name][1][2]) - float.fromhex(r[name][0][2]) for name in (fast, slow)}
        assert gain[fast] > 5 * gain[slow] > 0


@pytest.mark.parametrize("case, key", [("unknown", "width"), ("missing", "mass"), ("too_long", "length"),
                                       ("too_light", "mass"), ("nan", "mass"), ("inf", "length"),
                                       ("not_a_number", "length")])
def test_bad_design_raises_value_error_naming_the_key(results, case, key):
    r = measured(results, "bad_designs")[case]
    assert r["raised"] == "ValueError"
    assert repr(key) in r["message"]
    assert "length in [0.3, 1.5]" in r["message"] and "mass in [0.2, 2.0]" in r["message"]  # what is allowed
    assert r["design_after"] == {"length": 1.0, "mass": 1.0}  # a rejected design leaves the last one in place


@pytest.mark.parametrize("case", ["nan_action", "inf_action"])
def test_non_finite_action_raises_value_error(results, case):
    assert measured(results, "bad_designs")[case]["raised"] == "ValueError"


def test_same_seed_design_and_actions_give_bit_identical_trajectories(results):
    r = measured(results, "determinism")
    assert len(r["first"]) == 201
    assert r["first"] == r["second"]  # a fresh env and a reused one
    assert r["other_seed"][0] != r["first"][0]  # the seed does matter
    assert r["default"] == {"length": 0.9, "mass": 1.1}  # the middle of DESIGN_BOUNDS
    assert r["kept_design"] == r["kept_empty_options"] == {"length": 0.42, "mass": 1.7}
    assert r["kept"] == r["first"]  # the kept design is the one simulated, not only reported
