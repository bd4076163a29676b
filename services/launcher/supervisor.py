"""A small process supervisor: child specs (command, restart policy, log) and one loop over them.

The local launcher describes each process of a run as a `ChildSpec` and lets `Supervisor` start,
watch, restart and stop them, as Sample Factory's runner does for its workers. The supervisor
knows nothing of Zenoh or of runs beyond two things the launcher gives it: which child paces the
run (`lead`: its clean exit ends it) and whether the run has finished (then nothing restarts).
"""

from __future__ import annotations

import ctypes
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

from coaegis.services.runtime import EXIT_FATAL

PR_SET_PDEATHSIG = 1
MAX_RESTARTS = 3
EARLY_EXIT_S = 10.0  # a child other than the lead that exits 0 this long before the lead is wrong (unless finished)
LEAD_GRACE_S = 20.0  # after the lead's clean exit, how long the others get to leave


try:  # loaded here, not in the forked child (where another thread of ours may hold the loader's lock)
    _LIBC = ctypes.CDLL("libc.so.6", use_errno=True)
except OSError:
    _LIBC = None


def die_with_parent(sig: int = signal.SIGTERM) -> None:
    """Run in the child before exec: it gets `sig` when its parent dies. SIGTERM (the launcher's
    default) lets a service checkpoint and leave, so no orphan keeps a run alive."""
    if _LIBC is not None:
        _LIBC.prctl(PR_SET_PDEATHSIG, sig)


@dataclass(frozen=True)
class ChildSpec:
    """One process of a run.

    command(attempt) and log(attempt) give the command line and the log file of its first start
    (attempt 0) and of each restart; `on_restart` says, for the message, what a restart does
    (a worker's slots go to the others, the learner continues from its checkpoint)."""

    name: str
    command: Callable[[int], list[str]]
    log: Callable[[int], Path]
    on_restart: str
    max_restarts: int = MAX_RESTARTS


@dataclass
class Child:
    spec: ChildSpec
    attempt: int = 0
    proc: subprocess.Popen | None = None
    log_file: object = field(default=None, repr=False)

    @property
    def name(self) -> str:
        return self.spec.name

    @property
    def log_path(self) -> Path:
        return self.spec.log(self.attempt)

    def start(self, env: dict) -> None:
        self.log_file = open(self.log_path, "ab")
        self.proc = subprocess.Popen(self.spec.command(self.attempt), stdout=self.log_file, stderr=subprocess.STDOUT,
                                     env=env, preexec_fn=die_with_parent)

    def returncode(self) -> int | None:
        return self.proc.poll() if self.proc is not None else None

    def tail(self, lines: int = 15) -> str:
        try:
            return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-lines:])
        except OSError:
            return ""

    def close_log(self) -> None:
        if self.log_file is not None:
            self.log_file.close()
            self.log_file = None


@dataclass(frozen=True)
class Outcome:
    """How a supervised run ended: `code` for the launcher to return, and the child to blame."""

    code: int
    failed: Child | None = None


class Supervisor:
    """Starts every spec, restarts a child that exits with an error (never one that exits
    EXIT_FATAL, nor once the run has finished), and says when the run is over (`poll`)."""

    def __init__(self, specs: list[ChildSpec], lead: str, finished: Callable[[], bool], env: dict):
        self.children = {s.name: Child(s) for s in specs}
        self.lead, self.finished, self.env = lead, finished, env
        self.first_early: float | None = None

    def start(self) -> None:
        for child in self.children.values():
            child.start(self.env)

    def poll(self) -> Outcome | None:
        """One look at every child: restart what may be restarted; the run's outcome once it is over."""
        for name, child in list(self.children.items()):
            rc = child.returncode()
            if rc not in (None, 0, EXIT_FATAL) and child.attempt < child.spec.max_restarts and not self.finished():
                print(f"\n{name} exited with code {rc}; {child.spec.on_restart}; restarting it "
                      f"({child.attempt + 1}/{child.spec.max_restarts})", file=sys.stderr)
                child.close_log()
                self.children[name] = Child(child.spec, child.attempt + 1)
                self.children[name].start(self.env)
        lead = self.children[self.lead]
        failed = [c for c in self.children.values() if c.returncode() not in (None, 0)]
        # The others exit 0 once the lead says stop; only one that does so long before the lead is wrong.
        early = [c for c in self.children.values() if c is not lead and c.returncode() == 0 and lead.returncode() is None]
        if early and self.first_early is None:
            self.first_early = time.monotonic()
        if failed:
            return Outcome(1, failed[0])
        if early and time.monotonic() - self.first_early > EARLY_EXIT_S:
            if not self.finished():
                return Outcome(1, early[0])
            # The lead finished the run before the stop it sent, and is slow to leave (a loaded
            # machine): the run is done, and stop() ends the lead if it outstays its grace.
            if time.monotonic() - self.first_early > EARLY_EXIT_S + LEAD_GRACE_S:
                return Outcome(0)
        if lead.returncode() == 0:
            deadline = time.monotonic() + LEAD_GRACE_S
            while time.monotonic() < deadline and any(c.returncode() is None for c in self.children.values()):
                time.sleep(0.1)
            return Outcome(0 if self.finished() else 1)
        return None

    def stop(self, grace_s: float = 10.0) -> None:
        """SIGTERM to every child still running, SIGKILL to those still there after grace_s."""
        terminate([c.proc for c in self.children.values() if c.proc is not None], grace_s)
        for c in self.children.values():
            c.close_log()


def terminate(procs: list[subprocess.Popen], grace_s: float) -> None:
    """SIGTERM every process still running, then SIGKILL those still there after grace_s."""
    for proc in procs:
        if proc.poll() is None:
            proc.terminate()
    deadline = time.monotonic() + grace_s
    for proc in procs:
        try:
            proc.wait(timeout=max(deadline - time.monotonic(), 0.1))
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
