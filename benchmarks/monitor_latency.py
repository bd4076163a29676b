"""How soon a monitor started mid-run shows the run's state (target: within 1 s of serving its page).

Starts a short `coaegis run smd`, then, while it runs, starts `coaegis monitor --run-dir DIR`
--repeats times one after another, each polling its own /api/snapshot every 20 ms, and prints a
table: the seconds from the monitor's start to its first answer, and from that to a snapshot
with a step (the state of the run, pulled from the design optimiser's queryable and the
learner's topics).

    .venv/bin/python benchmarks/monitor_latency.py [--repeats 5]
"""

from __future__ import annotations

import argparse
import json
import socket
import statistics
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

TARGET_S = 1.0
RUN = ["--seed", "0", "--workers", "2", "--no-progress", "--set", "algorithm.n_env=8",
       "--set", "algorithm.n_design=4", "--set", "algorithm.n_inner=1", "--set", "algorithm.n_freeze=1",
       "--set", "algorithm.n_prune=2", "--set", "evaluation.n_eval=4"]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def snapshot(port: int) -> dict | None:
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/api/snapshot", timeout=0.3) as r:
            return json.loads(r.read())
    except (OSError, ValueError):
        return None


def one_monitor(run_dir: Path, log: Path, limit_s: float = 30.0) -> tuple[float, float] | None:
    """(seconds to serving, seconds from serving to a snapshot with a step), or None."""
    port = free_port()
    started = time.monotonic()
    with open(log, "ab") as out:  # --run-dir: the hub and the monitor's credentials from the run directory
        proc = subprocess.Popen([sys.executable, "-m", "coaegis.services.monitor", "--port", str(port), "--run-dir",
                                 str(run_dir)], stdout=subprocess.DEVNULL, stderr=out)
    serving = None
    try:
        while time.monotonic() - started < limit_s and proc.poll() is None:
            snap = snapshot(port)
            now = time.monotonic()
            if snap is not None and serving is None:
                serving = now
            if snap is not None and snap.get("status", {}).get("step", 0) > 0:
                return serving - started, now - serving
            time.sleep(0.02)
        return None
    finally:
        proc.terminate()
        proc.wait(timeout=15)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--total-steps", type=int, default=98304, help="steps of the smd run the monitors watch")
    args = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        run_dir = Path(tmp) / "run"
        run = subprocess.Popen([sys.executable, "-m", "coaegis.services.cli", "run", "smd", "--run-dir", str(run_dir),
                                "--total-steps", str(args.total_steps), *RUN],
                               stdout=subprocess.DEVNULL, stderr=open(Path(tmp) / "run.log", "wb"))
        try:
            deadline = time.monotonic() + 120
            while not ((run_dir / "hub.txt").exists() and (run_dir / "metrics.csv").exists()):
                if run.poll() is not None or time.monotonic() > deadline:
                    sys.exit("the run never got under way: " + (Path(tmp) / "run.log").read_text()[-2000:])
                time.sleep(0.1)
            rows = []
            for i in range(args.repeats):
                if run.poll() is not None:
                    print(f"(the run ended after {i} monitors)", file=sys.stderr)
                    break
                rows.append(one_monitor(run_dir, Path(tmp) / "monitors.log"))
        finally:
            run.terminate()
            run.wait(timeout=60)
    print("| monitor | serving after start (s) | state after serving (s) |")
    print("|--:|--:|--:|")
    for i, r in enumerate(rows, 1):
        print(f"| {i} | " + (" | ".join(f"{v:.2f}" for v in r) if r else "no state in 30 s | ") + " |")
    got = [r[1] for r in rows if r]
    if got:
        print(f"\nstate after serving: median {statistics.median(got):.2f} s, worst {max(got):.2f} s "
              f"(target <= {TARGET_S:.1f} s); {len(got)} of {len(rows)} monitors showed it")


if __name__ == "__main__":
    main()
