"""Deterministic even splits of slots (or evaluation items) over workers."""

from __future__ import annotations

import numpy as np


def assign_slots(workers: list[str], n_items: int) -> dict[str, np.ndarray]:
    """Contiguous blocks of item ids 0..n_items-1 over the sorted workers. Block sizes differ by
    at most one, the first workers take the remainder, and workers beyond n_items get none."""
    if not workers:
        raise ValueError("no workers to assign to")
    workers = sorted(workers)[:max(n_items, 1)]
    base, extra = divmod(n_items, len(workers))
    out, start = {}, 0
    for i, w in enumerate(workers):
        size = base + (1 if i < extra else 0)
        out[w] = np.arange(start, start + size, dtype=np.int32)
        start += size
    return out
