"""Maps of the glider's flight-physics metrics over the design space (performance.design_metrics),
as a pure function: metrics in, a matplotlib Figure out."""

from __future__ import annotations

import numpy as np
from matplotlib.figure import Figure

from common.cases.glider.performance import METRICS


def metric_maps(rows: list[dict], metrics: tuple[str, ...] = tuple(METRICS), columns: int = 4) -> Figure:
    """One panel per metric over (S_ref, AR), a grid of designs as design_metrics returns them
    (missing values blank)."""
    s_values = sorted({r["s_ref"] for r in rows})
    ar_values = sorted({r["aspect_ratio"] for r in rows})
    index = {(r["s_ref"], r["aspect_ratio"]): r for r in rows}
    n_rows = -(-len(metrics) // columns)
    fig = Figure(figsize=(3.6 * columns, 3.0 * n_rows), layout="constrained")
    for k, name in enumerate(metrics):
        ax = fig.add_subplot(n_rows, columns, k + 1)
        grid = np.array([[index[(s, a)][name] if index.get((s, a), {}).get(name) is not None else np.nan
                          for s in s_values] for a in ar_values], dtype=float)
        image = ax.pcolormesh(s_values, ar_values, grid, shading="nearest", cmap="viridis")
        fig.colorbar(image, ax=ax, label=METRICS[name])
        ax.set_title(name.replace("_", " "), fontsize=9)
        ax.set_xlabel("S_ref (m^2)", fontsize=8)
        ax.set_ylabel("aspect ratio", fontsize=8)
        ax.tick_params(labelsize=7)
    return fig
