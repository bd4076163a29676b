"""The monitor's Zenoh shell: subscribe and query only, feed a MonitorState.

What it declares on a run's bus, and nothing more (no publisher, no queryable, no token):

* a liveliness subscriber on `coaegis/*/live/**` (or `coaegis/<run>/live/**` with --run),
  which both discovers runs and tracks the run's learner, optimiser and workers;
* subscribers on `optimiser/distribution`, `learner/metrics` and `learner/round` (of the round
  message only the slot assignment is kept);
* a query on `optimiser/distribution` when the run is chosen and whenever its optimiser's
  token appears, so a monitor started mid-run shows the current state at once;
* a query on `optimiser/prunes` (every prune record so far) at the same times, and again while
  the latest state counts prunes it has no record of: the states only count them.

Zenoh's callbacks only copy payloads into the bus's bounded inbox (overflow is counted and
dropped, never waited on); `poll` drains it on the caller's thread. The optimiser and the
learner put distribution states and metrics with congestion control DROP, so a monitor that
is slow, stopped or gone costs the run nothing.
"""

from __future__ import annotations

import json
import logging
import time
from pathlib import Path

from coaegis.services.bus import Bus, Event
from coaegis.services.keys import ROOT, Keys, check_chunk
from coaegis.services.monitor.core import MonitorState
from coaegis.services.monitor.replay import read_config, read_metrics, read_summary
from coaegis.services.router import embedded

log = logging.getLogger("coaegis.monitor")

MAX_EVENTS_PER_POLL = 2000


class MonitorError(RuntimeError):
    """The monitor cannot go on (e.g. several live runs and no --run); the text says why."""


def read_hub(run_dir: Path) -> str | None:
    """The Zenoh endpoint the launcher wrote to RUN_DIR/hub.txt, or None while it is not there;
    raises MonitorError naming the file if what is there is not an endpoint."""
    if not (Path(run_dir) / "hub.txt").is_file():
        return None
    try:
        return embedded.read_hub(run_dir)
    except embedded.AccessError as exc:
        raise MonitorError(str(exc)) from None


def read_run_id(run_dir: Path) -> str | None:
    """The run id in RUN_DIR/run.json (written by `coaegis run`), or None."""
    try:
        run = json.loads((Path(run_dir) / "run.json").read_text()).get("run")
        return check_chunk(run, "run id") if isinstance(run, str) else None
    except (OSError, ValueError, AttributeError):
        return None


def parse_live_key(key: str) -> tuple[str, str, str | None] | None:
    """'coaegis/<run>/live/learner/<incarnation>' -> (run, 'learner', None); '.../live/optimiser' ->
    (run, 'optimiser', None); '.../live/worker/<w>' -> (run, 'worker', w)."""
    parts = key.split("/")
    if len(parts) < 4 or parts[0] != ROOT or parts[2] != "live":
        return None
    role = parts[3]
    if role == "worker":
        return (parts[1], "worker", parts[4]) if len(parts) >= 5 else None
    if role == "learner" and len(parts) == 5 or role == "optimiser" and len(parts) == 4:
        return parts[1], role, None
    return None


class LiveSource:
    """A run on the bus, watched through `Bus`; call `poll(state)` often (it never blocks)."""

    def __init__(self, connect: list[str] | None = None, run: str | None = None, run_dir: Path | None = None,
                 listen: list[str] | None = None, mode: str = "peer", config_file: str | None = None,
                 settle_s: float = 0.25, clock=time.monotonic):
        if run is not None:
            check_chunk(run, "run id")
        if not connect and run_dir is None:
            raise MonitorError("give --connect ENDPOINT (the run's Zenoh endpoint) or --run-dir DIR "
                               "(whose hub.txt the local launcher writes)")
        self.connect, self.listen, self.mode, self.config_file = list(connect or []), listen, mode, config_file
        self.run_dir = Path(run_dir) if run_dir is not None else None
        self.wanted_run = run
        self.run: str | None = None
        self.settle_s, self.clock = settle_s, clock
        self.bus: Bus | None = None
        self.hub: str | None = None
        self.opened_at = 0.0
        self.runs_changed_at = 0.0
        self.last_runs: list[str] = []
        self.next_check = 0.0
        self.queries = 0
        self.prune_queries = 0
        self.prunes_asked_at: float | None = None

    # --- set-up ----------------------------------------------------------------------------
    def new_state(self) -> MonitorState:
        total = read_config(self.run_dir).get("algorithm", {}).get("total_steps") if self.run_dir is not None else None
        return MonitorState(run=self.wanted_run, total_steps=total, source="live")

    def _endpoints(self) -> list[str] | None:
        if self.run_dir is None:
            return self.connect
        hub = read_hub(self.run_dir)
        if hub is None:
            return None
        self.hub = hub
        return [*self.connect, hub]

    def _open(self, state: MonitorState) -> bool:
        endpoints = self._endpoints()
        if endpoints is None:
            state.set_note(f"waiting for {self.run_dir / 'hub.txt'} (the launcher writes it when the run starts)")
            return False
        if self.run_dir is not None:
            if self.wanted_run is None:
                self.wanted_run = read_run_id(self.run_dir)  # the launcher's run.json names the run
            if state.total_steps is None:  # a monitor started before the run: config.toml is there now
                state.total_steps = read_config(self.run_dir).get("algorithm", {}).get("total_steps")
        mode, config_file = self.mode, self.config_file
        if self.run_dir is not None and self.hub is not None and embedded.is_secure(self.hub) and not config_file:
            try:  # the embedded run's hub admits the monitor role only: its file is in the run directory
                config_file, mode = str(embedded.role_config(self.run_dir, "monitor")), "client"
            except embedded.AccessError as exc:
                raise MonitorError(str(exc)) from None
        self.bus = Bus(self.wanted_run or "discovering", endpoints, self.listen, mode, config_file=config_file)
        live_key = f"{Keys(self.wanted_run).live_prefix}/**" if self.wanted_run else Keys("any").live_any_run
        self.bus.subscribe_liveliness(live_key, "live")
        self.opened_at = self.runs_changed_at = self.clock()
        log.info("connected to %s; watching %s", ", ".join(endpoints), live_key)
        if self.wanted_run:
            self._choose(self.wanted_run, state)
        else:
            state.set_note("looking for a live run")
        return True

    def _choose(self, run: str, state: MonitorState) -> None:
        """Subscribe to the run's observer topics, back-fill from its run directory, query the state."""
        bus = self.bus
        self.run = run
        bus.keys = keys = Keys(run)
        state.run = run
        bus.subscribe(keys.distribution, "distribution")
        bus.subscribe(keys.metrics, "metrics")
        bus.subscribe(keys.round, "round")
        for key in sorted(state.runs_seen.get(run, ())):
            parsed = parse_live_key(key)
            if parsed:
                state.apply_live(parsed[1], True, parsed[2], now=time.time())
        if self.run_dir is not None:
            for msg in read_metrics(self.run_dir):  # the reward curve so far; live metrics carry on from it
                state.apply_metrics(msg)
        self.query_state()
        self.query_prunes()
        state.set_note("")
        log.info("watching run %s", run)

    def _ask(self, key: str, kind: str) -> None:
        """Query `key`; its reply joins the inbox as a message of `kind`, like any put."""
        bus = self.bus

        def on_reply(reply) -> None:
            if reply.ok is not None:
                bus._enqueue(Event("msg", kind, str(reply.ok.key_expr), reply.ok.payload.to_bytes()))

        bus.session.get(key, on_reply, timeout=5.0)

    def query_state(self) -> None:
        """Ask the optimiser for its last state."""
        self.queries += 1
        self._ask(self.bus.keys.distribution, "distribution")

    def query_prunes(self) -> None:
        """Ask the optimiser for every prune record so far."""
        self.prune_queries += 1
        self.prunes_asked_at = self.clock()
        self._ask(self.bus.keys.prunes, "prune_history")

    def _ask_missing_prunes(self, state: MonitorState) -> None:
        """A state counts prunes we hold no record of: ask, at most once a second (the reply
        to the last question may still be on its way)."""
        if state.prunes_missing() and (self.prunes_asked_at is None or self.clock() - self.prunes_asked_at >= 1.0):
            self.query_prunes()

    # --- the loop --------------------------------------------------------------------------
    def poll(self, state: MonitorState) -> bool:
        """Drain what arrived into `state`; True when it changed. Never waits."""
        seq = state.seq
        now = self.clock()
        if self.bus is None:
            if now >= self.next_check:
                self.next_check = now + 0.5
                self._open(state)
            return state.seq != seq
        for _ in range(MAX_EVENTS_PER_POLL):
            event = self.bus.next_event(0.0)
            if event is None:
                break
            self._handle(event, state)
        if self.run is None:
            self._discover(state, now)
        if now >= self.next_check:
            self.next_check = now + 1.0
            self._periodic(state)
        return state.seq != seq

    def _handle(self, event: Event, state: MonitorState) -> None:
        wall = time.time()
        if event.type == "live":
            parsed = parse_live_key(event.key)
            if parsed is None:
                return
            run, role, worker = parsed
            state.see_token(run, event.key, event.alive)
            if run == self.run:
                state.apply_live(role, event.alive, worker, now=wall)
                if role == "optimiser" and event.alive:
                    self.query_state()  # a monitor that was waiting for the run gets the state at once
                    self.query_prunes()
            return
        if self.run is None:
            return
        msg = self.bus.decode(event)
        if msg is None:
            return
        if event.kind == "distribution":
            state.apply_prunes(msg.pop("new_prunes", []), now=wall)  # before the state that counts them
            state.apply_distribution(msg, now=wall)
            self._ask_missing_prunes(state)
        elif event.kind == "prune_history":
            state.apply_prunes(msg["prunes"], now=wall)
        elif event.kind == "metrics":
            state.apply_metrics(msg, now=wall)
        elif event.kind == "round":
            state.apply_round(msg, now=wall)

    def _discover(self, state: MonitorState, now: float) -> None:
        runs = state.live_runs()
        if runs != self.last_runs:
            self.last_runs, self.runs_changed_at = runs, now
            return
        if not runs or now - self.runs_changed_at < self.settle_s:
            if not runs:
                state.set_note("waiting for a run: no live run on this bus yet")
            return
        if len(runs) > 1:
            raise MonitorError(f"{len(runs)} runs are live ({', '.join(runs)}): choose one with --run")
        self._choose(runs[0], state)

    def _periodic(self, state: MonitorState) -> None:
        state.set_rejected(self.bus.rejection_counts())
        if self.run is not None:
            self._ask_missing_prunes(state)  # a reply lost, or the optimiser not up yet
        if self.run_dir is None:
            return
        if self.run is None and read_hub(self.run_dir) not in (None, self.hub):
            log.info("hub.txt changed: reconnecting")  # a new run in the same directory
            self.bus.close()
            self.bus = None
            return
        if state.summary is None and self.run is not None:
            summary = read_summary(self.run_dir)
            if summary is not None and summary.get("run") == self.run:
                state.apply_summary(summary, now=time.time())

    def close(self) -> None:
        if self.bus is not None:
            self.bus.close()
            self.bus = None
