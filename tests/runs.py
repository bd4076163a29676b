"""Shared helpers for tests that run whole studies as processes."""

import json
import subprocess
import sys
from pathlib import Path

# A shortened study that still passes through the warm start, mixture updates and two prunes:
# rounds of 8 slots x 256 steps (one full episode per slot per round), an outer iteration per
# round, warm start of one round, evaluation and pruning every second outer iteration.
SHORT = ["--set", "algorithm.n_env=8", "--set", "algorithm.n_design=4", "--set", "algorithm.n_inner=1",
         "--set", "algorithm.n_freeze=1", "--set", "algorithm.n_prune=2", "--set", "evaluation.n_eval=4",
         "--set", "transport.checkpoint_every=3", "--total-steps", "16384"]
VOLATILE = {"run", "wall_time_s", "steps_per_s", "bus_wait_s"}


def coaegis(*args, timeout=180, **kwargs):
    return subprocess.run([sys.executable, "-m", "coaegis.services.cli", *args], capture_output=True, text=True,
                          timeout=timeout, **kwargs)


def run_short(run_dir: Path, workers: int = 2, seed: int = 0, extra=()):
    result = coaegis("run", "smd", "--workers", str(workers), "--seed", str(seed), "--run-dir", str(run_dir),
                     "--no-progress", *SHORT, *extra)
    assert result.returncode == 0, result.stderr[-3000:]
    return json.loads((run_dir / "summary.json").read_text())


