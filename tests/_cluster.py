"""Helpers for the tests that start real routers and services as processes (secure profile,
compose cluster): ports, bounded waits, child processes that are always stopped."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

from coaegis.services.launcher.supervisor import die_with_parent

REPO = Path(__file__).resolve().parents[1]
ROUTER_CONFIG = REPO / "deploy" / "zenoh" / "router.json5"
# The short study of tests/test_local_run.py: warm start, mixture updates and a prune in 8 rounds.
SHORT = {"n_env": 8, "n_design": 4, "n_inner": 1, "n_freeze": 1, "n_prune": 2, "n_eval": 4,
         "checkpoint_every": 3, "total_steps": 16384}


def _die_with_parent() -> None:
    """Children get SIGKILL, not the launcher's SIGTERM, if the test process dies: none outlives a killed test run."""
    die_with_parent(signal.SIGKILL)


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for(check, timeout: float, what: str, every: float = 0.1):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = check()
        if value:
            return value
        time.sleep(every)
    raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}")


def port_open(host: str, port: int) -> bool:
    try:
        with socket.create_connection((host, port), timeout=0.5):
            return True
    except OSError:
        return False


def read_json5(path: Path) -> dict:
    """The JSON5 files `coaegis certs` writes are JSON with // comment lines."""
    return json.loads("\n".join(line for line in Path(path).read_text().splitlines()
                                if not line.lstrip().startswith("//")))


def write_config(path: Path, conf: dict) -> Path:
    path.write_text(json.dumps(conf, indent=2))
    return path


def no_retry(conf: dict) -> dict:
    """A client config that fails at once instead of retrying (to observe a refusal)."""
    conf = json.loads(json.dumps(conf))
    conf["connect"] = {"timeout_ms": 0, "exit_on_failure": True}
    return conf


class Procs:
    """Child processes with their logs; `stop_all` (SIGTERM, then SIGKILL) runs in every fixture teardown."""

    def __init__(self, log_dir: Path):
        self.log_dir = Path(log_dir)
        self.log_dir.mkdir(parents=True, exist_ok=True)
        self.procs: dict[str, subprocess.Popen] = {}
        self.files = []

    def start(self, name: str, argv: list[str], env: dict | None = None, cwd: Path | None = None) -> subprocess.Popen:
        log = open(self.log_dir / f"{name}.log", "ab")
        self.files.append(log)
        full_env = {**os.environ, "PYTHONUNBUFFERED": "1", "OMP_NUM_THREADS": "1", **(env or {})}
        proc = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT, env=full_env, cwd=cwd or REPO,
                                start_new_session=True, preexec_fn=_die_with_parent)
        self.procs[name] = proc
        return proc

    def log(self, name: str, lines: int = 30) -> str:
        try:
            return "\n".join((self.log_dir / f"{name}.log").read_text(errors="replace").splitlines()[-lines:])
        except OSError:
            return ""

    def logs(self) -> str:
        return "\n".join(f"--- {n} (exit {p.poll()})\n{self.log(n)}" for n, p in self.procs.items())

    def wait(self, name: str, timeout: float) -> int:
        try:
            return self.procs[name].wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            raise AssertionError(f"{name} still running after {timeout:.0f} s\n{self.logs()}") from None

    def stop(self, name: str, grace: float = 5.0) -> None:
        proc = self.procs[name]
        if proc.poll() is None:
            try:
                os.killpg(proc.pid, signal.SIGTERM)
            except ProcessLookupError:
                pass
            try:
                proc.wait(timeout=grace)
            except subprocess.TimeoutExpired:
                try:
                    os.killpg(proc.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                proc.wait(timeout=5)

    def stop_all(self) -> None:
        for name in reversed(list(self.procs)):
            self.stop(name)
        for f in self.files:
            f.close()


def python() -> list[str]:
    return [sys.executable, "-m"]
