"""Learner service: the Zenoh shell around `LearnerCore`; it paces the whole run.

Per round v: put weights v -> query the optimiser for the allocation in force at v (the
optimiser may update, evaluate and prune first) -> put the round plan -> gather one fragment
per assigned worker -> PPO update -> v+1. Weights and round are re-sent while a round
waits, so a message lost to a subscription still being set up costs seconds, not the run.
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

from common import messages
from common.atomic_io import atomic_write_text
from common.cases import get_case
from common.config import RunConfig
from services.bus import Bus, Event
from services.learner.core import FragmentRejected, LearnerCore
from services.learner.records import RunRecorder
from services.runtime import (
    ServiceError, StopFlag, load_config, open_bus, pump_until, service_arguments, setup_logging,
)

log = logging.getLogger("coaegis.learner")


class LearnerService:
    def __init__(self, config: RunConfig, bus: Bus, run_dir: Path, min_workers: int, startup_timeout: float):
        self.config, self.bus, self.run_dir = config, bus, Path(run_dir)
        self.case = get_case(config.case)
        self.core = LearnerCore(config, self.case)
        self.min_workers, self.startup_timeout = min_workers, startup_timeout
        self.workers: set[str] = set()
        self.optimiser_alive = False
        self.stop = StopFlag()
        keys = bus.keys
        bus.subscribe(keys.fragments, "fragment")
        bus.subscribe_liveliness(keys.live_workers, "worker")
        bus.subscribe_liveliness(keys.live_optimiser, "optimiser")
        bus.declare_token(keys.live_learner)

    # --- events ----------------------------------------------------------------------------
    def handle(self, event: Event) -> None:
        if event.type == "live":
            if event.kind == "worker":
                worker = self.bus.keys.worker_from_key(event.key)
                (self.workers.add if event.alive else self.workers.discard)(worker)
                if not event.alive and worker in self.core.missing_workers():
                    raise ServiceError(f"rollout worker {worker} was lost in the middle of round {self.core.version}")
            elif event.kind == "optimiser":
                if self.optimiser_alive and not event.alive:
                    raise ServiceError("the design optimiser was lost")
                self.optimiser_alive = event.alive
            return
        if event.kind == "fragment":
            frag = self.bus.decode(event)
            if frag is None:
                return
            try:
                self.core.add_fragment(frag)
            except FragmentRejected as exc:
                self.bus.count_reject("fragment", exc.reason, str(exc))

    # --- the run ---------------------------------------------------------------------------
    def run(self) -> dict:
        keys, cfg = self.bus.keys, self.config
        pump_until(self.bus, self.handle, lambda: self.optimiser_alive and len(self.workers) >= self.min_workers,
                   self.startup_timeout, f"the design optimiser and {self.min_workers} rollout worker(s)", self.stop)
        log.info("starting: %d worker(s) live, %d rounds of %d x %d steps", len(self.workers), cfg.num_rounds,
                 cfg.n_step, cfg.n_env)
        recorder = RunRecorder(self.run_dir)
        started = time.monotonic()
        wait_s = 0.0
        try:
            while not self.core.finished:
                t0 = time.monotonic()
                weights = messages.encode("weights", self.core.weights_message())
                self.bus.put_bytes(keys.weights, weights)
                allocation = self.request("allocation", keys.rpc_allocation, "allocation")
                round_msg = messages.encode("round", self.core.plan_round(sorted(self.workers), allocation))
                self.bus.put_bytes(keys.round, round_msg)

                def resend() -> None:
                    self.bus.put_bytes(keys.weights, weights)
                    self.bus.put_bytes(keys.round, round_msg)

                pump_until(self.bus, self.handle, lambda: self.core.round_complete, cfg.round_timeout_s,
                           f"round {self.core.version} fragments from {self.core.missing_workers()}", self.stop,
                           on_idle=resend, idle_every=5.0)
                t1 = time.monotonic()
                wait_s += t1 - t0
                stats = self.core.update()
                stats["update_s"] = time.monotonic() - t1
                stats["bus_wait_s"] = wait_s
                stats["workers"] = float(len(self.workers))
                recorder.record(self.core.step, stats)
                self.bus.put(keys.metrics, "metrics", {"step": self.core.step, "version": self.core.version,
                                                       "values": {k: float(v) for k, v in stats.items()}},
                             droppable=True)
                if self.core.version % cfg.checkpoint_every == 0:
                    self.core.checkpoint(self.run_dir / "checkpoints" / "learner.pt")
            self.bus.put_bytes(keys.weights, messages.encode("weights", self.core.weights_message()))
            report = self.request("finish", keys.rpc_finish, "final_report")
            wall = time.monotonic() - started
            self.core.checkpoint(self.run_dir / "checkpoints" / "learner.pt")
            summary = {
                "run": keys.run, "case": cfg.case, "mode": cfg.mode, "seed": cfg.seed,
                "total_steps": self.core.step, "policy_updates": self.core.version,
                "wall_time_s": wall, "steps_per_s": self.core.step / wall,
                "bus_wait_s": wait_s, "workers": len(self.workers),
                "final_mean_return_100": float(sum(self.core.recent_returns) / max(len(self.core.recent_returns), 1)),
                "final_components": report["components"], "best_design": report["best_design"],
                "best_eval_return": report["best_eval_return"],
                "rejected_messages": self.bus.rejection_counts(),
            }
            atomic_write_text(self.run_dir / "summary.json", json.dumps(summary, indent=2) + "\n")
            self.bus.put(keys.control, "control", {"command": "stop", "reason": "run finished"})
            time.sleep(0.5)  # let the stop reach everyone before our liveliness token goes
            return summary
        finally:
            recorder.close()

    def request(self, kind: str, key: str, reply_kind: str) -> dict:
        """Ask the optimiser (allocation for this version, or the final report), retrying until
        it answers or the round timeout passes."""
        fields = {"version": self.core.version, "step": self.core.step, "episodes": self.core.episodes}
        deadline = time.monotonic() + self.config.round_timeout_s
        while True:
            reply = self.bus.request(key, f"{kind}_request", fields, reply_kind,
                                     timeout=max(deadline - time.monotonic(), 1.0))
            if reply is not None:
                return reply
            if time.monotonic() > deadline or self.stop.set:
                raise ServiceError(f"the design optimiser did not answer the {kind} request for version "
                                   f"{self.core.version}")
            while (event := self.bus.next_event(0.0)) is not None:
                self.handle(event)
            time.sleep(0.2)


def main(argv: list[str] | None = None) -> None:
    p = service_arguments("coaegis learner: paces the run, runs PPO, publishes weights")
    p.add_argument("--run-dir", required=True, help="where metrics, checkpoints and summary.json go")
    p.add_argument("--min-workers", type=int, default=1, help="wait for this many rollout workers before starting")
    p.add_argument("--startup-timeout", type=float, default=120.0)
    args = p.parse_args(argv)
    setup_logging("learner", args.log_level)
    config = load_config(args)
    torch.set_num_threads(1)
    bus = open_bus(args)
    try:
        LearnerService(config, bus, Path(args.run_dir), args.min_workers, args.startup_timeout).run()
    except ServiceError as exc:
        log.error("%s", exc)
        try:
            bus.put(bus.keys.control, "control", {"command": "stop", "reason": f"learner failed: {exc}"})
        finally:
            bus.close()
        sys.exit(1)
    bus.close()


if __name__ == "__main__":
    main()
