"""Hostile input against a live run: everything is rejected and counted, nothing changes the result."""

import json
import subprocess
import sys
import time
from pathlib import Path

import pytest
from runs import SHORT, VOLATILE

pytestmark = pytest.mark.integration


def test_fuzzed_run_rejects_everything_and_matches_the_undisturbed_run(short_run, tmp_path):
    _, reference = short_run
    run_dir = tmp_path / "fuzzed"
    # An open hub (--insecure): the fuzzer is a stranger that gets in, so this tests the protocol's
    # defences behind the access control (tests/test_embedded_access.py tests the access control).
    proc = subprocess.Popen([sys.executable, "-m", "coaegis.services.cli", "run", "smd", "--workers", "2", "--seed", "0",
                             "--run-dir", str(run_dir), "--no-progress", "--insecure", *SHORT],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 60
    while not (run_dir / "hub.txt").exists() or not (run_dir / "run.json").exists():
        assert time.monotonic() < deadline and proc.poll() is None
        time.sleep(0.05)
    hub = (run_dir / "hub.txt").read_text().strip()
    run_id = json.loads((run_dir / "run.json").read_text())["run"]
    fuzzer = subprocess.run([sys.executable, str(Path(__file__).parent / "fuzz_harness.py"), "--run", run_id,
                             "--connect", hub, "--stop-file", str(run_dir / "summary.json"), "--seconds", "120",
                             "--rate", "80"], capture_output=True, text=True, timeout=180)
    _, err = proc.communicate(timeout=180)
    assert proc.returncode == 0, err[-3000:]
    assert fuzzer.returncode == 0, fuzzer.stderr[-3000:]
    sent = dict(line.rsplit(" ", 1) for line in fuzzer.stdout.splitlines())
    assert int(sent["total"]) > 100
    for variant in ("fragment/non_finite", "fragment/stale_version", "fragment/design_out_of_bounds",
                    "weights/random_bytes", "round/wrong_version", "fragment/huge", "weights/forged_tensors",
                    "weights/forged_incarnation", "round/forged_slots", "round/forged_incarnation"):
        assert any(k.startswith(variant) for k in sent), (variant, sorted(sent))

    summary = json.loads((run_dir / "summary.json").read_text())
    strip = lambda s: {k: v for k, v in s.items() if k not in VOLATILE | {"rejected_messages"}}  # noqa: E731
    assert strip(summary) == strip(reference)  # the same numbers as the undisturbed run
    learner = summary["rejected_messages"]
    for reason in ("not_msgpack", "wrong_schema", "wrong_version", "non_finite", "out_of_range", "too_large"):
        assert learner.get(f"fragment/{reason}", 0) >= 1, (reason, learner)
    assert sum(v for k, v in learner.items() if k.split("/")[1] in ("stale_version", "future_version",
                                                                     "duplicate", "wrong_slots")) >= 1, learner
    optimiser = json.loads((run_dir / "optimiser-rejections.json").read_text())
    assert sum(optimiser.values()) >= 1, optimiser
    worker_logs = "".join(p.read_text() for p in (run_dir / "logs").glob("worker-*.log"))
    assert "rejected weights message" in worker_logs and "rejected round message" in worker_logs
    # the well-formed forgeries: refused because their incarnation has no live token
    assert "rejected weights message (not_live_learner)" in worker_logs
    assert "rejected round message (not_live_learner)" in worker_logs
