"""What each prune of a co-design run decided on: every component's evaluation mean with ±1 and
±2 standard-error bars, its paired difference to the best, and the decision."""

from __future__ import annotations

import numpy as np
from matplotlib.figure import Figure

from coaegis.services.report.figures import COMPONENT_COLOURS, DPI, _footer
from coaegis.services.report.data import RunData

DECISION_MARKERS = {"best": "*", "survived": "o", "pruned": "x"}


def prune_events_with_records(run: RunData) -> list[dict]:
    return [e for e in run.prunes if e.get("components")]


def prune_figure(run: RunData) -> Figure:
    """One panel per prune: left, the components' evaluation means ± s.e.; right, the paired
    differences to the best ± s.e. (a bar that crosses zero: the ranking against the best is
    not resolved by the evaluation's episodes)."""
    events = prune_events_with_records(run)
    if not events:
        raise ValueError(f"{run.run_id}: no prune with per-component records")
    fig = Figure(figsize=(10.0, 1.2 + 2.6 * len(events)), dpi=DPI)
    gs = fig.add_gridspec(len(events), 2, left=0.08, right=0.98, bottom=0.9 / (1.2 + 2.6 * len(events)),
                          top=1 - 0.7 / (1.2 + 2.6 * len(events)), hspace=0.6, wspace=0.25)
    for row, event in enumerate(events):
        records = event["components"]
        for col, (key, err, title) in enumerate((("mean", "sem", "evaluation mean"),
                                                 ("diff_mean", "diff_sem", "paired difference to the best"))):
            ax = fig.add_subplot(gs[row, col])
            for x, r in enumerate(records):
                colour = COMPONENT_COLOURS[int(r["id"]) % len(COMPONENT_COLOURS)]
                y, e = r[key], r[err]
                if e is not None and np.isfinite(e):
                    ax.errorbar([x], [y], yerr=[[2 * e], [2 * e]], color=colour, alpha=0.35, capsize=2, lw=1)
                    ax.errorbar([x], [y], yerr=[[e], [e]], color=colour, capsize=4, lw=2)
                ax.plot([x], [y], DECISION_MARKERS.get(r["decision"], "o"), color=colour, ms=10 if
                        r["decision"] == "best" else 7, mew=2)
            if col == 1:
                ax.axhline(0.0, color="0.4", lw=0.8)
            ax.set_xticks(range(len(records)), [f"c{r['id']}\n{r['decision']}" for r in records], fontsize=7)
            ax.set_title(f"step {int(event['step']):,}: {title} (n = {len(records[0]['returns'])} episodes)",
                         fontsize=9)
            ax.grid(True, axis="y", alpha=0.3)
    fig.suptitle(f"{run.run_id}: prune decisions — bars ±1 s.e. (dark) and ±2 s.e. (light); ★ best, "
                 "○ survived, × pruned", fontsize=10)
    _footer(fig, f"run: {run.label}")
    return fig
