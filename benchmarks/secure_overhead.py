"""What the embedded run's closed hub costs: the smd study with and without `--insecure`.

Runs the full spring-mass-damper study (`coaegis run smd`, the paper's preset, 300 000 steps)
--repeats times in each hub mode, alternating closed and open so that a drift in the machine's
load hits both alike, all with the same seed (so both train exactly the same policy and only
the transport differs), and prints a markdown table of the medians:

  end-to-end        process start to exit of `coaegis run`
  start-up+shutdown end-to-end minus the learner's study wall time: credentials, the hub, the
                    interpreters and imports, the TLS handshakes, waiting for the workers, stopping
  study wall        summary.json wall_time_s (first round to the final report)
  steps/s           summary.json steps_per_s
  bus wait          the learner's time from publishing weights to holding every fragment

Before that, the pieces on their own, in this process: making and checking a run's credentials,
opening the hub (router with the profile, or the open peer), opening one client session, and
pushing messages from a worker's session to a learner's through the hub (200 kB, about a
glider worker's fragment per round, and 1 kB), as throughput.

Targets of secure by default: the closed hub adds at most 1 s to start-up and nothing
measurable per message (the study wall times agree within their spread).

Usage:  python benchmarks/secure_overhead.py [--repeats 3] [--workers 2] [--total-steps N]
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import time
from pathlib import Path

from _common import load_average, machine_note, markdown_table, run_study


def _timed(f):
    t0 = time.perf_counter()
    result = f()
    return time.perf_counter() - t0, result


def pieces() -> list[list[str]]:
    """Rows: what the closed and the open hub cost, piece by piece (see the module docstring)."""
    import zenoh

    from coaegis.services.bus import zenoh_config
    from coaegis.services.launcher.local import free_port
    from coaegis.services.router import embedded

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        create_s, creds = _timed(lambda: embedded.create(Path(tmp)))
        check_s, _ = _timed(lambda: embedded.check(Path(tmp)))
        rows.append(["make / check the run's credentials", f"{create_s * 1e3:.0f} / {check_s * 1e3:.1f} ms", "–"])
        cells = {}
        for closed in (True, False):
            hub = f"{'tls' if closed else 'tcp'}/127.0.0.1:{free_port()}"
            hub_conf = embedded.router_config(Path(tmp), hub) if closed else zenoh_config(listen=[hub])
            hub_s, router = _timed(lambda: zenoh.open(hub_conf))

            def client(role):
                if closed:
                    return zenoh.open(zenoh_config([hub], mode="client", base_file=str(creds / f"{role}.json5")))
                return zenoh.open(zenoh_config([hub]))
            client_s, sender = _timed(lambda: client("worker"))
            receiver = client("learner")
            got = []
            key = "coaegis/bench/worker/w/fragment"
            sub = receiver.declare_subscriber(key, lambda sample: got.append(1))
            deadline = time.monotonic() + 10
            while not got and time.monotonic() < deadline:  # routes up before timing
                sender.put(key, b"probe")
                time.sleep(0.05)
            rates = []
            for size, n in ((200_000, 300), (1_000, 3000)):
                time.sleep(0.2)
                got.clear()
                payload = b"x" * size
                t0 = time.perf_counter()
                for _ in range(n):
                    sender.put(key, payload, congestion_control=zenoh.CongestionControl.BLOCK)
                while len(got) < n and time.perf_counter() - t0 < 60:
                    time.sleep(0.0005)
                rates.append((len(got) / (time.perf_counter() - t0), size))
            cells[closed] = [f"{hub_s * 1e3:.0f} ms", f"{client_s * 1e3:.0f} ms",
                             f"{rates[0][0]:,.0f} ({rates[0][0] * rates[0][1] / 1e6:,.0f} MB/s)",
                             f"{rates[1][0]:,.0f}"]
            sub.undeclare()
            for session in (sender, receiver, router):
                session.close()
    names = ["open the hub", "open a client session", "200 kB messages/s, worker → learner", "1 kB messages/s"]
    rows += [[name, cells[True][i], cells[False][i]] for i, name in enumerate(names)]
    return rows


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--repeats", type=int, default=3, help="full runs per hub mode (0: the pieces only)")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--total-steps", type=int, help="shorter than the preset's 300 000, e.g. for a quick look")
    args = p.parse_args()
    extra = ["--total-steps", str(args.total_steps)] if args.total_steps else []
    load_start = load_average()
    print("the pieces, in one process\n")
    print(markdown_table(["piece", "closed hub (router, TLS, access control)", "open hub (--insecure: a peer)"],
                         pieces()))
    print()
    rows = {"closed": [], "open (--insecure)": []}
    with tempfile.TemporaryDirectory() as tmp:
        for i in range(args.repeats):
            for mode, flags in (("closed", []), ("open (--insecure)", ["--insecure"])):
                run = run_study(Path(tmp) / f"{'closed' if not flags else 'open'}-{i}", args.workers, args.seed,
                                [*extra, *flags])
                s = run.summary
                rows[mode].append({"end": run.end_to_end_s, "startup": run.end_to_end_s - s["wall_time_s"],
                                   "wall": s["wall_time_s"], "sps": s["steps_per_s"], "bus": s["bus_wait_s"],
                                   "best": (s["best_design"], s["best_eval_return"])})
                print(f"{mode} #{i + 1}: end-to-end {run.end_to_end_s:.1f} s, study {s['wall_time_s']:.1f} s",
                      file=sys.stderr)
    if args.repeats < 1:
        print(machine_note(load_start))
        return
    same = len({repr(r["best"]) for rs in rows.values() for r in rs}) == 1
    med = lambda rs, k: statistics.median(r[k] for r in rs)  # noqa: E731
    spread = lambda rs, k: max(r[k] for r in rs) - min(r[k] for r in rs)  # noqa: E731
    table = [[mode, f"{med(rs, 'end'):.1f}", f"{med(rs, 'startup'):.2f} (range {spread(rs, 'startup'):.2f})",
              f"{med(rs, 'wall'):.1f} (range {spread(rs, 'wall'):.1f})", f"{med(rs, 'sps'):,.0f}",
              f"{med(rs, 'bus'):.1f}"] for mode, rs in rows.items()]
    closed, open_ = rows["closed"], rows["open (--insecure)"]
    table.append(["closed − open", f"{med(closed, 'end') - med(open_, 'end'):+.1f}",
                  f"{med(closed, 'startup') - med(open_, 'startup'):+.2f}",
                  f"{med(closed, 'wall') - med(open_, 'wall'):+.1f}",
                  f"{med(closed, 'sps') - med(open_, 'sps'):+,.0f}", f"{med(closed, 'bus') - med(open_, 'bus'):+.1f}"])
    print(f"smd, {args.total_steps or 300_000:,} steps, {args.workers} workers, seed {args.seed}, "
          f"{args.repeats} runs per hub mode (medians)\n")
    print(markdown_table(["hub", "end-to-end (s)", "start-up+shutdown (s)", "study wall (s)", "steps/s",
                          "bus wait (s)"], table))
    print(f"\nevery run found the same best design and return: {'yes' if same else 'NO'}")
    print(machine_note(load_start))


if __name__ == "__main__":
    main()
