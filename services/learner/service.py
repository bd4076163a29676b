"""Learner service: the Zenoh shell around `LearnerCore`; it paces the whole run.

Per round v: put weights v -> query the optimiser for the allocation in force at v (the
optimiser may update, evaluate and prune first) -> put the round plan -> gather one fragment
per assigned worker -> PPO update -> v+1. Weights and round are re-sent every RESEND_S while
a round waits, so a message lost to a subscription still being set up costs seconds, not the run.
At the end it asks the optimiser for the final report, writes summary.json and tells every
service to stop.
"""

from __future__ import annotations

import json
import logging
import sys
import time
from pathlib import Path

import torch

from coaegis.common import messages
from coaegis.common.atomic_io import atomic_write_text
from coaegis.common.checkpoint import CheckpointError
from coaegis.common.config import RunConfig
from coaegis.common.timeline import LEARNER_PHASES, PhaseClock
from coaegis.services.bus import Bus, Event
from coaegis.services.learner.core import FragmentRejected, LearnerCore
from coaegis.services.learner.records import RunRecorder, TimelineRecorder
from coaegis.services.runtime import (
    EXIT_FATAL, RIVAL_WAIT_S, FatalError, ServiceError, StopFlag, Wait, load_config, open_bus, pump_until, service_arguments,
    setup_logging,
)

log = logging.getLogger("coaegis.learner")
STOP_GRACE_S = 2.0  # the longest the learner waits for its peers to leave after the stop
RESEND_S = 2.0
"""How often the learner puts its weights (and, while a round waits, the round) again. It bounds
what one lost message costs: a joiner, which declares its token only once it has weights, waits
at most this long for them, and so does a worker that missed a round or the round's weights, while
the round and every other worker wait on it. One value serves both waits, because in both a peer
idles until the repeat, and a repeat costs next to nothing: the bytes are encoded already, a
worker drops weights of a version it holds, a round's repeat names only the workers and slots
still missing, and a worker ignores a repeat that reached it before its answer went out. (A
repeat put while an answer is still in flight is answered again, and the copy is rejected and
counted as a duplicate; that window is one fragment's transit, so it is rare.)"""


class ResendTimer:
    """Says when a waiting message is due to be put again: `period_s` after the last reset(), or
    at once when made with `due_now`. Monotonic clock, so a change of the wall clock does not
    hold a repeat back or bring one forward."""

    def __init__(self, period_s: float, due_now: bool = False, clock=time.monotonic):
        self.period_s, self.clock = period_s, clock
        self.next_at = clock() if due_now else clock() + period_s

    def due(self) -> bool:
        return self.clock() >= self.next_at

    def reset(self) -> None:
        """The message went out: the next repeat is due one period from now."""
        self.next_at = self.clock() + self.period_s


class LearnerService:
    def __init__(self, config: RunConfig, bus: Bus, run_dir: Path, min_workers: int, startup_timeout: float,
                 resume: bool = False):
        self.config, self.bus, self.run_dir = config, bus, Path(run_dir)
        self.case = config.case_spec()
        self.core = LearnerCore(config, self.case)
        self.checkpoint_path = self.run_dir / "checkpoints" / "learner.pt"
        self.resumed = resume
        if resume and self.checkpoint_path.exists():
            try:
                self.core.load_checkpoint(self.checkpoint_path)
            except CheckpointError as exc:  # a restart would read the same file: do not train on it
                raise FatalError(f"cannot resume: {exc}") from None
            log.info("resumed at version %d, step %d", self.core.version, self.core.step)
        elif resume:
            log.info("--resume: no checkpoint yet, starting from the beginning")
        self.start_step = self.core.step
        self.weights_payload = b""  # the current version's weights, encoded once and put again while waiting
        self.min_workers, self.startup_timeout = min_workers, startup_timeout
        self.workers: set[str] = set()
        self.optimiser_alive = False
        self.ingest_s = 0.0  # this round's time decoding and checking fragments
        self.stop = StopFlag()
        keys = bus.keys
        bus.subscribe(keys.fragments, "fragment")
        bus.subscribe(keys.crashes, "crash")
        # evaluation results are the optimiser's progress while the learner waits on it (a prune or
        # the final evaluation can outlast round_timeout_s); the learner only counts them
        bus.subscribe(keys.eval_results, "eval_result")
        self.eval_results_seen: set[tuple[int, str, int]] = set()  # (request, worker, first item)
        self.crashes: dict[str, list[str]] = {}  # a crash's signature -> the workers it took down
        bus.subscribe_liveliness(keys.live_workers, "worker")
        bus.subscribe_liveliness(keys.live_optimiser, "optimiser")
        self.rivals: dict[str, float] = {}  # another learner incarnation's token -> when it was first seen
        bus.subscribe_liveliness(keys.live_learners, "learner")
        bus.declare_token(keys.live_learner(self.core.incarnation))

    # --- events ----------------------------------------------------------------------------
    def next_event(self, timeout: float) -> Event | None:
        """The bus's next event, after checking that no other learner has stayed live."""
        self.check_rivals()
        return self.bus.next_event(timeout)

    def handle(self, event: Event) -> None:
        if event.type == "live" and event.kind == "learner":
            other = self.bus.keys.incarnation_from_key(event.key)
            if other is not None and other != self.core.incarnation:
                if event.alive:
                    self.rivals.setdefault(other, time.monotonic())
                    log.warning("another learner (incarnation %s) is live on this run", other)
                else:
                    self.rivals.pop(other, None)
            return
        if event.type == "live":
            if event.kind == "worker":
                worker = self.bus.keys.worker_from_key(event.key)
                if event.alive:
                    if worker not in self.workers and self.core.version > 0:
                        log.info("rollout worker %s joined (%d live)", worker, len(self.workers) + 1)
                    self.workers.add(worker)
                else:
                    self.workers.discard(worker)
                    log.warning("rollout worker %s lost (%d live)", worker, len(self.workers))
                self.revise_round()
            elif event.kind == "optimiser":
                if self.optimiser_alive and not event.alive:
                    log.warning("the design optimiser was lost; waiting for it to come back")
                self.optimiser_alive = event.alive
            return
        if event.kind == "crash":
            self.see_crash(event)
            return
        if event.kind == "eval_result":
            result = self.bus.decode(event)
            if result is not None and len(result["items"]):  # a block sent again adds nothing to the set
                self.eval_results_seen.add((result["request"], result["worker"], int(result["items"][0])))
            return
        if event.kind == "fragment":
            t0 = time.perf_counter()
            frag = self.bus.decode(event)
            try:
                if frag is not None:
                    self.core.add_fragment(frag)
            except FragmentRejected as exc:
                self.bus.count_reject("fragment", exc.reason, str(exc))
            finally:
                self.ingest_s += time.perf_counter() - t0

    def see_crash(self, event: Event) -> None:
        """A worker's crash report. Its slots go to the others as for any lost worker; the same error
        at the same point a second time (the replacement, or another worker, hit it too) is a
        deterministic bug, and restarting workers would only repeat it: stop the run with it."""
        report = self.bus.decode(event)
        if report is None:
            return
        if self.bus.keys.worker_from_key(event.key) != report["worker"]:
            self.bus.count_reject("crash", "wrong_worker", f"{report['worker']!r} reported on {event.key}")
            return
        seen = self.crashes.setdefault(report["signature"], [])
        seen.append(report["worker"])
        log.error("rollout worker %s crashed: %s", report["worker"], report["signature"])
        if len(seen) >= 2:
            raise FatalError(f"the same error took down rollout workers {', '.join(seen)} at the same point, a "
                             f"deterministic bug that restarts would repeat; stopping the run. The traceback of "
                             f"{report['worker']}:\n{report['traceback']}")

    def check_rivals(self) -> None:
        """Two learners on one run would split its workers: fail, once a rival's token has stayed
        longer than a killed predecessor's can linger (RIVAL_WAIT_S)."""
        now = time.monotonic()
        for other, since in self.rivals.items():
            if now - since > RIVAL_WAIT_S:
                raise ServiceError(f"another learner (incarnation {other}) has been live on run {self.bus.keys.run} "
                                   f"for {now - since:.0f} s beside this one ({self.core.incarnation}); a run has one "
                                   "learner")

    def revise_round(self) -> None:
        """Give the unfinished slots of lost workers to the live ones (a revised round message)."""
        if self.core.plan is None or not self.workers:
            return
        revised = self.core.reassign(sorted(self.workers))
        if revised is not None:
            log.warning("round %d revision %d: slots reassigned to %s", revised["version"], revised["revision"],
                        {w: len(s) for w, s in revised["assignment"].items()})
            self.bus.put(self.bus.keys.round, "round", revised)

    # --- the run ---------------------------------------------------------------------------
    def run(self) -> dict:
        """The run from where this incarnation starts (the beginning, or the checkpoint __init__
        resumed from) to its end; returns what it wrote to summary.json."""
        self.wait_for_peers()
        self.open_records()
        try:
            while not self.core.finished:
                self.play_round()
            return self.finish()
        finally:
            self.recorder.close()
            self.timeline.close()

    def wait_for_peers(self) -> None:
        """Returns once the design optimiser and min_workers rollout workers are live, or raises
        ServiceError after startup_timeout. Workers join (declare their tokens) once they have
        weights whose case is theirs, so the weights of the version we start at go out
        meanwhile, every RESEND_S."""
        self.weights_payload = messages.encode("weights", self.core.weights_message())
        timer = ResendTimer(RESEND_S, due_now=True)

        def on_idle() -> None:
            self.check_rivals()
            self.resend_if_due(timer)

        pump_until(self.bus, self.handle, lambda: self.optimiser_alive and len(self.workers) >= self.min_workers,
                   self.startup_timeout, f"the design optimiser and {self.min_workers} rollout worker(s)", self.stop,
                   on_idle=on_idle, idle_every=0.5)
        cfg = self.config
        log.info("starting at step %d: %d worker(s) live, %d rounds of %d x %d steps", self.core.step,
                 len(self.workers), cfg.num_rounds, cfg.algorithm.n_step, cfg.algorithm.n_env)

    def open_records(self) -> None:
        """metrics.csv, timeline.csv and the TensorBoard events are open for appending (a resumed
        run drops the rows after its checkpoint, which it writes again), and the run's clocks
        start: the wall time and bus wait of summary.json, and the per-round phase clock."""
        resume_step = self.core.step if self.resumed else None
        self.recorder = RunRecorder(self.run_dir, resume_step=resume_step)
        self.timeline = TimelineRecorder(self.run_dir, resume_step=resume_step)
        self.clock = PhaseClock(LEARNER_PHASES)
        self.started = time.monotonic()
        self.bus_wait_s = 0.0  # summed over rounds: from the weights going out to the last fragment in
        self.last_checkpoint = self.core.version

    def play_round(self) -> None:
        """One round v: weights v out, the optimiser's allocation for v, a checkpoint if v starts
        an outer iteration, the round plan to the live workers (after waiting for one, if none
        is), every slot's fragment in, the PPO update to v+1, and its metrics and timeline rows."""
        t0 = time.monotonic()
        allocation = self.allocate()
        t_alloc = time.monotonic()
        with self.clock.timing("publish"):
            self.checkpoint_at_epoch_start(allocation)
        self.put_round(allocation)
        t_round, self.ingest_s = time.monotonic(), 0.0
        with self.clock.timing("collect_wait"):
            self.wait_for_round()
        self.clock.add("ingest", self.ingest_s)
        t1 = time.monotonic()
        self.bus_wait_s += t1 - t0
        with self.clock.timing("update"):
            stats = self.core.update()
        # This round's bus time, split: the optimiser's answer (its update, evaluation and
        # pruning included) and gathering every slot's fragment after the round went out.
        stats.update(update_s=time.monotonic() - t1, alloc_s=t_alloc - t0, collect_s=t1 - t_round,
                     ingest_s=self.ingest_s, bus_wait_s=self.bus_wait_s, workers=float(len(self.workers)))
        self.record_round(stats)

    def allocate(self) -> dict:
        """Puts the weights of the current version and returns the optimiser's allocation for it."""
        with self.clock.timing("publish"):
            self.weights_payload = messages.encode("weights", self.core.weights_message())
            self.bus.put_bytes(self.bus.keys.weights, self.weights_payload)
        with self.clock.timing("alloc_wait"):
            return self.request("allocation", self.bus.keys.rpc_allocation, "allocation")

    def checkpoint_at_epoch_start(self, allocation: dict) -> None:
        """Checkpoints, at most every checkpoint_every versions, and only where the optimiser has
        one too: at the start of an outer iteration."""
        at_epoch_start = allocation["valid_from_version"] == self.core.version
        if at_epoch_start and self.core.version - self.last_checkpoint >= self.config.transport.checkpoint_every:
            self.core.checkpoint(self.checkpoint_path)
            self.last_checkpoint = self.core.version

    def put_round(self, allocation: dict) -> None:
        """Waits for a live rollout worker if there is none, then plans the round over the live
        workers and puts it."""
        self.wait_for_worker()
        with self.clock.timing("publish"):
            self.bus.put(self.bus.keys.round, "round", self.core.plan_round(sorted(self.workers), allocation))

    def record_round(self, stats: dict) -> None:
        """The round's metrics row (and TensorBoard scalars, and a droppable metrics message for
        monitors) and its timeline rows are written."""
        keys = self.bus.keys
        with self.clock.timing("publish"):
            self.recorder.record(self.core.step, stats)
            self.bus.put(keys.metrics, "metrics", messages.metrics(
                step=self.core.step, version=self.core.version, values={k: float(v) for k, v in stats.items()}),
                droppable=True)
        self.timeline.record(self.core.step, self.core.version, self.clock.take(), self.core.round_timelines)

    def finish(self) -> dict:
        """After the last round: the final policy is checkpointed (for reports and evaluation; a
        resume from it comes straight here) and put, the optimiser's final report is in,
        summary.json is written, and every service has been told to stop and given up to
        STOP_GRACE_S to leave. Returns the summary."""
        keys = self.bus.keys
        self.core.checkpoint(self.checkpoint_path)
        self.weights_payload = messages.encode("weights", self.core.weights_message())
        self.bus.put_bytes(keys.weights, self.weights_payload)
        report = self.request("finish", keys.rpc_finish, "final_report")
        summary = self.summary(report, wall=time.monotonic() - self.started)
        atomic_write_text(self.run_dir / "summary.json", json.dumps(summary, indent=2) + "\n")
        self.bus.put(keys.control, "control", messages.control(command="stop", reason="run finished"))
        self.wait_for_peers_to_leave(STOP_GRACE_S)
        return summary

    def summary(self, report: dict, wall: float) -> dict:
        """summary.json: the run's totals and the optimiser's final report."""
        cfg = self.config
        return {
            "run": self.bus.keys.run, "case": cfg.case, "mode": cfg.mode, "seed": cfg.seed,
            "total_steps": self.core.step, "policy_updates": self.core.version,
            "wall_time_s": wall, "steps_per_s": (self.core.step - self.start_step) / wall,
            "bus_wait_s": self.bus_wait_s, "workers": len(self.workers), "resumed": self.resumed,
            "final_mean_return_100": float(sum(self.core.recent_returns) / max(len(self.core.recent_returns), 1)),
            "final_components": report["components"], "best_design": report["best_design"],
            "best_eval_return": report["best_eval_return"],
            # final_candidates: the designs drawn for the final choice, each with its evaluation return
            **({"final_candidates": report["candidates"]} if "candidates" in report else {}),
            # final_pruned: every pruned component's mean, flown in the final choice with its return
            **({"final_pruned_candidates": report["pruned_candidates"]} if "pruned_candidates" in report else {}),
            # final_phase = "choose": the design chosen after the last prune, and its candidates
            **({"final_phase_choice": report["choice"]} if "choice" in report else {}),
            # the design optimiser's evaluation episodes, as a share of the training steps
            "eval_steps": report["eval_steps"], "eval_share": report["eval_steps"] / max(self.core.step, 1),
            "rejected_messages": self.bus.rejection_counts(),
        }

    def wait_for_peers_to_leave(self, grace_s: float) -> None:
        """After the stop: until every worker's and the optimiser's liveliness token is gone
        (they have the stop and are leaving), at most grace_s, so that our own token does not
        vanish first and make a peer that has not seen the stop yet wait for a lost learner."""
        deadline = time.monotonic() + grace_s
        while (self.workers or self.optimiser_alive) and time.monotonic() < deadline:
            event = self.next_event(timeout=0.02)
            if event is None or event.type != "live" or event.alive:
                continue
            if event.kind == "worker":  # leaving as told: nothing to log or reassign
                self.workers.discard(self.bus.keys.worker_from_key(event.key))
            elif event.kind == "optimiser":
                self.optimiser_alive = False

    # --- waits -----------------------------------------------------------------------------
    def resend_if_due(self, timer: ResendTimer, with_round: bool = False) -> None:
        """Once `timer` is due: the current weights go out again (and, with_round, the round in
        progress as it stands, naming only what is still missing), and the timer restarts."""
        if not timer.due():
            return
        self.bus.put_bytes(self.bus.keys.weights, self.weights_payload)
        if with_round:
            self.bus.put(self.bus.keys.round, "round", self.core.round_message())
        timer.reset()

    def wait_for_worker(self) -> None:
        """Returns once a rollout worker is live (at once if one is), or raises ServiceError after
        peer_wait_s; meanwhile the weights go out every RESEND_S, since a worker joins once it
        has them."""
        wait = Wait("a rollout worker", self.config.transport.peer_wait_s, self.stop,
                    fail=lambda limit: f"no rollout worker joined within {limit:.0f} s",
                    note=lambda: "no live rollout worker; waiting for one to join")
        timer = ResendTimer(RESEND_S, due_now=True)
        while not self.workers:
            wait.check()
            self.resend_if_due(timer)
            event = self.next_event(timeout=0.1)
            if event is not None:
                self.handle(event)

    def wait_for_round(self) -> None:
        """Returns once every slot's fragment is in. The round just went out, so weights and round
        go out again every RESEND_S after it while it waits; with no live worker it waits (saying
        so every 10 s) up to peer_wait_s for one to join, else up to round_timeout_s without a new
        fragment, then raises ServiceError."""
        cfg = self.config
        wait = Wait(f"round {self.core.version}",
                    lambda: cfg.transport.round_timeout_s if self.workers else cfg.transport.peer_wait_s,
                    self.stop, fail=lambda limit: f"round {self.core.version}: no progress for {limit:.0f} s "
                                                  f"(waiting for {self.core.missing_workers()}, {len(self.workers)} live)",
                    note=lambda: None if self.workers else
                    f"no live rollout worker; waiting for one to join (round {self.core.version})")
        last_done = -1
        timer = ResendTimer(RESEND_S)
        while not self.core.round_complete:
            done = int(self.core.done.sum())
            if done != last_done:
                last_done = done
                wait.progressed()
            wait.check()
            self.resend_if_due(timer, with_round=True)
            event = self.next_event(timeout=0.05)
            if event is not None:
                self.handle(event)

    def request(self, kind: str, key: str, reply_kind: str) -> dict:
        """Ask the optimiser (allocation for this version, or the final report). Retries while it
        is alive but slow (up to round_timeout_s without progress: a new evaluation result counts,
        since a prune or the final evaluation may take longer) and while it is gone (up to
        peer_wait_s)."""
        fields = messages.allocation_request(version=self.core.version, step=self.core.step,
                                             incarnation=self.core.incarnation, **self.core.episodes_message())
        cfg = self.config
        wait = Wait(f"the design optimiser's {kind}", lambda: cfg.transport.round_timeout_s if self.optimiser_alive
                    else cfg.transport.peer_wait_s, self.stop,
                    fail=lambda limit: f"the design optimiser did not answer the {kind} request for version "
                                       f"{self.core.version} within {limit:.0f} s",
                    note=lambda: None if self.optimiser_alive else
                    f"waiting for the design optimiser (for the {kind} of version {self.core.version})")
        self.eval_results_seen.clear()
        seen = 0
        while True:
            reply = self.bus.request(key, f"{kind}_request", fields, reply_kind,
                                     timeout=cfg.transport.round_timeout_s if self.optimiser_alive else 2.0)
            if reply is not None:
                return reply
            while (event := self.next_event(0.0)) is not None:
                self.handle(event)
            if len(self.eval_results_seen) > seen:  # the optimiser is evaluating, and results come in
                seen = len(self.eval_results_seen)
                wait.progressed()
            wait.check()
            time.sleep(0.2)


def main(argv: list[str] | None = None) -> None:
    p = service_arguments("coaegis learner: paces the run, runs PPO, publishes weights")
    p.add_argument("--run-dir", required=True, help="where metrics, checkpoints and summary.json go")
    p.add_argument("--min-workers", type=int, default=1, help="wait for this many rollout workers before starting")
    p.add_argument("--startup-timeout", type=float, default=120.0)
    p.add_argument("--resume", action="store_true", help="continue from the run directory's last checkpoint")
    p.add_argument("--supervised", action="store_true",
                   help="a supervisor restarts this learner after a failure and stops the other processes itself: "
                        "on a failure, do not tell them to stop (they wait for the restarted learner)")
    args = p.parse_args(argv)
    setup_logging("learner", args.log_level)
    config = load_config(args)
    torch.set_num_threads(config.transport.learner_threads)  # the PPO update's threads (see RunConfig)
    with open_bus(args) as bus:
        try:
            LearnerService(config, bus, Path(args.run_dir), args.min_workers, args.startup_timeout, args.resume).run()
        except ServiceError as exc:
            log.error("%s", exc)
            code = EXIT_FATAL if isinstance(exc, FatalError) else 1
            if not (args.supervised and code != EXIT_FATAL):  # else a restart finds no optimiser left to follow it
                bus.put(bus.keys.control, "control", messages.control(command="stop", reason=f"learner failed: {exc}"))
        else:
            code = 0
    sys.exit(code)


if __name__ == "__main__":
    main()
