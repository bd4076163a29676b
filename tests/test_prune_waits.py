"""prune_min_length end to end: a real pitch-plunge-flap run over Zenoh whose young policy lets
some evaluation episodes end early (the aerofoil diverges), and the monitor replaying it in
headless Chromium.

The run is short (32 768 steps, a prune due every outer iteration past a one-round warm start),
and asks that some component's evaluation episodes last 90 % of the limit on average, so at
seed 0 it both prunes and postpones (the pure rule is tested in test_cores.py).
"""

from __future__ import annotations

import json
import subprocess
import sys
import time
import urllib.request

import pytest
from _browser import SKIP_BROWSER, start_browser
from runs import coaegis

from coaegis.common.distribution_log import read_log

NEEDED = 0.9
RUN = ["run", "ppf", "--workers", "2", "--seed", "0", "--no-progress", "--total-steps", "32768",
       "--set", "algorithm.n_env=8", "--set", "algorithm.n_design=4", "--set", "algorithm.n_inner=2",
       "--set", "algorithm.n_freeze=1", "--set", "algorithm.n_prune=1",
       "--set", "evaluation.n_eval=4", "--set", f"evaluation.prune_min_length={NEEDED}"]
pytestmark = [pytest.mark.integration, pytest.mark.timeout(300)]


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    d = tmp_path_factory.mktemp("prune_waits") / "run"
    result = coaegis(*RUN, "--run-dir", str(d), timeout=240)
    assert result.returncode == 0, result.stderr[-3000:]
    return d


def final_state(run_dir) -> dict:
    """The last distribution state, with the run's prune records as its prune_events."""
    log = read_log(run_dir / "distribution.jsonl")
    return dict(log.states[-1], prune_events=log.prunes)


def test_prunes_wait_for_the_policy_and_each_decision_follows_the_rule(run_dir):
    state = final_state(run_dir)
    prunes, postponed = state["prune_events"], state["postponed_prunes"]
    assert prunes and postponed, (len(prunes), len(postponed))  # the scenario exercises both sides
    for p in postponed:
        assert p["needed"] == NEEDED and p["best_length_share"] == max(p["length_share"].values()) < NEEDED
        assert sorted(p["length_share"]) == sorted(p["survival"]) == sorted(p["eval_returns"])  # every live one
    for e in prunes:
        assert max(e["length_share"].values()) >= NEEDED and e["pruned"]
        assert sorted(e["length_share"]) == sorted(str(c) for c in e["pruned"] + e["survivors"])
        # a component whose every episode ran to the limit lived the whole limit, and no longer
        assert all(e["length_share"][c] == 1.0 for c, f in e["survival"].items() if f == 1.0)
        assert max(e["length_share"].values()) <= 1.0
    # every evaluation is one or the other, at its own step; a postponed one drops nothing
    steps = [e["step"] for e in prunes] + [p["step"] for p in postponed]
    assert len(set(steps)) == len(steps)
    live_at = 4
    for step, kind in sorted([(e["step"], "prune") for e in prunes] + [(p["step"], "wait") for p in postponed]):
        if kind == "prune":
            live_at = len(next(e for e in prunes if e["step"] == step)["survivors"])
        else:
            assert len(next(p for p in postponed if p["step"] == step)["length_share"]) == live_at
    log = (run_dir / "logs" / "optimiser.log").read_text()
    assert log.count("prune postponed") == len(postponed)
    assert json.loads((run_dir / "summary.json").read_text())["total_steps"] == 32768


def test_the_monitor_lists_postponed_prunes_among_the_prunes(run_dir):
    if SKIP_BROWSER:
        pytest.skip(f"COAEGIS_SKIP_BROWSER={SKIP_BROWSER}")
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    monitor = subprocess.Popen([sys.executable, "-m", "coaegis.services.cli", "monitor", "--replay", str(run_dir),
                                "--duration", "0", "--port", str(port)],
                               stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    driver = None
    try:
        deadline = time.monotonic() + 30
        while True:
            try:
                urllib.request.urlopen(f"http://127.0.0.1:{port}/api/snapshot", timeout=0.5).read()
                break
            except OSError:
                assert monitor.poll() is None, monitor.stderr.read().decode()[-2000:]
                assert time.monotonic() < deadline, "the replay monitor never answered"
                time.sleep(0.2)
        driver, _ = start_browser()
        driver.get(f"http://127.0.0.1:{port}/")
        probe = """return [...document.querySelectorAll('#prune-log > li')].map(
                     (li) => [li.className, li.firstChild.textContent]);"""
        deadline = time.monotonic() + 20
        while True:
            entries = driver.execute_script(probe)
            if any(cls == "postponed" for cls, _ in entries) or time.monotonic() > deadline:
                break
            time.sleep(0.2)
    finally:
        if driver is not None:
            driver.quit()
        monitor.terminate()
        monitor.wait(timeout=10)
    state = final_state(run_dir)
    postponed = [text for cls, text in entries if cls == "postponed"]
    assert len(postponed) == len(state["postponed_prunes"]) and len(entries) == len(postponed) + len(
        state["prune_events"]), entries
    for text, p in zip(postponed, sorted(state["postponed_prunes"], key=lambda p: -p["step"])):
        assert text.startswith(f"step {p['step']:,}") and "prune postponed" in text, text
        assert f"at most {round(100 * p['best_length_share'])}% of the limit" in text, text
        assert f"{round(100 * NEEDED)}% needed" in text, text
    logged = [int(text.split()[1].replace(",", "")) for _, text in entries]
    assert logged == sorted(logged, reverse=True)  # latest first, prunes and postponements interleaved
