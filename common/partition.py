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


def rebalance(previous: dict[str, np.ndarray], workers: list[str], n_items: int) -> dict[str, np.ndarray]:
    """A sticky assignment: every live worker keeps what it had, as far as balance allows.

    Items of workers that are gone (or never assigned) go to the least-loaded live workers;
    then items move from workers above ceil(n/k) to workers below floor(n/k) (a new worker),
    highest ids first. Deterministic: ties break by worker id. Block sizes end up differing
    by at most one, like `assign_slots`, but far fewer items move when one worker comes or goes.
    """
    live = sorted(workers)
    if not live:
        raise ValueError("no workers to assign to")
    if not any(len(previous.get(w, ())) for w in live):
        return assign_slots(live, n_items)
    held = {w: sorted(int(i) for i in previous.get(w, ())) for w in live}
    taken = {i for items in held.values() for i in items}
    orphans = [i for i in range(n_items) if i not in taken]
    for i in orphans:
        w = min(live, key=lambda w: (len(held[w]), w))
        held[w].append(i)
    low, high = n_items // len(live), -(-n_items // len(live))
    while True:
        donor = max(live, key=lambda w: (len(held[w]), w))
        taker = min(live, key=lambda w: (len(held[w]), w))
        if len(held[donor]) <= high and len(held[taker]) >= low:
            break
        if len(held[donor]) - len(held[taker]) <= 1:
            break
        held[taker].append(held[donor].pop(held[donor].index(max(held[donor]))))
    return {w: np.array(sorted(items), np.int32) for w, items in held.items() if items}
