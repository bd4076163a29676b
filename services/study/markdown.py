"""study.md: the aggregate of `coaegis.services.study.aggregate` as Markdown tables."""

from __future__ import annotations

from pathlib import Path

from coaegis.services.study.retrain import RETRAIN_MODES


def _num(x, spec: str = ".2f") -> str:
    return "–" if x is None else format(x, spec)


def _pm(stats: dict, spec: str = ".2f") -> str:
    if stats["mean"] is None:
        return "–"
    return _num(stats["mean"], spec) + ("" if stats["std"] is None else f" ± {_num(stats['std'], spec)}")


def _design(design: dict) -> str:
    return ", ".join(f"{k}={v:.4g}" for k, v in design.items()) or "–"


def render(study: dict) -> str:
    runs, by_mode = study["runs"], study["by_mode"]
    finished = sum(r["status"] == "finished" for r in runs)
    lines = [f"# Study: {study['case']} — modes {', '.join(study['modes'])}; seeds "
             f"{', '.join(map(str, study['seeds']))}", "",
             f"{study['total_steps']:,} environment steps per run"
             + (f", with {' '.join('`--set ' + s + '`' for s in study['set'])}" if study["set"] else "")
             + (f"; fixed design `{study['design']}`" if "fixed" in study["modes"] else "") + ". "
             f"{finished} of {len(runs)} runs finished. ± is the sample standard deviation over seeds (n − 1). "
             "The same numbers are in `study.json`; `report.md` describes the figures.", ""]
    resumed = False
    fresh = [r["fresh_eval"]["episodes"] for r in runs if "fresh_eval" in r]
    fresh_head = f" fresh episodes ({fresh[0]}), mean ± s.e. |" if fresh else ""
    if fresh:
        lines += [f"\"Fresh episodes\": each run's best design flown by its final policy on the same {fresh[0]} "
                  "episodes, which no run trained or was evaluated on (`coaegis evaluate`); the final evaluation "
                  "return is the best of the run's candidates on the episodes that chose it.", ""]
    for mode in study["modes"]:
        lines += [f"## Mode {mode}", "", f"| seed | final evaluation return |{fresh_head} best design | wall time [s] "
                  "| run |", "|---|---|" + ("---|" if fresh else "") + "---|---|---|"]
        for r in (r for r in runs if r["mode"] == mode):
            link = f"[`{r['dir']}`]({r['dir']}/)"
            if r["status"] != "finished":
                lines.append(f"| {r['seed']} | not finished |{' – |' if fresh else ''} – | – | {link} |")
                continue
            mark = " †" if r["resumed"] else ""
            resumed |= r["resumed"]
            cell = ""
            if fresh:
                f = r.get("fresh_eval")
                cell = f" {_num(f['mean'])} ± {_num(f['sem'])} |" if f else " – |"
            lines.append(f"| {r['seed']} | {_num(r['final_eval_return'])} |{cell} {_design(r['best_design'])} | "
                         f"{_num(r['wall_time_s'], '.1f')}{mark} | {link} |")
        lines.append("")
    if resumed:
        lines += ["† resumed: the wall time counts only the part after the last resume.", ""]
    lines += ["## Mean ± std over seeds", "",
              f"| mode | seeds finished | final evaluation return |{' fresh episodes |' if fresh else ''} "
              "wall time [s] | total wall time [s] |", "|---|---|---|" + ("---|" if fresh else "") + "---|---|"]
    for mode in study["modes"]:
        s = by_mode[mode]
        n = len(s["seeds"]) + len(s["failed_seeds"])
        cell = f" {_pm(s['fresh_eval_return'])} |" if fresh else ""
        lines.append(f"| {mode} | {len(s['seeds'])}/{n} | {_pm(s['final_eval_return'])} |{cell} "
                     f"{_pm(s['wall_time_s'], '.1f')} | {_num(s['wall_time_s']['total'], '.1f')} |")
    names = list(dict.fromkeys(n for s in by_mode.values() for n in s["final_design"]))
    lines += ["", "## Spread of the final designs", "",
              "Standard deviation over seeds of each parameter of the best design, then its mean.", "",
              "| mode | " + " | ".join(f"std {n}" for n in names) + " | " + " | ".join(f"mean {n}" for n in names)
              + " |", "|---|" + "---|" * (2 * len(names))]
    for mode in study["modes"]:
        d = by_mode[mode]["final_design"]
        cells = [_num(d[n]["std"], ".4g") if n in d else "–" for n in names]
        cells += [_num(d[n]["mean"], ".4g") if n in d else "–" for n in names]
        lines.append(f"| {mode} | " + " | ".join(cells) + " |")
    if study.get("paired"):
        lines += ["", "## Paired comparisons on fresh episodes", "",
                  f"Per seed, mode A's fresh-episode mean minus mode B's. {study['beats_rule']}.", "",
                  "| A − B | seeds | per-seed differences | mean ± s.e. | positive | verdict |",
                  "|---|---|---|---|---|---|"]
        for c in study["paired"]:
            diffs = ", ".join(f"{d:+.1f}" for d in c["differences"]) or "–"
            spread = "" if c["sem"] is None else f" ± {c['sem']:.1f}"
            mean = "–" if c["mean"] is None else f"{c['mean']:+.1f}{spread}"
            lines.append(f"| {c['a']} − {c['b']} | {len(c['seeds'])} | {diffs} | {mean} | "
                         f"{c['positive']}/{len(c['seeds'])} | {c['verdict'] or 'neither beats the other'} |")
    if study.get("sweep"):
        land = study["sweep"]
        lines += ["", "## Near-optimal designs", "",
                  f"Each run's best design trained again alone, as the sweep trained its points (mode fixed, the "
                  f"sweep's seeds {', '.join(map(str, land['seeds']))}, {land['total_steps']:,} steps), and flown on "
                  f"the same fresh episodes; near-optimal when that score is at or above the 75th percentile of "
                  f"the sweep `{Path(land['dir']).name}` ({land['p75']:.1f}) minus one standard error of the score. "
                  f"The sweep's best point scores {land['best']['mean']:.1f}.", "",
                  "| mode | seed | design | retrained, fresh mean ± s.e. | near-optimal |", "|---|---|---|---|---|"]
        for r in runs:
            if "retrain" in r:
                t = r["retrain"]
                lines.append(f"| {r['mode']} | {r['seed']} | {_design(r['best_design'])} | {t['mean']:.1f} ± "
                             f"{t['sem']:.1f} | {'yes' if t['near_optimal'] else 'no'} |")
        lines += [""] + [f"- {mode}: {c['near_optimal']} of {c['judged']} near-optimal"
                         for mode, c in study["near_optimal"].items() if c["judged"]]
        retrained = land.get("retrained_modes")
        skipped = [m for m in RETRAIN_MODES if m in study["modes"] and retrained is not None and m not in retrained]
        lines += [f"- {mode}: not retrained (`--retrain {','.join(retrained)}`)" for mode in skipped]
    lines += ["", "## Figures", ""]
    lines += [f"- [`{f['file']}`]({f['file']}) — {f['caption']}" for f in study.get("figures", [])] or ["- none"]
    failed = [r for r in runs if r["status"] != "finished"]
    if failed:
        lines += ["", "## Not finished", ""]
        lines += [f"- `{r['dir']}`: `coaegis run` exited with code {r.get('exit_code')}; run the same "
                  "`coaegis study` command again to resume it" for r in failed]
    notes = study.get("notes") or []
    if notes:
        lines += ["", "## Notes", ""] + [f"- {n}" for n in notes]
    return "\n".join(lines) + "\n"
