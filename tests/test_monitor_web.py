"""The monitor end to end: a real co-design run over Zenoh, real monitor processes, headless Chromium.

One scenario (a module fixture) drives everything, and the tests below check what it saw:

* monitor A is started before the run (it waits for RUN_DIR/hub.txt) and Chromium loads its page;
* the run starts; once it is under way, monitor B (found the run by liveliness, no --run) and
  monitor C (--run-dir) are started mid-run; B is stopped with SIGSTOP for the rest of the run,
  C is killed with SIGKILL as soon as it shows the state;
* the run's summary.json must equal that of the same run without any monitor.

Needs Debian's `chromium` and `chromium-driver`; without them the browser tests fail with a clear
message, unless COAEGIS_SKIP_BROWSER is set to a reason (then they skip and the rest still runs).
"""

from __future__ import annotations

import json
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
from _browser import SKIP_BROWSER, network_urls, start_browser

from coaegis.common.distribution_log import read_log

# 8 slots x 256 steps a round, an outer iteration per round, warm start of one round, a prune every
# second outer iteration: 4 components at the start, 2 after step 4096, 1 after step 8192. The run
# goes on to 49152 so that monitors B and C, started once it is under way, have seconds to come up and
# be asked for tokens before it ends (at 12288 the whole run took 2 s and could end first). After the
# last prune it trains on the survivor's mean alone (final_phase = "fix"), which the page must show.
SHORT = ["--seed", "0", "--workers", "2", "--no-progress", "--set", "algorithm.n_env=8",
         "--set", "algorithm.n_design=4", "--set", "algorithm.n_inner=1", "--set", "algorithm.n_freeze=1",
         "--set", "algorithm.n_prune=2", "--set", "evaluation.n_eval=4", "--set", "evaluation.final_phase=fix",
         "--total-steps", "49152"]
TOTAL = int(SHORT[-1])
VOLATILE = {"run", "wall_time_s", "steps_per_s", "bus_wait_s"}
RUN_TIMEOUT_S = 150.0
# The scenario fixture (paid by the first test) waits for two runs of up to RUN_TIMEOUT_S each,
# a page 30 s and the final state 15 s; each of those waits names what it waited for.
pytestmark = [pytest.mark.integration, pytest.mark.timeout(480)]

PAGE_PROBE = """
const m = window.coaegisMonitor;
if (!m || !m.snapshot) return null;
const chart = m.pairCharts[0];
const sets = chart ? chart.data.datasets : [];
const txt = (id) => document.getElementById(id).textContent;
return {frames: m.frames, step: parseInt(txt('step').replace(/,/g, ''), 10), nLive: parseInt(txt('n-live'), 10),
        nComponents: parseInt(txt('n-components'), 10), state: txt('state'), phase: txt('phase'),
        liveEllipses: sets.filter((d) => d.kind === 'sigma1' && d.live).length,
        prunedEllipses: sets.filter((d) => d.kind === 'sigma1' && !d.live).length,
        designs: (sets.find((d) => d.kind === 'designs') || {data: []}).data.length,
        pruneLog: document.querySelectorAll('#prune-log li:not(.muted)').length,
        pruneRows: [...document.querySelectorAll('#prune-log > li:last-child tr.prune-row')].map(
          (tr) => [...tr.children].map((td) => td.textContent)),
        workers: document.querySelectorAll('#workers li').length,
        finalStars: sets.filter((d) => d.kind === 'final').map((d) => [d.data[0].x, d.data[0].y]),
        finalText: txt('final-design')};
"""


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run_command(run_dir: Path) -> list[str]:
    return [sys.executable, "-m", "coaegis.services.cli", "run", "smd", "--run-dir", str(run_dir), *SHORT]


def strip(summary: dict) -> dict:
    return {k: v for k, v in summary.items() if k not in VOLATILE}


def get_json(url: str, timeout: float = 0.5) -> dict | None:
    try:
        with urllib.request.urlopen(url, timeout=timeout) as r:
            return json.loads(r.read())
    except (OSError, ValueError):
        return None


@dataclass
class Monitor:
    name: str
    argv: list[str]
    log: Path
    port: int
    proc: subprocess.Popen | None = None
    started: float = 0.0
    http_up: float | None = None  # first answer of its HTTP server
    has_state: float | None = None  # first snapshot with step > 0
    first_step: int | None = None

    def start(self) -> None:
        self.started = time.monotonic()
        with open(self.log, "wb") as log:
            self.proc = subprocess.Popen(self.argv, stdout=subprocess.DEVNULL, stderr=log)

    def probe(self) -> None:
        if self.proc is None or self.has_state is not None:
            return
        snap = get_json(f"http://127.0.0.1:{self.port}/api/snapshot", timeout=0.3)
        now = time.monotonic()
        if snap is None:
            return
        if self.http_up is None:
            self.http_up = now
        if snap.get("status", {}).get("step", 0) > 0:
            self.has_state, self.first_step = now, snap["status"]["step"]

    def stop(self) -> int | None:
        if self.proc is None:
            return None
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGCONT)
            self.proc.terminate()
            try:
                return self.proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        return self.proc.returncode


def monitor_argv(port: int, *args: str) -> list[str]:
    return [sys.executable, "-m", "coaegis.services.monitor", "--port", str(port), "--log-level", "INFO", *args]


@dataclass
class Scenario:
    reference: dict
    summary: dict | None = None
    run_code: int | None = None
    run_err: str = ""
    observations: list[dict] = field(default_factory=list)
    browser_error: str | None = None
    run_dir: Path | None = None
    urls: list[str] = field(default_factory=list)
    resource_urls: list[str] = field(default_factory=list)
    base: str = ""
    screenshots: list[Path] = field(default_factory=list)
    monitors: dict[str, Monitor] = field(default_factory=dict)
    tokens: list[str] = field(default_factory=list)
    stalled_alive_at_end: bool = False
    monitor_codes: dict[str, int | None] = field(default_factory=dict)
    logs: dict[str, str] = field(default_factory=dict)


@pytest.fixture(scope="module")
def scenario(tmp_path_factory) -> Scenario:
    base_dir = tmp_path_factory.mktemp("monitor")
    # The same run without any monitor: the numbers every monitored run must reproduce.
    ref_dir = base_dir / "reference"
    ref = subprocess.run(run_command(ref_dir), capture_output=True, text=True, timeout=RUN_TIMEOUT_S)
    assert ref.returncode == 0, ref.stderr[-3000:]
    sc = Scenario(reference=json.loads((ref_dir / "summary.json").read_text()))

    run_dir = sc.run_dir = base_dir / "monitored"
    ports = {name: free_port() for name in "ABC"}
    sc.base = f"http://127.0.0.1:{ports['A']}/"
    a = Monitor("A", monitor_argv(ports["A"], "--run-dir", str(run_dir)), base_dir / "monitor-A.log", ports["A"])
    sc.monitors["A"] = a
    a.start()  # before the run: it waits for hub.txt
    driver = profile = None
    run = None
    try:
        if not SKIP_BROWSER:
            try:
                driver, profile = start_browser()
            except Exception as exc:  # noqa: BLE001 - reported by the browser tests, the rest still runs
                sc.browser_error = str(exc)
        deadline = time.monotonic() + 30
        while get_json(f"{sc.base}api/health") is None:
            assert a.proc.poll() is None, f"monitor A exited: {a.log.read_text()[-2000:]}"
            assert time.monotonic() < deadline, "monitor A never served its page"
            time.sleep(0.1)
        if driver is not None:
            driver.get(sc.base)
        with open(base_dir / "run.log", "wb") as run_log:
            run = subprocess.Popen(run_command(run_dir), stdout=run_log, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + RUN_TIMEOUT_S
        next_look = 0.0
        while run.poll() is None:
            assert time.monotonic() < deadline, "the monitored run did not finish in time"
            now = time.monotonic()
            hub = (run_dir / "hub.txt").read_text().strip() if (run_dir / "hub.txt").exists() else None
            a_snap = get_json(f"{sc.base}api/snapshot")
            under_way = a_snap is not None and a_snap["status"]["step"] > 0
            if under_way and hub and "B" not in sc.monitors:
                # mid-run: B finds the run through liveliness, C through the run directory
                # (B brings the monitor's credentials itself: the run's hub admits nothing else)
                b_args = ["--connect", hub, "--zenoh-mode", "client", "--zenoh-config",
                          str(run_dir / "credentials" / "monitor.json5")]
                sc.monitors["B"] = Monitor("B", monitor_argv(ports["B"], *b_args), base_dir / "monitor-B.log",
                                           ports["B"])
                sc.monitors["C"] = Monitor("C", monitor_argv(ports["C"], "--run-dir", str(run_dir)),
                                           base_dir / "monitor-C.log", ports["C"])
                sc.monitors["B"].start()
                sc.monitors["C"].start()
            mid = [sc.monitors[n] for n in "BC" if n in sc.monitors]
            for m in mid:
                if m.has_state is None and m.proc.poll() is None:
                    m.probe()
            if mid and not sc.tokens and all(m.has_state for m in mid):
                # three monitors on the bus now: none of them may have declared a token
                sc.tokens = live_tokens(hub, run_dir, a_snap["run"])
                sc.monitors["B"].proc.send_signal(signal.SIGSTOP)  # stalled for the rest of the run
                sc.monitors["C"].proc.send_signal(signal.SIGKILL)
            if driver is not None and now >= next_look:
                next_look = now + 0.3
                obs = driver.execute_script(PAGE_PROBE)
                if obs:
                    obs["t"] = now
                    sc.observations.append(obs)
                    if obs["prunedEllipses"] and len(sc.screenshots) == 0:
                        sc.screenshots.append(base_dir / "monitor-mid-run.png")
                        driver.save_screenshot(str(sc.screenshots[-1]))
            time.sleep(0.05)
        sc.run_code = run.returncode
        sc.run_err = (base_dir / "run.log").read_text(errors="replace")[-3000:]
        if (run_dir / "summary.json").exists():
            sc.summary = json.loads((run_dir / "summary.json").read_text())
        b = sc.monitors.get("B")
        sc.stalled_alive_at_end = b is not None and b.proc.poll() is None
        if driver is not None:
            deadline = time.monotonic() + 15
            while time.monotonic() < deadline:  # the page settles on the final state
                obs = driver.execute_script(PAGE_PROBE)
                if obs:
                    obs["t"] = time.monotonic()
                    sc.observations.append(obs)
                    if obs["state"] in ("finished", "ended") and obs["step"] == TOTAL:
                        break
                time.sleep(0.3)
            sc.screenshots.append(base_dir / "monitor.png")
            driver.save_screenshot(str(sc.screenshots[-1]))
            print(f"\nmonitor screenshots: {', '.join(map(str, sc.screenshots))}")
            (base_dir / "observations.json").write_text(json.dumps(sc.observations, indent=1))
            sc.urls = network_urls(driver)
            sc.resource_urls = driver.execute_script(
                "return performance.getEntriesByType('resource').map((e) => e.name)")
    finally:
        if run is not None and run.poll() is None:
            run.terminate()
            run.wait(timeout=30)
        if driver is not None:
            driver.quit()
        if profile:
            shutil.rmtree(profile, ignore_errors=True)
        for name, m in sc.monitors.items():
            sc.monitor_codes[name] = m.stop()
            sc.logs[name] = m.log.read_text(errors="replace")[-2000:] if m.log.exists() else ""
    return sc


def live_tokens(hub: str, run_dir: Path, run: str) -> list[str]:
    """The run's liveliness tokens, asked as the monitor role (the run's hub admits nothing else)."""
    import zenoh

    from coaegis.services.bus import zenoh_config

    session = zenoh.open(zenoh_config(connect=[hub], mode="client",
                                      base_file=str(run_dir / "credentials" / "monitor.json5")))
    try:
        time.sleep(0.3)
        return sorted(str(r.ok.key_expr) for r in session.liveliness().get(f"coaegis/{run}/live/**", timeout=2.0)
                      if r.ok)
    finally:
        session.close()


def need_browser(sc: Scenario) -> None:
    if SKIP_BROWSER:
        pytest.skip(f"COAEGIS_SKIP_BROWSER={SKIP_BROWSER}")
    if sc.browser_error:
        pytest.fail(f"no headless browser: {sc.browser_error}")


# --- the tests -------------------------------------------------------------------------------

def test_killed_and_stalled_monitors_do_not_change_the_result(scenario):
    sc = scenario
    assert sc.run_code == 0, sc.run_err
    assert set(sc.monitors) == {"A", "B", "C"}, "the mid-run monitors were never started"
    assert sc.monitors["B"].has_state and sc.monitors["C"].has_state, sc.logs
    assert sc.tokens, "the monitors were never stopped and killed"
    assert sc.stalled_alive_at_end, "monitor B should still exist (stopped) when the run ended"
    assert sc.monitors["C"].proc.returncode == -signal.SIGKILL
    assert strip(sc.summary) == strip(sc.reference)
    assert sc.monitor_codes["A"] == 0, sc.logs["A"]


def test_a_monitor_started_mid_run_shows_the_state(scenario):
    """How soon (the 1 s target) is benchmarks/monitor_latency.py's to measure; here: it does,
    while the run is still going."""
    for name in ("B", "C"):
        m = scenario.monitors[name]
        assert m.http_up is not None and m.has_state is not None, scenario.logs[name]
        assert 0 < m.first_step < scenario.summary["total_steps"]  # a state of the run under way
        print(f"monitor {name}: serving {m.http_up - m.started:.2f} s after start, step {m.first_step} shown "
              f"{m.has_state - m.http_up:.2f} s later")


def test_monitors_declare_no_liveliness_token(scenario):
    tokens = scenario.tokens
    run = scenario.summary["run"]
    assert tokens, "could not read the run's liveliness tokens"
    learners = [t for t in tokens if t.startswith(f"coaegis/{run}/live/learner/")]
    assert len(learners) <= 1, tokens  # one learner, its token carrying its incarnation
    assert set(tokens) - set(learners) <= {f"coaegis/{run}/live/{t}" for t in ("optimiser", "worker/worker-000",
                                                                                "worker/worker-001")}, tokens


def test_dashboard_shows_components_prunes_and_the_step_counter(scenario):
    sc = scenario
    need_browser(sc)
    obs = sc.observations
    assert obs, "the page never rendered a snapshot"
    first_four = next((i for i, o in enumerate(obs) if o["nLive"] == 4 and o["liveEllipses"] == 4), None)
    assert first_four is not None, [(o["step"], o["nLive"]) for o in obs]
    later = obs[first_four:]
    fewer = next((o for o in later if o["nLive"] < 4 and o["liveEllipses"] == o["nLive"] and o["prunedEllipses"]),
                 None)
    assert fewer is not None, [(o["step"], o["nLive"]) for o in obs]
    assert fewer["nComponents"] == 4 and fewer["pruneLog"] >= 1
    # The first prune's record (the log's last entry): one row per component, best first, with
    # mean ± s.e. of its n_eval = 4 returns, the paired difference to the best, and the decision.
    rows = fewer["pruneRows"]
    assert len(rows) == 4, rows
    assert [r[4] for r in rows] == ["best", "survived", "pruned", "pruned"], rows
    assert all(r[3] == "4" and " ± " in r[1] for r in rows) and rows[0][2] == "–" and " ± " in rows[1][2], rows
    steps = [o["step"] for o in obs]
    assert steps == sorted(steps) and len(set(steps)) >= 3, steps  # it advanced live, not only at the end
    final = obs[-1]
    assert final["step"] == TOTAL and final["state"] == "finished" and final["nLive"] == 1, final
    assert final["designs"] > 0 and max(o["workers"] for o in obs) == 2
    assert max(o["frames"] for o in obs) >= 3
    # the final phase: a star at the survivor's mean and a line naming it, from the last prune on
    log = read_log(sc.run_dir / "distribution.jsonl")
    last, prune_step = log.states[-1], log.prunes[-1]["step"]
    assert last["final_design"] == {"design": last["final_design"]["design"], "source": "mean",
                                    "since_step": prune_step}, last.get("final_design")
    (survivor,) = [c for c in last["components"] if c["live"]]
    mean = np.clip(survivor["mean"], last["space"]["lower"], last["space"]["upper"])
    assert last["final_design"]["design"] == pytest.approx(mean.tolist())
    assert final["finalStars"] == [pytest.approx(last["final_design"]["design"])], final
    assert "trains on the survivor's mean (k " in final["finalText"], final
    assert final["finalText"].endswith(f"alone since step {prune_step:,}."), final
    assert not any(o["finalStars"] or o["finalText"] for o in obs if o["nLive"] > 1)
    assert "final phase: the survivor's mean" in {o["phase"] for o in obs}, sorted({o["phase"] for o in obs})
    for path in sc.screenshots:
        assert path.stat().st_size > 10_000


def test_page_makes_no_request_beyond_loopback(scenario):
    sc = scenario
    need_browser(sc)
    network = [u for u in sc.urls if u.split(":", 1)[0] in ("http", "https", "ws", "wss", "ftp")]
    assert any(u.endswith("/static/vendor/chart.umd.min.js") for u in network), network
    assert any(u.endswith("/api/events") for u in network), network
    assert all(u.startswith(sc.base) for u in network), network
    assert sc.resource_urls and all(u.startswith(sc.base) for u in sc.resource_urls), sc.resource_urls
