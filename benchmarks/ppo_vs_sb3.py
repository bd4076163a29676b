"""coaegis PPO against stable-baselines3 PPO: same env, same fixed design, same steps, same hyperparameters.

Rows of the printed markdown table:

  coaegis        `coaegis run smd --mode fixed --design k=0.5,c=0.5 --workers 2`
  SB3 Dummy      SB3 PPO, 16 envs in one DummyVecEnv (one process)
  SB3 2 procs    SB3 PPO, the same 16 envs split over 2 subprocesses of 8 envs each (SB3's own
                 SubprocVecEnv puts one env in each process, i.e. 16 processes on this machine, so a
                 small VecEnv here runs a DummyVecEnv of 8 in each of 2 processes). Skip: --no-subproc

SB3 runs on gymnasium.make("coaegis/SpringMassDamper-v0") behind a wrapper that always resets with
design k=0.5, c=0.5, each env wrapped in Monitor, then VecNormalize(norm_obs, norm_reward,
clip 10/10, gamma 0.99), with PPOConfig's defaults: n_steps 256 per env (batch 4096), batch_size
512, 10 epochs, learning rate linear 3e-4 -> 0, gamma 0.99, lambda 0.95, clip 0.2, clip_range_vf 0.2,
ent 0, vf 0.5, max grad norm 0.5, separate tanh 64x64 actor and critic, orthogonal init, log std 0,
CPU, one torch thread. Each SB3 run is a subprocess of this script, so it is timed end to end too.

Timing columns:
  training wall   coaegis: summary.json wall_time_s (first round to final report, which includes its
                  8-episode final evaluation); SB3: model.learn()
  end-to-end      process start to exit (coaegis: the CLI with all its services; SB3: the child
                  process: imports, env and model construction, learn, saving, evaluation)

Returns:
  training return  mean undiscounted return of the last 100 training episodes (coaegis: the last
                   mean_return_100 of metrics.csv; SB3: Monitor episodes in model.ep_info_buffer)
  eval, 32 ep      deterministic (mean action) return on the same 32 seeded episodes of the fixed
                   design, scored by the same loop on common.cases.smd.SpringMassDamperBatch for both
                   (SB3 observations normalised with the frozen VecNormalize statistics; coaegis's
                   policy rebuilt from checkpoints/learner.pt, only if that holds the final step)
  eval, 8 ep       the 8 episodes of coaegis's own final evaluation (the design optimiser's seeds):
                   coaegis's summary.json best_eval_return, and SB3 scored here on the same seeds

Usage:  python benchmarks/ppo_vs_sb3.py [--total-steps N] [--repeats R] [--no-subproc] [--keep DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from _common import load_average, machine_note, markdown_table, median, run_study

DESIGN = {"k": 0.5, "c": 0.5}
DESIGN_ARG = "k=0.5,c=0.5"
EVAL_SEEDS = [20_000 + i for i in range(32)]
TARGET_RATIO = 0.5
N_ENVS = 16


# --- common deterministic evaluation --------------------------------------------------------------
def builtin_eval_seeds(seed: int, n_eval: int = 8) -> list[int]:
    """The episode seeds of coaegis's final evaluation in mode fixed (its only evaluation, eval_count 0),
    as the design optimiser draws them, so SB3 can be scored on exactly those episodes too."""
    from coaegis.common.cases import EVAL_STREAM, slot_seed

    return [slot_seed(seed, j, EVAL_STREAM, 0) for j in range(n_eval)]


def evaluate(act, seeds: list[int]) -> tuple[float, float]:
    """Mean and std of the return of one deterministic episode per seed, design DESIGN.

    `act(raw_obs (n, 4) float32) -> actions (n, 1)`; actions are clipped to [-1, 1] as in training.
    """
    from coaegis.common.cases.smd import SpringMassDamperBatch

    n = len(seeds)
    sim = SpringMassDamperBatch(n, seeds=seeds)
    idx = np.arange(n)
    sim.set_designs(idx, np.tile([DESIGN["k"], DESIGN["c"]], (n, 1)))
    obs = sim.reset(idx)
    returns = np.zeros(n)
    running = np.ones(n, bool)
    for _ in range(sim.episode_steps):
        actions = np.clip(np.asarray(act(obs), np.float64).reshape(n, 1), -1.0, 1.0)
        obs, rewards, terminated, truncated, _ = sim.step(actions)
        returns += np.where(running, rewards, 0.0)
        running &= ~(terminated | truncated)
        if not running.any():
            break
    return float(returns.mean()), float(returns.std())


def evaluate_coaegis(run_dir: Path, total_steps: int, seed: int) -> dict:
    """Both evaluations of the final learner checkpoint, or NaN (with a note) when there is none."""

    from coaegis.common.cases.smd import SMD_DESIGN_SPACE
    from coaegis.common.config import config_from_dict
    from coaegis.common.ppo import PPOLearner, policy_from_state

    path = run_dir / "checkpoints" / "learner.pt"
    if not path.exists():
        return {"eval_mean": float("nan"), "eval_std": float("nan"), "eval8_mean": float("nan"),
                "note": "no checkpoints/learner.pt written"}
    from coaegis.common import checkpoint

    state = checkpoint.load(path, "learner")
    if int(state["step"]) != total_steps:
        return {"eval_mean": float("nan"), "eval_std": float("nan"), "eval8_mean": float("nan"),
                "note": f"checkpoints/learner.pt is from step {state['step']:,}, not the final {total_steps:,}"}
    ppo_cfg = config_from_dict(state["config"]).ppo
    learner = PPOLearner(obs_dim=4, design_dim=2, act_dim=1, num_slots=N_ENVS, config=ppo_cfg, total_updates=1)
    learner.load_state_dict(state["ppo"])
    policy = policy_from_state(learner.policy_state(), 4, 2, 1, ppo_cfg)
    design = np.array([[DESIGN["k"], DESIGN["c"]]])

    def act(obs):
        designs_norm = SMD_DESIGN_SPACE.normalise(np.repeat(design, len(obs), axis=0)).astype(np.float32)
        return policy.act(obs, designs_norm, None)[0]

    eval_mean, eval_std = evaluate(act, EVAL_SEEDS)
    eval8_mean, _ = evaluate(act, builtin_eval_seeds(seed))
    return {"eval_mean": eval_mean, "eval_std": eval_std, "eval8_mean": eval8_mean, "note": ""}


# --- coaegis --------------------------------------------------------------------------------------
def run_coaegis(base: Path, tag: str, total_steps: int, seed: int, workers: int) -> dict:
    run_dir = base / f"coaegis-{tag}"
    run = run_study(run_dir, workers, seed, ["--mode", "fixed", "--design", DESIGN_ARG,
                                             "--total-steps", str(total_steps)])
    s = run.summary
    return {"train_s": float(s["wall_time_s"]), "end_to_end_s": run.end_to_end_s, "steps": int(s["total_steps"]),
            "train_return": float(run.metrics[-1]["mean_return_100"]), "builtin_eval": float(s["best_eval_return"]),
            **evaluate_coaegis(run_dir, int(s["total_steps"]), seed)}


# --- stable-baselines3 (runs in a child process) ----------------------------------------------------
def make_env():
    """One SB3 training env: the registered gymnasium env, design fixed to DESIGN, episode Monitor."""
    import gymnasium as gym
    from stable_baselines3.common.monitor import Monitor

    import coaegis.common.envs  # noqa: F401  (registers coaegis/SpringMassDamper-v0)

    class FixedDesign(gym.Wrapper):
        def reset(self, *, seed=None, options=None):
            return self.env.reset(seed=seed, options={"design": dict(DESIGN)})

    return Monitor(FixedDesign(gym.make(coaegis.common.envs.SMD_ENV_ID)))


def _split_worker(remote, parent_remote, fns) -> None:
    """Subprocess of SplitSubprocVecEnv: a DummyVecEnv over its share of the envs."""
    from stable_baselines3.common.vec_env import DummyVecEnv

    parent_remote.close()
    venv = DummyVecEnv(fns.var)
    try:
        while True:
            cmd, data = remote.recv()
            if cmd == "step":
                obs, rews, dones, infos = venv.step(data)
                remote.send((obs, rews, dones, infos, venv.reset_infos))
            elif cmd == "reset":
                venv._seeds, venv._options = list(data[0]), list(data[1])
                obs = venv.reset()
                remote.send((obs, venv.reset_infos))
            elif cmd == "spaces":
                remote.send((venv.observation_space, venv.action_space))
            elif cmd == "get_attr":
                remote.send(venv.get_attr(data[0], data[1]))
            elif cmd == "set_attr":
                remote.send(venv.set_attr(data[0], data[1], data[2]))
            elif cmd == "env_method":
                remote.send(venv.env_method(data[0], *data[1], indices=data[3], **data[2]))
            elif cmd == "env_is_wrapped":
                remote.send(venv.env_is_wrapped(data[0], data[1]))
            elif cmd == "close":
                venv.close()
                break
    finally:
        remote.close()


def make_split_vec_env(env_fns, n_procs: int):
    """An SB3 VecEnv of len(env_fns) envs in n_procs processes (each a DummyVecEnv of its share)."""
    import multiprocessing as mp

    from stable_baselines3.common.vec_env.base_vec_env import CloudpickleWrapper, VecEnv

    class SplitSubprocVecEnv(VecEnv):
        def __init__(self):
            n = len(env_fns)
            self.chunks = [list(c) for c in np.array_split(np.arange(n), n_procs)]
            ctx = mp.get_context("forkserver" if "forkserver" in mp.get_all_start_methods() else "spawn")
            self.remotes, work_remotes = zip(*[ctx.Pipe() for _ in self.chunks])
            self.processes = []
            for work, remote, chunk in zip(work_remotes, self.remotes, self.chunks):
                proc = ctx.Process(target=_split_worker, daemon=True,
                                   args=(work, remote, CloudpickleWrapper([env_fns[i] for i in chunk])))
                proc.start()
                self.processes.append(proc)
                work.close()
            self.remotes[0].send(("spaces", None))
            obs_space, act_space = self.remotes[0].recv()
            self.closed = False
            super().__init__(n, obs_space, act_space)

        def _by_proc(self, indices):
            """[(remote, local indices, global indices)] for the envs in `indices`."""
            wanted = set(int(i) for i in self._get_indices(indices))
            out = []
            for remote, chunk in zip(self.remotes, self.chunks):
                local = [j for j, g in enumerate(chunk) if g in wanted]
                if local:
                    out.append((remote, local, [chunk[j] for j in local]))
            return out

        def step_async(self, actions):
            for remote, chunk in zip(self.remotes, self.chunks):
                remote.send(("step", actions[chunk]))

        def step_wait(self):
            results = [remote.recv() for remote in self.remotes]
            obs = np.concatenate([r[0] for r in results])
            rews = np.concatenate([r[1] for r in results])
            dones = np.concatenate([r[2] for r in results])
            infos = [info for r in results for info in r[3]]
            self.reset_infos = [info for r in results for info in r[4]]
            return obs, rews, dones, infos

        def reset(self):
            for remote, chunk in zip(self.remotes, self.chunks):
                remote.send(("reset", ([self._seeds[i] for i in chunk], [self._options[i] for i in chunk])))
            results = [remote.recv() for remote in self.remotes]
            self.reset_infos = [info for r in results for info in r[1]]
            self._reset_seeds()
            self._reset_options()
            return np.concatenate([r[0] for r in results])

        def _gather(self, cmd, make_data, indices):
            parts = self._by_proc(indices)
            for remote, local, _ in parts:
                remote.send((cmd, make_data(local)))
            got = {}
            for remote, _, glob in parts:
                for g, value in zip(glob, remote.recv() or [None] * len(glob)):
                    got[g] = value
            return [got[int(i)] for i in self._get_indices(indices)]

        def get_attr(self, attr_name, indices=None):
            return self._gather("get_attr", lambda local: (attr_name, local), indices)

        def set_attr(self, attr_name, value, indices=None):
            self._gather("set_attr", lambda local: (attr_name, value, local), indices)

        def env_method(self, method_name, *method_args, indices=None, **method_kwargs):
            return self._gather("env_method", lambda local: (method_name, method_args, method_kwargs, local), indices)

        def env_is_wrapped(self, wrapper_class, indices=None):
            return self._gather("env_is_wrapped", lambda local: (wrapper_class, local), indices)

        def close(self):
            if self.closed:
                return
            for remote in self.remotes:
                remote.send(("close", None))
            for proc in self.processes:
                proc.join()
            for remote in self.remotes:
                remote.close()
            self.closed = True

    return SplitSubprocVecEnv()


def sb3_child(vec: str, total_steps: int, seed: int, out: Path) -> None:
    """Train SB3 PPO, evaluate it, write the results to `out` as JSON."""
    import torch
    import torch.nn as nn
    from stable_baselines3 import PPO
    from stable_baselines3.common.utils import LinearSchedule
    from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

    torch.set_num_threads(1)
    t_setup = time.perf_counter()
    env_fns = [make_env for _ in range(N_ENVS)]
    venv = DummyVecEnv(env_fns) if vec == "dummy" else make_split_vec_env(env_fns, 2)
    venv = VecNormalize(venv, norm_obs=True, norm_reward=True, clip_obs=10.0, clip_reward=10.0, gamma=0.99)
    model = PPO(
        "MlpPolicy", venv, n_steps=256, batch_size=512, n_epochs=10,
        learning_rate=LinearSchedule(3e-4, 0.0, 1.0), gamma=0.99, gae_lambda=0.95, clip_range=0.2,
        clip_range_vf=0.2, normalize_advantage=True, ent_coef=0.0, vf_coef=0.5, max_grad_norm=0.5,
        policy_kwargs=dict(net_arch=dict(pi=[64, 64], vf=[64, 64]), activation_fn=nn.Tanh, ortho_init=True,
                           log_std_init=0.0),
        device="cpu", seed=seed, verbose=0,
    )
    setup_s = time.perf_counter() - t_setup
    t0 = time.perf_counter()
    model.learn(total_timesteps=total_steps, progress_bar=False)
    train_s = time.perf_counter() - t0
    train_return = float(np.mean([ep["r"] for ep in model.ep_info_buffer]))
    venv.training, venv.norm_reward = False, False
    def act(obs):
        return model.predict(venv.normalize_obs(obs), deterministic=True)[0]

    eval_mean, eval_std = evaluate(act, EVAL_SEEDS)
    eval8_mean, _ = evaluate(act, builtin_eval_seeds(seed))
    venv.close()
    out.write_text(json.dumps({"train_s": train_s, "setup_s": setup_s, "steps": int(model.num_timesteps),
                               "train_return": train_return, "eval_mean": eval_mean, "eval_std": eval_std,
                               "eval8_mean": eval8_mean, "episodes_in_buffer": len(model.ep_info_buffer),
                               "note": ""}))


def run_sb3(base: Path, tag: str, vec: str, total_steps: int, seed: int) -> dict:
    out = base / f"sb3-{vec}-{tag}.json"
    log = base / f"sb3-{vec}-{tag}.log"
    cmd = [sys.executable, str(Path(__file__).resolve()), "--_child", vec, "--_out", str(out),
           "--total-steps", str(total_steps), "--seed", str(seed)]
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    with open(log, "wb") as f:
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, stdout=f, stderr=subprocess.STDOUT, env=env, timeout=3600)
        elapsed = time.perf_counter() - t0
    if proc.returncode != 0 or not out.exists():
        raise RuntimeError(f"SB3 ({vec}) failed with exit code {proc.returncode}:\n{log.read_text()[-3000:]}")
    result = json.loads(out.read_text())
    result["end_to_end_s"] = elapsed
    result["builtin_eval"] = None
    return result


# --- the table ------------------------------------------------------------------------------------
def _median(values) -> float:
    values = [float(v) for v in values]
    return float("nan") if any(np.isnan(values)) else median(values)


def summarise(runs: list[dict]) -> dict:
    keys = ("train_s", "end_to_end_s", "steps", "train_return", "eval_mean", "eval_std", "eval8_mean")
    out = {k: _median([r[k] for r in runs]) for k in keys}
    out["builtin_eval"] = None if runs[0]["builtin_eval"] is None else _median([r["builtin_eval"] for r in runs])
    out["train_all"] = [r["train_s"] for r in runs]
    out["notes"] = sorted({r["note"] for r in runs if r["note"]})
    return out


def _ret(x: float) -> str:
    return "n/a" if np.isnan(x) else f"{x:,.1f}"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--total-steps", type=int, default=300_000, help="environment steps per run (default 300000)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=2, help="coaegis rollout workers (default 2)")
    p.add_argument("--repeats", type=int, default=1, help="run every implementation R times (interleaved); "
                                                          "the table shows medians")
    p.add_argument("--no-subproc", action="store_true", help="skip the SB3 2-process row")
    p.add_argument("--keep", type=Path, help="keep run directories and logs under DIR")
    p.add_argument("--_child", choices=["dummy", "split"], help=argparse.SUPPRESS)
    p.add_argument("--_out", type=Path, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    load0 = load_average()
    if args.total_steps % N_ENVS:
        p.error(f"--total-steps must be a multiple of {N_ENVS}")
    if args._child:
        sb3_child(args._child, args.total_steps, args.seed, args._out)
        return 0

    impls = [("coaegis", f"coaegis ({args.workers} worker processes)"),
             ("dummy", f"SB3 PPO, DummyVecEnv ({N_ENVS} envs, 1 process)")]
    if not args.no_subproc:
        impls.append(("split", f"SB3 PPO, 2 processes x {N_ENVS // 2} envs"))
    runs: dict[str, list[dict]] = {key: [] for key, _ in impls}
    with tempfile.TemporaryDirectory(prefix="coaegis-vs-sb3-") as tmp:
        base = args.keep if args.keep is not None else Path(tmp)
        base.mkdir(parents=True, exist_ok=True)
        for rep in range(args.repeats):
            for key, label in impls:
                tag = f"s{args.seed}-r{rep}"
                print(f"[{rep + 1}/{args.repeats}] {label} ...", file=sys.stderr, flush=True)
                if key == "coaegis":
                    r = run_coaegis(base, tag, args.total_steps, args.seed, args.workers)
                else:
                    r = run_sb3(base, tag, key, args.total_steps, args.seed)
                print(f"    training {r['train_s']:.1f} s, end to end {r['end_to_end_s']:.1f} s, "
                      f"eval {r['eval_mean']:.1f}", file=sys.stderr, flush=True)
                runs[key].append(r)

    med = {key: summarise(rs) for key, rs in runs.items()}
    header = ["implementation", "training wall (s)", "end-to-end (s)", "steps", "steps/s (training)",
              "training return, last 100 ep", "deterministic eval, 32 ep (mean ± std)",
              "deterministic eval, coaegis's 8 final-eval ep"]
    rows, notes = [], []
    for key, label in impls:
        m = med[key]
        runs_txt = "" if args.repeats == 1 else " [" + ", ".join(f"{t:.1f}" for t in m["train_all"]) + "]"
        eval32 = "n/a¹" if np.isnan(m["eval_mean"]) else f"{m['eval_mean']:,.1f} ± {m['eval_std']:,.1f}"
        if m["builtin_eval"] is None:
            eval8 = _ret(m["eval8_mean"])
        else:  # coaegis's own best_eval_return, and this script's re-scoring of its final checkpoint
            eval8 = f"{m['builtin_eval']:,.1f} (best_eval_return)"
            if not np.isnan(m["eval8_mean"]):
                eval8 += f"; re-scored here {m['eval8_mean']:,.1f}"
        notes += [f"{label}: {n}" for n in m["notes"]]
        rows.append([label, f"{m['train_s']:.1f}{runs_txt}", f"{m['end_to_end_s']:.1f}", f"{int(m['steps']):,}",
                     f"{m['steps'] / m['train_s']:,.0f}", _ret(m["train_return"]), eval32, eval8])
    print(f"### PPO: coaegis vs stable-baselines3, spring-mass-damper, fixed design {DESIGN_ARG}, "
          f"{args.total_steps:,} steps, seed {args.seed}\n")
    print(markdown_table(header, rows))
    if notes:
        print("\n¹ not evaluated: " + "; ".join(notes) + " (coaegis's final policy is only in its checkpoint).")

    ratio_rows = []
    c = med["coaegis"]
    for key, label in impls[1:]:
        s = med[key]
        train_ratio = c["train_s"] / s["train_s"]
        e2e_ratio = c["end_to_end_s"] / s["end_to_end_s"]
        ratio_rows.append([f"coaegis / {label}", f"{train_ratio:.2f}",
                           f"≤ {TARGET_RATIO} → {'PASS' if train_ratio <= TARGET_RATIO else 'FAIL'}",
                           f"{e2e_ratio:.2f}",
                           f"≤ {TARGET_RATIO} → {'PASS' if e2e_ratio <= TARGET_RATIO else 'FAIL'}"])
    print()
    print(markdown_table(["wall-time ratio", "training wall", "target", "end-to-end", "target"], ratio_rows))
    print(f"\nTraining wall: coaegis summary.json wall_time_s, SB3 model.learn(). End-to-end: process start "
          f"to exit. SB3 runs whole rollouts, so it takes ceil(steps / 4096) x 4096 steps; coaegis "
          f"shortens its last round to land on the step count. Deterministic evals use the policy mean, "
          f"actions clipped to [-1, 1], {len(EVAL_SEEDS)} fixed episode seeds (or the optimiser's 8). "
          f"{'Medians of ' + str(args.repeats) + ' runs each. ' if args.repeats > 1 else ''}{machine_note(load0)}.")
    return 0


if __name__ == "__main__":
    sys.exit(main())
