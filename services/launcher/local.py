"""`coaegis run`: the whole cluster as separate OS processes on this machine.

The launcher's own Zenoh session is the run's hub: a router on a free loopback TLS port with the
secure profile's access-control rules and credentials made for this run (RUN_DIR/credentials,
owner-only; services/router/embedded.py). The design optimiser, the learner and the rollout
workers connect to it as clients, each as its role, so the hub is the only listener and a
process without the run's files can neither see nor send anything. `--insecure` keeps the old
open hub instead: a plain-TCP peer that any local process may join.

The launcher draws the progress bar from the metrics and distribution topics, restarts a child
that dies (workers under a new id, the learner and the optimiser from their checkpoints, at
most 3 times each), and stops every child at the end and on Ctrl-C, naming any that failed for
good.
"""

from __future__ import annotations

import json
import os
import secrets
import signal
import socket
import sys
import time
from pathlib import Path
from typing import Callable

from coaegis.common import messages
from coaegis.common.atomic_io import atomic_write_text
from coaegis.common.config import RunConfig, to_toml
from coaegis.services.launcher.supervisor import Child, ChildSpec, Supervisor
from coaegis.services.runtime import EXIT_FATAL


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def new_run_id(config: RunConfig) -> str:
    return f"{config.case}-{config.mode}-s{config.seed}-{time.strftime('%Y%m%d-%H%M%S')}-{secrets.token_hex(2)}"


class Progress:
    """A progress bar fed by the learner's metrics and the optimiser's distribution topic."""

    def __init__(self, total: int, enabled: bool):
        self.total, self.enabled = total, enabled
        self.step, self.live, self.phase = 0, None, "starting"
        self.values: dict = {}
        self.bar = None
        self.last_line = 0.0
        if enabled and sys.stderr.isatty():
            from tqdm import tqdm

            self.bar = tqdm(total=total, unit="step", unit_scale=True, dynamic_ncols=True,
                            bar_format="{l_bar}{bar}| {n_fmt}/{total_fmt} [{elapsed}<{remaining}] {postfix}")

    def on_metrics(self, payload: bytes) -> None:
        try:
            msg = messages.decode("metrics", payload)
        except messages.MessageError:
            return
        self.values = msg["values"]
        if self.bar is not None:
            self.bar.update(msg["step"] - self.step)
        self.step = msg["step"]
        self.refresh()

    def on_distribution(self, payload: bytes) -> None:
        try:
            msg = messages.decode("distribution", payload)
        except messages.MessageError:
            return
        self.live = sum(1 for c in msg["components"] if c.get("live", True))
        self.phase = msg["phase"]
        self.refresh()

    def refresh(self) -> None:
        ret = self.values.get("mean_return_100", float("nan"))
        sps = self.values.get("steps_per_s", 0.0)
        text = f"{sps:,.0f} steps/s | return {ret:.1f} | live components {self.live} | {self.phase}"
        if self.bar is not None:
            self.bar.set_postfix_str(text, refresh=True)
        elif self.enabled and time.monotonic() - self.last_line > 5.0:
            self.last_line = time.monotonic()
            print(f"step {self.step:,}/{self.total:,} | {text}", file=sys.stderr, flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def prepare_run_dir(config: RunConfig, run_dir: Path, run_id: str, resume: bool) -> Path:
    """The run directory with its logs/, and (for a new run) its config.toml and run.json."""
    (run_dir / "logs").mkdir(parents=True, exist_ok=True)
    config_path = run_dir / "config.toml"
    if not resume:
        atomic_write_text(config_path, to_toml(config))
        atomic_write_text(run_dir / "run.json", json.dumps({"run": run_id}) + "\n")
    return config_path


def hub_endpoint(run_dir: Path, resume: bool, insecure: bool):
    """(the hub's endpoint, its Zenoh config): the closed loopback router with the run's
    credentials, or with `insecure` an open peer. Raises embedded.AccessError for credentials
    that must be refused. The endpoint goes to RUN_DIR/hub.txt, where a monitor or another worker
    finds the run."""
    from coaegis.services.bus import zenoh_config
    from coaegis.services.router import embedded

    if insecure:
        print("warning: --insecure: the run's hub is an open Zenoh peer on loopback; any process on this "
              "machine can join it, read the run and send it messages", file=sys.stderr, flush=True)
        hub = f"tcp/127.0.0.1:{free_port()}"
        hub_config = zenoh_config(listen=[hub])
    else:
        embedded.ensure(run_dir, resume)
        hub = f"tls/127.0.0.1:{free_port()}"
        hub_config = embedded.router_config(run_dir, hub)
    atomic_write_text(run_dir / "hub.txt", hub + "\n")
    return hub, hub_config


def child_specs(run_dir: Path, run_id: str, config_path: Path, hub: str, workers: int, startup_timeout: float,
                resume: bool) -> list[ChildSpec]:
    """The run's processes: the design optimiser, the learner and `workers` rollout workers, each a
    client of the hub as its role. A restarted learner or optimiser continues from its
    checkpoints; a restarted worker is a new worker (a new id: its slots went to the others)."""
    from coaegis.services.router import embedded

    py = [sys.executable, "-m"]
    common_args = ["--run", run_id, "--config", str(config_path)]
    logs = run_dir / "logs"

    def service(module: str, role: str, *args: str) -> Callable[[int], list[str]]:
        def command(attempt: int) -> list[str]:
            again = ["--resume"] if resume or attempt else []
            return py + [module, "--run-dir", str(run_dir), *args, *again] + common_args \
                + embedded.client_options(run_dir, role, hub)
        return command

    def worker_id(index: int, attempt: int) -> str:
        return f"worker-{index:03d}" + (f"r{attempt}" if attempt else "")

    def worker(index: int) -> Callable[[int], list[str]]:
        return lambda attempt: py + ["coaegis.services.rollout_worker", *common_args,
                                     *embedded.client_options(run_dir, "worker", hub),
                                     "--worker-id", worker_id(index, attempt)]

    resumes = "continuing from its last checkpoint"
    specs = [
        ChildSpec("design-optimiser", service("coaegis.services.design_optimiser", "optimiser"),
                  lambda attempt: logs / "optimiser.log", resumes),
        # --supervised: a learner that fails leaves the others running for its restart (the supervisor
        # stops them itself once it gives up)
        ChildSpec("learner", service("coaegis.services.learner", "learner", "--min-workers", str(workers),
                                     "--startup-timeout", str(startup_timeout), "--supervised"),
                  lambda attempt: logs / "learner.log", resumes),
    ]
    for i in range(workers):
        specs.append(ChildSpec(f"rollout-worker-{i}", worker(i),
                               lambda attempt, i=i: logs / f"{worker_id(i, attempt)}.log",
                               "its slots go to the other workers"))
    return specs


def run_local(config: RunConfig, workers: int, run_dir: Path | None = None, run_id: str | None = None,
              progress: bool = True, startup_timeout: float = 120.0, resume: bool = False,
              insecure: bool = False) -> int:
    """Run a study with `workers` rollout workers; returns the exit code. With `resume`, the
    learner and the optimiser continue from the run directory's checkpoints. With `insecure`,
    the hub is an open peer instead of the access-controlled router."""
    import zenoh

    from coaegis.services.keys import Keys
    from coaegis.services.router import embedded

    run_id = run_id or new_run_id(config)
    run_dir = Path(run_dir) if run_dir is not None else Path("runs") / run_id
    config_path = prepare_run_dir(config, run_dir, run_id, resume)
    try:
        hub, hub_config = hub_endpoint(run_dir, resume, insecure)
    except embedded.AccessError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    # Losing a process costs time, not the run: a worker's slots go to the others and a
    # replacement starts under a new id; the learner and the optimiser restart from their
    # checkpoints, and the run continues exactly where those left it.
    supervisor = Supervisor(child_specs(run_dir, run_id, config_path, hub, workers, startup_timeout, resume),
                            lead="learner", finished=lambda: (run_dir / "summary.json").exists(),
                            env={**os.environ, "PYTHONUNBUFFERED": "1", "OMP_NUM_THREADS": "1"})
    print(f"run {run_id}: {config.case} mode={config.mode} seed={config.seed} steps={config.algorithm.total_steps:,} "
          f"workers={workers}\nrun directory: {run_dir}", file=sys.stderr, flush=True)

    interrupted = []
    previous = signal.signal(signal.SIGINT, lambda s, f: interrupted.append(s))
    previous_term = signal.signal(signal.SIGTERM, lambda s, f: interrupted.append(s))
    bar = Progress(config.algorithm.total_steps, progress)
    session = None
    try:
        # The launcher's own session is the hub every child dials (with --insecure, gossip then
        # meshes the peers); a restarted child finds the others again through it.
        session = zenoh.open(hub_config)
        keys = Keys(run_id)
        subs = [session.declare_subscriber(keys.metrics, lambda s: bar.on_metrics(s.payload.to_bytes())),
                session.declare_subscriber(keys.distribution, lambda s: bar.on_distribution(s.payload.to_bytes()))]
        supervisor.start()
        while (outcome := supervisor.poll()) is None and not interrupted:
            time.sleep(0.1)
        del subs
    finally:
        bar.close()
        supervisor.stop()
        if session is not None:
            session.close()
        signal.signal(signal.SIGINT, previous)
        signal.signal(signal.SIGTERM, previous_term)
    if interrupted:
        print("\ninterrupted: stopping every process", file=sys.stderr)
        return 130
    if outcome.failed is not None:
        report_failure(outcome.failed, run_dir)
    elif outcome.code == 0:
        print(format_summary(json.loads((run_dir / "summary.json").read_text())), file=sys.stderr)
    return outcome.code


def report_failure(child: Child, run_dir: Path) -> None:
    fatal = child.returncode() == EXIT_FATAL  # its last log lines say why: show them all
    print(f"\nerror: {child.name} exited with code {child.returncode()} (log {child.log_path}):\n"
          f"{child.tail(60 if fatal else 15)}", file=sys.stderr)
    print(f"the run can continue from its last checkpoint{' once that is fixed' if fatal else ''}: "
          f"coaegis run --resume {run_dir}", file=sys.stderr)


def format_summary(s: dict) -> str:
    lines = [f"finished {s['total_steps']:,} steps in {s['wall_time_s']:.1f} s ({s['steps_per_s']:,.0f} steps/s)",
             f"best design {s['best_design']} -> evaluation return {s['best_eval_return']:.2f}"]
    for c in s["final_components"]:
        lines.append(f"  component {c['id']}: mean {c['mean']} eval return {c['eval_return']:.2f}")
    return "\n".join(lines)
