"""The monitor without a network: MonitorState, the terminal view, replay, the frame hub, the page's files."""

from __future__ import annotations

import asyncio
import json
import re
from pathlib import Path

import numpy as np
import pytest

from coaegis.common import messages
from coaegis.common.distribution_log import prune_record
from coaegis.services.monitor import core
from coaegis.services.monitor.core import MonitorState, ellipse
from coaegis.services.monitor.replay import ReplaySource, timeline
from coaegis.services.monitor.service import LiveSource, MonitorError, parse_live_key
from coaegis.services.monitor.tui import progress_bar, render
from coaegis.services.monitor.web import FrameHub, to_json

MONITOR = Path(core.__file__).resolve().parent
SPACE2 = {"names": ["k", "c"], "lower": [-1.0, -1.0], "upper": [1.0, 1.0], "units": ["N/m", "N s/m"]}
SPACE3 = {"names": ["x_cg_w", "k_alpha", "k_beta"], "lower": [-0.8, 50.0, 1.0], "upper": [0.4, 260.0, 30.0],
          "units": ["semi-chords", "N m/rad", "N m/rad"]}


def component(cid: int, mean, cov, pruned_at=None) -> dict:
    cov = np.asarray(cov, dtype=np.float64)
    return {"id": cid, "live": pruned_at is None, "mean": list(map(float, mean)), "cov": cov.tolist(),
            "scale_tril": np.linalg.cholesky(cov).tolist(), "pruned_at": pruned_at}


def distribution(step=0, epoch=0, phase="freeze", components=None, designs=(), n_prunes=0, space=SPACE2,
                 version=None, postponed_prunes=(), final_design=None) -> dict:
    """A distribution message as the monitor receives it: encoded and decoded like on the bus."""
    fields = {"step": step, "version": step // 2048 if version is None else version, "epoch": epoch, "phase": phase,
              "mode": "gmm", "space": space, "components": components or [], "ranking": [],
              "n_prunes": n_prunes, "postponed_prunes": list(postponed_prunes),
              "recent_designs": list(designs), "n_updates": epoch,
              **({"final_design": final_design} if final_design is not None else {})}
    return messages.decode("distribution", messages.encode("distribution", fields))


def prune_history(events) -> list[dict]:
    """The records of these prune events as a prune_history reply brings them, encoded and decoded."""
    fields = {"prunes": [prune_record(i, e) for i, e in enumerate(events)]}
    return messages.decode("prune_history", messages.encode("prune_history", fields))["prunes"]


def four_components(pruned=()) -> list[dict]:
    means = [(0.5, 0.5), (-0.5, 0.5), (-0.5, -0.5), (0.5, -0.5)]
    return [component(i, m, [[0.04, 0.01], [0.01, 0.09]], 4096 if i in pruned else None) for i, m in enumerate(means)]


def metrics(step, ret, sps=1000.0) -> dict:
    fields = {"step": step, "version": step // 2048, "values": {"mean_return_100": ret, "steps_per_s": sps}}
    return messages.decode("metrics", messages.encode("metrics", fields))


def round_msg(version, assignment: dict[str, list[int]]) -> dict:
    """A decoded `round` message as far as the monitor reads it (its other fields belong to the workers)."""
    return {"version": version, "n_steps": 256, "assignment": {w: np.array(s, np.int32) for w, s in assignment.items()}}


def mahalanobis(points, mean, cov) -> np.ndarray:
    d = np.asarray(points) - np.asarray(mean)
    return np.sqrt(np.einsum("ni,ij,nj->n", d, np.linalg.inv(cov), d))


# --- ellipses and pairs ----------------------------------------------------------------------

def test_ellipses_are_the_one_and_two_sigma_contours():
    mean, cov = np.array([0.2, -0.3]), np.array([[0.04, 0.015], [0.015, 0.09]])
    for sigma in (1.0, 2.0):
        pts = ellipse(mean, cov, sigma)
        assert len(pts) == core.ELLIPSE_POINTS + 1 and pts[0] == pytest.approx(pts[-1])
        assert mahalanobis(pts, mean, cov) == pytest.approx(np.full(len(pts), sigma), abs=1e-6)
    flat = ellipse(mean, np.zeros((2, 2)), 2.0)  # fixed mode: a point, not NaN
    assert np.allclose(flat, mean)


def test_snapshot_projects_every_pair_of_a_three_parameter_space():
    cov = np.array([[0.01, 0.002, 0.0], [0.002, 100.0, 3.0], [0.0, 3.0, 4.0]])
    state = MonitorState(run="r")
    state.apply_distribution(distribution(components=[component(0, [-0.2, 150.0, 10.0], cov)], space=SPACE3))
    pairs = state.snapshot()["pairs"]
    assert [(p["x"], p["y"]) for p in pairs] == [(0, 1), (0, 2), (1, 2)]
    for p in pairs:
        c = p["components"][0]
        idx = [p["x"], p["y"]]
        sub = cov[np.ix_(idx, idx)]
        assert mahalanobis(c["sigma1"], c["mean"], sub) == pytest.approx(np.ones(len(c["sigma1"])), abs=1e-6)
        assert p["x_name"] == SPACE3["names"][p["x"]] and p["y_unit"] == SPACE3["units"][p["y"]]
        assert p["x_range"] == [SPACE3["lower"][p["x"]], SPACE3["upper"][p["x"]]]
    two = MonitorState()
    two.apply_distribution(distribution(components=four_components()))
    assert [(p["x"], p["y"]) for p in two.snapshot()["pairs"]] == [(0, 1)]


# --- distribution states ---------------------------------------------------------------------

def test_components_prune_and_status():
    state = MonitorState(run="r", total_steps=16384)
    state.apply_distribution(distribution(step=0, components=four_components()))
    s = state.snapshot()
    assert s["status"]["n_live"] == 4 and s["status"]["n_components"] == 4 and s["status"]["phase"] == "freeze"
    event = {"step": 4096, "version": 2, "pruned": [1, 2], "survivors": [0, 3], "eval_returns": {"0": -1.0}}
    state.apply_distribution(distribution(step=4096, epoch=2, phase="codesign",
                                          components=four_components(pruned=(1, 2)), n_prunes=1))
    assert state.prunes_missing() and state.snapshot()["prune_events"] == []
    assert state.apply_prunes(prune_history([event])) and not state.prunes_missing()
    assert not state.apply_prunes(prune_history([event]))  # a second reply adds nothing
    s = state.snapshot()
    assert s["status"]["n_live"] == 2 and s["status"]["phase_label"] == "co-design"
    assert [c["pruned_at"] for c in s["components"]] == [None, 4096, 4096, None]
    assert [c["live"] for c in s["pairs"][0]["components"]] == [True, False, False, True]
    assert s["prune_events"][0]["pruned"] == [1, 2]
    assert s["status"]["step"] == 4096 and s["status"]["progress"] == pytest.approx(0.25)
    assert s["components"][0]["std"] == pytest.approx([0.2, 0.3])


def test_the_final_phase_shows_its_one_design_to_the_end():
    state = MonitorState(run="r", total_steps=16384)
    state.apply_distribution(distribution(step=4096, epoch=2, phase="codesign", components=four_components()))
    assert state.snapshot()["final_design"] is None
    one_left = four_components(pruned=(1, 2, 3))
    chosen = {"design": [0.625, -0.25], "source": "chosen", "since_step": 8192}
    state.apply_distribution(distribution(step=10240, epoch=5, phase="final", components=one_left,
                                          final_design=chosen))
    s = state.snapshot()
    assert s["status"]["phase"] == "final" and s["status"]["phase_label"] == "final phase: the chosen design"
    assert s["final_design"] == {"design": [0.625, -0.25], "named": {"k": 0.625, "c": -0.25}, "source": "chosen",
                                 "source_label": "the chosen design", "since_step": 8192}
    text = render(s, width=120)
    assert "phase final phase: the chosen design" in text
    assert "final phase: trains on the chosen design (k 0.625, c -0.25) alone since step 8,192" in text
    # the final evaluation and the end keep naming the design; the phase is theirs
    state.apply_distribution(distribution(step=16384, epoch=8, phase="finished", components=one_left,
                                          final_design=dict(chosen, source="mean")))
    s = state.snapshot()
    assert s["status"]["phase_label"] == "finished" and s["final_design"]["source_label"] == "the survivor's mean"
    assert "trains on the survivor's mean (k 0.625, c -0.25)" in render(s)
    # a replayed distribution.jsonl line is not validated on the bus: a damaged design shows nothing
    for damaged in ({"design": [0.5], "source": "mean", "since_step": 1}, {"design": [0.5, None], "source": "mean",
                    "since_step": 1}, {"design": [0.5, 0.5], "source": "guess", "since_step": 1}, [0.5, 0.5]):
        replayed = MonitorState(run="r", source="replay")
        assert replayed.apply_distribution(dict(distribution(step=10240, epoch=5, phase="final", components=one_left,
                                                             final_design=chosen), final_design=damaged))
        s = replayed.snapshot()
        assert s["final_design"] is None and s["status"]["phase_label"] == "final phase: one design"
        assert "trains on" not in render(s)


def test_an_older_state_never_replaces_a_newer_one_and_a_repeat_adds_nothing():
    """A query reply can race the next put; a reply equal to a put must not double the designs."""
    design = {"design": [0.1, 0.2], "return": -5.0, "component": 0, "epoch": 1}
    newer = distribution(step=4096, epoch=2, phase="codesign", components=four_components(), designs=[design])
    older = distribution(step=2048, epoch=1, phase="codesign", components=four_components(), designs=[design])
    state = MonitorState()
    assert state.apply_distribution(newer)
    seq = state.seq
    assert not state.apply_distribution(older) and state.snapshot()["status"]["distribution_step"] == 4096
    assert not state.apply_distribution(newer)
    assert state.seq == seq and len(state.snapshot()["designs"]) == 1 and state.stale_states == 1
    # evaluating at epoch e comes after co-design at epoch e, finished after evaluating at the same step
    assert state.apply_distribution(distribution(step=4096, epoch=2, phase="evaluating", components=four_components()))
    assert not state.apply_distribution(distribution(step=4096, epoch=2, phase="codesign",
                                                     components=four_components()))
    assert state.apply_distribution(distribution(step=4096, epoch=2, phase="finished", components=four_components()))


def test_recent_designs_accumulate_over_a_window_of_epochs():
    state = MonitorState()
    for epoch in range(8):
        designs = [{"design": [0.0, 0.1 * i], "return": float(-epoch - i), "component": i % 4, "epoch": epoch}
                   for i in range(3)]
        designs.append({"design": [0.0, 0.0], "return": float("inf"), "component": 0, "epoch": epoch})
        state.apply_distribution(distribution(step=2048 * epoch, epoch=epoch, phase="codesign",
                                              components=four_components(), designs=designs))
    s = state.snapshot()
    epochs = sorted({d["epoch"] for d in s["designs"]})
    assert epochs == list(range(8 - core.DESIGN_EPOCHS, 8)) and len(s["designs"]) == 3 * core.DESIGN_EPOCHS
    lo, hi = s["return_range"]
    assert lo < hi and all(np.isfinite([lo, hi]))


# --- metrics, liveliness, rounds -----------------------------------------------------------------

def test_reward_curve_grows_ignores_repeats_and_stays_bounded():
    state = MonitorState()
    assert state.apply_metrics(metrics(2048, -100.0))
    assert not state.apply_metrics(metrics(2048, -100.0)) and not state.apply_metrics(metrics(1024, -1.0))
    assert state.apply_metrics(metrics(4096, -90.0, sps=1234.0))
    s = state.snapshot()
    assert s["curve"] == {"step": [2048, 4096], "mean_return_100": [-100.0, -90.0]}
    assert s["status"]["steps_per_s"] == 1234.0 and s["status"]["mean_return_100"] == -90.0
    big = MonitorState()
    for i in range(1, 3 * core.MAX_CURVE_POINTS):
        big.apply_metrics({"step": i, "version": i, "values": {"mean_return_100": float(i)}})
    steps = big.snapshot()["curve"]["step"]
    assert len(steps) <= core.MAX_CURVE_POINTS and steps == sorted(steps) and steps[-1] > 2 * core.MAX_CURVE_POINTS


def test_liveliness_rounds_and_run_state():
    state = MonitorState(run="r")
    assert state.run_state() == "waiting"
    state.apply_live("optimiser", True)
    state.apply_live("learner", True)
    for w in ("worker-000", "worker-001"):
        state.apply_live("worker", True, w)
    assert state.apply_round(round_msg(3, {"worker-000": [0, 1, 2, 3, 4], "worker-001": [5, 6, 7]}))
    assert not state.apply_round(round_msg(3, {"worker-000": [0, 1, 2, 3, 4], "worker-001": [5, 6, 7]}))  # re-sent
    assert not state.apply_round(round_msg(2, {"worker-000": list(range(8))}))  # older
    s = state.snapshot()
    assert s["state"] == "running" and s["services"] == {"learner": True, "optimiser": True}
    assert s["workers"] == [{"id": "worker-000", "slots": 5}, {"id": "worker-001", "slots": 3}]
    state.apply_live("worker", False, "worker-001")
    assert state.snapshot()["workers"] == [{"id": "worker-000", "slots": 5}]
    for role in ("optimiser", "learner"):
        state.apply_live(role, False)
    state.apply_live("worker", False, "worker-000")
    assert state.run_state() == "ended"
    state.apply_distribution(distribution(step=8192, epoch=3, phase="finished", components=four_components()))
    assert state.run_state() == "finished"


def test_live_keys_and_discovery():
    assert parse_live_key("coaegis/run-1/live/learner/1f2e3d4c") == ("run-1", "learner", None)
    assert parse_live_key("coaegis/run-1/live/learner") is None  # (the token carries the incarnation)
    assert parse_live_key("coaegis/run-1/live/worker/w-3") == ("run-1", "worker", "w-3")
    assert parse_live_key("coaegis/run-1/learner/metrics") is None
    assert parse_live_key("other/run-1/live/learner/1f2e3d4c") is None
    state = MonitorState()
    state.see_token("a", "coaegis/a/live/learner/1f2e3d4c", True)
    state.see_token("b", "coaegis/b/live/optimiser", True)
    state.see_token("b", "coaegis/b/live/optimiser", False)
    assert state.live_runs() == ["a"]


def test_discovery_refuses_to_guess_between_several_live_runs():
    with pytest.raises(MonitorError, match="--connect ENDPOINT"):
        LiveSource()
    clock = [0.0]
    source = LiveSource(connect=["tcp/127.0.0.1:9"], settle_s=0.25, clock=lambda: clock[0])
    state = source.new_state()
    source._discover(state, clock[0])
    assert "no live run" in state.note and source.run is None
    state.see_token("run-a", "coaegis/run-a/live/optimiser", True)
    state.see_token("run-b", "coaegis/run-b/live/learner/1f2e3d4c", True)
    source._discover(state, 0.1)  # the set just changed: wait for it to settle
    with pytest.raises(MonitorError, match=r"2 runs are live \(run-a, run-b\): choose one with --run"):
        source._discover(state, 0.5)
    with pytest.raises(ValueError):
        LiveSource(connect=["tcp/127.0.0.1:9"], run="bad/run")


def test_snapshot_is_strict_json():
    state = MonitorState(run="r", total_steps=8192)
    state.apply_distribution(distribution(components=four_components()))
    state.apply_metrics({"step": 10, "version": 1, "values": {"mean_return_100": float("nan"), "steps_per_s": 5.0}})
    text = to_json(state.snapshot())
    back = json.loads(text)
    assert back["status"]["n_live"] == 4 and "NaN" not in text and "Infinity" not in text
    assert back["metrics"] == {"steps_per_s": 5.0}


# --- the terminal view -------------------------------------------------------------------------

def test_tui_render_shows_the_state():
    state = MonitorState(run="smd-gmm-s0-x", total_steps=16384)
    state.apply_live("optimiser", True)
    state.apply_live("learner", True)
    state.apply_live("worker", True, "worker-000")
    state.apply_round(round_msg(4, {"worker-000": list(range(8))}))
    state.apply_metrics(metrics(8192, -321.5, sps=1500.0))
    state.apply_prunes(prune_history([{"step": 4096, "version": 2, "pruned": [1], "survivors": [0, 2, 3],
                                       "eval_returns": {},
                                       "components": [{"id": 2, "mean": -10.0, "sem": 1.5, "diff_mean": 0.0,
                                                       "diff_sem": None, "decision": "best"},
                                                      {"id": 1, "mean": -30.25, "sem": 2.0, "diff_mean": -20.25,
                                                       "diff_sem": 0.5, "decision": "pruned"}]}]))
    state.apply_distribution(distribution(step=8192, epoch=4, phase="codesign", components=four_components(pruned=(1,)),
                                          n_prunes=1, designs=[{"design": [0.25, -0.5], "return": -12.0, "component": 0,
                                                    "epoch": 4}],
                                          postponed_prunes=[{"step": 6144, "version": 3, "survival": {"0": 0.0},
                                                             "length_share": {"0": 0.25},
                                                             "best_length_share": 0.25, "needed": 0.5,
                                                             "eval_returns": {"0": -50.0}},
                                                            {"step": 7168, "version": 4, "survival": {"0": 1.0},
                                                             "length_share": {"0": 1.0},
                                                             "best_length_share": 1.0, "needed": 0.0,
                                                             "best_return": -996.0, "needed_return": 0.0,
                                                             "reason": "the best component returned -996.0 on "
                                                                       "average, 0.0 needed",
                                                             "eval_returns": {"0": -996.0}}]))
    text = render(state.snapshot(), width=120)
    lines = text.splitlines()
    assert all(len(line) <= 120 for line in lines)
    assert "run smd-gmm-s0-x" in lines[0] and "running" in lines[0]
    assert "step 8,192 / 16,384" in text and "50.0%" in text and "[" + "#" * 15 + "." * 15 + "]" in text
    assert "phase co-design" in text and "1,500 steps/s" in text and "-321.50" in text
    assert "worker-000 (8 slots)" in text and "optimiser up" in text
    assert "components: 3 live of 4" in text and "k [N/m]" in text and "c [N s/m]" in text
    row1 = next(line for line in lines if re.match(r"\s+1\s+no\s", line))
    assert row1.rstrip().endswith("4,096") and "-0.5" in row1
    assert "step 4,096 (v2): pruned [1] -> survivors [0, 2, 3]" in text
    assert "c2   -10.0 ± 1.5  best" in text and "c1   -30.2 ± 2.0  vs best -20.2 ± 0.5  pruned" in text
    assert "best at k=+0.25, c=-0.5" in text
    # a record from before prune_min_return has no reason: its rule was the length
    assert ("step 6,144 (v3): prune postponed, evaluation episodes lasted at most 25% of the limit on average, "
            "50% needed") in text
    assert "step 7,168 (v4): prune postponed, the best component returned -996.0 on average, 0.0 needed" in text
    narrow = render(state.snapshot(), width=40)
    assert max(len(line) for line in narrow.splitlines()) <= 40
    assert progress_bar(None, 4) == "[????]" and progress_bar(1.5, 4).startswith("[####]")


# --- replay ------------------------------------------------------------------------------------

def write_run(run_dir: Path) -> None:
    states = [distribution(step=0, components=four_components()),
              distribution(step=4096, epoch=2, phase="codesign", components=four_components()),
              distribution(step=4096, epoch=3, phase="codesign", components=four_components(pruned=(1, 2))),
              distribution(step=8192, epoch=3, phase="finished", components=four_components(pruned=(1, 2)))]
    run_dir.mkdir(parents=True)
    (run_dir / "distribution.jsonl").write_text("".join(json.dumps(s) + "\n" for s in states) + '{"step": 81')
    rows = "".join(f"{s},{-100 + i},1000\n" for i, s in enumerate(range(2048, 8193, 2048)))
    (run_dir / "metrics.csv").write_text("step,mean_return_100,steps_per_s\n" + rows)
    (run_dir / "config.toml").write_text('case = "smd"\ntotal_steps = 8192\n')
    (run_dir / "summary.json").write_text(json.dumps({"run": "replayed", "best_design": {"k": 0.5, "c": 0.5},
                                                      "best_eval_return": -3.0}))


def test_replay_plays_the_run_in_step_order(tmp_path):
    write_run(tmp_path / "run")
    clock = [100.0]
    source = ReplaySource(tmp_path / "run", duration=10.0, clock=lambda: clock[0])
    kinds = [(step, kind) for step, kind, _ in source.events]
    assert kinds == [(0, "distribution"), (2048, "metrics"), (4096, "metrics"), (4096, "distribution"),
                     (4096, "distribution"), (6144, "metrics"), (8192, "metrics"), (8192, "distribution")]
    state = source.new_state()
    assert state.run == "replayed" and state.total_steps == 8192
    source.poll(state)
    assert state.snapshot()["status"]["step"] == 0 and state.snapshot()["status"]["n_live"] == 4
    clock[0] += 5.0  # half way: everything up to step 4096
    source.poll(state)
    s = state.snapshot()
    assert s["status"]["step"] == 4096 and s["status"]["n_live"] == 2 and s["summary"] is None
    clock[0] += 5.0
    source.poll(state)
    s = state.snapshot()
    assert source.done and s["state"] == "finished" and s["summary"]["best_eval_return"] == -3.0
    assert s["curve"]["step"] == [2048, 4096, 6144, 8192]
    assert timeline([], []) == []


# --- the web side, without a network ---------------------------------------------------------

def test_frame_hub_drops_old_frames_for_a_slow_client_only():
    async def scenario():
        hub = FrameHub(queue_size=2)
        slow, fast = hub.register(), hub.register()
        for i in range(10):
            hub.publish(f"frame {i}")
            assert fast.get_nowait() == f"frame {i}"  # a client that keeps up sees every frame
        assert slow.qsize() == 2 and [slow.get_nowait(), slow.get_nowait()] == ["frame 8", "frame 9"]
        assert hub.dropped == 8
        late = hub.register()
        assert late.get_nowait() == "frame 9"  # a new client gets the current frame at once
        hub.unregister(slow)
        hub.publish("frame 10")
        assert slow.empty() and len(hub.clients) == 2

    asyncio.run(scenario())


def test_monitor_never_publishes():
    """The monitor's code declares no publisher, queryable or liveliness token and puts nothing."""
    forbidden = re.compile(r"\.put\(|put_bytes|declare_publisher|declare_queryable|\.queryable\(|declare_token|"
                           r"\.reply\(")
    offenders = [f"{p.name}: {m.group(0)}" for p in MONITOR.glob("*.py") for m in forbidden.finditer(p.read_text())]
    assert not offenders


def test_page_loads_only_its_own_files():
    html = (MONITOR / "static" / "index.html").read_text()
    refs = re.findall(r'(?:src|href)="([^"]+)"', html)
    assert refs and all(r.startswith("/static/") or r.startswith("data:") for r in refs), refs
    for ref in refs:
        if ref.startswith("/static/"):
            assert (MONITOR / ref.removeprefix("/")).stat().st_size > 0
    js = (MONITOR / "static" / "app.js").read_text()
    assert not re.search(r"https?://", js)
    assert (MONITOR / "static" / "vendor" / "chart.js-LICENSE.md").read_text().startswith("The MIT License")
    import tomllib

    data = tomllib.loads((MONITOR.parents[1] / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]
    assert set(data["coaegis.services.monitor.static"]) == {"*.html", "*.js", "*.css"}  # every file the page loads
    assert data["coaegis.services.monitor.static.vendor"] == ["*"]
