"""Design optimiser service: the Zenoh shell around `OptimiserCore`.

It answers the learner's allocation queries (first finishing the outer iteration: updating
the mixture on the complete episodes the learner reports, evaluating and pruning when due),
publishes the allocation and the full distribution state after every change, answers queries
for that state and for every prune record so far, so a late subscriber needs no history, and
appends every published state to distribution.jsonl, each new prune's record once before it
(common/distribution_log.py). It checkpoints at the start of every outer iteration and keeps
the last few, so a learner resumed from an older checkpoint can be followed back exactly.
"""

from __future__ import annotations

import json
import logging
import sys
from pathlib import Path

import torch

from coaegis.common import checkpoint, messages
from coaegis.common.atomic_io import atomic_write_text
from coaegis.common.config import ConfigError, RunConfig
from coaegis.common.distribution_log import LogError, parse
from coaegis.services.bus import Bus, Event
from coaegis.services.design_optimiser.core import OptimiserCore
from coaegis.services.runtime import (
    EXIT_FATAL, FatalError, ServiceError, StopFlag, load_config, open_bus, pump_until, service_arguments, setup_logging,
)

log = logging.getLogger("coaegis.optimiser")


def lines_up_to(path: Path, version: int) -> list[str]:
    """distribution.jsonl's lines of versions up to `version`. Only the last line may be cut
    short (by a kill); a malformed line before it raises LogError naming the file and line."""
    lines = path.read_text(errors="replace").splitlines(keepends=True)
    kept = []
    for number, line in enumerate(lines, start=1):
        try:
            record = json.loads(line)
            if not isinstance(record, dict) or not isinstance(record.get("version"), int):
                raise ValueError("not a record with an integer version")
        except ValueError as exc:
            if number == len(lines):
                break  # a line cut short by a kill ends what we keep
            raise LogError(f"{path}:{number}: malformed line ({exc})") from None
        if record["version"] <= version:
            kept.append(line)
    return kept


class OptimiserService:
    def __init__(self, config: RunConfig, bus: Bus, run_dir: Path, resume: bool = False):
        self.config, self.bus, self.run_dir = config, bus, Path(run_dir)
        self.case = config.case_spec()
        self.core = OptimiserCore(config, self.case)
        self.checkpoints = self.run_dir / "checkpoints"
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.jsonl = open(self.run_dir / "distribution.jsonl", "a")
        self.prunes_written = 0  # prune records distribution.jsonl holds
        latest = self.checkpoints / "optimiser.pt"
        if resume and latest.exists():
            self.core.load_state_dict(self.read_checkpoint(latest))
            self.trim_history()
            log.info("resumed at version %d (epoch %d)", self.core.version, self.core.epoch)
        self.workers: set[str] = set()
        self.deferred: list[Event] = []
        self.busy = False
        self.last_state: bytes | None = None
        self.exit_code: int | None = None
        self.stop = StopFlag()
        keys = bus.keys
        bus.subscribe(keys.eval_results, "eval_result")
        bus.subscribe(keys.control, "control")
        bus.subscribe_liveliness(keys.live_workers, "worker")
        bus.queryable(keys.rpc_allocation, "allocation_request")
        bus.queryable(keys.rpc_finish, "finish_request")
        bus.queryable(keys.distribution, "distribution_query")
        bus.queryable(keys.prunes, "prunes_query")
        self.publish_state()
        bus.declare_token(keys.live_optimiser)

    # --- events ----------------------------------------------------------------------------
    def handle(self, event: Event) -> None:
        if event.type == "live":
            worker = self.bus.keys.worker_from_key(event.key)
            (self.workers.add if event.alive else self.workers.discard)(worker)
            return
        if event.type == "query":
            if event.kind == "distribution_query":
                self.reply_state(event)
            elif event.kind == "prunes_query":
                self.reply_prunes(event)
            elif self.busy:
                self.deferred.append(event)
            else:
                self.answer(event)
            return
        msg = self.bus.decode(event)
        if msg is None:
            return
        try:
            if event.kind == "eval_result":
                if not self.core.add_eval_result(msg):
                    self.bus.count_reject("eval_result", "stale", f"result for request {msg['request']}")
            elif event.kind == "control":
                log.info("stop requested: %s", msg["reason"])
                self.exit_code = 0
        except ValueError as exc:
            self.bus.count_reject(event.kind, "inconsistent", str(exc))

    def answer(self, event: Event) -> None:
        req = self.bus.decode(event, event.kind)
        if req is None:
            event.query.drop()
            return
        self.busy = True
        try:
            if event.kind == "allocation_request":
                self.bus.reply(event.query, "allocation", self.allocation_for(req))
            else:
                self.bus.reply(event.query, "final_report", self.final_report(req))
        finally:
            self.busy = False
        while self.deferred:  # a retried query that arrived while we were busy
            self.answer(self.deferred.pop(0))

    # --- the outer loop --------------------------------------------------------------------
    def follow(self, req: dict) -> None:
        """Match the learner: a learner resumed from an older checkpoint takes us back to the
        checkpoint of the same version (each is taken at the start of an outer iteration)."""
        core = self.core
        core.incarnation = req["incarnation"]
        if core.allocation is not None and req["version"] < core.allocation["valid_from_version"]:
            path = self.checkpoints / f"optimiser-v{req['version']:08d}.pt"
            if not path.exists():
                raise ServiceError(f"the learner asks for version {req['version']} but the optimiser is at "
                                   f"{core.version} and has no checkpoint of that version")
            core.load_state_dict(self.read_checkpoint(path))
            self.trim_history()
            log.info("followed the learner back to version %d", req["version"])

    def allocation_for(self, req: dict) -> dict:
        core = self.core
        self.follow(req)
        episodes = core.episodes_of(req)
        core.observe(episodes)
        if core.needs_new_epoch(req["version"]):
            if core.allocation is not None:
                info = core.end_outer_iteration(req["step"], req["version"], episodes)
                if info.get("stepped"):
                    log.info("mixture update %d at step %d: loss %.4f over %d episodes", core.n_updates,
                             req["step"], info["loss"], info["n_episodes"])
                if core.prune_due():
                    self.evaluate(core.start_evaluation)
                    pruned = core.finish_prune_evaluation()
                    if not core.prune_postponed:
                        log.info("step %d: pruned components %s, %d live", req["step"], pruned, core.n_live())
                    else:
                        log.info("step %d: prune postponed: %s", req["step"], core.postponed_prunes[-1]["reason"])
                if core.choice_due():
                    self.evaluate(core.start_choice)
                    choice = core.finish_choice()
                    log.info("step %d: chose %s (%.1f on %d episodes, of %d candidates) for the final phase",
                             req["step"], choice["design"], choice["eval_return"], choice["episodes"],
                             len(choice["candidates"]))
            else:
                core.step, core.version = req["step"], req["version"]
            allocation = core.new_allocation(req["version"])
            self.bus.put(self.bus.keys.allocation, "allocation", allocation, droppable=True)
            self.publish_state()
            self.checkpoint()
        return core.allocation

    def final_report(self, req: dict) -> dict:
        if self.core.final_report is None:
            self.follow(req)
            self.core.observe(self.core.episodes_of(req))
            self.core.step, self.core.version = req["step"], req["version"]
            self.evaluate(lambda workers: self.core.start_evaluation(workers, final=True))
            self.core.finish_final_evaluation()
            self.publish_state()
        return self.core.final_report

    def evaluate(self, start) -> None:
        """Evaluate the request start(workers) builds (a prune's, the final choice's, the end's),
        then batch after batch while the core asks for more (adaptive prune evaluation)."""
        pump_until(self.bus, self.handle, lambda: bool(self.workers), self.config.transport.round_timeout_s,
                   "a live rollout worker to evaluate on", self.stop)
        request = start(sorted(self.workers))
        self.publish_state()
        self.run_evaluation(request)
        while self.core.more_evaluation_needed():
            pump_until(self.bus, self.handle, lambda: bool(self.workers), self.config.transport.round_timeout_s,
                       "a live rollout worker to evaluate on", self.stop)
            self.run_evaluation(self.core.extend_evaluation(sorted(self.workers)))

    def run_evaluation(self, request: dict) -> None:
        payload = messages.encode("eval_request", request)
        self.bus.put_bytes(self.bus.keys.eval_request, payload)

        def check_lost() -> None:
            missing = self.core.missing_eval_workers()
            lost = [w for w in missing if w not in self.workers]
            if lost:
                raise ServiceError(f"rollout worker(s) {lost} lost during evaluation")
            # re-put for the workers that still owe results only: the others would send theirs again
            owing = {w: request["assignment"][w] for w in missing}
            again = messages.eval_request(request=request["request"], version=request["version"],
                                          incarnation=request["incarnation"], designs=request["designs"],
                                          seeds=request["seeds"], assignment=owing)
            self.bus.put_bytes(self.bus.keys.eval_request, messages.encode("eval_request", again))

        pump_until(self.bus, self.handle, lambda: self.core.evaluation_complete, self.config.transport.round_timeout_s,
                   "evaluation results", self.stop, on_idle=check_lost, idle_every=5.0,
                   progress=self.core.eval_items_done)  # workers answer block by block: a long evaluation progresses

    def trim_history(self) -> None:
        """After going back to a checkpoint, drop the states and prune records written after it:
        they will be written again, and distribution.jsonl should read as one run."""
        path = self.run_dir / "distribution.jsonl"
        self.jsonl.close()
        self.prunes_written = 0
        if path.exists():
            try:
                kept = lines_up_to(path, self.core.version)
                self.prunes_written = len(parse(kept, path).prunes)
            except LogError as exc:
                raise ServiceError(f"cannot resume: {exc}") from None
            atomic_write_text(path, "".join(kept))
        self.jsonl = open(path, "a")

    # --- publishing ------------------------------------------------------------------------
    def publish_state(self) -> None:
        """Publish the state and write it to distribution.jsonl, after the records of the prunes
        it is the first to count; its recent designs are then drained (each is shown once)."""
        state = self.core.distribution_state()
        new = self.core.prune_records(self.prunes_written)
        self.last_state = messages.encode("distribution", messages.distribution(**state, new_prunes=new))
        self.core.take_recent()
        self.bus.put_bytes(self.bus.keys.distribution, self.last_state, droppable=True)
        for record in new:
            self.jsonl.write(json.dumps(record) + "\n")
            self.prunes_written += 1
        self.jsonl.write(json.dumps(state) + "\n")
        self.jsonl.flush()

    def reply_state(self, event: Event) -> None:
        try:
            event.query.reply(self.bus.keys.distribution, self.last_state)
        finally:
            event.query.drop()

    def reply_prunes(self, event: Event) -> None:
        """Every prune record so far: a monitor that joins mid-run has the history at once."""
        self.bus.reply(event.query, "prune_history", messages.prune_history(prunes=self.core.prune_records()))

    def checkpoint(self) -> None:
        """At the start of an outer iteration: the latest, plus one per version for `follow`."""
        state = self.core.state_dict()
        checkpoint.save(self.checkpoints / f"optimiser-v{self.core.version:08d}.pt", "optimiser", state)
        checkpoint.save(self.checkpoints / "optimiser.pt", "optimiser", state)
        keep = max(self.config.transport.checkpoint_every // self.config.algorithm.n_inner + 3, 4)
        for old in sorted(self.checkpoints.glob("optimiser-v*.pt"))[:-keep]:
            old.unlink(missing_ok=True)

    @staticmethod
    def read_checkpoint(path: Path) -> dict:
        try:
            return checkpoint.load(path, "optimiser")
        except checkpoint.CheckpointError as exc:
            raise FatalError(f"cannot resume: {exc}") from None  # a restart would read the same file

    def run(self) -> int:
        while self.exit_code is None:
            if self.stop.set:
                return 0
            event = self.bus.next_event(timeout=0.5)
            if event is not None:
                self.handle(event)
        return self.exit_code

    def close(self) -> None:
        self.jsonl.close()
        counts = self.bus.rejection_counts()
        log.info("rejected messages: %s", counts or "none")
        atomic_write_text(self.run_dir / "optimiser-rejections.json", json.dumps(counts, indent=2) + "\n")


def main(argv: list[str] | None = None) -> None:
    p = service_arguments("coaegis design optimiser: owns the design mixture and the outer loop")
    p.add_argument("--run-dir", required=True, help="where distribution.jsonl and checkpoints go")
    p.add_argument("--resume", action="store_true", help="continue from the run directory's last checkpoint")
    args = p.parse_args(argv)
    setup_logging("optimiser", args.log_level)
    config = load_config(args)
    try:
        config.check_episode_limit(config.case_spec().episode_steps)
    except ConfigError as exc:
        sys.exit(f"error: {exc}")
    torch.set_num_threads(1)
    with open_bus(args) as bus:
        try:
            service = OptimiserService(config, bus, Path(args.run_dir), resume=args.resume)
        except ServiceError as exc:
            log.error("%s", exc)
            sys.exit(EXIT_FATAL if isinstance(exc, FatalError) else 1)
        try:
            code = service.run()
        except ServiceError as exc:
            log.error("%s", exc)
            code = EXIT_FATAL if isinstance(exc, FatalError) else 1
        finally:
            service.close()
    sys.exit(code)


if __name__ == "__main__":
    main()
