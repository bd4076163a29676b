"""`coaegis cases`: the cases this installation can run, and where each one comes from."""

from __future__ import annotations

import argparse
import json
import sys

from coaegis.services.case_hooks import has_analysis, has_report_figures


def describe(name: str) -> dict:
    """One case as `coaegis cases` shows it; a plugin that cannot be built gives its error."""
    from coaegis.common.cases import NeedsParams, case_origins, get_case

    origin, error = case_origins()[name]
    if error is not None:
        return {"case": name, "origin": origin, "error": error}
    try:
        spec = get_case(name)
    except NeedsParams:  # the Gymnasium adapter: a case for any env, given with --env
        return {"case": name, "origin": origin, "title": "any design-conditioned Gymnasium env",
                "usage": "coaegis run --env PKG.MODULE:ENV_ID --design-space NAME=LO:HI[,...] (docs/your_case.md)"}
    except Exception as exc:  # noqa: BLE001 - a plugin's factory may fail in any way; show it, do not crash
        return {"case": name, "origin": origin, "error": f"{type(exc).__name__}: {exc}"}
    space = spec.design_space
    return {"case": name, "origin": spec.origin, "title": spec.title,
            "design_space": {n: [float(lo), float(hi)] for n, lo, hi in zip(space.names, space.lower, space.upper)},
            "episode_steps": spec.episode_steps, "obs_dim": spec.obs_dim, "act_dim": spec.act_dim,
            "named_designs": sorted(spec.named_designs), "analysis": has_analysis(spec),
            "report_figures": has_report_figures(spec)}


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="coaegis cases", description=__doc__)
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    args = p.parse_args(argv)
    from coaegis.common.cases import SHADOWED, available_cases

    rows = [describe(name) for name in available_cases()]
    if args.json:
        print(json.dumps({"cases": rows, "ignored": SHADOWED}, indent=2))
        return
    print("| case | from | what | design space | episode steps | named designs |")
    print("|---|---|---|---|---|---|")
    for r in rows:
        if "error" in r:
            print(f"| {r['case']} | {r['origin']} | **cannot be used**: {r['error']} | | | |")
            continue
        if "usage" in r:
            print(f"| {r['case']} | {r['origin']} | {r['title']}: `{r['usage']}` | the env's | the env's | – |")
            continue
        space = ", ".join(f"{n} {lo:g}..{hi:g}" for n, (lo, hi) in r["design_space"].items())
        print(f"| {r['case']} | {r['origin']} | {r['title']} | {space} | {r['episode_steps']} | "
              f"{', '.join(r['named_designs']) or '–'} |")
    for note in SHADOWED:
        print(f"ignored: {note}", file=sys.stderr)


if __name__ == "__main__":
    main()
