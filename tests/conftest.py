"""Shared fixtures, and the two tiers of the suite.

`pytest -m "not integration"` (`make test-fast`) is the unit tier: in-process tests of the pure
cores, the physics against closed forms, config, messages, the mixture and the PPO maths, in
well under two minutes on two cores, so it can be run after every edit. `make test` and CI run
every test: the unit tier is a quick first look, never the verdict.

A test is integration when it starts a process (a coaegis command, a router, a browser, a
network namespace, a container tool), opens a socket or a Zenoh session, uses a fixture that
does, or takes more than about a second in process (training, long simulations). Mark it:

- a module whose every test is integration: `pytestmark = pytest.mark.integration` after its
  imports;
- one test of a mixed module: `@pytest.mark.integration` on it.

The guard (`pytest_runtest_protocol` below): while an unmarked test is set up, run and torn
down, starting a process (subprocess, multiprocessing) or opening a Zenoh session fails it, in
either tier, with a message saying to mark it; sockets and slowness it cannot see. The tests in
tests/test_tiers.py check that it does, and that the fixtures that start processes are used only
by marked tests (a session fixture first set up by a marked test would slip past the guard).
"""

from __future__ import annotations

import multiprocessing.process
import subprocess

import pytest

from runs import run_short  # noqa: E402

# MuJoCo's first import probes for GLFW by running a process; done here, once, it is no unit
# test's doing, whichever test happens to import a case first.
import mujoco  # noqa: E402,F401

try:
    import zenoh
except ImportError:  # (the guard then has no session to refuse)
    zenoh = None


@pytest.fixture(scope="session")
def short_run(tmp_path_factory):
    """The shortened reference study (2 workers, seed 0), run once per test session."""
    run_dir = tmp_path_factory.mktemp("runs") / "short"
    return run_dir, run_short(run_dir)


@pytest.fixture(scope="session")
def final_choice_run(tmp_path_factory):
    """The reference study with final_candidates=6, final_pruned=true and final_episodes=6,
    which act only on the final evaluation, run once per test session."""
    run_dir = tmp_path_factory.mktemp("runs") / "candidates"
    return run_dir, run_short(run_dir, extra=("--set", "evaluation.final_candidates=6", "--set", "evaluation.final_pruned=true",
                                              "--set", "evaluation.final_episodes=6"))


# --- the tiers ---------------------------------------------------------------------------------

# Every test collected, also those `-m` then deselects: nodeid -> (marked integration, the names
# of the fixtures it uses). For tests/test_tiers.py, which sees the whole suite from either tier.
COLLECTED: dict[str, tuple[bool, tuple[str, ...]]] = {}


@pytest.hookimpl(tryfirst=True)  # (before the -m deselection)
def pytest_collection_modifyitems(items):
    for item in items:
        COLLECTED[item.nodeid] = (item.get_closest_marker("integration") is not None, tuple(item.fixturenames))


def _refuse(what: str):
    def refused(*args, **kwargs):
        # pytest.fail raises a BaseException: an `except Exception` around the call cannot hide it
        pytest.fail(f"this test is not marked integration but {what}: mark it @pytest.mark.integration "
                    f"(see tests/conftest.py)")
    return refused


@pytest.hookimpl(wrapper=True)
def pytest_runtest_protocol(item, nextitem):
    """The guard: see the docstring above."""
    if item.get_closest_marker("integration") is not None:
        return (yield)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(subprocess.Popen, "_execute_child", _refuse("starts a process"))  # (run, check_output, asyncio)
        mp.setattr(multiprocessing.process.BaseProcess, "start", _refuse("starts a process"))  # (Pool, executors)
        if zenoh is not None:
            mp.setattr(zenoh, "open", _refuse("opens a Zenoh session"))
        return (yield)
