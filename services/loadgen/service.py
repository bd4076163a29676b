"""`coaegis loadgen`: many synthetic rollout workers in one process, for scale tests.

    coaegis loadgen --run ID --config FILE --count 64 [--sessions each|one] --connect tcp/HOST:7447

Each synthetic worker (see core.py) holds a liveliness token like a real worker, declared as a
real worker declares it, once the first weights show the run's case is ours (another case: no
token, exit 3), and answers rounds and evaluation requests over the real keys and messages; with `--sessions each`
(default) every worker has its own Zenoh session, as separate machines would, so the router
and the learner see `count` links, each receiving its own copy of every weights and round
message. Weights are decoded once, to check the case; a synthetic worker runs no policy.

On exit (a stop message from the learner, SIGTERM or SIGINT) it writes --stats FILE (JSON):
what was received and sent, and the time spent making and putting fragments.
"""

from __future__ import annotations

import json
import logging
import queue
import sys
import time
from pathlib import Path

import numpy as np

from coaegis.common import messages
from coaegis.common.cases import identity_differences
from coaegis.common.atomic_io import atomic_write_text
from coaegis.common.config import RunConfig
from coaegis.services.bus import undeclare_all, zenoh_config
from coaegis.services.keys import Keys, check_chunk
from coaegis.services.loadgen.core import SyntheticWorker
from coaegis.services.runtime import EXIT_FATAL, StopFlag, join_local_run, load_config, service_arguments, setup_logging

log = logging.getLogger("coaegis.loadgen")
MAX_COUNT = 4096


class LoadGenerator:
    def __init__(self, config: RunConfig, run_id: str, count: int, sessions: str, prefix: str,
                 connect: list[str], listen: list[str], mode: str, config_file: str | None,
                 connect_timeout: float = 30.0, inbox_size: int = 65536):
        import zenoh

        self.keys = Keys(run_id)
        case = self.case = config.case_spec()
        ids = [check_chunk(f"{prefix}-{i:04d}", "worker id") for i in range(count)]
        self.workers = [SyntheticWorker(w, config, case, seed=config.seed * 100_003 + i) for i, w in enumerate(ids)]
        self.inbox: queue.Queue = queue.Queue(maxsize=inbox_size)
        self.stats = {"workers": count, "sessions": 0, "rounds_received": 0, "weights_received": 0,
                      "weights_bytes": 0, "fragments_sent": 0, "fragment_bytes": 0, "eval_results_sent": 0,
                      "make_s": 0.0, "put_s": 0.0, "inbox_dropped": 0, "rejected": 0,
                      "round_s": {}}  # policy version -> time making and putting that round's fragments
        n_sessions = count if sessions == "each" else 1
        # session index -> the workers it speaks for
        self.members = [self.workers[i::n_sessions] for i in range(n_sessions)]
        self.sessions, self._entities = [], []
        self.encoded: dict[int, tuple[dict, bytes]] = {}  # id(fragment) -> (it, its bytes), for repeated rounds
        self._decoded: dict[tuple[str, int], dict] = {}
        self.encoded_version = -1
        self.check_next = True  # check the encoding of the first fragment only
        deadline = time.monotonic() + connect_timeout
        for s in range(n_sessions):
            while True:
                try:
                    session = zenoh.open(zenoh_config(connect, listen, mode, base_file=config_file))
                    break
                except zenoh.ZError as exc:
                    if time.monotonic() >= deadline:
                        raise SystemExit(f"error: cannot reach Zenoh at {', '.join(connect) or '(no --connect)'}: "
                                         f"{str(exc).split(' at ')[0]}") from None
                    time.sleep(1.0)
            self.sessions.append(session)
            for key, kind in ((self.keys.weights, "weights"), (self.keys.round, "round"),
                              (self.keys.eval_request, "eval_request"), (self.keys.control, "control")):
                self._entities.append(session.declare_subscriber(key, self._callback(s, kind)))
        self.joined = [False] * n_sessions  # a session's tokens come with its first weights of our case
        self.stats["sessions"] = n_sessions
        self.stop = StopFlag()
        self.exit_code: int | None = None

    def _callback(self, session_index: int, kind: str):
        def on_sample(sample) -> None:
            try:
                self.inbox.put_nowait((session_index, kind, sample.payload.to_bytes()))
            except queue.Full:  # never block a Zenoh thread
                self.stats["inbox_dropped"] += 1
        return on_sample

    def _decode(self, kind: str, payload: bytes) -> dict | None:
        """Decode once per distinct payload: with one session per worker every copy arrives `count` times."""
        key = (kind, hash(payload))
        if key not in self._decoded:
            try:
                msg = messages.decode(kind, payload)
            except messages.MessageError as exc:
                self.stats["rejected"] += 1
                log.warning("rejected %s message: %s", kind, exc)
                return None
            if len(self._decoded) > 8:
                self._decoded.clear()
            self._decoded[key] = msg
        return self._decoded[key]

    def handle(self, session_index: int, kind: str, payload: bytes) -> None:
        session = self.sessions[session_index]
        if kind == "weights":
            self.stats["weights_received"] += 1
            self.stats["weights_bytes"] += len(payload)
            if not self.joined[session_index]:
                self.join(session_index, payload)
            return
        msg = self._decode(kind, payload)
        if msg is None:
            return
        if kind == "control":
            log.info("stop requested: %s", msg["reason"])
            self.exit_code = 0
        elif kind == "round":
            self.stats["rounds_received"] += 1
            for w in self.members[session_index]:
                if w.worker_id not in msg["waiting_for"]:  # its fragments are in: as a real worker, send none
                    continue
                t0 = time.perf_counter()
                fragments = w.handle_round(msg)
                blobs = []
                for frag in fragments:
                    if id(frag) not in self.encoded:
                        # The first fragment is checked as a real worker checks every one; the
                        # rest come from the same code, and the learner checks them all anyway.
                        # The entry keeps frag alive, so its id cannot be reused while cached.
                        self.encoded[id(frag)] = (frag, messages.encode("fragment", frag, check=self.check_next))
                        self.check_next = False
                    blobs.append(self.encoded[id(frag)][1])
                t1 = time.perf_counter()
                for blob in blobs:
                    session.put(self.keys.fragment(w.worker_id), blob)
                    self.stats["fragments_sent"] += 1
                    self.stats["fragment_bytes"] += len(blob)
                self.stats["make_s"] += t1 - t0
                self.stats["put_s"] += time.perf_counter() - t1
                by_round = self.stats["round_s"]
                by_round[str(msg["version"])] = by_round.get(str(msg["version"]), 0.0) + time.perf_counter() - t0
            if msg["version"] != self.encoded_version:  # once per round, not once per session's copy
                self.encoded_version = msg["version"]
                live = {id(f) for w in self.workers for f in w.answers}
                self.encoded = {k: v for k, v in self.encoded.items() if k in live}
        elif kind == "eval_request":
            for w in self.members[session_index]:
                result = w.handle_eval(msg)
                if result is not None:
                    session.put(self.keys.eval_result(w.worker_id), messages.encode("eval_result", result))
                    self.stats["eval_results_sent"] += 1

    def join(self, session_index: int, payload: bytes) -> None:
        """As a real worker joins: the weights' case must be ours, then the session's workers
        declare their tokens (the learner assigns slots from those); another case: exit, unseen."""
        msg = self._decode("weights", payload)
        if msg is None:
            return
        differences = identity_differences(msg["case"], self.case.identity())
        if differences:
            log.error("refused: these synthetic workers' case is not the run's: %s", "; ".join(differences))
            self.exit_code = EXIT_FATAL
            return
        session = self.sessions[session_index]
        for w in self.members[session_index]:
            self._entities.append(session.liveliness().declare_token(self.keys.live_worker(w.worker_id)))
        self.joined[session_index] = True

    def run(self) -> int:
        while self.exit_code is None and not self.stop.set:
            try:
                item = self.inbox.get(timeout=0.5)
            except queue.Empty:
                continue
            self.handle(*item)
        return self.exit_code or 0

    def close(self) -> None:
        undeclare_all(self._entities)
        for session in self.sessions:
            session.close()


def main(argv: list[str] | None = None) -> None:
    p = service_arguments("coaegis loadgen: many synthetic rollout workers (random transitions, no simulator) "
                          "for scale tests of a learner and optimiser", joins_local_runs=True)
    p.add_argument("--count", type=int, required=True, help=f"number of synthetic workers (1-{MAX_COUNT})")
    p.add_argument("--sessions", choices=("each", "one"), default="each",
                   help="one Zenoh session per worker (as separate machines; default) or one shared session")
    p.add_argument("--worker-prefix", default="synth", help="worker ids are PREFIX-0000, PREFIX-0001, ...")
    p.add_argument("--stats", metavar="FILE", help="write traffic and timing counters here (JSON) on exit")
    args = p.parse_args(argv)
    join_local_run(p, args)
    setup_logging("loadgen", args.log_level)
    if not 1 <= args.count <= MAX_COUNT:
        p.error(f"--count: must be between 1 and {MAX_COUNT} (got {args.count})")
    try:
        check_chunk(f"{args.worker_prefix}-0000", "--worker-prefix")
        Keys(args.run)
    except ValueError as exc:
        p.error(str(exc))
    config = load_config(args)
    np.seterr(all="ignore")
    gen = LoadGenerator(config, args.run, args.count, args.sessions, args.worker_prefix, args.connect,
                        args.listen, args.zenoh_mode, args.zenoh_config, args.connect_timeout)
    log.info("%d synthetic workers on %d session(s)", args.count, len(gen.sessions))
    try:
        code = gen.run()
    finally:
        gen.close()
        if args.stats:
            atomic_write_text(Path(args.stats), json.dumps(gen.stats, indent=2) + "\n")
        log.info("%s", gen.stats)
    sys.exit(code)


if __name__ == "__main__":
    main()
