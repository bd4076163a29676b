"""The monitor's pure core: decoded bus events in, one JSON-able snapshot out.

`MonitorState` takes what the Zenoh shell (or a replay of a run directory) hands it — decoded
`distribution`, `prune_history`, `metrics` and `round` messages and liveliness changes — and
keeps only what a view needs: the latest distribution state (with 1σ/2σ ellipses of every
component projected onto every pair of design parameters), every prune record (a state only
counts them: the shell asks the optimiser for those it lacks), a bounded window of recently
sampled designs, the reward curve, the live services and the slots each worker holds.
`snapshot()` returns plain dicts, lists, numbers and strings, so the web page, the terminal
view and tests all read the same thing. No network, no threads, no clock of its own (times
are passed in).
"""

from __future__ import annotations

import math
from collections import deque
from typing import Any

import numpy as np

PHASE_LABELS = {"freeze": "warm start (freeze)", "codesign": "co-design", "final": "final phase: one design",
                "evaluating": "evaluating", "finished": "finished"}
FINAL_SOURCE_LABELS = {"mean": "the survivor's mean", "chosen": "the chosen design"}
_PHASE_RANK = {"freeze": 0, "codesign": 0, "final": 0, "evaluating": 1, "finished": 2}
ELLIPSE_POINTS = 48
MAX_DESIGNS = 1500
DESIGN_EPOCHS = 4  # sampled designs of this many most recent epochs are shown
MAX_CURVE_POINTS = 4000


def ellipse(mean2: np.ndarray, cov2: np.ndarray, sigma: float, n: int = ELLIPSE_POINTS) -> list[list[float]]:
    """The closed `sigma`-σ contour of a 2-D Gaussian (n+1 points, the first repeated last).
    A singular covariance gives a segment or a point, never NaN."""
    w, v = np.linalg.eigh(0.5 * (cov2 + cov2.T))
    radii = np.sqrt(np.clip(w, 0.0, None))
    t = np.linspace(0.0, 2.0 * math.pi, n + 1)
    circle = np.stack([np.cos(t), np.sin(t)])  # 2 x (n+1)
    pts = mean2[:, None] + sigma * (v * radii) @ circle
    return np.round(pts.T, 9).tolist()


def state_key(dist: dict) -> tuple[int, int, int]:
    """Order of distribution states within a run: a query reply racing a newer put must not win."""
    return int(dist["step"]), int(dist["epoch"]), _PHASE_RANK.get(dist["phase"], 0)


def _finite(x: Any) -> float | None:
    try:
        x = float(x)
    except (TypeError, ValueError):
        return None
    return x if math.isfinite(x) else None


def final_design_of(dist: dict | None) -> dict | None:
    """The one design the final phase trains on (final_phase fix or choose) in a distribution
    state, named and labelled, or None. A line replayed from distribution.jsonl is not validated
    like a bus message, so anything malformed gives None rather than a wrong number."""
    final = dist.get("final_design") if isinstance(dist, dict) else None
    if not isinstance(final, dict) or final.get("source") not in FINAL_SOURCE_LABELS:
        return None
    names = list((dist.get("space") or {}).get("names") or [])
    design = [_finite(x) for x in final.get("design") or []]
    if len(design) != len(names) or None in design or _finite(final.get("since_step")) is None:
        return None
    return {"design": design, "named": dict(zip(names, design)), "source": final["source"],
            "source_label": FINAL_SOURCE_LABELS[final["source"]], "since_step": int(final["since_step"])}


class MonitorState:
    """Everything a monitor shows about one run, built from events; see module doc."""

    def __init__(self, run: str | None = None, total_steps: int | None = None, source: str = "live"):
        self.run = run
        self.total_steps = total_steps
        self.source = source  # "live" | "replay"
        self.seq = 0  # bumped on every change; views redraw when it moves
        self.dist: dict | None = None
        self._dist_key: tuple | None = None
        self._prunes: dict[int, dict] = {}  # prune records by index
        self.designs: deque[dict] = deque(maxlen=MAX_DESIGNS)
        self.curve_step: list[int] = []
        self.curve_return: list[float] = []
        self._curve_stride = 1
        self._curve_pending = 0
        self.metrics: dict[str, float] = {}
        self.metrics_step = 0
        self.metrics_version = 0
        self.services: dict[str, bool] = {}  # "learner" / "optimiser" -> alive
        self.workers: dict[str, bool] = {}  # worker id -> alive
        self.slots: dict[str, int] = {}  # worker id -> slots in the last round
        self.round_version: int | None = None
        self.runs_seen: dict[str, set[str]] = {}  # run id -> live token keys (discovery)
        self.summary: dict | None = None
        self.note = ""
        self.rejected: dict[str, int] = {}
        self.updated_at: float | None = None
        self.stale_states = 0  # distribution states ignored as older than the one shown

    # --- events ----------------------------------------------------------------------------
    def _changed(self, now: float | None) -> None:
        self.seq += 1
        if now is not None:
            self.updated_at = now

    def apply_distribution(self, dist: dict, now: float | None = None) -> bool:
        """A decoded `distribution` message (or a state of distribution.jsonl, common/distribution_log).
        Older states than the one shown are ignored, and so is the same state twice (a query reply
        equal to a put)."""
        key = state_key(dist)
        if self._dist_key is not None and (key < self._dist_key or (key == self._dist_key and dist == self.dist)):
            self.stale_states += key < self._dist_key
            return False
        self.dist, self._dist_key = dist, key
        for d in dist.get("recent_designs") or []:
            design = [float(x) for x in d.get("design", [])]
            ret = _finite(d.get("return"))
            if ret is None or not all(math.isfinite(x) for x in design):
                continue
            self.designs.append({"design": design, "return": ret, "component": int(d.get("component", -1)),
                                 "epoch": int(d.get("epoch", 0))})
        self._changed(now)
        return True

    def apply_prunes(self, records: list[dict], now: float | None = None) -> bool:
        """Prune records ({"index", "step", "pruned", "survivors", ...}: a prune_history reply, or
        records of distribution.jsonl); those already held are ignored. True when one was new."""
        new = [r for r in records if int(r["index"]) not in self._prunes]
        for r in new:
            self._prunes[int(r["index"])] = r
        if new:
            self._changed(now)
        return bool(new)

    @property
    def prune_history(self) -> list[dict]:
        """The prune records held, from the first up to the first one missing."""
        out = []
        while len(out) in self._prunes:
            out.append(self._prunes[len(out)])
        return out

    def prunes_missing(self) -> bool:
        """The latest state counts prunes whose records are not all held."""
        return self.dist is not None and int(self.dist.get("n_prunes", 0)) > len(self.prune_history)

    def apply_metrics(self, msg: dict, now: float | None = None) -> bool:
        """A decoded `metrics` message {step, version, values}; repeated or older steps are ignored."""
        step = int(msg["step"])
        if self.curve_step and step <= self.curve_step[-1]:
            return False
        values = {k: float(v) for k, v in msg["values"].items() if _finite(v) is not None}
        self.metrics, self.metrics_step, self.metrics_version = values, step, int(msg.get("version", 0))
        ret = values.get("mean_return_100")
        if ret is not None:
            self._curve_pending += 1
            if self._curve_pending >= self._curve_stride:
                self._curve_pending = 0
                self.curve_step.append(step)
                self.curve_return.append(ret)
            if len(self.curve_step) > MAX_CURVE_POINTS:  # keep the curve bounded: halve its density
                self.curve_step, self.curve_return = self.curve_step[::2], self.curve_return[::2]
                self._curve_stride *= 2
        self._changed(now)
        return True

    def apply_live(self, role: str, alive: bool, worker: str | None = None, now: float | None = None) -> bool:
        """A liveliness token of this run appeared or went: role learner / optimiser / worker."""
        if role == "worker":
            if worker is None:
                return False
            self.workers[worker] = alive
            if not alive:
                self.slots.pop(worker, None)
        else:
            self.services[role] = alive
        self._changed(now)
        return True

    def apply_round(self, msg: dict, now: float | None = None) -> bool:
        """A decoded `round` message: only the slot assignment (slots per worker) is kept."""
        version = int(msg["version"])
        if self.round_version is not None and version < self.round_version:
            return False
        slots = {w: int(len(ids)) for w, ids in msg["assignment"].items()}
        if version == self.round_version and slots == self.slots:
            return False  # a re-sent round
        self.round_version, self.slots = version, slots
        self._changed(now)
        return True

    def apply_summary(self, summary: dict, now: float | None = None) -> bool:
        if summary == self.summary:
            return False
        self.summary = summary
        self._changed(now)
        return True

    def set_note(self, note: str, now: float | None = None) -> None:
        if note != self.note:
            self.note = note
            self._changed(now)

    def set_rejected(self, counts: dict[str, int], now: float | None = None) -> None:
        if counts != self.rejected:
            self.rejected = dict(counts)
            self._changed(now)

    # --- discovery -------------------------------------------------------------------------
    def see_token(self, run: str, key: str, alive: bool) -> None:
        """Discovery: a liveliness token of any run (`coaegis/<run>/live/...`)."""
        tokens = self.runs_seen.setdefault(run, set())
        (tokens.add if alive else tokens.discard)(key)

    def live_runs(self) -> list[str]:
        return sorted(r for r, tokens in self.runs_seen.items() if tokens)

    # --- the snapshot ----------------------------------------------------------------------
    @property
    def step(self) -> int:
        return max(self.metrics_step, int(self.dist["step"]) if self.dist else 0)

    def run_state(self) -> str:
        if self.dist is not None and self.dist["phase"] == "finished":
            return "finished"
        if self.summary is not None:
            return "finished"
        anyone = [*self.services.values(), *self.workers.values()]
        if not anyone and self.dist is None and not self.metrics:
            return "waiting"
        if anyone and not any(anyone):
            return "ended"
        return "running"

    def _components(self) -> list[dict]:
        if self.dist is None:
            return []
        out = []
        for c in self.dist["components"]:
            cov = np.asarray(c.get("cov", []), dtype=np.float64)
            std = np.sqrt(np.clip(np.diag(cov), 0.0, None)).tolist() if cov.ndim == 2 and cov.size else []
            out.append({"id": int(c["id"]), "live": bool(c.get("live", True)), "mean": [float(x) for x in c["mean"]],
                        "std": std, "pruned_at": c.get("pruned_at")})
        return out

    def _pairs(self) -> list[dict]:
        """Every (x, y) pair of design parameters with each component's 1σ and 2σ projections."""
        if self.dist is None:
            return []
        space = self.dist["space"]
        names, units = list(space["names"]), list(space.get("units") or [""] * len(space["names"]))
        lower, upper = space["lower"], space["upper"]
        d = len(names)
        pairs = []
        # lower triangle of the pairwise grid: x = parameter j, y = parameter i > j (one panel for d = 2)
        index_pairs = [(j, i) for i in range(1, d) for j in range(i)] if d >= 2 else [(0, 0)]
        for xi, yi in index_pairs:
            comps = []
            for c in self.dist["components"]:
                mean = np.asarray(c["mean"], dtype=np.float64)
                cov = np.asarray(c.get("cov") or np.zeros((d, d)), dtype=np.float64).reshape(d, d)
                idx = [xi, yi]
                m2, c2 = mean[idx], cov[np.ix_(idx, idx)]
                comps.append({"id": int(c["id"]), "live": bool(c.get("live", True)), "pruned_at": c.get("pruned_at"),
                              "mean": m2.tolist(), "sigma1": ellipse(m2, c2, 1.0), "sigma2": ellipse(m2, c2, 2.0)})
            pairs.append({"x": xi, "y": yi, "x_name": names[xi], "y_name": names[yi], "x_unit": units[xi],
                          "y_unit": units[yi], "x_range": [lower[xi], upper[xi]], "y_range": [lower[yi], upper[yi]],
                          "components": comps})
        return pairs

    def _recent_designs(self) -> list[dict]:
        if not self.designs:
            return []
        last_epoch = max(d["epoch"] for d in self.designs)
        return [d for d in self.designs if d["epoch"] > last_epoch - DESIGN_EPOCHS]

    def _final_design(self) -> dict | None:
        return final_design_of(self.dist)

    def _phase_label(self) -> str:
        if self.dist is None:
            return "waiting"
        phase, final = self.dist["phase"], self._final_design()
        if phase == "final" and final is not None:
            return f"final phase: {final['source_label']}"
        return PHASE_LABELS.get(phase, phase)

    def snapshot(self) -> dict:
        dist = self.dist
        designs = self._recent_designs()
        returns = np.array([d["return"] for d in designs]) if designs else np.zeros(0)
        rng = [float(np.percentile(returns, 5)), float(np.percentile(returns, 95))] if returns.size else None
        components = self._components()
        # live tokens, plus workers the last round assigned whose token we have not seen go
        live_workers = sorted({w for w, a in self.workers.items() if a}
                              | {w for w in self.slots if self.workers.get(w, True)})
        step = self.step
        return {
            "seq": self.seq,
            "run": self.run,
            "source": self.source,
            "state": self.run_state(),
            "note": self.note,
            "updated_at": self.updated_at,
            "status": {
                "step": step,
                "total_steps": self.total_steps,
                "progress": (min(step / self.total_steps, 1.0) if self.total_steps else None),
                "version": max(self.metrics_version, int(dist["version"]) if dist else 0),
                "phase": dist["phase"] if dist else None,
                "phase_label": self._phase_label(),
                "mode": dist["mode"] if dist else None,
                "epoch": int(dist["epoch"]) if dist else None,
                "n_updates": int(dist["n_updates"]) if dist else None,
                "distribution_step": int(dist["step"]) if dist else None,
                "steps_per_s": self.metrics.get("steps_per_s"),
                "mean_return_100": self.metrics.get("mean_return_100"),
                "n_components": len(components),
                "n_live": sum(c["live"] for c in components),
                "n_prunes": int(dist.get("n_prunes", 0)) if dist else 0,
            },
            "services": {"learner": self.services.get("learner"), "optimiser": self.services.get("optimiser")},
            "workers": [{"id": w, "slots": self.slots.get(w, 0)} for w in live_workers],
            "space": ({"names": list(dist["space"]["names"]), "units": list(dist["space"].get("units") or []),
                       "lower": list(dist["space"]["lower"]), "upper": list(dist["space"]["upper"])}
                      if dist else None),
            "components": components,
            "pairs": self._pairs(),
            "designs": designs,
            "return_range": rng,
            "ranking": list(dist.get("ranking") or []) if dist else [],
            "final_design": self._final_design(),
            "prune_events": self.prune_history,
            "postponed_prunes": list(dist.get("postponed_prunes") or []) if dist else [],
            "curve": {"step": list(self.curve_step), "mean_return_100": list(self.curve_return)},
            "metrics": dict(self.metrics),
            "summary": self.summary,
            "live_runs": self.live_runs(),
            "rejected": dict(self.rejected),
            "stale_states": self.stale_states,
        }
