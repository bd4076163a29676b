"""Glider simulation throughput per core (prints a table).

For 1, 16 and 128 gliders in one model (designs drawn over the design space) it times
  raw   MuJoCo alone on the same batched model (mj_step1 + mj_step2, no loads),
  aero  the full simulator step (strip-theory loads before every physics step, the thermal
        field, observations, rewards, resets),
and prints glider physics steps per second, glider control (env) steps per second and the
ratio aero/raw (1.0: the aerodynamics cost nothing; target >= 0.5). One process, one thread.
Each rate is measured in wall-clock and in CPU (process) time, raw and aero alternating over
--repeats rounds, best round kept: on a loaded machine the CPU-time columns are the ones to
compare.

    python benchmarks/glider_sim.py [--seconds 3] [--repeats 3]
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from common.cases.glider import GliderParams, ThermalGliderBatch  # noqa: E402


def make(n: int) -> ThermalGliderBatch:
    rng = np.random.default_rng(0)
    b = ThermalGliderBatch(n, seeds=list(range(n)), params=GliderParams())
    b.set_designs(np.arange(n), np.c_[rng.uniform(0.04, 0.3, n), rng.uniform(4, 24, n)])
    b.reset(np.arange(n))
    return b


def timed(fn, seconds: float) -> tuple[float, float]:
    """Calls of fn per second of wall-clock and of CPU time over at least `seconds`."""
    calls, t0, c0 = 0, time.perf_counter(), time.process_time()
    while time.perf_counter() - t0 < seconds:
        fn()
        calls += 1
    return calls / (time.perf_counter() - t0), calls / max(time.process_time() - c0, 1e-9)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=3.0, help="timed seconds per variant (split over the rounds)")
    ap.add_argument("--repeats", type=int, default=3, help="alternating raw/aero rounds (best kept)")
    args = ap.parse_args()
    p = GliderParams()
    print(f"physics dt {p.dt} s, {p.control_substeps} physics steps per control step, {p.n_sections} sections "
          f"per semi-span; load average {os.getloadavg()[0]:.2f}")
    print(f"{'gliders':>8} {'raw phys/s':>12} {'aero phys/s':>12} {'env steps/s':>12} {'aero/raw':>9} "
          f"{'raw CPU':>12} {'aero CPU':>12} {'CPU ratio':>9}")
    for n in (1, 16, 128):
        rb, b = make(n), make(n)
        m, d = rb.model, rb.data
        actions = np.clip(np.random.default_rng(1).normal(-0.1, 0.1, (n, 2)), -1, 1)

        def raw():
            for _ in range(p.control_substeps):
                mujoco.mj_step1(m, d)
                mujoco.mj_step2(m, d)

        def aero():
            b.step(actions)

        raw(), aero()  # warm-up
        best = {"raw": (0.0, 0.0), "aero": (0.0, 0.0)}
        for _ in range(args.repeats):
            for name, fn in (("raw", raw), ("aero", aero)):
                wall, cpu = timed(fn, args.seconds / args.repeats)
                best[name] = (max(best[name][0], wall), max(best[name][1], cpu))
        # glider physics steps per second
        raw_wall, raw_cpu = (r * p.control_substeps * n for r in best["raw"])
        aero_wall, aero_cpu = (r * p.control_substeps * n for r in best["aero"])
        print(f"{n:8d} {raw_wall:12.0f} {aero_wall:12.0f} {aero_wall / p.control_substeps:12.0f} "
              f"{aero_wall / raw_wall:9.2f} {raw_cpu:12.0f} {aero_cpu:12.0f} {aero_cpu / raw_cpu:9.2f}")


if __name__ == "__main__":
    main()
