"""The worked example, end to end: examples/coaegis-pendulum installed (a real pip install into a
directory), co-designed with `coaegis run --env` over Zenoh with two workers; a worker without
the package, and one with another version of it, are refused when they join and the run finishes
without them; `coaegis evaluate` then flies the run's design."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytestmark = pytest.mark.integration

REPO = Path(__file__).resolve().parent.parent
EXAMPLE = REPO / "examples" / "coaegis-pendulum"
ENV = "coaegis_pendulum:DesignPendulum-v0"
SPACE = "length=0.3:1.5,mass=0.2:2.0"


def _install(tmp: Path, version: str) -> Path:
    src = tmp / f"src-{version}"
    shutil.copytree(EXAMPLE, src, ignore=shutil.ignore_patterns("build", "*.egg-info", "__pycache__"))
    pyproject = src / "pyproject.toml"
    pyproject.write_text(pyproject.read_text().replace('version = "0.1.0"', f'version = "{version}"'))
    site = tmp / f"site-{version}"
    out = subprocess.run([sys.executable, "-m", "pip", "install", "--no-deps", "--no-build-isolation", "-q",
                          "--target", str(site), str(src)], capture_output=True, text=True, timeout=180)
    assert out.returncode == 0, out.stderr[-2000:]
    assert (site / f"coaegis_pendulum-{version}.dist-info").is_dir()
    return site


@pytest.fixture(scope="module")
def sites(tmp_path_factory) -> dict[str, Path]:
    tmp = tmp_path_factory.mktemp("pendulum")
    return {"0.1.0": _install(tmp, "0.1.0"), "0.2.0": _install(tmp, "0.2.0")}


def _env(site: Path | None) -> dict:
    env = {k: v for k, v in os.environ.items() if k != "PYTHONPATH"}
    return {**env, "PYTHONPATH": str(site)} if site is not None else env


def _worker(run_dir: Path, worker_id: str, site: Path | None, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "coaegis.services.cli", "worker", "--run-dir", str(run_dir),
                           "--worker-id", worker_id], capture_output=True, text=True, timeout=90, env=_env(site),
                          cwd=cwd)


def test_the_example_is_co_designed_and_a_worker_without_it_is_refused(sites, tmp_path):
    run_dir = tmp_path / "run"
    total = 147456
    proc = subprocess.Popen([sys.executable, "-m", "coaegis.services.cli", "run", "--env", ENV, "--design-space",
                             SPACE, "--workers", "2", "--run-dir", str(run_dir), "--no-progress", "--total-steps",
                             str(total)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=_env(sites["0.1.0"]), cwd=tmp_path)
    try:
        deadline = time.monotonic() + 90
        while not (run_dir / "metrics.csv").exists():  # the run is under way
            assert time.monotonic() < deadline and proc.poll() is None
            time.sleep(0.1)
        missing = _worker(run_dir, "without", None, tmp_path)
        other = _worker(run_dir, "v2", sites["0.2.0"], tmp_path)
        assert proc.poll() is None, "the run ended before the workers joined: make it longer"
        _, err = proc.communicate(timeout=180)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err[-3000:]

    assert missing.returncode == 3, missing.stderr[-2000:]
    assert "cannot import 'coaegis_pendulum'" in missing.stderr
    assert "refused: the run's learner runs case 'gym' from gym env DesignPendulum-v0 (coaegis-pendulum 0.1.0)" \
        in missing.stderr
    assert other.returncode == 3, other.stderr[-2000:]
    assert ("refused: this worker's case is not the run's: origin: the learner's is 'gym env DesignPendulum-v0 "
            "(coaegis-pendulum 0.1.0)', this worker's 'gym env DesignPendulum-v0 (coaegis-pendulum 0.2.0)'") \
        in other.stderr

    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["case"] == "gym" and summary["total_steps"] == total
    assert summary["rejected_messages"] == {}  # the refused workers never joined: no slot was moved
    assert set(summary["best_design"]) == {"length", "mass"}
    config = (run_dir / "config.toml").read_text()
    assert f'env = "{ENV}"' in config and f'design_space = "{SPACE}"' in config

    ev = subprocess.run([sys.executable, "-m", "coaegis.services.cli", "evaluate", str(run_dir), "--episodes", "8",
                         "--json", str(tmp_path / "ev.json")], capture_output=True, text=True, timeout=180,
                        env=_env(sites["0.1.0"]), cwd=tmp_path)
    assert ev.returncode == 0, ev.stderr[-2000:]
    [row] = json.loads((tmp_path / "ev.json").read_text())
    assert row["case_params"] == {"env": ENV, "design_space": SPACE}
    assert row["episodes"] == 8 and row["mean_length"] == 200  # the env's own limit: no episode ends early
    # Hanging still scores -pi^2 a step (-1974 an episode); the co-designed pair swings up and balances.
    assert row["mean"] > -1000, row
