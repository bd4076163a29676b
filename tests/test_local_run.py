"""End to end: `coaegis run smd` as separate processes talking over Zenoh on loopback."""

import csv
import json
import os
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import pytest

from coaegis.common.distribution_log import read_log
from runs import SHORT, VOLATILE, coaegis, run_short  # noqa: F401  (short_run comes from conftest)

pytestmark = pytest.mark.integration


def tensorboard_tags(tb_dir: Path) -> set[str]:
    """Read scalar tags from TFRecord event files (length, crc, Event proto, crc)."""
    from tensorboardX.proto import event_pb2

    tags = set()
    for path in tb_dir.glob("events.out.tfevents.*"):
        data = path.read_bytes()
        pos = 0
        while pos < len(data):
            (length,) = struct.unpack("<Q", data[pos:pos + 8])
            event = event_pb2.Event.FromString(data[pos + 12:pos + 12 + length])
            tags.update(v.tag for v in event.summary.value)
            pos += 12 + length + 4
    return tags


def test_run_directory_holds_everything(short_run):
    run_dir, summary = short_run
    for key in ("case", "mode", "seed", "total_steps", "wall_time_s", "steps_per_s", "final_components",
                "best_design", "best_eval_return"):
        assert key in summary
    assert summary["case"] == "smd" and summary["mode"] == "gmm" and summary["total_steps"] == 16384
    assert set(summary["best_design"]) == {"k", "c"}
    for comp in summary["final_components"]:
        assert set(comp["mean"]) == {"k", "c"} and len(comp["cov"]) == 2 and "eval_return" in comp
    assert (run_dir / "config.toml").read_text().count("n_env = 8") == 1
    rows = list(csv.DictReader(open(run_dir / "metrics.csv")))
    assert len(rows) == 8 and int(rows[-1]["step"]) == 16384
    for column in ("policy_loss", "value_loss", "approx_kl", "clip_fraction", "explained_variance", "steps_per_s",
                   "mean_return_100"):
        assert column in rows[0]
    assert {"learner/policy_loss", "learner/approx_kl", "learner/steps_per_s"} <= tensorboard_tags(run_dir / "tb")
    # timeline.csv: per round the learner's phases and each worker's (common.timeline)
    timeline = list(csv.DictReader(open(run_dir / "timeline.csv")))
    learner = [r for r in timeline if r["role"] == "learner"]
    assert [int(r["step"]) for r in learner] == [int(r["step"]) for r in rows]
    for r, m in zip(learner, rows):
        assert abs(float(r["update"]) - float(m["update_s"])) < 0.05
        assert float(r["collect_wait"]) >= float(r["ingest"]) >= 0
    workers = [r for r in timeline if r["role"] == "worker"]
    assert len({r["process"] for r in workers}) == 2 and len(workers) == 2 * len(rows)
    for r in workers:
        seconds = {k: float(r[k]) for k in ("mujoco", "aero", "env", "reset", "policy", "rollout", "design", "eval",
                                            "send", "wait")}
        assert min(seconds.values()) >= 0
        assert seconds["env"] > 0 and seconds["policy"] > 0  # every round steps the smd and its policy
        assert seconds["mujoco"] == seconds["aero"] == 0  # the smd has neither
    assert sum(float(r["eval"]) for r in workers) > 0  # the prunes' evaluations
    assert (run_dir / "checkpoints" / "learner.pt").stat().st_size > 0
    assert (run_dir / "checkpoints" / "optimiser.pt").stat().st_size > 0
    assert not list((run_dir / "checkpoints").glob("*.tmp"))


def test_schedule_passes_freeze_updates_and_prunes(short_run):
    run_dir, summary = short_run
    log = read_log(run_dir / "distribution.jsonl")
    states = log.states
    live_counts = [sum(c["live"] for c in s["components"]) for s in states]
    assert live_counts[0] == 4 and live_counts[-1] < 4, live_counts
    assert states[0]["phase"] == "freeze" and "codesign" in {s["phase"] for s in states}
    assert "evaluating" in {s["phase"] for s in states} and states[-1]["phase"] == "finished"
    assert states[-1]["n_updates"] >= 3
    events = log.prunes
    assert states[-1]["n_prunes"] == len(events) >= 1 and all(len(e["pruned"]) >= 1 for e in events)
    assert len(summary["final_components"]) == live_counts[-1]
    # The mixture moved: some surviving mean differs from where LHS put it.
    first = {c["id"]: c["mean"] for c in states[0]["components"]}
    last = {c["id"]: c["mean"] for c in states[-1]["components"] if c["live"]}
    assert any(first[k] != v for k, v in last.items())


def test_same_seed_same_summary_for_any_worker_count(short_run, tmp_path):
    """2 workers (4 + 4 slots) and 3 workers (3 + 3 + 2, a count that does not divide n_env)
    give bit-identical results; another seed does not."""
    _, reference = short_run
    three_workers = run_short(tmp_path / "w3", workers=3)
    strip = lambda s: {k: v for k, v in s.items() if k not in VOLATILE | {"workers"}}  # noqa: E731
    assert strip(three_workers) == strip(reference)
    other_seed = run_short(tmp_path / "s1", workers=2, seed=1)
    assert strip(other_seed) != strip(reference)


def test_a_final_choice_of_12548_episodes_flown_block_by_block_completes(tmp_path):
    """A final evaluation of 12,548 episodes (49 designs x 256, and the n_eval draws), which the
    workers answer in blocks of 128, under a 2 s round_timeout_s: every block reaches the
    optimiser, which waits block by block (tests/test_waits.py), and every candidate is scored.
    (The smd simulator flies a worker's whole share within the 2 s too, so this does not show
    the timeout; the glider's evaluations do, docs/studies/glider.md.)"""
    run_dir = tmp_path / "long-eval"
    summary = run_short(run_dir, extra=("--set", "transport.round_timeout_s=2", "--set", "evaluation.final_candidates=48",
                                        "--set", "evaluation.final_episodes=256"))
    assert len(summary["final_candidates"]) == 48 * len(summary["final_components"])
    assert summary["best_eval_return"] == max([c["eval_return"] for c in summary["final_candidates"]]
                                              + [c["mean_eval_return"] for c in summary["final_components"]])


def test_bad_config_names_the_field_and_starts_nothing(tmp_path):
    result = coaegis("run", "smd", "--run-dir", str(tmp_path / "bad"), "--set", "n_envs=3")
    assert result.returncode == 2 and "n_envs: unknown field" in result.stderr
    assert "did you mean algorithm.n_env?" in result.stderr
    result = coaegis("run", "smd", "--run-dir", str(tmp_path / "bad"), "--set", "algorithm.n_env=three")
    assert result.returncode == 2 and "algorithm.n_env: expected int" in result.stderr
    result = coaegis("run", "smd", "--run-dir", str(tmp_path / "bad"), "--total-steps", "1000")
    assert result.returncode == 2 and "algorithm.total_steps: must be a multiple of algorithm.n_env=16" in result.stderr
    result = coaegis("run", "ppf", "--run-dir", str(tmp_path / "bad"), "--set", "case_params.terminal_penatly=true")
    assert result.returncode == 2 and "case_params.terminal_penatly: unknown field (allowed: " in result.stderr
    assert "terminal_penalty, " in result.stderr  # the allowed fields are PPFParams'
    result = coaegis("run", "smd", "--run-dir", str(tmp_path / "bad"), "--mode", "fixed", "--design", "k=3,c=0")
    assert result.returncode == 2 and "'k': value 3 outside [-1, 1]" in result.stderr
    # co-design needs an episode to fit in an allocation epoch (ppf episodes are 512 steps)
    result = coaegis("run", "ppf", "--run-dir", str(tmp_path / "bad"), "--set", "algorithm.n_inner=1")
    assert result.returncode == 2 and "n_step: an allocation epoch of n_inner x n_step = 1 x 256" in result.stderr
    assert not (tmp_path / "bad").exists()
    # the optimiser started on its own (a cluster) refuses the same config before joining the bus
    (tmp_path / "ppf.toml").write_text('case = "ppf"\nn_inner = 1\n')
    result = subprocess.run([sys.executable, "-m", "coaegis.services.design_optimiser", "--run", "r", "--config",
                             str(tmp_path / "ppf.toml"), "--run-dir", str(tmp_path / "bad")],
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 1 and "n_step: an allocation epoch" in result.stderr
    assert not (tmp_path / "bad").exists()


def children_of(pid: int) -> list[int]:
    path = Path(f"/proc/{pid}/task/{pid}/children")
    return [int(p) for p in path.read_text().split()] if path.exists() else []


def alive(pid: int) -> bool:
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except FileNotFoundError:
        return False
    return "State:\tZ" not in status


def metric_rows(run_dir: Path) -> int:
    path = run_dir / "metrics.csv"
    return max(len(path.read_text().splitlines()) - 1, 0) if path.exists() else 0


def start_long_run(run_dir: Path, *extra, rows: int = 1):
    proc = subprocess.Popen([sys.executable, "-m", "coaegis.services.cli", "run", "smd", "--workers", "2", "--run-dir",
                             str(run_dir), "--no-progress", *extra], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True)
    deadline = time.monotonic() + 90
    while metric_rows(run_dir) < rows:
        assert proc.poll() is None, proc.communicate()[1][-2000:]
        assert time.monotonic() < deadline, "the run never started"
        time.sleep(0.05)
    kids = children_of(proc.pid)
    assert len(kids) == 4  # optimiser, learner, two workers
    return proc, kids


def test_sigint_stops_every_child(tmp_path):
    proc, kids = start_long_run(tmp_path / "interrupted")
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=30)
    assert proc.returncode == 130, err[-2000:]
    deadline = time.monotonic() + 10
    while any(alive(k) for k in kids) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not [k for k in kids if alive(k)]


def test_a_killed_worker_costs_slots_not_the_run(tmp_path):
    """SIGKILL a worker mid-run: the learner reassigns its slots (the batch completes), the
    launcher starts a replacement, and the run ends on exactly the configured step count."""
    run_dir = tmp_path / "killed"
    proc, kids = start_long_run(run_dir, "--total-steps", "81920", rows=2)
    worker = next(k for k in kids if "worker-001" in Path(f"/proc/{k}/cmdline").read_text())
    os.kill(worker, signal.SIGKILL)
    _, err = proc.communicate(timeout=180)
    assert proc.returncode == 0, err[-3000:]
    assert "rollout-worker-1 exited with code -9; its slots go to the other workers; restarting it" in err
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["total_steps"] == 81920
    rows = list(csv.DictReader(open(run_dir / "metrics.csv")))
    steps = [int(r["step"]) for r in rows]
    assert steps == list(range(4096, 81921, 4096))  # every batch complete, none counted twice
    assert (run_dir / "logs" / "worker-001r1.log").exists()


def start_short_run(run_dir: Path, rows: int, *extra):
    proc = subprocess.Popen([sys.executable, "-m", "coaegis.services.cli", "run", "smd", "--workers", "2", "--seed", "0",
                             "--run-dir", str(run_dir), "--no-progress", *SHORT, *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 90
    while metric_rows(run_dir) < rows:
        assert proc.poll() is None, proc.communicate()[1][-2000:]
        assert time.monotonic() < deadline
        time.sleep(0.02)
    return proc


def child_running(proc, module: str) -> int:
    return next(k for k in children_of(proc.pid) if module in Path(f"/proc/{k}/cmdline").read_text())


strip_volatile = lambda s: {k: v for k, v in s.items() if k not in VOLATILE | {"resumed"}}  # noqa: E731


@pytest.mark.parametrize("module", ["coaegis.services.learner", "coaegis.services.design_optimiser"])
def test_killed_learner_or_optimiser_restarts_from_checkpoints_with_the_same_result(short_run, tmp_path, module):
    """SIGKILL the learner (or the optimiser) mid-run: the launcher restarts it with --resume, it
    continues from its last checkpoint, and the summary equals the uninterrupted run's."""
    _, reference = short_run
    run_dir = tmp_path / "restarted"
    proc = start_short_run(run_dir, 5)
    os.kill(child_running(proc, module), signal.SIGKILL)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err[-3000:]
    assert "exited with code -9" in err and "continuing from its last checkpoint" in err
    summary = json.loads((run_dir / "summary.json").read_text())
    assert strip_volatile(summary) == strip_volatile(reference)
    steps = [int(r["step"]) for r in csv.DictReader(open(run_dir / "metrics.csv"))]
    assert steps == list(range(2048, 16385, 2048))  # rows after a checkpoint are replaced, not repeated
    timeline = [int(r["step"]) for r in csv.DictReader(open(run_dir / "timeline.csv")) if r["role"] == "learner"]
    assert timeline == steps


def test_a_learner_that_fails_is_restarted_and_the_others_wait_for_it(short_run, tmp_path):
    """Freeze the optimiser (SIGSTOP) until the learner gives up on its allocation
    (round_timeout_s = 2 s), a ServiceError and exit 1, then let it go on. The learner must not
    tell the others to stop: the launcher restarts it, the optimiser follows it back to its
    checkpoint, and the run ends with the uninterrupted run's summary."""
    _, reference = short_run
    run_dir = tmp_path / "failed"
    proc = start_short_run(run_dir, 5, "--set", "transport.round_timeout_s=2")
    learner, optimiser = (child_running(proc, m) for m in ("coaegis.services.learner",
                                                            "coaegis.services.design_optimiser"))
    os.kill(optimiser, signal.SIGSTOP)
    try:
        deadline = time.monotonic() + 30
        while alive(learner) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not alive(learner)
    finally:
        os.kill(optimiser, signal.SIGCONT)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err[-3000:]
    assert "learner exited with code 1" in err and "design-optimiser exited" not in err
    assert "did not answer the allocation request" in (run_dir / "logs" / "learner.log").read_text()
    summary = json.loads((run_dir / "summary.json").read_text())
    assert strip_volatile(summary) == strip_volatile(reference)


def kill_launcher_then_resume(run_dir: Path, *extra, before_resume=None) -> dict:
    """Start the short run, SIGKILL its launcher after five updates (its children die with it,
    PDEATHSIG), then (after before_resume(run_dir), if given) finish it with `coaegis run
    --resume`; the resumed summary."""
    proc = start_short_run(run_dir, 5, *extra)
    kids = children_of(proc.pid)
    proc.kill()
    proc.communicate(timeout=30)
    deadline = time.monotonic() + 15
    while any(alive(k) for k in kids) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not [k for k in kids if alive(k)]
    assert not (run_dir / "summary.json").exists()
    if before_resume is not None:
        before_resume(run_dir)
    result = coaegis("run", "--resume", str(run_dir), "--workers", "2", "--no-progress")
    assert result.returncode == 0, result.stderr[-3000:]
    resumed = json.loads((run_dir / "summary.json").read_text())
    assert resumed["resumed"] is True
    return resumed


def test_killed_launcher_then_run_resume_gives_the_uninterrupted_result(short_run, tmp_path):
    """SIGKILL the launcher: `coaegis run --resume` finishes the run with the uninterrupted run's numbers."""
    _, reference = short_run
    assert strip_volatile(kill_launcher_then_resume(tmp_path / "resumed")) == strip_volatile(reference)


def as_prune_history_in_every_state(run_dir: Path) -> None:
    """Rewrite distribution.jsonl in the form that carries the whole prune history in every state
    and has no prune records."""
    path, events, lines = run_dir / "distribution.jsonl", [], []
    for line in path.read_text().splitlines():
        record = json.loads(line)
        if record.get("kind") == "prune":
            events.append({k: v for k, v in record.items() if k not in ("kind", "index")})
            continue
        record.pop("n_prunes")
        lines.append(json.dumps(dict(record, prune_events=list(events))))
    assert events  # killed after five updates, the short run has pruned once
    path.write_text("\n".join(lines) + "\n")


def test_a_run_resumed_over_the_prune_history_in_every_state_reads_as_one_run(short_run, tmp_path):
    """A run directory whose distribution.jsonl repeats the prune history in every state, resumed:
    the run ends as the uninterrupted one, the prunes after the resume are written as records,
    and the file reads back as the uninterrupted run's states and prunes."""
    ref_dir, reference = short_run
    run_dir = tmp_path / "resumed"
    resumed = kill_launcher_then_resume(run_dir, before_resume=as_prune_history_in_every_state)
    assert strip_volatile(resumed) == strip_volatile(reference)
    text = (run_dir / "distribution.jsonl").read_text()
    assert '"prune_events"' in text and '"kind": "prune"' in text  # both forms in one file
    got, want = read_log(run_dir / "distribution.jsonl"), read_log(ref_dir / "distribution.jsonl")
    canon = lambda x: json.dumps(x, sort_keys=True)  # noqa: E731
    assert canon(got.prunes) == canon(want.prunes) and len(want.prunes) == 2
    assert canon(got.states) == canon(want.states)


def test_a_resumed_uniform_run_gives_the_uninterrupted_result(tmp_path):
    """Mode uniform draws a new Latin hypercube every epoch. Killed after five updates and
    resumed, the run draws the designs it would have drawn, and ends as the uninterrupted run."""
    reference = run_short(tmp_path / "reference", extra=("--mode", "uniform"))
    resumed = kill_launcher_then_resume(tmp_path / "resumed", "--mode", "uniform")
    assert strip_volatile(resumed) == strip_volatile(reference)


def test_ppf_case_runs_over_zenoh(tmp_path):
    result = coaegis("run", "ppf", "--workers", "2", "--run-dir", str(tmp_path / "ppf"), "--no-progress",
                     "--set", "algorithm.n_env=4", "--set", "algorithm.n_design=2", "--set", "algorithm.n_inner=1",
                     "--set", "algorithm.n_freeze=1", "--set", "algorithm.n_prune=1", "--set", "evaluation.n_eval=2",
                     "--set", "episode_steps=256", "--total-steps", "4096")
    assert result.returncode == 0, result.stderr[-3000:]
    summary = json.loads((tmp_path / "ppf" / "summary.json").read_text())
    assert summary["case"] == "ppf" and summary["total_steps"] == 4096
    assert set(summary["best_design"]) == {"x_cg_w", "k_alpha", "k_beta"}


def test_resume_refuses_what_it_cannot_continue(short_run, tmp_path):
    run_dir, _ = short_run
    result = coaegis("run", "--resume", str(run_dir))
    assert result.returncode == 2 and "already finished" in result.stderr
    result = coaegis("run", "--resume", str(tmp_path / "nothing"))
    assert result.returncode == 2 and "not a run directory" in result.stderr


def test_a_worker_joining_mid_run_gets_slots_at_the_next_round(tmp_path):
    run_dir = tmp_path / "joined"
    proc = subprocess.Popen([sys.executable, "-m", "coaegis.services.cli", "run", "smd", "--workers", "1", "--run-dir",
                             str(run_dir), "--no-progress", "--set", "algorithm.n_env=8", "--total-steps", "40960"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 90
    while metric_rows(run_dir) < 2:
        assert proc.poll() is None and time.monotonic() < deadline
        time.sleep(0.05)
    # `coaegis worker --run-dir`: the run's id, config, hub and the worker's credentials from the directory
    extra = subprocess.Popen([sys.executable, "-m", "coaegis.services.cli", "worker", "--run-dir", str(run_dir),
                              "--worker-id", "late-joiner"],
                             stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    _, err = proc.communicate(timeout=180)
    assert proc.returncode == 0, err[-3000:]
    assert extra.wait(timeout=30) == 0  # it stopped with the run
    rows = list(csv.DictReader(open(run_dir / "metrics.csv")))
    assigned = [float(r["assigned_workers"]) for r in rows]
    assert assigned[0] == 1.0 and assigned[-1] == 2.0, assigned  # the joiner took slots at a round boundary
    assert int(rows[-1]["step"]) == 40960


def test_unreachable_router_is_a_clear_error_after_a_bounded_wait():
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]  # nothing listens here once the socket closes
    started = time.monotonic()
    result = subprocess.run([sys.executable, "-m", "coaegis.services.rollout_worker", "--run", "x", "--zenoh-mode", "client",
                             "--connect", f"tcp/127.0.0.1:{port}", "--connect-timeout", "2"],
                            capture_output=True, text=True, timeout=60)
    assert result.returncode == 1
    assert f"cannot reach Zenoh at tcp/127.0.0.1:{port} after 2 s" in result.stderr
    assert time.monotonic() - started < 30
