"""The unit tier (`pytest -m "not integration"`) stays free of processes and transport: the rule
in tests/conftest.py finds them through helpers and fixtures, and no collected test of the unit
tier uses a fixture that starts a run, a router, a Zenoh session, a namespace or a browser."""

from __future__ import annotations

import importlib
import math
import subprocess
from pathlib import Path

import conftest

# Fixtures that start processes or transport. The scan must find each one by itself (so a
# change to the helpers that hid them would fail here), and no unit test may use them.
PROCESS_FIXTURES = {"short_run", "final_choice_run", "unfinished_run", "buses", "pair", "router", "topology",
                    "scenario"}


def _spawn():
    return subprocess.run(["true"], check=False)


def _through_a_helper():
    return _spawn()


class _Launcher:
    def start(self):
        return _through_a_helper()


def _pure(x):
    return [math.sqrt(v) for v in range(x)]


# (looked up by name: a test that loaded these functions would itself reach a process)
SAMPLES = {"spawn": _spawn, "helper": _through_a_helper, "launcher": _Launcher, "pure": _pure}


def test_the_scan_follows_helpers_and_classes_and_leaves_pure_code_alone():
    assert conftest.reaches_transport(SAMPLES["spawn"]) == "subprocess"
    assert conftest.reaches_transport(SAMPLES["helper"]) == "_spawn -> subprocess"
    assert conftest.reaches_transport(SAMPLES["launcher"]).endswith("subprocess")
    assert conftest.reaches_transport(SAMPLES["pure"]) is None


def test_no_unit_test_uses_a_process_fixture():
    # conftest.COLLECTED holds the whole suite as collected, also under -m "not integration"
    users = [f"{nodeid} uses {name}" for nodeid, (reason, fixtures) in conftest.COLLECTED.items()
             if reason is None for name in fixtures if name in PROCESS_FIXTURES]
    assert not users, "unit-tier tests using process fixtures:\n" + "\n".join(users)


def test_the_scan_finds_a_process_in_every_process_fixture():
    used = {(name, func) for _, fixtures in conftest.COLLECTED.values()
            for name, funcs in fixtures.items() if name in PROCESS_FIXTURES for func in funcs}
    unseen = sorted(f"{func.__module__}.{name}" for name, func in used if not conftest.reaches_transport(func))
    assert not unseen, f"the scan in tests/conftest.py no longer sees a process in {unseen}"


def test_every_slow_entry_names_a_test():
    """A renamed slow test would otherwise fall silently into the unit tier."""
    stale = []
    for entry in conftest.SLOW:
        path, _, name = entry.partition("::")
        module = importlib.import_module(Path(path).stem)  # (tests/ is on sys.path, as for conftest)
        if not callable(getattr(module, name.split("::")[0], None)):
            stale.append(entry)
    assert not stale, f"SLOW in tests/conftest.py names tests that do not exist: {stale}"
