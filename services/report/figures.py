"""Paper-style figures of finished runs, as pure functions: loaded data in, a matplotlib Figure out.

Figures are built on `matplotlib.figure.Figure` (no pyplot, no global state) and saved with
the Agg renderer at a fixed size (`DPI` and each function's figure size), so the same data give
the same picture. Every axis carries its unit (from the distribution's `space.units`) and
every figure names the run(s) it came from.
"""

from __future__ import annotations

import math
import textwrap
from collections import defaultdict
from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from coaegis.common.config import ConfigError, config_from_dict
from coaegis.services.monitor.core import ellipse, final_design_of
from coaegis.services.report.data import RunData

DPI = 100
REWARD_SIZE = (10.0, 6.0)
LANDSCAPE_SIZE_2D = (8.0, 6.5)
CRITICAL_SIZE = (10.0, 6.0)
LOCUS_SIZE = (8.0, 6.5)
MODE_COLOURS = {"gmm": "#1f77b4", "uniform": "#ff7f0e", "fixed": "#2ca02c"}
COMPONENT_COLOURS = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b", "#e377c2", "#7f7f7f",
                     "#bcbd22", "#17becf"]


def landscape_size(d: int) -> tuple[float, float]:
    """Figure size (inches) of a design landscape over d parameters: one panel, or the pairwise grid."""
    if d <= 2:
        return LANDSCAPE_SIZE_2D
    return (3.6 * (d - 1) + 1.6, 3.3 * (d - 1) + 1.0)


def save(fig: Figure, path: str | Path) -> Path:
    """PNG at exactly figsize x DPI pixels (no tight bounding box)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    FigureCanvasAgg(fig)
    fig.savefig(path, dpi=DPI, format="png")
    return path


def axis_label(name: str, unit: str | None) -> str:
    return f"{name} [{unit}]" if unit else name


FOOTER_POINTS = 7
FOOTER_CHARS_PER_INCH = 17
"""Characters of the footer's 7-point type per inch of figure width: about 0.53 em a character,
rounded down so a line of run ids never runs past the right edge."""


def footer_lines(fig: Figure, text: str) -> list[str]:
    """The footer's text broken into lines that fit the figure's width (at word boundaries)."""
    width = max(20, int(fig.get_figwidth() * FOOTER_CHARS_PER_INCH))
    return textwrap.wrap(text, width=width, break_long_words=False, break_on_hyphens=False) or [""]


def footer_height(fig: Figure, text: str) -> float:
    """Height of the footer as a fraction of the figure's height (line spacing 1.2, margin included)."""
    return (len(footer_lines(fig, text)) * 1.2 * FOOTER_POINTS + 2.0) / (fig.get_figheight() * 72.0)


def _footer(fig: Figure, text: str) -> None:
    fig.text(0.01, 0.005, "\n".join(footer_lines(fig, text)), fontsize=FOOTER_POINTS, color="0.35",
             ha="left", va="bottom", linespacing=1.2)


# --- reward curves ---------------------------------------------------------------------------

SMOOTHING_EPOCHS = 2
"""Outer iterations averaged into each point of the reward curve."""


def smoothing_rounds(run: RunData) -> int:
    """PPO updates per point of the reward curve: whole outer iterations (N_inner updates each).

    gmm and uniform give every slot a new design at each outer iteration, so the episodes of all
    slots start together and most end in the same update; a window of a fixed number of
    episodes (mean_return_100) then alternates between that burst and the few episodes that end
    between bursts, and zigzags with a period of N_inner updates that says nothing about learning.
    A window of whole outer iterations always holds complete bursts."""
    return SMOOTHING_EPOCHS * max(1, int(run.config.get("algorithm", {}).get("n_inner", 1)))


def smoothed_return(episodes: np.ndarray, mean_returns: np.ndarray, window: int) -> np.ndarray:
    """At each update, the mean return of every episode that ended in the last `window` updates:
    the per-update means weighted by their episode counts (an update with no episode weighs
    nothing); NaN while the window holds no episode."""
    counts = np.nan_to_num(np.asarray(episodes, np.float64))
    totals = counts * np.where(counts > 0, np.nan_to_num(np.asarray(mean_returns, np.float64)), 0.0)
    n = np.convolve(counts, np.ones(window))[: counts.size]
    total = np.convolve(totals, np.ones(window))[: counts.size]
    return np.where(n > 0, total / np.maximum(n, 1.0), np.nan)


def run_curve(run: RunData) -> tuple[np.ndarray, np.ndarray] | None:
    """(steps, smoothed return) of one run, or None when its metrics.csv lacks the per-update episode columns.

    The curve ends at the last update that reported an episode. A run stops inside an outer
    iteration, and the episodes begun in it end after the run does, so its last updates report
    none; their windows would hold fewer of the updates between bursts and jump. A fixed-mode
    run ends sooner still, at complete_until."""
    m = run.metrics
    if not all(k in m and m[k].size for k in ("step", "episodes_this_round", "mean_return_round")):
        return None
    counts = np.nan_to_num(np.asarray(m["episodes_this_round"], np.float64))
    y = smoothed_return(counts, m["mean_return_round"], smoothing_rounds(run))
    reported = np.flatnonzero(counts > 0)
    keep = np.isfinite(y) & (np.arange(y.size) <= (reported[-1] if reported.size else -1))
    keep &= m["step"] <= complete_until(run)
    return m["step"][keep], y[keep]


def complete_until(run: RunData) -> float:
    """The last step at which every episode that ends in an update is reported (inf: all of them).

    A worker reports an episode only if it starts with the whole episode limit L left in its
    allocation epoch (see the rollout worker). mode=fixed keeps one epoch for the whole run, so
    an update ending in the run's last L steps per slot misses the short episodes (early crashes)
    begun after the cut-off and reports only the long, high-return ones that began before it:
    the curve would rise over its last updates. In gmm and uniform every epoch is cut the same
    way, and the curve's windows of whole outer iterations hold every epoch's episodes."""
    if run.mode != "fixed":
        return math.inf
    try:
        config = config_from_dict(run.config)
        limit = config.case_spec().episode_steps
    except ConfigError:  # a config this code cannot rebuild: no cut
        return math.inf
    return float(config.algorithm.total_steps - limit * config.algorithm.n_env)  # total_steps is a multiple of n_env


def reward_figure(runs: list[RunData]) -> Figure:
    """Smoothed mean episode return vs steps (run_curve); runs of the same case and mode are
    aggregated over seeds (mean line, ±1 standard deviation band), each mode in its own colour."""
    groups: dict[tuple[str, str], list[tuple[RunData, np.ndarray, np.ndarray]]] = defaultdict(list)
    for run in runs:
        curve = run_curve(run)
        if curve is not None and curve[0].size:
            groups[(run.case, run.mode)].append((run, *curve))
    windows = sorted({smoothing_rounds(r) for ms in groups.values() for r, _, _ in ms})
    footer = f"smoothing: {'/'.join(map(str, windows)) or '?'} PPO updates; runs: " + "; ".join(r.run_id for r in runs)
    fig = Figure(figsize=REWARD_SIZE, dpi=DPI)
    # the axes stand on the footer: a study's list of run ids takes several lines, and the
    # tick labels and the x-axis label need about 0.1 of the height below the axes
    bottom = max(0.14, footer_height(fig, footer) + 0.1)
    ax = fig.add_axes((0.09, bottom, 0.88, 0.92 - bottom))
    cases = sorted({case for case, _ in groups})
    for i, ((case, mode), members) in enumerate(sorted(groups.items())):
        colour = MODE_COLOURS.get(mode, COMPONENT_COLOURS[i % len(COMPONENT_COLOURS)])
        seeds = ", ".join(str(r.seed) for r, _, _ in members)
        label = f"{mode}" + (f" ({case})" if len(cases) > 1 else "") + f" — {len(members)} seed(s): {seeds}"
        if len(members) == 1:
            _, x, y = members[0]
            ax.plot(x, y, color=colour, lw=2, label=label)
            continue
        lo = max(float(x.min()) for _, x, _ in members)
        hi = min(float(x.max()) for _, x, _ in members)
        grid = np.unique(np.concatenate([x for _, x, _ in members]))
        grid = grid[(grid >= lo) & (grid <= hi)]
        if grid.size == 0:
            continue
        ys = np.stack([np.interp(grid, x, y) for _, x, y in members])
        mean, std = ys.mean(axis=0), ys.std(axis=0)
        ax.plot(grid, mean, color=colour, lw=2, label=label + " (mean)")
        ax.fill_between(grid, mean - std, mean + std, color=colour, alpha=0.25, lw=0, label=f"{mode} ±1 std")
    ax.set_xlabel("environment steps")
    ax.set_ylabel(f"mean episode return (episodes of the last {SMOOTHING_EPOCHS} outer iterations)")
    ax.set_title(f"Reward curve — case {', '.join(cases) or '?'}")
    ax.grid(True, alpha=0.3)
    if groups:
        ax.legend(loc="lower right", fontsize=9)
    _footer(fig, footer)
    return fig


# --- design landscapes ---------------------------------------------------------------------

def state_at(run: RunData, step: int) -> int | None:
    """Index of the state shown for `step`: the last state published at the first step >= `step`
    (at a prune that is the state after pruning); None when the run never got there."""
    candidates = [i for i, s in enumerate(run.states) if int(s["step"]) >= step]
    if not candidates:
        return None
    first = int(run.states[candidates[0]]["step"])
    return max(i for i in candidates if int(run.states[i]["step"]) == first)


def designs_for(run: RunData, index: int, limit: int = 1500) -> list[dict]:
    """Designs sampled in the stage that ends at state `index`: since the previous prune (or the start)."""
    step = int(run.states[index]["step"])
    earlier = [p for p in run.prune_steps() if p < step]
    since = earlier[-1] if earlier else -1
    out = []
    for s in run.states[: index + 1]:
        if int(s["step"]) > since:
            out.extend(d for d in (s.get("recent_designs") or []) if math.isfinite(d.get("return", math.nan)))
    return out[-limit:]


def landscape_figure(run: RunData, index: int) -> Figure:
    """The mixture at state `index`: each component's 1σ and 2σ ellipse and mean (components
    pruned at this step dashed and faded with their step, earlier ones faint), the designs
    sampled in this stage coloured by episode return; a pairwise grid for more than two parameters."""
    state = run.states[index]
    space = state["space"]
    names, units = space["names"], space.get("units") or [""] * len(space["names"])
    d = len(names)
    fig = Figure(figsize=landscape_size(d), dpi=DPI)
    step = int(state["step"])
    designs = designs_for(run, index)
    final = final_design_of(state)
    returns = np.array([x["return"] for x in designs]) if designs else np.zeros(0)
    vmin, vmax = (np.percentile(returns, [5, 95]) if returns.size else (0.0, 1.0))
    if vmax <= vmin:
        vmax = vmin + 1.0
    if d == 1:
        _landscape_1d(fig, state, designs, returns, (vmin, vmax), axis_label(names[0], units[0]), final)
        _footer(fig, f"run: {run.label}")
        return fig
    pairs = [(0, 1)] if d == 2 else [(j, i) for i in range(1, d) for j in range(i)]
    if d == 2:
        axes = {(0, 1): fig.add_axes((0.11, 0.15, 0.68, 0.75))}
        cax = fig.add_axes((0.83, 0.15, 0.03, 0.75))
    else:
        n = d - 1
        gs = fig.add_gridspec(n, n, left=0.09, right=0.86, bottom=0.09, top=0.91, wspace=0.35, hspace=0.35)
        axes = {(j, i): fig.add_subplot(gs[i - 1, j]) for (j, i) in pairs}
        cax = fig.add_axes((0.89, 0.09, 0.02, 0.82))
    scatter = None
    for (xi, yi), ax in axes.items():
        if designs:
            pts = np.array([x["design"] for x in designs])
            scatter = ax.scatter(pts[:, xi], pts[:, yi], c=returns, cmap="viridis", vmin=vmin, vmax=vmax, s=9,
                                 zorder=1, linewidths=0)
        for c in state["components"]:
            mean = np.asarray(c["mean"], dtype=np.float64)
            cov = np.asarray(c.get("cov") or np.zeros((d, d)), dtype=np.float64).reshape(d, d)
            idx = [xi, yi]
            m2, c2 = mean[idx], cov[np.ix_(idx, idx)]
            colour = COMPONENT_COLOURS[int(c["id"]) % len(COMPONENT_COLOURS)]
            pruned_here = not c.get("live", True) and c.get("pruned_at") == step
            if c.get("live", True):
                alpha, style, tag = 1.0, "-", f"c{c['id']}"
            elif pruned_here:
                alpha, style, tag = 0.45, "--", f"c{c['id']} pruned @ {step:,}"
            else:
                alpha, style, tag = 0.12, ":", None
            for sigma, lw in ((1.0, 1.8), (2.0, 1.0)):
                pts = np.array(ellipse(m2, c2, sigma))
                ax.plot(pts[:, 0], pts[:, 1], style, color=colour, alpha=alpha * (1.0 if sigma == 1 else 0.6), lw=lw,
                        zorder=2)
            ax.plot([m2[0]], [m2[1]], "x", color=colour, alpha=alpha, ms=8, mew=2, zorder=3)
            if tag:
                ax.annotate(tag, (m2[0], m2[1]), xytext=(5, 5), textcoords="offset points", fontsize=8,
                            color=colour, alpha=max(alpha, 0.7))
        if final is not None:  # the final phase's one design, a star over everything else (as in the monitor)
            ax.plot([final["design"][xi]], [final["design"][yi]], "*", color="#111827", ms=15, zorder=4,
                    label=f"final design ({final['source_label']})")
            ax.legend(loc="upper right", fontsize=8)
        ax.set_xlim(space["lower"][xi], space["upper"][xi])
        ax.set_ylim(space["lower"][yi], space["upper"][yi])
        ax.set_xlabel(axis_label(names[xi], units[xi]))
        ax.set_ylabel(axis_label(names[yi], units[yi]))
        ax.grid(True, alpha=0.25)
    if scatter is not None:
        fig.colorbar(scatter, cax=cax, label="episode return")
    else:
        cax.set_axis_off()
    n_live = sum(1 for c in state["components"] if c.get("live", True))
    fig.suptitle(f"Design distribution at step {step:,} ({state['phase']}, {state['mode']}): {n_live} live "
                 f"component(s), {len(designs)} sampled designs\n1σ (thick) and 2σ (thin) ellipses, × means"
                 + _final_caption(final, names), fontsize=10)
    _footer(fig, f"run: {run.label}")
    return fig


def _final_caption(final: dict | None, names: list[str]) -> str:
    """The suptitle's line naming the final phase's design, as the monitor names it."""
    if final is None:
        return ""
    design = ", ".join(f"{n} {v:.4g}" for n, v in zip(names, final["design"]))
    return f"; ★ final design ({final['source_label']}): {design}, since step {final['since_step']:,}"


def _landscape_1d(fig: Figure, state: dict, designs: list[dict], returns: np.ndarray, limits: tuple[float, float],
                  label: str, final: dict | None = None) -> None:
    """One design parameter: the sampled designs against their returns, and each component's
    mean (×) with its 1σ and 2σ bands (live solid, pruned here dashed, pruned earlier faint)."""
    space, step = state["space"], int(state["step"])
    ax = fig.add_axes((0.11, 0.15, 0.68, 0.72))
    cax = fig.add_axes((0.83, 0.15, 0.03, 0.72))
    if designs:
        xs = np.array([x["design"][0] for x in designs])
        scatter = ax.scatter(xs, returns, c=returns, cmap="viridis", vmin=limits[0], vmax=limits[1], s=9,
                             linewidths=0, zorder=1)
        fig.colorbar(scatter, cax=cax, label="episode return")
    else:
        cax.set_axis_off()
    for c in state["components"]:
        mean = float(np.asarray(c["mean"], dtype=np.float64)[0])
        sd = math.sqrt(max(float(np.asarray(c.get("cov") or [[0.0]], dtype=np.float64).reshape(-1)[0]), 0.0))
        colour = COMPONENT_COLOURS[int(c["id"]) % len(COMPONENT_COLOURS)]
        live = c.get("live", True)
        alpha = 1.0 if live else (0.45 if c.get("pruned_at") == step else 0.12)
        for sigma, shade in ((1.0, 0.18), (2.0, 0.08)):
            ax.axvspan(mean - sigma * sd, mean + sigma * sd, color=colour, alpha=shade * alpha, lw=0, zorder=0)
        ax.axvline(mean, color=colour, ls="-" if live else "--", alpha=alpha, lw=1.4, zorder=2)
        ax.annotate(f"c{c['id']}" + ("" if live else " pruned"), (mean, 1.0), xycoords=("data", "axes fraction"),
                    xytext=(3, -12), textcoords="offset points", fontsize=8, color=colour, alpha=max(alpha, 0.6))
    if final is not None:
        ax.plot([final["design"][0]], [1.0], "*", color="#111827", ms=15, zorder=4, clip_on=False,
                transform=ax.get_xaxis_transform(), label=f"final design ({final['source_label']})")
        ax.legend(loc="upper right", fontsize=8)
    ax.set_xlim(space["lower"][0], space["upper"][0])
    ax.set_xlabel(label)
    ax.set_ylabel("episode return")
    ax.grid(True, alpha=0.25)
    n_live = sum(1 for c in state["components"] if c.get("live", True))
    fig.suptitle(f"Design distribution at step {step:,} ({state['phase']}, {state['mode']}): {n_live} live "
                 f"component(s), {len(designs)} sampled designs\nmeans (lines) with 1σ and 2σ bands"
                 + _final_caption(final, state["space"]["names"]), fontsize=10)


# --- pitch-plunge-flap -------------------------------------------------------------------------

def critical_speed_figure(run: RunData, history: list[dict]) -> Figure:
    """Flutter (first onset), divergence and control-reversal speeds of every live component's
    mean over the run (records of `coaegis.common.cases.ppf.critical_speed_history`)."""
    fig = Figure(figsize=CRITICAL_SIZE, dpi=DPI)
    ax = fig.add_axes((0.09, 0.14, 0.7, 0.78))
    by_comp: dict[int, list[dict]] = defaultdict(list)
    for rec in history:
        by_comp[int(rec["component"])].append(rec)
    styles = {"flutter": "-", "divergence": "--", "reversal": ":"}
    for cid, recs in sorted(by_comp.items()):
        colour = COMPONENT_COLOURS[cid % len(COMPONENT_COLOURS)]
        steps = [r["step"] for r in recs]
        series = {
            "flutter": [r["flutter"][0]["speed"] if r["flutter"] else np.nan for r in recs],
            "divergence": [r["divergence"] if r["divergence"] is not None else np.nan for r in recs],
            "reversal": [r["reversal"] if r["reversal"] is not None else np.nan for r in recs],
        }
        for kind, ys in series.items():
            ax.plot(steps, ys, styles[kind], marker=".", color=colour, label=f"c{cid} {kind}")
    ax.set_xlabel("environment steps")
    ax.set_ylabel("critical airspeed [m/s]")
    ax.set_title("Critical speeds of the live components' means (flutter —, divergence --, reversal ··)")
    ax.grid(True, alpha=0.3)
    if by_comp:
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=7, ncol=1)
    _footer(fig, f"run: {run.label} — speeds above the scan limit are not drawn")
    return fig


def root_locus_figure(run: RunData, design: dict, speeds: np.ndarray, eigenvalues: np.ndarray) -> Figure:
    """Eigenvalues of the final design over airspeed (upper half-plane), coloured by airspeed."""
    fig = Figure(figsize=LOCUS_SIZE, dpi=DPI)
    ax = fig.add_axes((0.11, 0.12, 0.68, 0.78))
    cax = fig.add_axes((0.83, 0.12, 0.03, 0.78))
    ev = np.asarray(eigenvalues)
    u = np.repeat(np.asarray(speeds, dtype=np.float64)[:, None], ev.shape[1], axis=1)
    upper = ev.imag >= 0
    sc = ax.scatter(ev.real[upper], ev.imag[upper], c=u[upper], cmap="plasma", s=8)
    ax.axvline(0.0, color="0.3", lw=0.8)
    ax.set_xlabel("Re λ [1/s]")
    ax.set_ylabel("Im λ [rad/s]")
    where = ", ".join(f"{k}={v:.4g}" for k, v in design.items())
    ax.set_title(f"Root locus of the final design ({where})", fontsize=10)
    ax.grid(True, alpha=0.3)
    fig.colorbar(sc, cax=cax, label="airspeed [m/s]")
    _footer(fig, f"run: {run.label}")
    return fig
