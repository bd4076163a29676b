"""Spring-mass-damper case: physics, batched simulator and Gymnasium wrapper."""

import math
import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from scipy.integrate import solve_ivp
from scipy.stats import kstest

import coaegis.common.envs  # noqa: F401  (registers the env id)
from coaegis.common.cases.smd import (
    SMD_DESIGN_SPACE,
    SMDParams,
    SpringMassDamperBatch,
    observation_bound,
    sample_reference_schedule,
    zoh_matrices,
)
from coaegis.common.envs import SMD_ENV_ID

P = SMDParams()


# ---------------------------------------------------------------------------
# Closed-form solution of m x'' + c x' + k x = F (F constant), written from the
# characteristic roots, independently of the matrix exponential.
# ---------------------------------------------------------------------------


def analytic_state(x0, v0, k, c, m, F, t):
    if k == 0 and c == 0:  # free mass under constant force
        return x0 + v0 * t + F / (2 * m) * t**2, v0 + F / m * t
    if k == 0:  # first order in v: v -> F / c exponentially with rate c / m
        v_inf = F / c
        decay = math.exp(-c * t / m)
        return x0 + v_inf * t + (v0 - v_inf) * (m / c) * (1 - decay), v_inf + (v0 - v_inf) * decay
    xp = F / k  # static deflection (particular solution)
    y0 = x0 - xp
    disc = c * c - 4 * m * k
    if disc > 0:
        r1 = (-c + math.sqrt(disc)) / (2 * m)
        r2 = (-c - math.sqrt(disc)) / (2 * m)
        a = (v0 - r2 * y0) / (r1 - r2)
        b = (r1 * y0 - v0) / (r1 - r2)
        e1, e2 = math.exp(r1 * t), math.exp(r2 * t)
        return xp + a * e1 + b * e2, a * r1 * e1 + b * r2 * e2
    if disc < 0:
        s = -c / (2 * m)
        w = math.sqrt(-disc) / (2 * m)
        b = (v0 - s * y0) / w
        cos, sin, env = math.cos(w * t), math.sin(w * t), math.exp(s * t)
        y = env * (y0 * cos + b * sin)
        return xp + y, s * y + env * w * (b * cos - y0 * sin)
    r = -c / (2 * m)  # repeated root
    g = v0 - r * y0
    env = math.exp(r * t)
    return xp + env * (y0 + g * t), env * (r * (y0 + g * t) + g)


DESIGNS = {
    "underdamped": (1.0, 0.2),
    "overdamped": (0.1, 1.0),
    "critically_damped": (0.25, 1.0),  # c^2 = 4 m k exactly in floating point
    "critically_negative": (0.25, -1.0),
    "negative_stiffness": (-1.0, 0.5),
    "negative_both": (-0.7, -0.9),
    "negative_damping": (1.0, -0.5),
    "k_zero": (0.0, 0.7),
    "k_zero_negative_c": (0.0, -0.7),
    "c_zero": (1.0, 0.0),
    "c_zero_negative_k": (-1.0, 0.0),
    "k_c_zero": (0.0, 0.0),
}


@pytest.mark.parametrize("dt", [P.dt, 1.7])
@pytest.mark.parametrize("name", list(DESIGNS))
def test_zoh_step_matches_closed_form(name, dt):
    k, c = DESIGNS[name]
    params = SMDParams(dt=dt)
    Ad, Bd = zoh_matrices(np.array([[k, c]]), params)
    for x0, v0, u in [(0.0, 0.0, 1.0), (1.3, -0.4, -1.0), (-2.0, 3.0, 0.35), (0.5, 0.5, 0.0)]:
        got = Ad[0] @ np.array([x0, v0]) + Bd[0] * u
        want = np.array(analytic_state(x0, v0, k, c, params.mass, params.f_max * u, dt))
        np.testing.assert_allclose(got, want, rtol=1e-9, atol=1e-12 * (1 + np.abs(want).max()))


def test_rollout_matches_fine_ode_integration():
    design = np.array([-0.4, 0.5])  # open-loop unstable, stabilised by the feedback below
    b = SpringMassDamperBatch(1, seeds=[11])
    b.set_designs(np.array([0]), design[None])
    b.reset(np.array([0]))
    s = b.state[0].copy()
    x_ref = b.x_ref[0].copy()
    k, c = design
    for n in range(200):
        u = float(np.clip(0.8 * (x_ref[n] - b.state[0, 0]) - 0.6 * b.state[0, 1], -1, 1))
        _, r, term, trunc, _ = b.step(np.array([[u]]))
        sol = solve_ivp(
            lambda t, y: [y[1], (P.f_max * u - c * y[1] - k * y[0]) / P.mass],
            (0.0, P.dt), s, method="DOP853", rtol=1e-12, atol=1e-13,
        )
        s = sol.y[:, -1]
        np.testing.assert_allclose(b.state[0], s, rtol=1e-8, atol=1e-10)
        assert not term[0] and not trunc[0]
        # Reward uses the post-transition position against the reference held during the step.
        assert r[0] == pytest.approx(-((x_ref[n] - s[0]) ** 2), rel=1e-8, abs=1e-12)


@pytest.mark.integration
def test_batch_equals_single_slot_runs():
    seeds = [3, 1, 4, 1_000_003, 5, 9, 2, 6]
    designs = np.array([[1, 1], [-1, -1], [0.2, -0.3], [0, 0], [-0.5, 0.9], [1, -1], [0.7, 0.1], [-1, 0]])
    steps = 600  # > 2 episodes of 256 steps, so truncations and resets happen
    actions = np.random.default_rng(0).uniform(-1.2, 1.2, (steps, 8, 1))  # also exercises clipping

    batch = SpringMassDamperBatch(8, seeds=seeds)
    batch.set_designs(np.arange(8), designs)
    out_batch = [batch.reset(np.arange(8))]
    for n in range(steps):
        out_batch.extend(batch.step(actions[n]))

    for i in range(8):
        single = SpringMassDamperBatch(1, seeds=[seeds[i]])
        single.set_designs(np.array([0]), designs[i : i + 1])
        out_single = [single.reset(np.array([0]))]
        for n in range(steps):
            out_single.extend(single.step(actions[n, i : i + 1]))
        for a, s in zip(out_batch, out_single):
            np.testing.assert_array_equal(a[i], s[0])

    terminated = np.array(out_batch[3::5])
    truncated = np.array(out_batch[4::5])
    assert terminated.any() and truncated.any()  # the comparison crossed both kinds of auto-reset
    assert not (terminated & truncated).any()


def test_auto_reset_and_final_obs():
    b = SpringMassDamperBatch(2, seeds=[7, 8])
    b.set_designs(np.array([0, 1]), np.array([[1.0, 1.0], [0.5, 0.5]]))
    b.reset(np.array([0, 1]))
    first_schedule = b.x_ref.copy()
    for n in range(P.episode_steps):
        obs, r, term, trunc, final = b.step(np.zeros((2, 1)))
        if n < P.episode_steps - 1:
            assert not trunc.any() and np.array_equal(obs, final)
    assert trunc.all() and not term.any()
    assert final[0, 3] == np.float32(first_schedule[0, -1])  # last obs shows x_ref at t = T dt
    assert np.all(b.t == 0)
    assert not np.array_equal(b.x_ref, first_schedule)  # a fresh schedule was drawn
    np.testing.assert_array_equal(obs[:, 3], b.x_ref[:, 0].astype(np.float32))
    assert np.all(np.abs(obs[:, :2]) <= P.init_noise)


def test_reference_schedule_statistics():
    rng = np.random.default_rng(123)
    all_levels = []
    lo_steps = math.floor(P.tau_min / P.dt)
    hi_steps = math.ceil(P.tau_max / P.dt)
    for _ in range(300):
        x_ref, tau, levels = sample_reference_schedule(rng, P.episode_steps, P.dt, P.x_ref_max, P.tau_min, P.tau_max)
        assert x_ref.shape == (P.episode_steps + 1,)
        assert tau[0] == 0.0 and tau[-1] > P.episode_steps * P.dt
        durations = np.diff(tau)
        assert np.all((durations >= P.tau_min) & (durations <= P.tau_max))
        assert np.all(np.abs(levels) <= P.x_ref_max) and np.all(np.abs(x_ref) <= P.x_ref_max)
        # Each grid point carries the level of the hold interval that contains it.
        for n in range(0, P.episode_steps + 1, 17):
            i = np.nonzero(tau <= n * P.dt)[0][-1]
            assert x_ref[n] == levels[i]
        # Run lengths on the grid: every complete hold spans floor or ceil of dtau / dt steps.
        change = np.flatnonzero(np.diff(x_ref)) + 1
        runs = np.diff(np.concatenate(([0], change, [len(x_ref)])))
        assert np.all((runs[:-1] >= lo_steps) & (runs[:-1] <= hi_steps))
        assert runs[-1] <= hi_steps
        all_levels.append(np.unique(x_ref))
    # Levels are uniform on [-x_ref_max, x_ref_max].
    levels = np.concatenate(all_levels)
    assert kstest(levels, "uniform", args=(-P.x_ref_max, 2 * P.x_ref_max)).pvalue > 1e-3


def test_batch_schedules_are_per_slot_and_in_range():
    b = SpringMassDamperBatch(4, seeds=[0, 1, 2, 3])
    b.set_designs(np.arange(4), np.zeros((4, 2)))
    obs = b.reset(np.arange(4))
    assert np.all(np.abs(b.x_ref) <= P.x_ref_max)
    assert len({tuple(row) for row in b.x_ref}) == 4
    np.testing.assert_array_equal(obs[:, 3], b.x_ref[:, 0].astype(np.float32))
    np.testing.assert_array_equal(obs[:, 2], (b.x_ref[:, 0] - b.state[:, 0]).astype(np.float32))


def _zero_action_episode(design, seed):
    b = SpringMassDamperBatch(1, seeds=[seed])
    b.set_designs(np.array([0]), np.array([design]))
    b.reset(np.array([0]))
    x_ref = b.x_ref[0].copy()
    rewards = []
    for _ in range(P.episode_steps):
        _, r, term, trunc, final = b.step(np.zeros((1, 1)))
        rewards.append(r[0])
        if term[0] or trunc[0]:
            return np.array(rewards), bool(term[0]), final[0], x_ref


def test_divergence_terminates_and_is_not_rewarded():
    seed = 5
    rewards, terminated, final, x_ref = _zero_action_episode([-1.0, -1.0], seed)
    n = len(rewards)
    assert terminated and n < P.episode_steps
    assert abs(final[0]) > P.x_limit or abs(final[1]) > P.v_limit

    remaining = P.episode_steps - n
    sq_err = (x_ref[n - 1] - float(final[0])) ** 2
    assert rewards[-1] == pytest.approx(-(1 + remaining) * sq_err, rel=1e-5)
    # The charge per remaining step is at least what sitting at the divergence
    # boundary, as close to the reference as possible, would cost per step.
    assert rewards[-1] <= -(1 + remaining) * (P.x_limit - P.x_ref_max) ** 2

    # Ending early is not rewarded. Any episode that survives while staying in
    # the reference band |x| <= x_ref_max scores at least -T (2 x_ref_max)^2;
    # without the penalty this diverged episode would beat that bound, with it
    # the episode falls below it.
    band_worst = -P.episode_steps * (2 * P.x_ref_max) ** 2
    unpenalised = rewards[:-1].sum() - sq_err
    assert unpenalised > band_worst
    assert rewards.sum() < band_worst
    # Doing nothing on a stable design (same seed, so same reference) also beats diverging.
    stable_rewards, stable_terminated, _, stable_ref = _zero_action_episode([1.0, 1.0], seed)
    assert not stable_terminated and len(stable_rewards) == P.episode_steps
    np.testing.assert_array_equal(stable_ref, x_ref)
    assert rewards.sum() < stable_rewards.sum()


def test_observation_bound_contains_one_step_past_the_limits():
    high = observation_bound(P)
    rng = np.random.default_rng(0)
    ks, cs = np.meshgrid(np.linspace(-1, 1, 9), np.linspace(-1, 1, 9))
    designs = np.stack([ks.ravel(), cs.ravel()], axis=1)
    Ad, Bd = zoh_matrices(designs, P)
    corners = np.array([[sx * P.x_limit, sv * P.v_limit] for sx in (-1, 1) for sv in (-1, 1)])
    starts = np.concatenate([corners, rng.uniform(-1, 1, (50, 2)) * [P.x_limit, P.v_limit]])
    for u in (-1.0, 1.0):
        nxt = np.einsum("dij,sj->dsi", Ad, starts) + Bd[:, None, :] * u
        assert np.all(np.abs(nxt) <= high[:2])
    # Not vacuous: the worst corner reaches at least 95 % of the bound.
    assert np.abs(np.einsum("dij,sj->dsi", Ad, corners) + Bd[:, None, :]).max(axis=(0, 1))[0] > 0.95 * high[0]


def test_actions_are_clipped():
    runs = []
    for scale in (1.0, 7.0):
        b = SpringMassDamperBatch(2, seeds=[0, 1])
        b.set_designs(np.array([0, 1]), np.array([[0.3, 0.2], [-0.3, 0.1]]))
        b.reset(np.array([0, 1]))
        runs.append(b.step(np.array([[scale], [-scale]]))[0])
    np.testing.assert_array_equal(runs[0], runs[1])


def test_velocity_limit_terminates():
    params = SMDParams(v_limit=1.0, init_noise=0.0)
    b = SpringMassDamperBatch(1, seeds=[0], params=params)
    b.set_designs(np.array([0]), np.array([[0.0, 0.0]]))  # free mass: v = (F_max / m) t
    b.reset(np.array([0]))
    for n in range(1, 20):
        _, _, term, _, final = b.step(np.ones((1, 1)))
        if term[0]:
            break
    # v = 2 t first exceeds 1 m/s at step 11 (t = 0.55 s) while x = t^2 is far below x_limit.
    assert term[0] and n == 11
    assert final[0, 1] > params.v_limit and abs(final[0, 0]) < params.x_limit


def test_batch_rejects_bad_input():
    b = SpringMassDamperBatch(2, seeds=[0, 1])
    with pytest.raises(RuntimeError, match="set_designs"):
        b.reset(np.array([0]))
    with pytest.raises(ValueError, match="'k'"):
        b.set_designs(np.array([0, 1]), np.array([[1.5, 0.0], [0.0, 0.0]]))
    with pytest.raises(ValueError, match="finite"):
        b.set_designs(np.array([0, 1]), np.array([[0.0, np.nan], [0.0, 0.0]]))
    with pytest.raises(ValueError, match="shape"):
        b.set_designs(np.array([0, 1]), np.zeros((2, 3)))
    with pytest.raises(ValueError, match="slots"):
        b.set_designs(np.array([0, 2]), np.zeros((2, 2)))
    b.set_designs(np.array([0, 1]), np.zeros((2, 2)))
    with pytest.raises(RuntimeError, match="reset"):
        b.step(np.zeros((2, 1)))


# ---------------------------------------------------------------------------
# Gymnasium wrapper
# ---------------------------------------------------------------------------


def test_check_env_passes_without_warnings():
    env = gym.make(SMD_ENV_ID)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env.unwrapped)
    assert [str(w.message) for w in caught] == []


def test_make_and_run_episode_to_truncation():
    env = gym.make(SMD_ENV_ID)
    obs, info = env.reset(seed=0, options={"design": {"k": 1.0, "c": 1.0}})
    assert obs.dtype == np.float32 and obs.shape == (4,)
    assert info["x_ref"] == pytest.approx(obs[3])
    for n in range(1, P.episode_steps + 1):
        obs, reward, terminated, truncated, info = env.step(env.action_space.sample())
        assert env.observation_space.contains(obs) and isinstance(reward, float)
        if terminated or truncated:
            break
    assert truncated and not terminated and n == P.episode_steps
    with pytest.raises(RuntimeError, match="reset"):
        env.unwrapped.step(np.zeros(1, dtype=np.float32))


def test_reset_design_as_dict_or_array():
    env = gym.make(SMD_ENV_ID)
    obs_d, info_d = env.reset(seed=4, options={"design": {"c": -0.5, "k": 0.25}})
    obs_a, info_a = env.reset(seed=4, options={"design": [0.25, -0.5]})
    np.testing.assert_array_equal(info_d["design"], [0.25, -0.5])
    np.testing.assert_array_equal(info_a["design"], [0.25, -0.5])
    np.testing.assert_array_equal(obs_d, obs_a)
    np.testing.assert_array_equal(env.unwrapped.sim.designs[0], [0.25, -0.5])
    np.testing.assert_array_equal(env.unwrapped.sim.Bd[0], zoh_matrices(np.array([[0.25, -0.5]]), P)[1][0])


def test_reset_without_design_samples_uniformly_and_reproducibly():
    env = gym.make(SMD_ENV_ID)
    _, first = env.reset(seed=9)
    _, again = env.reset(seed=9)
    np.testing.assert_array_equal(first["design"], again["design"])
    designs = np.array([env.reset()[1]["design"] for _ in range(200)])
    assert all(SMD_DESIGN_SPACE.contains(d) for d in designs)
    assert np.all(designs.min(axis=0) < -0.8) and np.all(designs.max(axis=0) > 0.8)


@pytest.mark.parametrize(
    "design, match",
    [
        ({"k": 0.1}, "missing.*'c'"),
        ({"k": 0.1, "c": 0.0, "m": 1.0}, "unknown.*'m'"),
        ([0.1], "shape"),
        ([0.1, 0.2, 0.3], "shape"),
        ([1.5, 0.0], "'k'.*outside"),
        ([0.0, -1.01], "'c'.*outside"),
        ([float("nan"), 0.0], "'k'.*finite"),
        ({"k": 0.0, "c": float("inf")}, "'c'.*finite"),
    ],
)
def test_reset_rejects_bad_design(design, match):
    env = gym.make(SMD_ENV_ID)
    with pytest.raises(ValueError, match=match):
        env.reset(seed=0, options={"design": design})


def test_reset_rejects_unknown_option():
    env = gym.make(SMD_ENV_ID)
    with pytest.raises(ValueError, match="velocity"):
        env.reset(seed=0, options={"velocity": 3.0})
