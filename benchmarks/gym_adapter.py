"""What the Gymnasium adapter (coaegis.common.cases.gym_env.GymEnvBatch) adds to an env's own step.

The same envs, the same actions and the same episode limit, stepped two ways:
  raw      a Python loop over the unwrapped envs calling env.step, resetting at the limit;
  adapter  GymEnvBatch.step over all slots (action scaling, the time limit, auto-reset, the
           observation, reward and flag arrays a rollout worker consumes).
The overhead is the difference per env step; the goal is <= 20 us.

    python benchmarks/gym_adapter.py [--slots 1,16,64] [--steps 20000] [--repeats 5]

It uses the example env (examples/coaegis-pendulum); not installed, it is taken from the source tree.
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

EXAMPLE = Path(__file__).resolve().parent.parent / "examples" / "coaegis-pendulum"
ENV = "coaegis_pendulum:DesignPendulum-v0"
SPACE = "length=0.3:1.5,mass=0.2:2.0"


def time_raw(n: int, steps: int, limit: int, actions: np.ndarray, designs: list[dict]) -> float:
    from coaegis.common.cases.gym_env import action_map, make_env

    envs = [make_env(ENV) for _ in range(n)]
    for i, env in enumerate(envs):
        env.reset(seed=i, options={"design": designs[i]})
    centre, half = action_map(envs[0].action_space)
    env_actions = (centre + half * actions).astype(np.float32)  # scaled beforehand, outside the timing
    t = 0
    start = time.perf_counter()
    for k in range(steps):
        t += 1
        for i, env in enumerate(envs):
            env.step(env_actions[k % len(actions), i])
        if t >= limit:
            t = 0
            for i, env in enumerate(envs):
                env.reset(seed=k + i, options={"design": designs[i]})
    return (time.perf_counter() - start) / (steps * n)


def time_adapter(n: int, steps: int, limit: int, actions: np.ndarray, designs: list[dict]) -> float:
    from coaegis.common.cases.gym_env import GymEnvBatch, parse_design_space

    space = parse_design_space(SPACE)
    batch = GymEnvBatch(n, list(range(n)), ENV, space, limit)
    batch.set_designs(np.arange(n), np.array([[d["length"], d["mass"]] for d in designs]))
    batch.reset(np.arange(n))
    start = time.perf_counter()
    for k in range(steps):
        batch.step(actions[k % len(actions)])
    return (time.perf_counter() - start) / (steps * n)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--slots", default="1,16,64")
    p.add_argument("--steps", type=int, default=20_000, help="batch steps per measurement")
    p.add_argument("--repeats", type=int, default=5)
    args = p.parse_args()
    try:
        import coaegis_pendulum  # noqa: F401
    except ImportError:  # run again with the example's source tree importable
        env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(EXAMPLE), os.environ.get("PYTHONPATH")]))}
        sys.exit(subprocess.run([sys.executable, __file__, *sys.argv[1:]], env=env).returncode)
    from coaegis.common.cases.gym_env import describe_env

    limit = describe_env(ENV, SPACE, 0)[3]
    rng = np.random.default_rng(0)
    print(f"{ENV}, episodes of {limit} steps, {args.steps:,} batch steps x {args.repeats} repeats (median)\n")
    print("| slots | env.step alone (µs) | through the adapter (µs) | overhead per env step (µs) |")
    print("|--:|--:|--:|--:|")
    for n in (int(x) for x in args.slots.split(",")):
        actions = rng.uniform(-1, 1, (64, n, 1))
        designs = [{"length": float(rng.uniform(0.3, 1.5)), "mass": float(rng.uniform(0.2, 2.0))} for _ in range(n)]
        steps = max(args.steps // n, 2 * limit)
        raw = statistics.median(time_raw(n, steps, limit, actions, designs) for _ in range(args.repeats))
        adapted = statistics.median(time_adapter(n, steps, limit, actions, designs) for _ in range(args.repeats))
        print(f"| {n} | {raw * 1e6:.2f} | {adapted * 1e6:.2f} | {(adapted - raw) * 1e6:.2f} |")


if __name__ == "__main__":
    main()
