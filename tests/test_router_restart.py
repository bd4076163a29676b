"""A Zenoh router restarted in the middle of a run: every service reconnects and the run finishes."""

import json
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from coaegis.common.config import build_config, to_toml

pytestmark = pytest.mark.integration

ROUTER_CONFIG = Path(__file__).resolve().parents[1] / "deploy" / "zenoh" / "router.json5"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def metric_rows(run_dir: Path) -> int:
    path = run_dir / "metrics.csv"
    return max(len(path.read_text().splitlines()) - 1, 0) if path.exists() else 0


def start_router(listen: str, log: Path, certs: Path | None) -> subprocess.Popen:
    secure = ["--config", str(ROUTER_CONFIG), "--certs", str(certs)] if certs else []
    return subprocess.Popen([sys.executable, "-m", "coaegis.services.cli", "router", *secure, "--listen", listen],
                            stdout=open(log, "ab"), stderr=subprocess.STDOUT)


@pytest.mark.parametrize("profile", ["plain", "secure"])
@pytest.mark.timeout(600)  # its waits: the run's start 120 s, the learner 240 s, three peers 30 s each
def test_run_survives_a_router_restart(tmp_path, profile):
    """Plain TCP, and the secure profile (TLS, a user and certificate per role, access control)."""
    port = free_port()
    certs = None
    if profile == "secure":
        from coaegis.services.router import certs as certs_mod

        certs = tmp_path / "certs"
        certs_mod.main([str(certs)])
    listen = f"tls/127.0.0.1:{port}" if certs else f"tcp/127.0.0.1:{port}"
    endpoint = f"tls/localhost:{port}" if certs else listen

    def role(name: str) -> list[str]:
        return ["--zenoh-config", str(certs / f"{name}.json5")] if certs else []

    run_dir = tmp_path / "run"
    run_dir.mkdir()
    config = build_config("smd", overrides={"algorithm.n_env": 8, "algorithm.total_steps": 32768})
    (run_dir / "config.toml").write_text(to_toml(config))
    router = start_router(listen, tmp_path / "router.log", certs)
    common = ["--run", "rr", "--config", str(run_dir / "config.toml"), "--connect", endpoint,
              "--zenoh-mode", "client", "--connect-timeout", "60"]
    py = [sys.executable, "-m"]
    procs = {
        "optimiser": subprocess.Popen(py + ["coaegis.services.design_optimiser", *common, *role("optimiser"),
                                            "--run-dir", str(run_dir)],
                                      stdout=open(tmp_path / "optimiser.log", "ab"), stderr=subprocess.STDOUT),
        "learner": subprocess.Popen(py + ["coaegis.services.learner", *common, *role("learner"), "--run-dir", str(run_dir),
                                          "--min-workers", "2"],
                                    stdout=open(tmp_path / "learner.log", "ab"), stderr=subprocess.STDOUT),
    }
    for i in range(2):
        procs[f"worker{i}"] = subprocess.Popen(py + ["coaegis.services.rollout_worker", *common, *role("worker"),
                                                     "--worker-id", f"w{i}"],
                                               stdout=open(tmp_path / f"worker{i}.log", "ab"),
                                               stderr=subprocess.STDOUT)
    try:
        deadline = time.monotonic() + 120
        while metric_rows(run_dir) < 3:
            assert procs["learner"].poll() is None, (tmp_path / "learner.log").read_text()[-3000:]
            assert time.monotonic() < deadline, "the run never got going"
            time.sleep(0.1)
        router.send_signal(signal.SIGKILL)
        router.wait()
        time.sleep(2.0)
        router = start_router(listen, tmp_path / "router.log", certs)
        assert procs["learner"].wait(timeout=240) == 0, (tmp_path / "learner.log").read_text()[-3000:]
        print((tmp_path / "learner.log").read_text()[-2000:])  # what the learner saw, for the record
        summary = json.loads((run_dir / "summary.json").read_text())
        assert summary["total_steps"] == 32768
        steps = [int(line.split(",")[0]) for line in (run_dir / "metrics.csv").read_text().splitlines()[1:]]
        assert steps == list(range(2048, 32769, 2048))  # every batch once
        for name in ("optimiser", "worker0", "worker1"):
            assert procs[name].wait(timeout=30) == 0, (tmp_path / f"{name}.log").read_text()[-2000:]
    finally:
        for proc in [*procs.values(), router]:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
