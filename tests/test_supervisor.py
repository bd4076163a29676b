"""die_with_parent: a child started with it gets the chosen signal when its parent dies (the
launcher's SIGTERM lets a service leave cleanly; the tests' SIGKILL leaves nothing behind)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest

pytestmark = pytest.mark.integration

# The child notes a SIGTERM in its file and leaves; a SIGKILL leaves no note.
CHILD = """
import signal, sys, time
def term(*_):
    open(sys.argv[1], "w").write("term"); sys.exit(0)
signal.signal(signal.SIGTERM, term)
open(sys.argv[1] + ".ready", "w").close()
time.sleep(60)
"""

# The parent starts the child with die_with_parent(sig), prints its pid and waits to be killed.
PARENT = """
import functools, subprocess, sys, time
from coaegis.services.launcher.supervisor import die_with_parent
child = subprocess.Popen([sys.executable, "-c", sys.argv[1], sys.argv[2]],
                         preexec_fn=functools.partial(die_with_parent, int(sys.argv[3])))
print(child.pid, flush=True)
time.sleep(60)
"""


def gone(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    # a zombie (already dead, not reaped: its parent is gone, so init reaps it) counts as gone
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] == "Z"
    except FileNotFoundError:  # reaped between the two looks
        return True


@pytest.mark.parametrize("sig, note", [(signal.SIGTERM, "term"), (signal.SIGKILL, "")])
def test_the_child_gets_the_chosen_signal_when_its_parent_is_killed(tmp_path, sig, note):
    mark = tmp_path / "note"
    parent = subprocess.Popen([sys.executable, "-c", PARENT, CHILD, str(mark), str(int(sig))],
                              stdout=subprocess.PIPE, text=True)
    try:
        child = int(parent.stdout.readline())
        deadline = time.monotonic() + 20
        while not (tmp_path / "note.ready").exists():  # positive control: the child runs
            assert time.monotonic() < deadline, "the child never started"
            time.sleep(0.05)
        assert not gone(child)
        parent.kill()
        parent.wait(timeout=10)
        deadline = time.monotonic() + 10
        while not gone(child):
            assert time.monotonic() < deadline, f"the child outlived its parent by 10 s under {sig.name}"
            time.sleep(0.05)
        assert (mark.read_text() if mark.exists() else "") == note
    finally:
        parent.kill()
        parent.wait(timeout=10)


def supervised(tmp_path, lead_s: float, other_s: float, finished: bool):
    """A lead that exits 0 after lead_s and another child that exits 0 after other_s, under a
    supervisor that sees the run as finished (or not); polled until it gives an outcome."""
    from coaegis.services.launcher.supervisor import ChildSpec, Supervisor

    def spec(name, seconds):
        return ChildSpec(name, lambda attempt: [sys.executable, "-c", f"import time; time.sleep({seconds})"],
                         lambda attempt: tmp_path / f"{name}.log", "restarts")

    sup = Supervisor([spec("lead", lead_s), spec("other", other_s)], lead="lead", finished=lambda: finished,
                     env=dict(os.environ))
    sup.start()
    started = time.monotonic()
    try:
        while (outcome := sup.poll()) is None:
            assert time.monotonic() - started < 30, "no outcome"
            time.sleep(0.05)
        return outcome, time.monotonic() - started, sup.children["lead"].returncode()
    finally:
        sup.stop(grace_s=2)


def test_a_child_that_leaves_long_before_the_lead_fails_an_unfinished_run(tmp_path, monkeypatch):
    monkeypatch.setattr("coaegis.services.launcher.supervisor.EARLY_EXIT_S", 0.5)
    outcome, took, lead_rc = supervised(tmp_path, lead_s=20, other_s=0, finished=False)
    assert outcome.code == 1 and outcome.failed.name == "other" and lead_rc is None and took < 5


def test_a_lead_slow_to_leave_a_finished_run_does_not_fail_it(tmp_path, monkeypatch):
    """The learner writes summary.json, then puts the stop: the optimiser and the workers may
    leave before it does, and on a loaded machine it may take longer than EARLY_EXIT_S to follow.
    A finished run is not failed for that; a lead that never leaves is given LEAD_GRACE_S more,
    after which the run ends with its code 0 (and stop() ends the lead)."""
    monkeypatch.setattr("coaegis.services.launcher.supervisor.EARLY_EXIT_S", 0.5)
    monkeypatch.setattr("coaegis.services.launcher.supervisor.LEAD_GRACE_S", 3.0)
    outcome, took, lead_rc = supervised(tmp_path, lead_s=2.0, other_s=0, finished=True)
    assert outcome.code == 0 and outcome.failed is None and lead_rc == 0 and took >= 1.9  # it waited for the lead
    outcome, took, lead_rc = supervised(tmp_path, lead_s=20, other_s=0, finished=True)
    assert outcome.code == 0 and lead_rc is None and 3.4 < took < 10  # EARLY_EXIT_S + LEAD_GRACE_S, then ended
