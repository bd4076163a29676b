"""The Gymnasium adapter (coaegis.common.cases.gym_env) and `coaegis run --env`: the BatchedSim
contract over plain Gymnasium envs, the refusals before any process starts, a worker whose case
is not the run's, and a crashing env (one-off: the run goes on; deterministic: the run stops)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import design_envs  # noqa: F401 - registers the test envs
from coaegis.common.cases import ENV_STREAM, get_case, identity_differences, slot_seed
from coaegis.common.cases.gym_env import GymEnvBatch, GymEnvRefused, describe_env, parse_design_space
from coaegis.common.config import ConfigError, build_config

TESTS = Path(__file__).resolve().parent
SPACE = "k=0.5:4"
ENV = "design_envs:Spring-v0"


def gym_config(env: str = ENV, space: str = SPACE, **overrides):
    return build_config("gym", overrides={"case_params.env": env, "case_params.design_space": space, **overrides})


# --- the design space ----------------------------------------------------------------------

@pytest.mark.parametrize("text, rule", [
    ("k=4:0.5", "LO must be below HI"), ("k=1:1", "LO must be below HI"),
    ("k=1:2,k=2:3", "appears twice"), ("k=1", "is not NAME=LO:HI"), ("k=a:2", "must be numbers"),
    ("k=1:inf", "must be finite"), ("1k=1:2", "identifier"), ("", "give NAME=LO:HI"),
])
def test_a_bad_design_space_is_refused_naming_the_rule(text, rule):
    with pytest.raises(GymEnvRefused, match=rule):
        parse_design_space(text)


def test_a_design_space_keeps_its_order_and_bounds():
    space = parse_design_space(" length=0.3:1.5 , mass=0.2:2")
    assert space.names == ("length", "mass")
    assert list(space.lower) == [0.3, 0.2] and list(space.upper) == [1.5, 2.0]


# --- the refusals ----------------------------------------------------------------------------

@pytest.mark.parametrize("env, space, overrides, rule", [
    ("design_envs:SpringIgnores-v0", SPACE, {}, "ignores the design"),
    ("design_envs:SpringLateIgnored-v0", SPACE, {}, r"ignores the design.* over 50 steps \(the episode"),
    (ENV, "q=0.5:4", {}, r"must accept the design space's names \['q'\]"),
    ("design_envs:DictObs-v0", SPACE, {}, "observation space is Dict"),
    ("design_envs:SpringNoLimit-v0", SPACE, {}, "give --episode-steps"),
    ("no_such_module_here:Spring-v0", SPACE, {}, "cannot import 'no_such_module_here'"),
    ("design_envs:NoSuch-v0", SPACE, {}, "not a registered Gymnasium env"),
])
def test_what_cannot_work_is_refused_before_a_run(env, space, overrides, rule):
    with pytest.raises(ConfigError, match=rule):
        gym_config(env, space, **overrides)


def test_an_env_that_uses_its_design_only_late_in_the_episode_is_accepted():
    """SpringLate flies k = 1 for its first 60 of 80 steps whatever the design: the probe runs
    until the two corners differ, not a fixed number of steps (its 50-step twin is refused above)."""
    case = gym_config("design_envs:SpringLate-v0").case_spec()
    assert case.episode_steps == 80


def test_an_env_without_a_limit_runs_with_episode_steps():
    config = gym_config("design_envs:SpringNoLimit-v0", episode_steps=25)
    assert config.case_spec().episode_steps == 25


def test_the_gym_case_without_an_env_says_how_to_give_one():
    with pytest.raises(ConfigError, match="--env PKG.MODULE:ENV_ID --design-space"):
        build_config("gym")


def test_the_cli_refuses_before_starting_anything(tmp_path, capsys):
    from coaegis.services.cli import cmd_run

    run_dir = tmp_path / "run"
    code = cmd_run(["--env", "design_envs:SpringIgnores-v0", "--design-space", SPACE, "--run-dir", str(run_dir)])
    assert code == 2
    assert "ignores the design" in capsys.readouterr().err
    assert not run_dir.exists()  # no process started, nothing written


def test_the_case_carries_the_env_and_a_preset_that_fits_its_episodes():
    case = gym_config().case_spec()
    assert case.name == "gym" and case.episode_steps == 40 and (case.obs_dim, case.act_dim) == (3, 1)
    assert "Spring-v0" in case.origin and "not an installed distribution" in case.origin
    long = describe_env("design_envs:SpringNoLimit-v0", SPACE, 1000)
    assert long[3] == 1000
    config = gym_config("design_envs:SpringNoLimit-v0", episode_steps=1000)
    assert config.algorithm.n_inner * config.algorithm.n_step >= 1000  # one episode fits in an allocation epoch
    config.check_episode_limit(1000)


# --- the BatchedSim contract -----------------------------------------------------------------

def _batch(n, seeds, designs, env=ENV):
    space = parse_design_space(SPACE)
    batch = GymEnvBatch(n, seeds, env, space, 40)
    batch.set_designs(np.arange(n), np.asarray(designs, float).reshape(n, 1))
    return batch, batch.reset(np.arange(n))


def test_a_slot_does_the_same_whatever_batch_it_is_in():
    seeds = [slot_seed(7, s, ENV_STREAM) for s in range(3)]
    actions = np.random.default_rng(1).uniform(-1, 1, (90, 3, 1))
    together, obs3 = _batch(3, seeds, [0.5, 2.0, 4.0])
    alone, obs1 = _batch(1, seeds[1:2], [2.0])
    assert np.array_equal(obs3[1], obs1[0])
    for a in actions:
        o3, r3, te3, tr3, f3 = together.step(a)
        o1, r1, te1, tr1, f1 = alone.step(a[1:2])
        assert np.array_equal(o3[1], o1[0]) and r3[1] == r1[0] and np.array_equal(f3[1], f1[0])
        assert (te3[1], tr3[1]) == (te1[0], tr1[0])


def test_actions_map_onto_the_box_and_the_limit_truncates_and_resets():
    batch, obs = _batch(2, [1, 2], [1.0, 3.0])
    for t in range(1, 41):
        a = np.array([[-1.0], [1.0]]) if t % 2 else np.array([[0.0], [5.0]])  # 5 is clipped to 1
        out, rewards, terminated, truncated, final = batch.step(a)
        # the applied action, echoed in the observation: [-1, 1] -> [-2, 3]
        assert final[:, 2].tolist() == ([-2.0, 3.0] if t % 2 else [0.5, 3.0])
        if t < 40:
            assert not truncated.any() and np.array_equal(out, final)
    assert truncated.all() and not terminated.any()  # the env's spec limit, as a truncation
    assert np.array_equal(out[:, 2], [0.0, 0.0]) and not np.array_equal(out, final)  # reset observations


def test_termination_is_not_truncation():
    batch, _ = _batch(1, [3], [0.5])
    for _ in range(40):  # full push with the weakest spring: |x| passes 4 m before the limit
        _, _, terminated, truncated, final = batch.step(np.array([[1.0]]))
        if terminated[0]:
            break
    assert terminated[0] and not truncated[0] and abs(final[0, 0]) > 4.0


def test_a_reused_batch_is_a_fresh_one():
    """GymEnvBatch.reusable: reseeded and given designs, it repeats a fresh batch exactly."""
    actions = np.random.default_rng(2).uniform(-1, 1, (50, 2, 1))
    used, _ = _batch(2, [5, 6], [1.0, 2.0])
    for a in actions[:17]:
        used.step(a)
    used.reseed(np.arange(2), [8, 9])
    used.set_designs(np.arange(2), np.array([[3.0], [0.7]]))
    first = used.reset(np.arange(2))
    fresh, first_fresh = _batch(2, [8, 9], [3.0, 0.7])
    assert np.array_equal(first, first_fresh)
    for a in actions:
        assert all(np.array_equal(x, y) for x, y in zip(used.step(a), fresh.step(a)))


def test_bad_actions_and_designs_are_refused():
    batch, _ = _batch(1, [0], [1.0])
    with pytest.raises(ValueError, match="finite"):
        batch.step(np.array([[np.nan]]))
    with pytest.raises(ValueError, match="inside"):
        batch.set_designs([0], np.array([[9.0]]))


# --- a worker with another case --------------------------------------------------------------

def test_identity_differences_name_each_field():
    case = gym_config().case_spec()
    mine = case.identity()
    assert identity_differences(mine, dict(mine)) == []
    other = {**mine, "origin": "gym env Spring-v0 (springs 0.2.0)", "design_space": [["k", 0.5, 5.0]], "obs_dim": 4}
    diffs = identity_differences(other, mine)
    assert len(diffs) == 3
    assert any(d.startswith("origin: the learner's is 'gym env Spring-v0 (springs 0.2.0)'") for d in diffs)
    assert any("design space: the learner's is k=[0.5, 5], this worker's k=[0.5, 4]" in d for d in diffs)
    assert any(d.startswith("observation size") for d in diffs)
    assert identity_differences(get_case("smd").identity(), mine)[0].startswith("case: the learner's is 'smd'")


def test_a_worker_refuses_weights_of_another_case():
    from coaegis.services.learner.core import LearnerCore
    from coaegis.services.rollout_worker.core import CaseMismatch, WorkerCore

    config = gym_config(n_env=2)
    learner_case = config.case_spec()
    worker_config = gym_config("design_envs:Spring-v0", "k=0.5:5", n_env=2)
    worker = WorkerCore("w", worker_config, worker_config.case_spec())
    weights = LearnerCore(config, learner_case).weights_message()
    with pytest.raises(CaseMismatch, match=r"design space: the learner's is k=\[0.5, 4\], this worker's k=\[0.5, 5\]"):
        worker.handle_weights(weights)
    assert worker.policy_version < 0 or worker.policy is None  # nothing adopted


# --- crashing envs, end to end ---------------------------------------------------------------

def _run(tmp_path, env_id, total, extra_env=None, timeout=150):
    run_dir = tmp_path / "run"
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(TESTS), os.environ.get("PYTHONPATH", "")]),
           **(extra_env or {})}
    started = time.monotonic()
    out = subprocess.run([sys.executable, "-m", "coaegis.services.cli", "run", "--env", f"design_envs:{env_id}",
                          "--design-space", SPACE, "--workers", "2", "--run-dir", str(run_dir), "--no-progress",
                          "--total-steps", str(total), "--set", "algorithm.n_env=4", "--set", "algorithm.n_step=64",
                          "--set", "algorithm.n_inner=1", "--set", "algorithm.n_freeze=1", "--set", "algorithm.n_design=2",
                          "--set", "evaluation.n_eval=2"],
                         capture_output=True, text=True, timeout=timeout, env=env, cwd=tmp_path)
    return out, run_dir, time.monotonic() - started


@pytest.mark.integration
def test_a_deterministic_crash_stops_the_run_with_its_traceback(tmp_path):
    out, run_dir, took = _run(tmp_path, "SpringCrashes-v0", 4096)
    assert out.returncode != 0
    assert took < 60, took  # within a minute, no loop of restarts and waits
    assert "a deterministic bug that restarts would repeat" in out.stderr, out.stderr[-3000:]
    assert "RuntimeError: a deterministic bug at step 35" in out.stderr  # the traceback, shown
    assert 'design_envs.py", line' in out.stderr
    assert not (run_dir / "summary.json").exists()
    assert "error: learner exited with code 3" in out.stderr  # the learner stopped the run ...
    assert "continuing from its last checkpoint; restarting" not in out.stderr  # ... and was not restarted
    assert "restarting it (2/" not in out.stderr  # no worker was restarted twice
    logs = "".join(p.read_text() for p in (run_dir / "logs").glob("worker-*.log"))
    assert "Traceback" in logs and "a deterministic bug at step 35" in logs  # each crash is in its worker's log


@pytest.mark.integration
def test_a_one_off_crash_costs_one_worker_and_the_run_finishes(tmp_path):
    marker = tmp_path / "crash-once"
    marker.write_text("")
    total = 4096
    out, run_dir, _ = _run(tmp_path, "SpringCrashesOnce-v0", total, {"DESIGN_ENVS_CRASH_FILE": str(marker)})
    assert out.returncode == 0, out.stderr[-3000:]
    assert (tmp_path / "crash-once.claimed").exists() and not marker.exists()  # it did crash, once
    assert "exited with code 1; its slots go to the other workers; restarting it (1/" in out.stderr
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["total_steps"] == total
    logs = "".join(p.read_text() for p in (run_dir / "logs").glob("worker-*.log"))
    assert logs.count("RuntimeError: a one-off failure") >= 1 and "Traceback" in logs


# --- the other commands, for an env ----------------------------------------------------------

@pytest.mark.integration
def test_sweep_and_report_work_for_an_env(tmp_path):
    """`coaegis sweep --env` trains a fixed-design policy at each grid point (mode fixed), scores
    each on fresh episodes, and `coaegis report` reads a point's run directory like any other."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(TESTS), os.environ.get("PYTHONPATH", "")])}
    cli = [sys.executable, "-m", "coaegis.services.cli"]
    out = subprocess.run([*cli, "sweep", "--env", ENV, "--design-space", SPACE, "--grid", "2", "--episodes", "4",
                          "--total-steps", "2048", "--workers", "1", "--no-progress", "--out", str(tmp_path / "sw"),
                          "--set", "algorithm.n_env=4", "--set", "algorithm.n_step=64"],
                         capture_output=True, text=True, timeout=240, env=env, cwd=tmp_path)
    assert out.returncode == 0, out.stderr[-3000:]
    sweep = json.loads((tmp_path / "sw" / "sweep.json").read_text())
    assert sweep["case"] == "gym" and [p["design"] for p in sweep["points"]] == [{"k": 0.5}, {"k": 4.0}]
    assert all(p["score"]["n_seeds"] == 1 and p["score"]["mean_length"] > 0 for p in sweep["points"])
    run_dir = tmp_path / "sw" / "runs" / "p001-s0"
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["mode"] == "fixed" and summary["best_design"] == {"k": 4.0}
    rep = subprocess.run([*cli, "report", str(run_dir), "--out", str(tmp_path / "rep")], capture_output=True,
                         text=True, timeout=240, env=env, cwd=tmp_path)
    assert rep.returncode == 0, rep.stderr[-3000:]
    assert (tmp_path / "rep" / "report.md").exists() and list((tmp_path / "rep").glob("landscape_*.png"))
