"""Synthetic scale test: one learner and one design optimiser against many rollout workers.

For each worker count W it starts a Zenoh router (the secure profile, as every `coaegis run`
hub, unless --insecure), the design optimiser and the learner (client mode, as on a cluster)
and `coaegis loadgen --count W`: W synthetic workers, each on its own Zenoh session, answering
rounds over the real protocol with random transitions (no simulator, no policy), so the numbers
are the learner's, the optimiser's and the transport's alone.

    .venv/bin/python benchmarks/scale.py                         # weak scaling: 8 slots per worker
    .venv/bin/python benchmarks/scale.py --n-env 256             # strong scaling: 256 slots split W ways
    .venv/bin/python benchmarks/scale.py --workers 1,16,128 --rounds 8 --sessions one

Per W, from the learner's metrics.csv (first round left out: subscriptions still settling):
  collect       median time from putting the round to holding every slot's fragment
  ingest        transitions (and fragments, MB) per second of collection = learner ingest rate
  decode+check  the learner's own time decoding and checking this round's fragments; transitions
                over it = the learner's ingest capacity, what it could take from infinitely fast workers
  make+put      the load generator's time making and putting one round's fragments (median); it
                makes them one after another on one core where real workers work in parallel, so
                `collect` here is an upper bound of what a cluster would see
  alloc         the optimiser's answer to the allocation request, median and max (the max
                includes an evaluation on the workers and a prune)
  update        PPO update time (one epoch: the update is not what this measures)
  CPU           CPU seconds per wall second of the learner, optimiser, router and load generator
                after the first round (from /proc), to show which process saturates
Bounded: W <= 1024, and each run is killed after --timeout seconds.
"""

from __future__ import annotations

import argparse
import csv
import json
import os
import signal
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

from _common import load_average, machine_note, markdown_table  # noqa: E402
from coaegis.common.config import build_config, to_toml  # noqa: E402
from coaegis.services.router import embedded  # noqa: E402


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start(argv: list[str], log: Path) -> subprocess.Popen:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1"}
    return subprocess.Popen(argv, stdout=open(log, "ab"), stderr=subprocess.STDOUT, cwd=REPO, env=env,
                            start_new_session=True)


TICK = os.sysconf("SC_CLK_TCK")


def cpu_seconds(pid: int) -> float | None:
    """User + system CPU seconds of a live process (from /proc), None once it is gone."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / TICK  # utime, stime


def watch(procs: dict, metrics: Path, timeout: float) -> tuple[dict, float]:
    """Wait for the learner to exit; the CPU share of every process (CPU seconds per wall second)
    between the end of the first round and the learner's last sample, leaving start-up out."""
    deadline = time.monotonic() + timeout
    first = last = None
    while procs["learner"].poll() is None:
        if time.monotonic() > deadline:
            for proc in procs.values():
                os.killpg(proc.pid, signal.SIGKILL)
            raise RuntimeError(f"the run did not finish within {timeout:.0f} s")
        sample = (time.monotonic(), {k: cpu_seconds(p.pid) for k, p in procs.items()})
        if None not in sample[1].values():
            if first is None and metrics.exists() and len(metrics.read_text().splitlines()) >= 2:
                first = sample
            last = sample
        time.sleep(0.1)
    if first is None or last is None or last[0] <= first[0]:
        return {k: float("nan") for k in procs}, 0.0
    span = last[0] - first[0]
    return {k: (last[1][k] - first[1][k]) / span for k in procs}, span


def stop(proc: subprocess.Popen, timeout: float) -> None:
    try:
        proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGTERM)
        proc.wait(timeout=10)


def one_run(workers: int, args: argparse.Namespace, work: Path) -> dict:
    n_env = args.n_env or args.slots_per_worker * workers
    if n_env < workers:
        raise SystemExit(f"--n-env {n_env} is fewer slots than {workers} workers")
    config = build_config(args.case, overrides={
        "algorithm.n_env": n_env, "algorithm.n_step": args.n_step, "episode_steps": args.n_step,
        "algorithm.total_steps": n_env * args.n_step * args.rounds,
        "algorithm.n_inner": 1, "algorithm.n_freeze": 1, "algorithm.n_prune": max(2, args.rounds // 3),
        "algorithm.n_design": 4, "evaluation.n_eval": 4,
        "ppo.update_epochs": 1, "transport.round_timeout_s": args.timeout, "seed": 0})
    run_dir = work / f"w{workers}"
    run_dir.mkdir(parents=True)
    (run_dir / "config.toml").write_text(to_toml(config))
    py = [sys.executable, "-m"]
    if args.insecure:
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        router = ["--listen", endpoint]
        role = lambda name: []  # noqa: E731
    else:  # the secure profile, as every `coaegis run` hub: TLS, one user per role, access control
        endpoint = f"tls/127.0.0.1:{free_port()}"
        creds = embedded.create(run_dir)
        router = ["--config", str(embedded.profile_path()), "--certs", str(creds), "--listen", endpoint]
        role = lambda name: ["--zenoh-config", str(creds / f"{name}.json5")]  # noqa: E731
    common = ["--run", f"scale{workers}", "--config", str(run_dir / "config.toml"), "--connect", endpoint,
              "--zenoh-mode", "client"]
    procs = {"router": start(py + ["coaegis.services.cli", "router", *router], run_dir / "router.log")}
    procs["optimiser"] = start(py + ["coaegis.services.design_optimiser", *common, *role("optimiser"), "--run-dir",
                                     str(run_dir)], run_dir / "optimiser.log")
    procs["learner"] = start(py + ["coaegis.services.learner", *common, *role("learner"), "--run-dir", str(run_dir),
                                   "--min-workers", str(workers), "--startup-timeout", str(args.timeout)],
                             run_dir / "learner.log")
    procs["loadgen"] = start(py + ["coaegis.services.loadgen", *common, *role("worker"), "--count", str(workers),
                                   "--sessions", args.sessions, "--stats", str(run_dir / "loadgen.json")],
                             run_dir / "loadgen.log")
    try:
        cpu, _ = watch(procs, run_dir / "metrics.csv", args.timeout)
    finally:
        stop(procs["loadgen"], 20.0)
        stop(procs["optimiser"], 20.0)
        os.killpg(procs["router"].pid, signal.SIGTERM)
        stop(procs["router"], 10.0)
    if procs["learner"].returncode != 0 or not (run_dir / "summary.json").exists():
        tail = (run_dir / "learner.log").read_text(errors="replace")[-2000:]
        raise RuntimeError(f"W={workers}: the learner failed (exit {procs['learner'].returncode}):\n{tail}")
    summary = json.loads((run_dir / "summary.json").read_text())
    with open(run_dir / "metrics.csv", newline="") as f:
        rows = [{k: float(v) for k, v in r.items()} for r in csv.DictReader(f)][1:]
    stats = json.loads((run_dir / "loadgen.json").read_text()) if (run_dir / "loadgen.json").exists() else {}
    collect = [r["collect_s"] for r in rows]
    ingest = statistics.median(r["ingest_s"] for r in rows)
    alloc = [r["alloc_s"] for r in rows]
    transitions = n_env * args.n_step
    frag_bytes = stats.get("fragment_bytes", 0) / max(stats.get("fragments_sent", 1), 1)
    med = statistics.median(collect)
    return {
        "workers": workers, "n_env": n_env, "slots_per_worker": n_env / workers,
        "collect_s": med, "transitions_per_s": transitions / med, "fragments_per_s": workers / med,
        "mb_per_s": workers * frag_bytes / med / 1e6, "alloc_median_s": statistics.median(alloc),
        "alloc_max_s": max(alloc), "update_s": statistics.median(r["update_s"] for r in rows),
        "ingest_s": ingest, "learner_capacity_per_s": transitions / ingest if ingest > 0 else float("inf"),
        "loadgen_s": statistics.median([v for k, v in stats.get("round_s", {}).items() if int(k) > 0] or [0.0]),
        "steps_per_s": summary["steps_per_s"], "rejected": sum(summary["rejected_messages"].values()),
        "rejected_reasons": summary["rejected_messages"],
        "cpu_share": cpu, "loadgen": stats,
    }


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--workers", default="1,2,4,8,16,32,64,128", help="comma-separated worker counts")
    p.add_argument("--slots-per-worker", type=int, default=8, help="weak scaling: n_env = this x W (default 8)")
    p.add_argument("--n-env", type=int, default=0, help="strong scaling: this many slots, split over W workers")
    p.add_argument("--n-step", type=int, default=64, help="steps per slot per round (default 64)")
    p.add_argument("--rounds", type=int, default=10, help="PPO rounds per run (default 10)")
    p.add_argument("--sessions", choices=("each", "one"), default="each", help="Zenoh session per synthetic worker")
    p.add_argument("--case", default="smd")
    p.add_argument("--insecure", action="store_true",
                   help="an open plain-TCP router instead of the secure profile (to measure what security costs)")
    p.add_argument("--timeout", type=float, default=300.0, help="seconds before a run is killed")
    p.add_argument("--json", metavar="FILE", help="also write the rows as JSON")
    args = p.parse_args()
    counts = [int(x) for x in args.workers.split(",")]
    if any(not 1 <= w <= 1024 for w in counts):
        p.error("--workers: each count must be between 1 and 1024")
    load = load_average()
    results = []
    with tempfile.TemporaryDirectory(prefix="coaegis-scale-") as tmp:
        for w in counts:
            r = one_run(w, args, Path(tmp))
            results.append(r)
            print(f"W={w}: collect {r['collect_s'] * 1e3:.1f} ms, alloc {r['alloc_median_s'] * 1e3:.1f} ms", flush=True)
    scaling = (f"strong scaling, n_env = {args.n_env}" if args.n_env else
               f"weak scaling, {args.slots_per_worker} slots per worker")
    print(f"\n{args.case}, {scaling}, {args.n_step} steps per slot per round, {args.rounds} rounds, "
          f"sessions: {args.sessions}\n")
    header = ["workers", "slots", "collect (ms)", "ingest (k transitions/s)", "fragments/s", "MB/s",
              "learner decode+check (ms)", "learner capacity (k transitions/s)", "loadgen make+put (ms)",
              "alloc median (ms)", "alloc max (ms)", "PPO update (ms)", "CPU learner / optimiser / router / loadgen",
              "rejected"]
    rows = [[r["workers"], r["n_env"], f"{r['collect_s'] * 1e3:.1f}", f"{r['transitions_per_s'] / 1e3:.0f}",
             f"{r['fragments_per_s']:.0f}", f"{r['mb_per_s']:.1f}", f"{r['ingest_s'] * 1e3:.1f}",
             f"{r['learner_capacity_per_s'] / 1e3:.0f}", f"{r['loadgen_s'] * 1e3:.1f}",
             f"{r['alloc_median_s'] * 1e3:.1f}",
             f"{r['alloc_max_s'] * 1e3:.0f}", f"{r['update_s'] * 1e3:.0f}",
             " / ".join(f"{r['cpu_share'][k]:.2f}" for k in ("learner", "optimiser", "router", "loadgen")),
             r["rejected"]] for r in results]
    print(markdown_table(header, rows))
    for r in results:
        if r["rejected"]:  # e.g. fragments re-sent for a round the learner re-put after 5 s
            print(f"\nW={r['workers']}: rejected {r['rejected_reasons']}")
    print(f"\n{machine_note(load)}")
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=2) + "\n")


if __name__ == "__main__":
    main()
