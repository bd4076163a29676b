"""distribution.jsonl and the prune history: written once, read in every form, queried by a late monitor.

The fixture tests/fixtures/smd_prunes holds one run's distribution.jsonl in both forms (the prune
history in every state; each prune a record of its own). The live tests run an optimiser service
and a monitor on real Zenoh sessions on loopback, the optimiser's core driven directly.
"""

from __future__ import annotations

import copy
import json
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from coaegis.common import messages
from coaegis.common.cases import get_case
from coaegis.common.config import build_config
from coaegis.common.distribution_log import LogError, parse, read_log
from coaegis.services.bus import Bus
from coaegis.services.design_optimiser.core import OptimiserCore
from coaegis.services.design_optimiser.service import OptimiserService
from coaegis.services.monitor.core import MonitorState
from coaegis.services.monitor.replay import ReplaySource
from coaegis.services.monitor.service import LiveSource
from runs import SHORT, coaegis
from test_cores import fly_synthetic, synthetic_return

FIXTURE = Path(__file__).parent / "fixtures" / "smd_prunes"
FORMS = ("old", "new")
WAIT_S = 15.0
canon = lambda x: json.dumps(x, sort_keys=True)  # noqa: E731  (NaN equals NaN as text)


def run_dir_of(form: str, path: Path) -> Path:
    """A run directory holding the fixture run with its distribution.jsonl in `form`."""
    path.mkdir(parents=True)
    for name in ("metrics.csv", "summary.json", "config.toml"):
        shutil.copy(FIXTURE / name, path / name)
    shutil.copy(FIXTURE / f"{form}.distribution.jsonl", path / "distribution.jsonl")
    return path


def lines_of(form: str) -> list[str]:
    return (FIXTURE / f"{form}.distribution.jsonl").read_text().splitlines(keepends=True)


# --- the file, in both forms -------------------------------------------------------------------

def test_the_fixture_is_one_run_in_both_forms():
    old, new = lines_of("old"), lines_of("new")
    assert all('"prune_events"' in line and '"kind"' not in line for line in old)
    assert sum('"kind": "prune"' in line for line in new) == 2 and not any('"prune_events"' in line for line in new)
    assert len(new) == len(old) + 2


def test_both_forms_read_as_the_same_states_and_prunes():
    old, new = parse(lines_of("old"), "old"), parse(lines_of("new"), "new")
    assert canon(old.states) == canon(new.states)
    assert canon(old.prunes) == canon(new.prunes)
    assert [p["index"] for p in new.prunes] == [0, 1] and [p["step"] for p in new.prunes] == [4096, 8192]
    assert [p["pruned"] for p in new.prunes] == [[1, 0], [2]]
    assert [s["n_prunes"] for s in new.states] == [0, 0, 0, 0, 1, 1, 1, 2, 2, 2, 2]
    assert not any("prune_events" in s for s in old.states)
    # in file order, each prune record comes just before the first state that counts it
    kinds = [(kind, r.get("index", r.get("n_prunes"))) for kind, r in old.entries]
    assert kinds[3:6] == [("state", 0), ("prune", 0), ("state", 1)]


def test_a_half_written_last_line_is_left_out():
    lines = lines_of("new")
    log = parse([*lines, lines[-1][:40]], "d.jsonl")
    assert len(log.states) == len(parse(lines).states)


def shrink_history(lines: list[str]) -> list[str]:
    state = json.loads(lines[-1])
    state["prune_events"] = state["prune_events"][:1]
    return [*lines[:-1], json.dumps(state) + "\n", lines[-1]]


def record_field(nth: int, **fields):
    def change(lines: list[str]) -> list[str]:
        at = [i for i, line in enumerate(lines) if '"kind": "prune"' in line][nth]
        record = json.loads(lines[at])
        record.update(fields)
        return [*lines[:at], json.dumps(record) + "\n", *lines[at + 1:]]
    return change


def without_record(lines: list[str]) -> list[str]:
    return [line for line in lines if '"index": 1' not in line]


@pytest.mark.parametrize("form, damage, line, what", [
    ("new", lambda ls: [*ls[:2], '{"step": 2048, "vers\n', *ls[2:]], 3, "not JSON"),
    ("new", lambda ls: [*ls[:1], "[1, 2]\n", *ls[1:]], 2, "a list, not a JSON object"),
    ("new", lambda ls: [*ls[:1], '{"kind": "metrics", "step": 0}\n', *ls[1:]], 2, "unknown record kind 'metrics'"),
    ("new", without_record, 9, "counts 2 prunes, but 1 prune records precede it"),
    ("new", record_field(1, index=3), 9, "prune record 3 where prune 1 was due (a record is missing)"),
    ("new", record_field(1, index=0), 9, "prune record 0 where prune 1 was due (a prune written twice)"),
    ("new", record_field(0, step="4096"), 5, "'step' is '4096', not a non-negative integer"),
    ("new", record_field(0, survivors=None), 5, "prune record 0 has no list 'survivors'"),
    ("old", shrink_history, 11, "holds 1 prune events, 2 were read before it"),
    ("old", lambda ls: [*ls[:1], ls[1].replace('"components": [', '"components": {"x": ['), *ls[2:]], 2, "not JSON"),
])
def test_what_cannot_be_read_is_named_with_its_file_and_line(tmp_path, form, damage, line, what):
    path = tmp_path / "distribution.jsonl"
    path.write_text("".join(damage(lines_of(form))))
    with pytest.raises(LogError) as exc:
        read_log(path)
    assert str(exc.value).startswith(f"{path}, line {line}: ") and what in str(exc.value), str(exc.value)


# --- replay and report, old and new ------------------------------------------------------------

@pytest.mark.parametrize("form", FORMS)
def test_replay_plays_every_prune_at_its_step(tmp_path, form):
    clock = [0.0]
    source = ReplaySource(run_dir_of(form, tmp_path / form), duration=10.0, clock=lambda: clock[0])
    assert [(step, kind) for step, kind, _ in source.events if kind == "prune"] == [(4096, "prune"), (8192, "prune")]
    state = source.new_state()
    source.poll(state)
    assert state.snapshot()["prune_events"] == []
    clock[0] = 10.0 * 6000 / 12288  # past the first prune only
    source.poll(state)
    assert [e["step"] for e in state.snapshot()["prune_events"]] == [4096] and not state.prunes_missing()
    clock[0] = 10.0
    source.poll(state)
    s = state.snapshot()
    assert source.done and s["state"] == "finished" and s["status"]["n_prunes"] == 2
    assert canon(s["prune_events"]) == canon(parse(lines_of("new")).prunes)


@pytest.mark.integration
def test_monitor_replay_shows_the_same_run_for_either_form(tmp_path):
    shown = {}
    for form in FORMS:
        run_dir = run_dir_of(form, tmp_path / "run")
        result = coaegis("monitor", "--replay", str(run_dir), "--tui", "--duration", "0", timeout=60)
        assert result.returncode == 0, result.stderr[-2000:]
        shown[form] = result.stdout
        shutil.rmtree(run_dir)
    assert shown["old"] == shown["new"]
    assert "prune events: 2" in shown["new"]
    assert "step 4,096 (v2): pruned [1, 0] -> survivors [2, 3]" in shown["new"]
    assert "step 8,192 (v4): pruned [2] -> survivors [3]" in shown["new"]


@pytest.mark.integration
def test_monitor_replay_of_a_damaged_file_names_the_line(tmp_path):
    run_dir = run_dir_of("new", tmp_path / "run")
    lines = lines_of("new")
    (run_dir / "distribution.jsonl").write_text("".join([*lines[:3], "{not json\n", *lines[3:]]))
    result = coaegis("monitor", "--replay", str(run_dir), "--tui", "--duration", "0", timeout=60)
    assert result.returncode == 2
    assert f"error: {run_dir / 'distribution.jsonl'}, line 4: not JSON" in result.stderr


@pytest.mark.integration
def test_report_draws_the_same_figures_for_either_form(tmp_path):
    made = {}
    for form in FORMS:
        run_dir = run_dir_of(form, tmp_path / form)
        result = coaegis("report", str(run_dir), "--out", str(tmp_path / f"report-{form}"), timeout=120)
        assert result.returncode == 0, result.stderr[-2000:]
        made[form] = sorted(p.name for p in (tmp_path / f"report-{form}").glob("*.png"))
    assert made["old"] == made["new"]
    run = "smd-gmm-s0-20261225-110422-754c"
    assert f"prunes_{run}.png" in made["new"]
    assert {f"landscape_{run}_step{s}.png" for s in (4096, 8192, 12288)} <= set(made["new"])


@pytest.mark.integration
def test_report_of_a_damaged_file_names_the_line(tmp_path):
    run_dir = run_dir_of("old", tmp_path / "run")
    (run_dir / "distribution.jsonl").write_text("".join(shrink_history(lines_of("old"))))
    result = coaegis("report", str(run_dir), timeout=60)
    assert result.returncode == 2
    assert (f"error: {run_dir / 'distribution.jsonl'}, line 11: the state holds 1 prune events, 2 were read "
            "before it") in result.stderr


# --- the optimiser writes each prune once, and answers for all of them ---------------------------

CONFIG = {"n_env": 8, "n_design": 4, "n_inner": 1, "n_freeze": 1, "n_prune": 2, "n_eval": 4, "total_steps": 8 * 2048}


def free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def optimiser(tmp_path, request):
    """An optimiser service on its own Zenoh session (listening on loopback), its core driven by the test."""
    run = f"test-{request.node.name}"[:64].replace("[", "-").replace("]", "")
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    bus = Bus(run, listen=[endpoint])
    service = OptimiserService(build_config("smd", overrides=CONFIG), bus, tmp_path / "run")
    service.endpoint = endpoint
    try:
        yield service
    finally:
        service.close()
        bus.close()


def advance(service: OptimiserService, version: int) -> None:
    """One allocation request of the learner at `version`, answered as the service does, its
    evaluations flown with synthetic returns; the state is published after the allocation."""
    core = service.core
    step = version * core.config.steps_per_round
    if not core.needs_new_epoch(version):
        return
    if core.allocation is not None:
        designs = core.allocation["designs"]
        request = {"epoch": core.epoch, "episode_slots": np.arange(len(designs), dtype=np.int32),
                   "episode_indices": np.full(len(designs), version, np.int64),
                   "episode_returns": np.array([synthetic_return(d) for d in designs]),
                   "episode_lengths": np.full(len(designs), 256, np.int32)}
        episodes = core.episodes_of(request)
        core.observe(episodes)
        core.end_outer_iteration(step, version, episodes)
        if core.prune_due():
            fly_synthetic(core, core.start_evaluation(["w"]))
            core.finish_prune_evaluation()
    else:
        core.step, core.version = step, version
    core.new_allocation(version)
    service.publish_state()
    service.checkpoint()


def advance_until(service: OptimiserService, n_prunes: int, version: int = 0) -> int:
    while len(service.core.prune_events) < n_prunes:
        advance(service, version)
        version += 1
    return version


@pytest.mark.integration
def test_each_prune_is_written_once_before_the_state_that_counts_it(optimiser):
    advance_until(optimiser, 2)
    optimiser.jsonl.flush()
    text = (optimiser.run_dir / "distribution.jsonl").read_text()
    log = parse(text.splitlines(), "distribution.jsonl")
    assert canon(log.prunes) == canon(optimiser.core.prune_records()) and len(log.prunes) == 2
    assert text.count('"kind": "prune"') == 2 and '"prune_events"' not in text
    n_prunes = [s["n_prunes"] for s in log.states]
    assert n_prunes == sorted(n_prunes) and n_prunes[-1] == 2 and n_prunes[0] == 0
    assert all(p["components"] and p["eval_returns"] for p in log.prunes)  # the evidence, once


@pytest.mark.integration
@pytest.mark.parametrize("form", FORMS)
def test_resuming_over_either_form_keeps_the_prunes_written_and_writes_the_rest_once(optimiser, form):
    """The optimiser resumed at version 2, just after the fixture run's first prune: the file is
    cut back to that version and the one prune it holds is not written again; the next prune is
    written once, as a record, whatever form the lines before it have."""
    path = optimiser.run_dir / "distribution.jsonl"
    path.write_text("".join(lines_of(form)))
    core = optimiser.core
    reference = parse(lines_of("new")).prunes
    core.version = 2
    optimiser.trim_history()
    kept = parse(path.read_text().splitlines())
    assert optimiser.prunes_written == 1 and max(s["version"] for s in kept.states) == 2
    assert canon(kept.prunes) == canon(reference[:1])
    core.prune_events = [{k: v for k, v in p.items() if k not in ("kind", "index")} for p in reference]
    optimiser.publish_state()
    optimiser.publish_state()
    optimiser.jsonl.flush()
    whole = read_log(path)
    assert canon(whole.prunes) == canon(reference)
    assert path.read_text().count('"index": 1') == 1
    assert [s["n_prunes"] for s in whole.states[-2:]] == [2, 2]


@pytest.mark.integration
def test_a_resume_over_a_damaged_file_says_which_line(optimiser):
    from coaegis.services.runtime import ServiceError

    path = optimiser.run_dir / "distribution.jsonl"
    path.write_text("".join(without_record(lines_of("new"))))
    optimiser.core.version = 6
    with pytest.raises(ServiceError, match=r"cannot resume: .*distribution.jsonl, line 9: the state counts 2 prunes"):
        optimiser.trim_history()


def pump(optimiser: OptimiserService, source: LiveSource, state: MonitorState, until, what: str) -> None:
    """Run both sides' loops (the optimiser answers queries, the monitor drains its inbox) until `until()`."""
    deadline = time.monotonic() + WAIT_S
    while not until():
        assert time.monotonic() < deadline, f"waited {WAIT_S} s for {what}"
        event = optimiser.bus.next_event(0.02)
        if event is not None:
            optimiser.handle(event)
        source.poll(state)


@pytest.mark.integration
def test_a_monitor_that_joins_mid_run_gets_the_whole_prune_history_by_query(optimiser):
    version = advance_until(optimiser, 1)
    source = LiveSource(connect=[optimiser.endpoint], run=optimiser.bus.keys.run)
    state = source.new_state()
    try:
        pump(optimiser, source, state, lambda: len(state.snapshot()["prune_events"]) == 1, "the first prune's record")
        assert source.prune_queries >= 1 and not state.prunes_missing()
        assert canon(state.prune_history) == canon(optimiser.core.prune_records())
        # the next prune reaches the monitor with the state that first counts it, so it needs no
        # question (the questions asked so far are answered first, so that none of them brings it)
        pump(optimiser, source, state, lambda: state.dist is not None and state.dist["n_prunes"] == 1, "the state")
        settle = time.monotonic() + 1.5
        pump(optimiser, source, state, lambda: time.monotonic() > settle, "the questions asked to be answered")
        asked = source.prune_queries
        advance_until(optimiser, 2, version)
        pump(optimiser, source, state, lambda: len(state.snapshot()["prune_events"]) == 2, "the second prune's record")
        assert source.prune_queries == asked
        assert canon(state.snapshot()["prune_events"]) == canon(optimiser.core.prune_records())
        assert state.dist["n_prunes"] == 2 and "prune_events" not in state.dist
    finally:
        source.close()


@pytest.mark.integration
def test_the_prunes_query_answers_every_record_so_far(optimiser):
    advance_until(optimiser, 2)
    asker = Bus(optimiser.bus.keys.run, connect=[optimiser.endpoint])
    try:
        deadline, reply = time.monotonic() + WAIT_S, None
        while reply is None:
            assert time.monotonic() < deadline, "no answer on optimiser/prunes"
            got = []
            asker.session.get(asker.keys.prunes, got.append, timeout=2.0)
            end = time.monotonic() + 2.0
            while not got and time.monotonic() < end:
                event = optimiser.bus.next_event(0.02)
                if event is not None:
                    optimiser.handle(event)
            if got and got[0].ok is not None:
                reply = messages.decode("prune_history", got[0].ok.payload.to_bytes())
        assert canon(reply["prunes"]) == canon(optimiser.core.prune_records())
        assert [r["index"] for r in reply["prunes"]] == [0, 1]
    finally:
        asker.close()


@pytest.mark.integration
def test_a_monitor_joining_a_run_mid_way_gets_its_prunes_through_the_runs_secure_hub(tmp_path):
    """`coaegis run` (its hub closed, each role with its own credentials) and, once the first prune
    is written, a monitor on --run-dir: it asks the optimiser and holds the prunes made before it came."""
    run_dir = tmp_path / "run"
    proc = subprocess.Popen([sys.executable, "-m", "coaegis.services.cli", "run", "smd", "--seed", "0", "--workers",
                             "2", "--no-progress", "--run-dir", str(run_dir), *SHORT[:-2], "--total-steps", "49152"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    path, source = run_dir / "distribution.jsonl", None
    try:
        deadline = time.monotonic() + 120
        while not (path.exists() and '"kind": "prune"' in path.read_text()):
            assert proc.poll() is None, proc.communicate()[1][-2000:]
            assert time.monotonic() < deadline, "the run wrote no prune record"
            time.sleep(0.05)
        source = LiveSource(run_dir=run_dir)
        state = source.new_state()
        deadline = time.monotonic() + 30
        while not state.prune_history:
            assert proc.poll() is None, "the run ended before the monitor had the prunes"
            assert time.monotonic() < deadline, f"the monitor holds no prune record ({state.note})"
            source.poll(state)
            time.sleep(0.05)
        assert source.prune_queries >= 1 and source.bus.rejection_counts() == {}
        held = state.prune_history
        assert canon(held) == canon(read_log(path).prunes[:len(held)])
    finally:
        if source is not None:
            source.close()
        _, err = proc.communicate(timeout=180)
    assert proc.returncode == 0, err[-2000:]


# --- publishing is a command, the state a query ----------------------------------------------

def same(a, b) -> bool:
    """Checkpoint states compared value by value (arrays, tensors and containers)."""
    import torch

    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
    if isinstance(a, (list, tuple)):
        return isinstance(b, (list, tuple)) and len(a) == len(b) and all(same(x, y) for x, y in zip(a, b))
    if isinstance(a, np.ndarray):
        return isinstance(b, np.ndarray) and a.dtype == b.dtype and np.array_equal(a, b, equal_nan=True)
    if isinstance(a, torch.Tensor):
        return isinstance(b, torch.Tensor) and torch.equal(a, b)
    return a == b or (a != a and b != b)


@pytest.mark.integration
def test_distribution_state_is_a_query_and_take_recent_drains_what_it_showed(optimiser):
    advance_until(optimiser, 1)
    core = optimiser.core
    designs = core.allocation["designs"]
    core.observe(core.episodes_of({"epoch": core.epoch, "episode_slots": np.arange(4, dtype=np.int32),
                                   "episode_indices": np.zeros(4, np.int64), "episode_returns": -np.arange(4.0),
                                   "episode_lengths": np.full(4, 256, np.int32)}))
    before = copy.deepcopy(core.state_dict())
    first, second = core.distribution_state(), core.distribution_state()
    assert len(first["recent_designs"]) == 4 and first["recent_designs"][0]["design"] == designs[0].tolist()
    assert canon(first) == canon(second)
    assert first["n_prunes"] == 1 and "prune_events" not in first
    optimiser.publish_state()  # publishing sends the state and drains its recent designs
    assert same(core.state_dict(), before)
    published = parse((optimiser.run_dir / "distribution.jsonl").read_text().splitlines()).states[-1]
    assert canon(published) == canon(first)
    assert core.distribution_state()["recent_designs"] == []
    assert canon({**core.distribution_state(), "recent_designs": first["recent_designs"]}) == canon(first)


def test_a_fresh_core_counts_no_prunes_and_has_no_records():
    core = OptimiserCore(build_config("smd", overrides=CONFIG), get_case("smd"))
    assert core.distribution_state()["n_prunes"] == 0 and core.prune_records() == []


@pytest.mark.integration
def test_the_published_state_carries_the_prunes_it_is_the_first_to_count_once(optimiser):
    """A subscriber shows a prune with the state it changes: the state that first counts a prune
    carries its record; no later state carries it again."""
    carried = []
    version = 0
    while len(optimiser.core.prune_events) < 2:
        advance(optimiser, version)
        version += 1
        published = messages.decode("distribution", optimiser.last_state)
        carried += published.get("new_prunes", [])
        assert published["n_prunes"] == len(carried)  # each record in the one state that first counts it
    assert canon(carried) == canon(optimiser.core.prune_records())


def test_a_state_whose_new_prunes_do_not_end_at_its_count_is_refused():
    state = {"step": 0, "version": 0, "epoch": 0, "phase": "codesign", "mode": "gmm",
             "space": {"names": ["k"], "lower": [0.0], "upper": [1.0], "units": [""]},
             "components": [{"id": 0, "mean": [0.5]}], "ranking": [], "n_prunes": 2, "postponed_prunes": [],
             "recent_designs": [], "n_updates": 0}
    record = {"kind": "prune", "index": 1, "step": 10, "version": 1, "pruned": [1], "survivors": [0]}
    ok = messages.decode("distribution", messages.encode("distribution", {**state, "new_prunes": [record]}))
    assert ok["new_prunes"] == [record]
    with pytest.raises(messages.MessageError, match="prunes"):
        messages.encode("distribution", {**state, "new_prunes": [{**record, "index": 0}]})
