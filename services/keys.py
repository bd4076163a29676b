"""Every Zenoh key expression coaegis uses, in one place.

All keys live under ``coaegis/<run-id>/``; a run id is one key chunk (no '/', '*', '$', '?', '#').
See docs/architecture.md for who puts, subscribes and queries each one.
"""

from __future__ import annotations

import re

ROOT = "coaegis"
_CHUNK = re.compile(r"^[A-Za-z0-9_.\-]{1,64}$")


def check_chunk(value: str, what: str) -> str:
    """Run and worker ids become key chunks; reject anything that would change a key's meaning."""
    if not _CHUNK.match(value):
        raise ValueError(f"{what} {value!r}: use 1-64 characters from A-Z a-z 0-9 _ . -")
    return value


class Keys:
    """Key expressions of one run."""

    def __init__(self, run_id: str):
        self.run = check_chunk(run_id, "run id")
        base = f"{ROOT}/{self.run}"
        self.base = base
        # learner -> workers: policy weights of each version, then the round plan (allocation, slots, steps)
        self.weights = f"{base}/learner/weights"
        self.round = f"{base}/learner/round"
        # learner -> anyone: per-update metrics
        self.metrics = f"{base}/learner/metrics"
        # learner -> all services: stop at the end of the run (or on failure)
        self.control = f"{base}/learner/control"
        # optimiser -> workers, learner, monitor: design allocation of every env slot
        self.allocation = f"{base}/optimiser/allocation"
        # optimiser -> monitor (put, and queryable for late subscribers): mixture state
        self.distribution = f"{base}/optimiser/distribution"
        # optimiser -> monitor (queryable): every prune record so far, which the states only count
        self.prunes = f"{base}/optimiser/prunes"
        # optimiser -> workers: evaluation requests (deterministic policy)
        self.eval_request = f"{base}/optimiser/eval/request"
        # learner -> optimiser (queries): allocation for a policy version; end-of-run report
        self.rpc_allocation = f"{base}/optimiser/rpc/allocation"
        self.rpc_finish = f"{base}/optimiser/rpc/finish"
        # liveliness tokens
        self.live_prefix = f"{base}/live"
        self.live_workers = f"{base}/live/worker/*"
        self.live_learners = f"{base}/live/learner/*"  # one token per learner process: live/learner/<incarnation>
        self.live_optimiser = f"{base}/live/optimiser"
        self.live_any_run = f"{ROOT}/*/live/**"
        # workers -> learner / optimiser
        self.fragments = f"{base}/worker/*/fragment"
        self.episodes = f"{base}/worker/*/episode"
        self.eval_results = f"{base}/worker/*/eval"
        # a crashing worker -> learner: its error and traceback (the learner stops the run when
        # the same error recurs: a deterministic bug that restarts would only repeat)
        self.crashes = f"{base}/worker/*/crash"

    def live_worker(self, worker: str) -> str:
        return f"{self.base}/live/worker/{check_chunk(worker, 'worker id')}"

    def live_learner(self, incarnation: str) -> str:
        """The learner's token carries its incarnation: workers follow only a learner that is live."""
        return f"{self.base}/live/learner/{check_chunk(incarnation, 'learner incarnation')}"

    @staticmethod
    def incarnation_from_key(key: str) -> str | None:
        """'coaegis/<run>/live/learner/<incarnation>' -> '<incarnation>' (None for any other key)."""
        parts = key.split("/")
        return parts[4] if len(parts) == 5 and parts[2] == "live" and parts[3] == "learner" else None

    def fragment(self, worker: str) -> str:
        return f"{self.base}/worker/{worker}/fragment"

    def episode(self, worker: str) -> str:
        return f"{self.base}/worker/{worker}/episode"

    def crash(self, worker: str) -> str:
        return f"{self.base}/worker/{worker}/crash"

    def eval_result(self, worker: str) -> str:
        return f"{self.base}/worker/{worker}/eval"

    @staticmethod
    def worker_from_key(key: str) -> str:
        """'coaegis/<run>/live/worker/<w>' or '.../worker/<w>/<kind>' -> '<w>'."""
        parts = key.split("/")
        if len(parts) >= 5 and parts[2] == "live" and parts[3] == "worker":
            return parts[4]
        if len(parts) >= 4 and parts[2] == "worker":
            return parts[3]
        raise ValueError(f"not a worker key: {key}")

    @staticmethod
    def run_from_key(key: str) -> str:
        return key.split("/")[1]
