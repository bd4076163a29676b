"""`coaegis analyse ppf --design ...`: flutter, divergence and control-reversal speeds of a design."""

from __future__ import annotations

import argparse
import json
import math
import sys


def main(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(prog="coaegis analyse", description=__doc__)
    p.add_argument("case", choices=["ppf"], help="the case to analyse (pitch-plunge-flap)")
    p.add_argument("--design", required=True, help="e.g. x_cg_w=-0.54,k_alpha=254.16,k_beta=30")
    p.add_argument("--u-max", type=float, default=150.0, help="search limit for the critical speeds, m/s")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    args = p.parse_args(argv)
    from common.cases import ppf

    try:
        design = ppf.PPF_DESIGN_SPACE.parse(args.design)
        if not (math.isfinite(args.u_max) and args.u_max > 0):
            raise ValueError(f"--u-max: must be a positive speed in m/s (got {args.u_max})")
    except ValueError as exc:
        sys.exit(f"error: {exc}")
    result = ppf.critical_speeds(design, u_max=args.u_max)
    if args.json:
        result = {**result, "design": dict(zip(ppf.PPF_DESIGN_SPACE.names, [float(x) for x in design]))}
        print(json.dumps(result, indent=2, default=float))
        return
    names = ", ".join(f"{n}={v:g}" for n, v in zip(ppf.PPF_DESIGN_SPACE.names, design))
    print(f"critical speeds of {names} (search up to {args.u_max:g} m/s)")
    flutter = result["flutter"]
    if flutter:
        for f in flutter:
            print(f"  flutter          {f['speed']:8.2f} m/s at {f['frequency_hz']:.2f} Hz")
    else:
        print("  flutter          none")
    for key, label in (("divergence", "divergence"), ("reversal", "control reversal")):
        value = result[key]
        print(f"  {label:<16} " + (f"{value:8.2f} m/s" if value is not None else "none"))


if __name__ == "__main__":
    main()
