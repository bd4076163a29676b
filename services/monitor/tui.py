"""The monitor's terminal view: the dashboard's state as a plain-text table with a progress bar.

`render(snapshot, width)` is pure (a snapshot in, text out); `run_tui` redraws it with ANSI
escapes on a terminal, or prints a frame every few seconds when output is not a terminal
(a log file, CI). It ends when the run has finished or its services have gone.
"""

from __future__ import annotations

import signal
import sys
import time

from coaegis.services.monitor.core import MonitorState


def _num(x, fmt: str = "{:,.1f}", missing: str = "-") -> str:
    return missing if x is None else fmt.format(x)


def progress_bar(fraction: float | None, width: int = 30) -> str:
    if fraction is None:
        return "[" + "?" * width + "]"
    fraction = min(max(fraction, 0.0), 1.0)
    full = int(round(fraction * width))
    return "[" + "#" * full + "." * (width - full) + f"] {100 * fraction:5.1f}%"


def render(s: dict, width: int = 100) -> str:
    """The snapshot as lines of at most `width` characters."""
    st = s["status"]
    lines = [f"coaegis monitor | run {s['run'] or '(none yet)'} | {s['state']} ({s['source']})"]
    if s.get("note"):
        lines.append(f"  {s['note']}")
    total = st.get("total_steps")
    step_text = f"step {st['step']:,}" + (f" / {total:,}" if total else "")
    lines.append(f"{step_text}  {progress_bar(st.get('progress'))}")
    lines.append(f"phase {st['phase_label']} | policy v{st['version']} | epoch {_num(st['epoch'], '{}')} | "
                 f"mixture updates {_num(st['n_updates'], '{}')} | {_num(st['steps_per_s'], '{:,.0f}')} steps/s | "
                 f"mean return (100) {_num(st['mean_return_100'], '{:,.2f}')}")
    if s["source"] == "live":
        svc = s["services"]
        up = lambda v: "up" if v else ("gone" if v is False else "?")  # noqa: E731
        workers = ", ".join(f"{w['id']} ({w['slots']} slots)" for w in s["workers"]) or "none"
        lines.append(f"optimiser {up(svc.get('optimiser'))} | learner {up(svc.get('learner'))} | "
                     f"workers {len(s['workers'])}: {workers}")
    lines.append("")
    space = s.get("space")
    mode = f" ({st['mode']})" if st["mode"] else ""
    lines.append(f"components: {st['n_live']} live of {st['n_components']}{mode}")
    if space and s["components"]:
        heads = [f"{n} [{u}]" if u else n for n, u in zip(space["names"], space["units"] or [""] * len(space["names"]))]
        col = 22
        lines.append("    id  live  " + "".join(f"{h:<{col}}" for h in heads) + "pruned at")
        for c in s["components"]:
            cells = []
            for i, m in enumerate(c["mean"]):
                sd = c["std"][i] if i < len(c["std"]) else None
                cells.append(f"{m:+.4g}" + (f" ± {sd:.3g}" if sd is not None else ""))
            pruned = f"{c['pruned_at']:,}" if c["pruned_at"] is not None else ""
            lines.append(f"  {c['id']:>4}  {'yes' if c['live'] else 'no':<4}  " + "".join(f"{x:<{col}}" for x in cells)
                         + pruned)
    final = s.get("final_design")
    if final:
        design = ", ".join(f"{n} {v:.4g}" for n, v in final["named"].items())
        lines.append(f"final phase: trains on {final['source_label']} ({design}) alone since step "
                     f"{final['since_step']:,}")
    events = s.get("prune_events") or []
    lines.append("")
    lines.append(f"prune events: {len(events)}")
    for e in events[-6:]:
        lines.append(f"  step {e['step']:,} (v{e['version']}): pruned {e['pruned']} -> survivors {e['survivors']}")
        for c in e.get("components") or []:  # mean ± s.e., and the paired difference to the best
            sem = "" if c["sem"] is None else f" ± {c['sem']:,.1f}"
            diff = "" if c["decision"] == "best" else f"  vs best {c['diff_mean']:+,.1f}" + (
                "" if c["diff_sem"] is None else f" ± {c['diff_sem']:,.1f}")
            lines.append(f"    c{c['id']:<3} {c['mean']:,.1f}{sem}{diff}  {c['decision']}")
    for p in (s.get("postponed_prunes") or [])[-3:]:
        # runs made before prune_min_return recorded no reason: their only rule was the length
        reason = p.get("reason") or (f"evaluation episodes lasted at most {p['best_length_share']:.0%} of the limit "
                                     f"on average, {p['needed']:.0%} needed")
        lines.append(f"  step {p['step']:,} (v{p['version']}): prune postponed, {reason}")
    designs = s.get("designs") or []
    if designs:
        best = max(designs, key=lambda d: d["return"])
        names = space["names"] if space else [f"x{i}" for i in range(len(best["design"]))]
        where = ", ".join(f"{n}={v:+.3g}" for n, v in zip(names, best["design"]))
        rets = [d["return"] for d in designs]
        lines.append(f"recent designs: {len(designs)} | return {min(rets):,.1f} .. {max(rets):,.1f} | "
                     f"best at {where}")
    curve = s.get("curve", {}).get("step") or []
    if curve:
        lines.append(f"reward curve: {len(curve)} points")
    summary = s.get("summary")
    if summary:
        best = ", ".join(f"{k}={v:+.4g}" for k, v in (summary.get("best_design") or {}).items())
        lines.append(f"finished: best design {best} -> evaluation return "
                     f"{_num(summary.get('best_eval_return'), '{:,.2f}')}")
    if s.get("rejected"):
        lines.append("rejected messages: " + ", ".join(f"{k} {v}" for k, v in s["rejected"].items()))
    return "\n".join(line[:width] for line in lines)


def run_tui(source, state: MonitorState, out=None, interval: float = 0.5, plain_every: float = 5.0) -> int:
    """Redraw until the run ends (or, for a replay, until it has played); 0, or 130 on Ctrl-C."""
    out = out or sys.stdout
    tty = out.isatty()
    stop: list[int] = []
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda n, f: stop.append(n))
    last_seq, last_draw, width = -1, 0.0, 160
    try:
        while True:
            source.poll(state)
            now = time.monotonic()
            snap = None
            if state.seq != last_seq and (tty or now - last_draw >= plain_every):
                snap = state.snapshot()
                last_seq, last_draw = state.seq, now
                if tty:
                    import shutil

                    width = shutil.get_terminal_size((100, 40)).columns
                    out.write("\x1b[H\x1b[2J" + render(snap, width) + "\n")
                else:
                    out.write(render(snap, width) + "\n\n")
                out.flush()
            finished = state.run_state() in ("finished", "ended") and getattr(source, "done", True)
            if stop or finished:
                if state.seq != last_seq:
                    out.write(render(state.snapshot(), width) + "\n")
                    out.flush()
                return 130 if stop else 0
            time.sleep(interval)
    finally:
        source.close()
