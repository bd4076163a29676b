"""The tiers of tests/conftest.py: its guard fails an unmarked test that starts a process or opens
a Zenoh session, and the fixtures that start processes are used only by tests marked integration."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

import conftest

# The fixtures that start a run, a router, a Zenoh session, a namespace or a browser, by name (a
# unit test's own fixture must not take one of these names).
PROCESS_FIXTURES = {
    "short_run", "final_choice_run",  # conftest.py: the reference study
    "unfinished_run",  # test_embedded_access.py
    "pair",  # test_bus.py: two Buses
    "buses",  # test_one_learner.py (also test_round_repeats.py, test_waits.py): Zenoh sessions
    "topology",  # test_compose_cluster.py: _netns.Topology
    "router", "session",  # test_secure_router.py: _cluster.Procs, Zenoh sessions
    "scenario",  # test_monitor_web.py: a run, the monitor, _browser
    "run_dir",  # test_prune_waits.py (test_embedded_access.py's is over unfinished_run)
    "study",  # test_report.py
    "sites",  # test_example_case.py: pip installs
    "results",  # test_example_env.py
    "optimiser",  # test_distribution_log.py: an optimiser service on a Zenoh session
}

SAMPLE = '''
import multiprocessing
import subprocess
import sys

import pytest


def test_unmarked_subprocess():
    subprocess.run([sys.executable, "-c", "pass"], check=True)


def test_unmarked_subprocess_whose_error_is_swallowed():
    try:
        subprocess.run([sys.executable, "-c", "pass"], check=True)
    except Exception:
        pass


def test_unmarked_multiprocessing():
    p = multiprocessing.Process(target=print)
    p.start()
    p.join()


def test_unmarked_zenoh():
    import zenoh
    zenoh.open(zenoh.Config())


@pytest.fixture
def spawned():
    return subprocess.run([sys.executable, "-c", "print(1)"], capture_output=True, text=True, check=True).stdout


def test_unmarked_fixture(spawned):
    pass


@pytest.mark.integration
def test_marked(spawned):
    assert spawned == "1\\n"


def test_unmarked_pure():
    assert sum(range(4)) == 6
'''


@pytest.mark.integration
def test_the_guard_fails_every_unmarked_test_that_starts_a_process(tmp_path):
    tests = Path(conftest.__file__).parent
    shutil.copy(tests / "conftest.py", tmp_path / "conftest.py")
    (tmp_path / "pytest.ini").write_text("[pytest]\naddopts = --strict-markers\nmarkers =\n    integration: x\n")
    (tmp_path / "test_sample.py").write_text(SAMPLE)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(tests), str(tests.parent), os.environ.get("PYTHONPATH", "")])}
    result = subprocess.run([sys.executable, "-m", "pytest", "-rA", "-p", "no:cacheprovider", "test_sample.py"],
                            cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
    outcomes = {line.split()[1].split("::")[1]: line.split()[0] for line in result.stdout.splitlines()
                if line.startswith(("PASSED ", "FAILED ", "ERROR "))}
    assert outcomes == {"test_unmarked_subprocess": "FAILED", "test_unmarked_subprocess_whose_error_is_swallowed": "FAILED",
                        "test_unmarked_multiprocessing": "FAILED", "test_unmarked_zenoh": "FAILED",
                        "test_unmarked_fixture": "ERROR", "test_marked": "PASSED", "test_unmarked_pure": "PASSED"}, \
        result.stdout[-5000:] + result.stderr[-2000:]
    assert result.stdout.count("mark it @pytest.mark.integration") >= 5, result.stdout[-5000:]


def test_process_fixtures_are_used_only_by_marked_tests():
    # conftest.COLLECTED holds the whole suite as collected, also under -m "not integration"
    unmarked = sorted(f"{nodeid} uses {name}" for nodeid, (marked, names) in conftest.COLLECTED.items()
                      if not marked for name in PROCESS_FIXTURES.intersection(names))
    assert not unmarked, "mark these @pytest.mark.integration:\n" + "\n".join(unmarked)


def test_every_process_fixture_is_still_used():
    """A renamed fixture would otherwise drop out of the check above unnoticed."""
    modules = {nodeid.split("::")[0].rpartition("/")[2] for nodeid in conftest.COLLECTED}
    if {p.name for p in Path(conftest.__file__).parent.glob("test_*.py")} - modules:
        pytest.skip("only a part of the suite is collected")
    used = {name for _, names in conftest.COLLECTED.values() for name in names}
    assert not PROCESS_FIXTURES - used, f"no test uses {sorted(PROCESS_FIXTURES - used)}: rename them here"
