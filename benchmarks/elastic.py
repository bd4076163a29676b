"""Elastic workers, measured (prints two tables).

1. Join: a run (spring-mass-damper, then the rollout-bound glider) starts with one rollout
   worker; after `--join-after` rounds a second worker joins through the run's hub. Throughput
   per round (steps/s of that round, from metrics.csv) before and after, and the round at
   which the learner assigned it slots.
2. Loss: a run with two launcher workers plus one extra worker; the extra one is SIGKILLed
   mid-run. Time from the kill to the learner's "rollout worker ... lost" log line (the Zenoh
   liveliness lease, 3 s, bounds it for a vanished machine; a killed process's closed sockets
   are noticed at once), to the reassignment of its slots, and whether the run
   still finishes with exactly the configured steps. Repeated `--repeats` times.

    python benchmarks/elastic.py [--repeats 3]
"""

from __future__ import annotations

import argparse
import csv
import os
import re
import signal
import subprocess
import sys
import tempfile
import time
from datetime import datetime
from pathlib import Path

PY = [sys.executable, "-m"]


# (case, n_env, n_step): smd is bound by per-step overheads and the learner, the glider by its
# simulation (a rollout-bound configuration, where a second worker should add throughput).
SHAPES = {"smd": (8, 256), "glider": (32, 128)}


def start_run(run_dir: Path, workers: int, total: int, case: str = "smd") -> subprocess.Popen:
    n_env, n_step = SHAPES[case]
    return subprocess.Popen([*PY, "coaegis.services.cli", "run", case, "--workers", str(workers), "--run-dir", str(run_dir),
                             "--no-progress", "--set", f"algorithm.n_env={n_env}", "--set", f"algorithm.n_step={n_step}",
                             "--total-steps", str(total)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def rows(run_dir: Path) -> list[dict]:
    try:
        return list(csv.DictReader(open(run_dir / "metrics.csv")))
    except FileNotFoundError:
        return []


def join_worker(run_dir: Path, worker_id: str) -> subprocess.Popen:
    """`coaegis worker --run-dir`: the run's id, config, hub and worker credentials from its directory."""
    return subprocess.Popen([*PY, "coaegis.services.cli", "worker", "--run-dir", str(run_dir), "--worker-id", worker_id],
                            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def wait_rows(run_dir: Path, n: int, proc: subprocess.Popen, timeout: float = 300) -> None:
    deadline = time.monotonic() + timeout
    while len(rows(run_dir)) < n:
        if proc.poll() is not None or time.monotonic() > deadline:
            raise RuntimeError(f"run ended or stalled before {n} rounds: {proc.stderr.read()[-2000:]}")
        time.sleep(0.05)


def join_table(tmp: Path, join_after: int, case: str) -> None:
    run_dir = tmp / f"join-{case}"
    n_env, n_step = SHAPES[case]
    per_round = n_env * n_step
    rounds = 60 if case == "smd" else 16  # long enough for the joiner's start-up (imports, Zenoh)
    total = per_round * (join_after + rounds)
    proc = start_run(run_dir, 1, total, case)
    wait_rows(run_dir, join_after, proc)
    extra = join_worker(run_dir, "joiner")
    proc.wait(timeout=600)
    try:
        extra.wait(timeout=60)
    except subprocess.TimeoutExpired:
        extra.kill()
        print("note: the joined worker did not stop with the run within 60 s (killed)")
    r = rows(run_dir)
    print(f"\nworker joining mid-run ({case}, {n_env} slots x {n_step} steps per round)")
    print(f"{'round':>6} {'workers':>8} {'round steps/s':>14}")
    prev_wall = 0.0
    for i, row in enumerate(r):
        wall = float(row["wall_time_s"])
        rate = per_round / (wall - prev_wall) if wall > prev_wall else float("nan")
        prev_wall = wall
        print(f"{i:6d} {float(row['assigned_workers']):8.0f} {rate:14.0f}")
    one = [per_round / (float(b["wall_time_s"]) - float(a["wall_time_s"])) for a, b in zip(r, r[1:])
           if float(b["assigned_workers"]) == 1]
    two = [per_round / (float(b["wall_time_s"]) - float(a["wall_time_s"])) for a, b in zip(r, r[1:])
           if float(a["assigned_workers"]) == 2 and float(b["assigned_workers"]) == 2]
    if one and two:
        print(f"median round throughput: 1 worker {sorted(one)[len(one) // 2]:.0f} steps/s, "
              f"2 workers {sorted(two)[len(two) // 2]:.0f} steps/s")


_STAMP = re.compile(r"^(\d{4}-\d\d-\d\d \d\d:\d\d:\d\d,\d{3})")


def log_time(line: str) -> float:
    return datetime.strptime(_STAMP.match(line).group(1), "%Y-%m-%d %H:%M:%S,%f").timestamp()


def loss_once(tmp: Path, k: int) -> tuple[float, float, bool]:
    run_dir = tmp / f"loss{k}"
    total = 8 * 256 * 150
    proc = start_run(run_dir, 2, total)
    wait_rows(run_dir, 2, proc)
    victim = join_worker(run_dir, "victim")
    log = run_dir / "logs" / "learner.log"
    deadline = time.monotonic() + 120
    while "victim joined" not in log.read_text():
        assert time.monotonic() < deadline, "the extra worker never joined"
        time.sleep(0.05)
    wait_rows(run_dir, len(rows(run_dir)) + 2, proc)  # it has slots by now
    killed = time.time()
    os.kill(victim.pid, signal.SIGKILL)
    victim.wait()
    lost = reassigned = None
    deadline = time.monotonic() + 60
    while lost is None or reassigned is None:
        for line in log.read_text().splitlines():
            if not _STAMP.match(line) or log_time(line) < killed - 0.01:
                continue
            if lost is None and "rollout worker victim lost" in line:
                lost = log_time(line) - killed
            if reassigned is None and "slots reassigned" in line:
                reassigned = log_time(line) - killed
        if time.monotonic() > deadline:
            break
        time.sleep(0.05)
    proc.wait(timeout=600)
    exact = int(rows(run_dir)[-1]["step"]) == total and proc.returncode == 0
    return lost if lost is not None else float("nan"), reassigned if reassigned is not None else float("nan"), exact


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--join-after", type=int, default=4)
    ap.add_argument("--cases", default="smd,glider", help="cases of the join table")
    ap.add_argument("--no-loss", action="store_true", help="skip the loss table")
    args = ap.parse_args()
    print(f"load average at start {os.getloadavg()[0]:.2f}, {os.cpu_count()} cores")
    with tempfile.TemporaryDirectory() as tmp:
        for case in args.cases.split(","):
            join_table(Path(tmp), args.join_after, case)
        if args.no_loss:
            return
        print("\nworker SIGKILLed mid-run (liveliness lease 3 s)")
        print(f"{'trial':>6} {'lost after [s]':>15} {'slots reassigned after [s]':>27} {'exact steps':>12}")
        for k in range(args.repeats):
            lost, reassigned, exact = loss_once(Path(tmp), k)
            print(f"{k:6d} {lost:15.2f} {reassigned:27.2f} {str(exact):>12}")


if __name__ == "__main__":
    main()
