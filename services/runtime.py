"""What every service process shares: command-line options, logging, stop signals, waiting."""

from __future__ import annotations

import argparse
import logging
import os
import signal
import sys
import time
from pathlib import Path
from typing import Callable

from coaegis.common.config import ConfigError, RunConfig, build_config
from coaegis.services.bus import Bus, Event

log = logging.getLogger("coaegis")

# Two learner tokens on one run: a token can outlive its killed process by a Zenoh lease (10 s),
# so a resumed learner may briefly overlap its predecessor's; two for longer are two learners,
# and the learner and the workers both give up (docs/architecture.md, "One learner").
RIVAL_WAIT_S = 30.0


class ServiceError(RuntimeError):
    """A service cannot go on (a timeout, a lost peer); the message says what happened."""


class FatalError(ServiceError):
    """A service must not be restarted: a restart would only repeat the failure (a worker whose
    case is not the run's, the same crash recurring on every worker)."""


EXIT_FATAL = 3  # the exit code of a FatalError: launchers do not restart the process


def crash_signature(exc: BaseException) -> str:
    """"Type: message at file:line in function" of where `exc` was raised: the same on any
    machine (the file's name, not its path) for the same bug at the same point."""
    import traceback

    frames = traceback.extract_tb(exc.__traceback__)
    where = f" at {Path(frames[-1].filename).name}:{frames[-1].lineno} in {frames[-1].name}" if frames else ""
    return f"{type(exc).__name__}: {exc}{where}"


def service_arguments(description: str, joins_local_runs: bool = False) -> argparse.ArgumentParser:
    """The options every service takes. With `joins_local_runs` (workers and the load generator)
    also `--run-dir DIR`, which `join_local_run` turns into the run id, config, hub and credentials."""
    p = argparse.ArgumentParser(description=description)
    p.add_argument("--run", required=not joins_local_runs, help="run id (one key chunk: A-Z a-z 0-9 _ . -)")
    if joins_local_runs:
        p.add_argument("--run-dir", metavar="DIR",
                       help="join the `coaegis run` in DIR: its run id, config.toml, hub.txt and the worker's "
                            "credentials (instead of --run, --config, --connect and --zenoh-config)")
    p.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="Zenoh endpoint to connect to, e.g. tcp/127.0.0.1:7447 (repeatable)")
    p.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                   help="Zenoh endpoint to listen on (peer mode; repeatable)")
    p.add_argument("--zenoh-mode", choices=("peer", "client"), default="peer")
    p.add_argument("--zenoh-config", metavar="FILE",
                   help="Zenoh JSON5 config to start from (TLS, credentials); endpoints and mode are set on top")
    p.add_argument("--config", metavar="FILE", help="run configuration (TOML), e.g. a run directory's config.toml")
    p.add_argument("--case", default="smd", help="case preset when no --config is given")
    p.add_argument("--connect-timeout", type=float, default=30.0, metavar="S",
                   help="client mode: how long to keep trying to reach the router before giving up")
    p.add_argument("--log-level", default="INFO")
    return p


def join_local_run(p: argparse.ArgumentParser, args: argparse.Namespace, role: str = "worker") -> None:
    """Fill the session options from `--run-dir` (a run of `coaegis run` on this machine): the
    run's id and config, its hub, and for an access-controlled hub the role's credentials. Without
    --run-dir, --run is required."""
    from pathlib import Path

    from coaegis.common.run_json import read_run_id
    from coaegis.services.router import embedded

    if args.run_dir is None:
        if args.run is None:
            p.error("give --run RUN_ID (with --connect), or --run-dir DIR to join a local run")
        return
    if args.connect or args.zenoh_config:
        p.error("--run-dir takes the hub and the credentials from the run directory: drop --connect/--zenoh-config")
    run_dir = Path(args.run_dir)
    try:
        run_id = read_run_id(run_dir)
        hub = embedded.read_hub(run_dir)
        if args.run is not None and args.run != run_id:
            raise embedded.AccessError(f"--run {args.run} but {run_dir / 'run.json'} names run {run_id}")
        args.run, args.config = run_id, args.config or str(run_dir / "config.toml")
        args.connect = [hub]
        if embedded.is_secure(hub):
            args.zenoh_mode, args.zenoh_config = "client", str(embedded.role_config(run_dir, role))
    except (OSError, ValueError, KeyError, TypeError) as exc:
        p.error(f"--run-dir {run_dir}: not a run directory of `coaegis run` ({exc})")
    except embedded.AccessError as exc:
        p.error(f"--run-dir {run_dir}: {exc}")


def load_config(args: argparse.Namespace) -> RunConfig:
    if args.config:
        from coaegis.common.cases import env_import

        env_import.named_by(args.config)  # an env module it names is never imported from its directory
    try:
        return build_config(args.case, file=args.config)
    except ConfigError as exc:
        sys.exit(f"error: {exc}")


def open_bus(args: argparse.Namespace) -> Bus:
    """The service's session, from the common options. A client that cannot reach its router
    keeps trying for --connect-timeout seconds, then exits with an error saying so."""
    import zenoh

    deadline = time.monotonic() + args.connect_timeout
    while True:
        try:
            return Bus(args.run, args.connect, args.listen, args.zenoh_mode, config_file=args.zenoh_config)
        except zenoh.ZError as exc:
            if time.monotonic() >= deadline:
                where = ", ".join(args.connect) or "(no --connect endpoint)"
                sys.exit(f"error: cannot reach Zenoh at {where} after {args.connect_timeout:.0f} s "
                         f"(is the router running, and the address and port right?): {str(exc).split(' at ')[0]}")
            time.sleep(1.0)


def setup_logging(name: str, level: str) -> None:
    logging.basicConfig(level=getattr(logging, level.upper(), logging.INFO),
                        format=f"%(asctime)s {name} %(levelname)s %(message)s", stream=sys.stderr)

    def crash(kind, value, tb) -> None:
        # Zenoh's threads would keep a crashed service alive (and its peers waiting): log, then go.
        log.critical("%s crashed", name, exc_info=(kind, value, tb))
        logging.shutdown()
        os._exit(1)

    sys.excepthook = crash


class StopFlag:
    """Set by SIGTERM/SIGINT so main loops can finish what they hold and exit cleanly."""

    def __init__(self) -> None:
        self.set = False
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, self._handle)

    def _handle(self, signum, frame) -> None:  # noqa: ARG002
        self.set = True


NOTE_EVERY_S = 10.0  # how often a long wait says, in the log, what it waits for


class Wait:
    """One wait of a service: a limit on the time without progress (a number, or a function read
    at every check, e.g. shorter while the peer is alive), a note in the log every NOTE_EVERY_S
    while `note()` has something to say, and the stop flag."""

    def __init__(self, what: str, limit_s: float | Callable[[], float], stop: StopFlag,
                 fail: Callable[[float], str] | None = None, note: Callable[[], str | None] | None = None):
        self.what, self.stop, self.note = what, stop, note
        self.limit_s = limit_s if callable(limit_s) else (lambda: limit_s)
        self.fail = fail or (lambda limit: f"timed out after {limit:.0f} s waiting for {what}")
        self.last_progress = time.monotonic()
        self.last_note = 0.0

    def progressed(self) -> None:
        self.last_progress = time.monotonic()

    def check(self) -> None:
        """Raise ServiceError when stopped or past the limit since the last progress; log the note."""
        if self.stop.set:
            raise ServiceError(f"stopped by signal while waiting for {self.what}")
        now, limit = time.monotonic(), self.limit_s()
        if now - self.last_progress > limit:
            raise ServiceError(self.fail(limit))
        if self.note is not None and now - self.last_note > NOTE_EVERY_S:
            text = self.note()
            if text:
                self.last_note = now
                log.warning("%s", text)


def pump_until(bus: Bus, handle: Callable[[Event], None], done: Callable[[], bool], timeout: float,
               what: str, stop: StopFlag, on_idle: Callable[[], None] | None = None, idle_every: float = 2.0,
               progress: Callable[[], object] | None = None) -> None:
    """Drain the inbox into `handle` until `done()`; raise ServiceError after `timeout` seconds
    without progress (a change of `progress()`, when given; else since the start).
    `on_idle` runs every `idle_every` seconds while waiting (e.g. to re-send a request)."""
    wait = Wait(what, timeout, stop)
    next_idle = time.monotonic() + idle_every
    seen = progress() if progress is not None else None
    while not done():
        if progress is not None and (now := progress()) != seen:
            seen = now
            wait.progressed()
        wait.check()
        if on_idle is not None and time.monotonic() >= next_idle:
            on_idle()
            next_idle = time.monotonic() + idle_every
        event = bus.next_event(timeout=0.05)
        if event is not None:
            handle(event)
