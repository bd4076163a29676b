"""What a prune decision rests on, per component: its evaluation returns, their mean and standard
error, and its paired difference against the best component.

The evaluation gives every live component N_eval designs, and the j-th design of each meets the
same episode seed j (common random numbers). So the difference of two components' returns
episode by episode cancels the episode's own difficulty, and its standard error says whether
the ranking the prune acts on is resolved, or is a coin toss.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import numpy as np


def _sem(x: np.ndarray) -> float | None:
    return float(x.std(ddof=1) / math.sqrt(x.size)) if x.size >= 2 else None


def component_records(returns: Mapping[int, np.ndarray], pruned: list[int]) -> list[dict]:
    """One record per evaluated component, best first: {"id", "returns", "mean", "sem",
    "diff_mean", "diff_sem" (paired, against the best; 0 and None for the best itself),
    "decision" ("best", "survived" or "pruned")}. Every returns array has the same length,
    entry j of each from episode seed j. NaN returns (a failed episode) make the mean NaN."""
    arrays = {int(c): np.asarray(r, dtype=np.float64) for c, r in returns.items()}
    lengths = {a.size for a in arrays.values()}
    if len(lengths) > 1:
        raise ValueError(f"paired returns need one length for every component, got {sorted(lengths)}")
    means = {c: float(a.mean()) for c, a in arrays.items()}
    order = sorted(arrays, key=lambda c: (-means[c] if math.isfinite(means[c]) else math.inf, c))
    best = order[0]
    out = []
    for c in order:
        diff = arrays[c] - arrays[best]
        decision = "best" if c == best else ("pruned" if c in pruned else "survived")
        out.append({"id": c, "returns": arrays[c].tolist(), "mean": means[c], "sem": _sem(arrays[c]),
                    "diff_mean": float(diff.mean()), "diff_sem": None if c == best else _sem(diff),
                    "decision": decision})
    return out


def ranked(returns: Mapping[int, np.ndarray]) -> list[int]:
    """Component ids best first by mean return, as GaussianMixture.prune ranks them (NaN last,
    ties to the lower id)."""
    means = {int(c): float(np.mean(r)) for c, r in returns.items()}
    return sorted(means, key=lambda c: (-means[c] if math.isfinite(means[c]) else math.inf, c))


def unresolved_pairs(returns: Mapping[int, np.ndarray], n_drop: int, z: float, margin: float) -> list[tuple[int, int]]:
    """The (survivor, pruned) pairs a prune of the `n_drop` worst components would decide without
    the evidence for it. A pair is resolved when the paired difference's interval mean ± z s.e.
    excludes zero (the two are separated), or lies inside ±margin (they are equivalent, and the
    prune may go by the means). With fewer than two episodes nothing is resolved."""
    order = ranked(returns)
    if n_drop <= 0:
        return []
    survivors, pruned = order[:len(order) - n_drop], order[len(order) - n_drop:]
    arrays = {int(c): np.asarray(r, dtype=np.float64) for c, r in returns.items()}
    open_pairs = []
    for s in survivors:
        for p in pruned:
            if np.isfinite(arrays[s]).all() and not np.isfinite(arrays[p]).all():
                continue  # an episode of the pruned one failed: it ranks last whatever the others do
            diff = arrays[s] - arrays[p]
            if diff.size < 2 or not np.isfinite(diff).all():
                open_pairs.append((s, p))
                continue
            mean, half = float(diff.mean()), z * float(diff.std(ddof=1) / math.sqrt(diff.size))
            separated = mean - half > 0
            equivalent = -margin < mean - half and mean + half < margin
            if not (separated or equivalent):
                open_pairs.append((s, p))
    return open_pairs
