"""die_with_parent: a child started with it gets the chosen signal when its parent dies (the
launcher's SIGTERM lets a service leave cleanly; the tests' SIGKILL leaves nothing behind)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest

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
