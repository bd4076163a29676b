"""Rollout worker service: the Zenoh shell around `WorkerCore`.

It announces itself with a liveliness token (the learner assigns slots from those tokens) once
the first weights it receives show that its case is the run's. It adopts each weights version,
steps its slots for each round it is part of, and publishes the episode summaries and then the
fragment. It runs its share of evaluation requests with the deterministic policy. A round or
evaluation request that names weights not yet received is kept and run as soon as they arrive.
"""

from __future__ import annotations

import logging
import os
import socket
import sys
import time
import traceback

import numpy as np

from coaegis.common import messages
from coaegis.common.config import ConfigError, RunConfig, build_config
from coaegis.services.bus import Bus, Event
from coaegis.services.keys import check_chunk
from coaegis.services.rollout_worker.core import CaseMismatch, WorkerCore
from coaegis.services.runtime import (
    EXIT_FATAL, RIVAL_WAIT_S, StopFlag, crash_signature, join_local_run, open_bus, service_arguments,
    setup_logging,
)

log = logging.getLogger("coaegis.worker")
LEARNER_GRACE_S = 3.0
CRASH_REPORT_S = 0.3
LEARNER_CASE_WAIT_S = 10.0  # the learner re-sends its weights every 2 s while it waits (its RESEND_S)
LEARNER_KINDS = ("weights", "round", "eval_request")  # messages that speak for a learner incarnation


class WorkerService:
    def __init__(self, config: RunConfig, bus: Bus, worker_id: str):
        self.bus, self.worker_id = bus, worker_id
        self.core = WorkerCore(worker_id, config, config.case_spec())
        self.pending_round: dict | None = None
        self.answered: tuple | None = None  # (incarnation, version, revision, monotonic s) of our last fresh answer
        self.eval_answered: tuple | None = None  # (request, monotonic s) of the evaluation we last answered
        self.pending_eval: dict | None = None
        self.learner_seen = False
        self.live_learners: set[str] = set()  # incarnations whose liveliness token is up
        self.held: dict[str, dict] = {}  # kind -> the latest message of a learner whose token is not up yet
        self.rivals_since: float | None = None
        self.rival_wait_s = RIVAL_WAIT_S
        self.learner_lost_at: float | None = None
        self.said_waiting = False
        self.peer_wait_s = config.transport.peer_wait_s
        self.exit_code: int | None = None
        self.stop = StopFlag()
        keys = bus.keys
        bus.subscribe(keys.weights, "weights")
        bus.subscribe(keys.round, "round")
        bus.subscribe(keys.eval_request, "eval_request")
        bus.subscribe(keys.control, "control")
        bus.subscribe_liveliness(keys.live_learners, "learner")
        # The liveliness token, by which the learner assigns slots, comes once the first weights
        # show that our case is the run's (join): a worker that is refused never takes slots.
        self.joined = False

    def handle(self, event: Event) -> None:
        if event.type == "live":
            self.see_learner_token(event)
            return
        msg = self.bus.decode(event)
        if msg is None:
            return
        if event.kind == "round" and self.is_echo(msg, event.received):
            return
        if event.kind == "eval_request" and self.eval_answered is not None \
                and self.eval_answered[0] == msg["request"] and event.received < self.eval_answered[1]:
            return  # as for rounds: the optimiser re-put it before it could have our results
        self.dispatch(event.kind, msg)

    def is_echo(self, msg: dict, received: float) -> bool:
        """A repeat of the round we last answered that arrived before our answer went out: the
        learner put it before it could have our fragments, so it is no sign they were lost (it
        re-puts a waiting round every 2 s, and one glider round takes longer). Answering it would
        only send them twice; if they were lost, the next repeat comes after and is answered."""
        last = self.answered
        return last is not None and last[:3] == (msg["incarnation"], msg["version"], msg["revision"]) \
            and received < last[3]

    def see_learner_token(self, event: Event) -> None:
        incarnation = self.bus.keys.incarnation_from_key(event.key)
        if incarnation is None:
            return
        (self.live_learners.add if event.alive else self.live_learners.discard)(incarnation)
        if self.live_learners:
            self.learner_seen, self.learner_lost_at, self.said_waiting = True, None, False
        elif self.learner_seen:
            # The learner's token can vanish just before its final stop message arrives.
            self.learner_lost_at = time.monotonic()
        if len(self.live_learners) > 1:
            if self.rivals_since is None:
                self.rivals_since = time.monotonic()
                log.warning("two learners are live (%s): following neither", ", ".join(sorted(self.live_learners)))
        else:
            self.rivals_since = None
            for kind in LEARNER_KINDS:  # what waited for this learner's token, oldest kind first
                if kind in self.held and self.live_learners:
                    self.dispatch(kind, self.held.pop(kind))

    def learner_verdict(self, msg: dict) -> str:
        """"ok" for a message of the one live learner, "hold" while no token or two are up (the
        message may have overtaken its learner's token), else why it is refused."""
        if len(self.live_learners) != 1:
            return "hold"
        if msg["incarnation"] not in self.live_learners:
            return "not_live_learner"  # a learner that is gone, or a forgery
        if msg["incarnation"] == self.core.incarnation and msg["version"] < self.core.policy_version:
            return "stale_version"  # behind the policy this worker already follows
        return "ok"

    def dispatch(self, kind: str, msg: dict) -> None:
        if kind in LEARNER_KINDS:
            verdict = self.learner_verdict(msg)
            if verdict == "hold":
                self.held[kind] = msg
                return
            if verdict != "ok":
                self.bus.count_reject(kind, verdict, f"incarnation {msg['incarnation']!r} version {msg['version']}, "
                                                     f"live learner(s) {sorted(self.live_learners)}")
                return
        if kind == "weights":
            try:
                self.core.handle_weights(msg)
            except CaseMismatch as exc:  # before we join: the run never sees us
                log.error("refused: %s", exc)
                self.exit_code = EXIT_FATAL
                return
            except ValueError as exc:
                self.bus.count_reject("weights", "bad_shape", str(exc))
                return
            if not self.joined:
                self.bus.declare_token(self.bus.keys.live_worker(self.worker_id))
                self.joined = True
        elif kind == "round":
            self.pending_round = msg
        elif kind == "eval_request":
            if len(msg["assignment"].get(self.worker_id, [])):
                self.pending_eval = msg
        elif kind == "control":
            log.info("stop requested: %s", msg["reason"])
            self.exit_code = 0
        self.try_work()

    def try_work(self) -> None:
        keys = self.bus.keys
        if self.pending_round is not None and self.worker_id not in self.pending_round["waiting_for"]:
            self.pending_round = None  # the learner has every slot of ours (or we have none this round)
        if self.pending_round is not None:
            msg = self.pending_round
            before = len(self.core.done.get(msg["version"], ()))
            outputs = self.core.handle_round(msg)
            if outputs is not None or msg["incarnation"] != self.core.incarnation \
                    or msg["version"] < self.core.policy_version:
                self.pending_round = None  # done, or superseded
            with self.core.clock.timing("send"):
                for fragment, episodes in outputs or []:
                    for ep in episodes:  # for monitors; the learner gets them inside the fragment
                        self.bus.put(keys.episode(self.worker_id), "episode", ep, droppable=True)
                    self.bus.put(keys.fragment(self.worker_id), "fragment", fragment)
            if len(self.core.done.get(msg["version"], ())) > before:  # stepped slots, not only re-sent
                self.answered = (msg["incarnation"], msg["version"], msg["revision"], time.monotonic())
        if self.pending_eval is not None and self.pending_eval["version"] <= self.core.policy_version:
            request, self.pending_eval = self.pending_eval, None
            sent = False
            for result in self.core.handle_eval(request):  # each block as soon as it is flown
                with self.core.clock.timing("send"):
                    self.bus.put(keys.eval_result(self.worker_id), "eval_result", result)
                sent = True
            if sent:
                self.eval_answered = (request["request"], time.monotonic())

    def run(self) -> int:
        while self.exit_code is None:
            if self.stop.set:
                return 0
            if self.rivals_since is not None and time.monotonic() - self.rivals_since > self.rival_wait_s:
                log.error("two learners have been live on this run for %.0f s (incarnations %s): a run has one "
                          "learner; stopping", self.rival_wait_s, ", ".join(sorted(self.live_learners)))
                return 1
            if self.learner_lost_at is not None:
                gone = time.monotonic() - self.learner_lost_at
                if gone > self.peer_wait_s:
                    log.error("the learner has been gone for %.0f s; stopping", gone)
                    return 1
                if gone > LEARNER_GRACE_S and not self.said_waiting:
                    self.said_waiting = True
                    log.warning("the learner was lost; waiting up to %.0f s for it to come back", self.peer_wait_s)
            event = self.bus.next_event(timeout=0.5)
            if event is not None:
                self.handle(event)
        return self.exit_code


def learners_case(args, wait_s: float) -> dict | None:
    """The case identity in the run's weights (CaseSpec.identity), read without a config of our
    own, to say what a worker that cannot build the run's case is missing; None if no weights
    arrive within wait_s."""
    try:
        bus = open_bus(args)
    except SystemExit:
        return None
    with bus:
        bus.subscribe(bus.keys.weights, "weights")
        deadline = time.monotonic() + wait_s
        while time.monotonic() < deadline:
            event = bus.next_event(timeout=0.2)
            msg = bus.decode(event) if event is not None else None
            if msg is not None:
                return msg["case"]
        return None


def default_worker_id() -> str:
    host = "".join(c if c.isalnum() or c in "_.-" else "-" for c in socket.gethostname())[:40] or "host"
    return f"{host}-{os.getpid()}"


def main(argv: list[str] | None = None) -> None:
    p = service_arguments("coaegis rollout worker: steps design-conditioned env slots", joins_local_runs=True)
    p.add_argument("--worker-id", default=None, help="unique id (default: HOSTNAME-PID)")
    args = p.parse_args(argv)
    join_local_run(p, args)
    setup_logging("worker", args.log_level)
    try:
        config = build_config(args.case, file=args.config)
    except ConfigError as exc:  # e.g. the run's case or env is not installed here
        print(f"error: {exc}", file=sys.stderr)
        learner = learners_case(args, LEARNER_CASE_WAIT_S)
        if learner is not None:
            print(f"refused: the run's learner runs case {learner['case']!r} from {learner['origin']}; install "
                  "it on this machine", file=sys.stderr)
        sys.exit(EXIT_FATAL)
    worker_id = args.worker_id or default_worker_id()
    try:
        check_chunk(worker_id, "worker id")
    except ValueError as exc:
        sys.exit(f"error: {exc}")
    np.seterr(all="ignore")  # unstable designs overflow before the divergence check ends them
    with open_bus(args) as bus:
        try:
            code = WorkerService(config, bus, worker_id).run()
        except Exception as exc:
            # Tell the learner what took us down (it stops the run when the same error recurs on a
            # replacement: a deterministic bug), then crash as any service does, traceback in the log.
            report = messages.crash(worker=worker_id, signature=crash_signature(exc),
                                    traceback="".join(traceback.format_exception(exc)))
            bus.put(bus.keys.crash(worker_id), "crash", report)
            time.sleep(CRASH_REPORT_S)  # let the report leave before the session closes
            raise
        finally:
            log.info("rejected messages: %s", bus.rejection_counts() or "none")
    sys.exit(code)


if __name__ == "__main__":
    main()
