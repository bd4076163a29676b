"""`coaegis analyse CASE ...`: a design's physics from the model the env flies (CaseSpec.analysis).

ppf: flutter, divergence and control-reversal speeds. glider: mass, wing loading, the trimmed
glide polar (stall speed, best glide, minimum sink), the wing's shape in a 1 g glide, the roll
mode, the roll to 45 deg of bank, the 45 deg steady turn and the wing's first frequencies
(common.cases.glider.performance, manoeuvres, wing_modes)."""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
from pathlib import Path


def main(argv: list[str] | None = None) -> None:
    """`coaegis analyse CASE ARGS...`: the case's own analysis (CaseSpec.analysis) with ARGS."""
    from coaegis.common.cases import available_cases, get_case
    from coaegis.services.case_hooks import analysis_of

    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0].startswith("-"):
        with_analysis = [name for name in available_cases() if _analysis_of(name)]
        print(f"usage: coaegis analyse CASE [ARGS...] (CASE: {', '.join(with_analysis)}; "
              "coaegis analyse CASE --help for its options)", file=sys.stderr)
        sys.exit(0 if argv[:1] in (["-h"], ["--help"]) else 2)
    try:
        spec = get_case(argv[0])
    except ValueError as exc:
        sys.exit(f"error: {exc}")
    analyse = analysis_of(spec)
    if analyse is None:
        sys.exit(f"error: case {spec.name!r} ({spec.origin}) has no analysis")
    analyse(argv[1:])


def _analysis_of(name: str):
    from coaegis.common.cases import get_case
    from coaegis.services.case_hooks import analysis_of

    try:
        return analysis_of(get_case(name))
    except ValueError:
        return None


def analyse_glider_command(argv: list[str]) -> None:
    p = argparse.ArgumentParser(prog="coaegis analyse glider", description=__doc__)
    p.add_argument("--design", default=None, help="e.g. s_ref=0.24,aspect_ratio=17.25 or feather")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.add_argument("--grid", default=None, help="NxM designs over (S_ref, AR) instead of --design "
                   "(2..20 each); writes glider_metrics.json and glider_maps.png into --out")
    p.add_argument("--out", default="glider-maps", help="--grid: the output directory")
    p.add_argument("--case-param", action="append", default=[], metavar="FIELD=VALUE",
                   help="analyse under this case parameter (as --set case_params.FIELD for a run), "
                        "e.g. induced_drag=lifting_line")
    args = p.parse_args(argv)
    case_params = _glider_case_params(args.case_param)
    if args.grid is not None:
        return analyse_glider_grid(args.grid, Path(args.out), args.json, case_params)
    if args.design is None:
        sys.exit("error: --design or --grid is required")
    return analyse_glider(args.design, args.json, case_params)


def analyse_ppf(argv: list[str]) -> None:
    p = argparse.ArgumentParser(prog="coaegis analyse ppf", description="the design's flutter, divergence and "
                                "control-reversal speeds")
    p.add_argument("--design", required=True, help="e.g. x_cg_w=-0.54,k_alpha=254.16,k_beta=30")
    p.add_argument("--u-max", type=float, default=150.0, help="search limit for the critical speeds, m/s")
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    args = p.parse_args(argv)
    from coaegis.common.cases import ppf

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


def _glider_case_params(items: list[str]) -> dict:
    """--case-param FIELD=VALUE items checked as a run's case_params are (the field named)."""
    from coaegis.common.config import ConfigError, build_config
    from coaegis.services.cli import parse_set

    try:
        values = parse_set(items)
        return build_config("glider", overrides={f"case_params.{k}": v for k, v in values.items()}).case_params
    except ConfigError as exc:
        sys.exit(f"error: --case-param: {exc}")


def analyse_glider(text: str, as_json: bool, case_params: dict | None = None) -> None:
    import numpy as np

    from coaegis.common.cases import get_case
    from coaegis.common.cases.glider.flight_metrics import manoeuvres
    from coaegis.common.cases.glider.performance import glide_polar, roll_mode
    from coaegis.common.cases.glider.wing_modes import wing_modes

    case = get_case("glider", 0, case_params)
    try:
        s_ref, aspect_ratio = (float(v) for v in case.parse_design(text))
    except ValueError as exc:
        sys.exit(f"error: {exc}")
    polar = glide_polar(s_ref, aspect_ratio, case.params)
    best = polar.best_trim
    roll = roll_mode(s_ref, aspect_ratio, case.params, elevon=best.elevon) if best is not None else None
    turn = flight = None
    if best is not None:
        [turn], [flight] = manoeuvres(np.array([[s_ref, aspect_ratio]]), np.array([best.elevon]), case.params)
    modes = wing_modes(s_ref, aspect_ratio, case.params)
    result = {
        "design": {"s_ref": s_ref, "aspect_ratio": aspect_ratio}, "case_params": dict(case_params or {}),
        "mass_kg": polar.mass, "wing_loading_n_m2": polar.wing_loading,
        "stall_speed_m_s": polar.stall_speed, "stall_note": polar.stall_note,
        "best_glide_speed_m_s": polar.best_glide_speed, "best_glide_ratio": polar.best_glide_ratio,
        "min_sink_rate_m_s": polar.min_sink_rate, "min_sink_speed_m_s": polar.min_sink_speed,
        "glide_1g": None if best is None else {
            "elevon_deg": math.degrees(best.elevon), "tip_deflection_m": best.tip_deflection,
            "tip_twist_deg": math.degrees(best.tip_twist),
            "effective_dihedral_deg": math.degrees(best.effective_dihedral)},
        "roll_mode": None if roll is None else {
            "time_constant_s": roll.time_constant, "roll_damping_n_m_s": roll.roll_damping,
            "roll_inertia_kg_m2": roll.roll_inertia, "roll_rate_per_rad_differential": roll.roll_rate_per_elevon},
        "wing_modes_hz": {"model_bending": modes.model_bending_hz, "model_torsion": modes.model_torsion_hz,
                          "physical_bending": modes.physical_bending_hz, "physical_torsion": modes.physical_torsion_hz},
        "roll_to_45_deg": None if flight is None else {
            "time_s": flight.time, "bank_rate_rad_s": flight.bank_rate,
            "differential_deg": math.degrees(flight.differential),
            "peak_bank_deg": math.degrees(flight.peak_bank), "peak_roll_rate_rad_s": flight.peak_roll_rate,
            "failure": flight.failure},
        "turn_45_deg": None if turn is None else {
            "failure": turn.failure, **({} if turn.failure else {
                "airspeed_m_s": turn.airspeed, "sink_rate_m_s": turn.sink_rate, "radius_m": turn.radius,
                "turn_rate_rad_s": turn.turn_rate, "load_factor": turn.load_factor,
                "sideslip_deg": math.degrees(turn.sideslip), "pitch_deg": math.degrees(turn.pitch),
                "differential_deg": math.degrees(turn.differential),
                "outer_tip_deflection_m": turn.outer_tip_deflection,
                "outer_tip_twist_deg": math.degrees(turn.outer_tip_twist),
                "outer_effective_dihedral_deg": math.degrees(turn.outer_effective_dihedral),
                "inner_tip_deflection_m": turn.inner_tip_deflection,
                "inner_effective_dihedral_deg": math.degrees(turn.inner_effective_dihedral)})},
        "trims": [dataclasses.asdict(t) for t in polar.trims],
    }
    if as_json:
        print(json.dumps(result, indent=2))
        return

    def num(value, fmt, unit=""):
        return "none" if value is None else f"{value:{fmt}}{unit}"

    print(f"glider s_ref={s_ref:g} m^2, aspect_ratio={aspect_ratio:g}: trimmed glides of the env's model, "
          "still air")
    print(f"  mass                 {polar.mass:.3f} kg, wing loading {polar.wing_loading:.1f} N/m^2")
    print(f"  stall speed          {num(polar.stall_speed, '.2f', ' m/s')} ({polar.stall_note})")
    print(f"  best glide           {num(polar.best_glide_ratio, '.1f')} "
          f"at {num(polar.best_glide_speed, '.2f', ' m/s')}")
    print(f"  minimum sink         {num(polar.min_sink_rate, '.3f', ' m/s')} "
          f"at {num(polar.min_sink_speed, '.2f', ' m/s')}")
    if best is not None:
        print(f"  1 g glide (best)     tip {best.tip_deflection * 1e3:.2f} mm up, "
              f"twist {math.degrees(best.tip_twist):.3f} deg, "
              f"effective dihedral {math.degrees(best.effective_dihedral):.2f} deg")
    if roll is not None:
        print(f"  roll mode            {roll.time_constant * 1e3:.1f} ms, L_p {roll.roll_damping:.3f} N m s, "
              f"{roll.roll_rate_per_elevon:.2f} rad/s per rad of differential")
    print(f"  wing modes           model: bending {modes.model_bending_hz:.1f} Hz, "
          f"torsion {modes.model_torsion_hz:.1f} Hz (armature-capped); "
          f"physical: {modes.physical_bending_hz:.1f} Hz, {modes.physical_torsion_hz:.0f} Hz")
    if flight is not None:
        if flight.failure is None:
            print(f"  roll to 45 deg       {flight.time:.2f} s at {math.degrees(flight.differential):.1f} deg of "
                  f"differential, banking {math.degrees(flight.bank_rate):.0f} deg/s then")
        else:
            print(f"  roll to 45 deg       none: {flight.failure}")
    if turn is not None:
        if turn.failure is None:
            print(f"  45 deg turn          radius {turn.radius:.2f} m (thermals: 15-40 m), {turn.airspeed:.2f} m/s, "
                  f"sink {turn.sink_rate:.3f} m/s, n {turn.load_factor:.2f}, "
                  f"sideslip {math.degrees(turn.sideslip):.1f} deg")
            print(f"                       outer wing: tip {turn.outer_tip_deflection * 1e3:.2f} mm up, twist "
                  f"{math.degrees(turn.outer_tip_twist):.3f} deg, effective dihedral "
                  f"{math.degrees(turn.outer_effective_dihedral):.2f} deg; inner: tip "
                  f"{turn.inner_tip_deflection * 1e3:.2f} mm")
        else:
            print(f"  45 deg turn          none: {turn.failure}")
    failed = [t for t in polar.trims if t.failure]
    if failed:
        print(f"  {len(failed)} of {len(polar.trims)} elevon settings did not trim, e.g. {failed[0].failure}")


def parse_grid(text: str) -> tuple[int, int]:
    """(points in S_ref, points in AR) from "NxM", each 2..20; ValueError naming --grid."""
    parts = text.lower().split("x")
    try:
        n, m = (int(v) for v in parts)
    except ValueError:
        raise ValueError(f"--grid: {text!r} is not points per axis such as 5x5 (S_ref x AR)") from None
    if not (2 <= n <= 20 and 2 <= m <= 20):
        raise ValueError(f"--grid: {text!r}: each axis needs 2..20 points")
    return n, m


def analyse_glider_grid(text: str, out: Path, as_json: bool, case_params: dict | None = None) -> None:
    import time

    import numpy as np

    from coaegis.common.cases import get_case
    from coaegis.common.cases.glider.flight_metrics import METRICS, design_metrics
    from coaegis.common.atomic_io import atomic_write_text

    try:
        n, m = parse_grid(text)
    except ValueError as exc:
        sys.exit(f"error: {exc}")
    case = get_case("glider", 0, case_params)
    space = case.design_space
    s_values, ar_values = np.linspace(space.lower[0], space.upper[0], n), np.linspace(space.lower[1], space.upper[1], m)
    designs = np.array([(s, a) for a in ar_values for s in s_values])
    started = time.monotonic()
    rows = design_metrics(designs, case.params)
    elapsed = time.monotonic() - started
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "glider_metrics.json", json.dumps({"grid": [n, m], "units": METRICS, "designs": rows,
                                                               "case_params": dict(case_params or {}),
                                                               "seconds": elapsed}, indent=2) + "\n")
    import matplotlib

    matplotlib.use("Agg")
    from coaegis.services.report.glider_maps import metric_maps

    fig = metric_maps(rows)
    fig.savefig(out / "glider_maps.png", dpi=110)
    if as_json:
        print(json.dumps({"grid": [n, m], "designs": rows}, indent=2))
        return
    print(f"{n} x {m} glider designs in {elapsed:.0f} s: {out / 'glider_metrics.json'}, {out / 'glider_maps.png'}")
    for name in ("min_sink_rate", "best_glide_ratio", "roll_damping"):
        values = [(r[name], r["s_ref"], r["aspect_ratio"]) for r in rows if r[name] is not None]
        lo, hi = min(values), max(values)
        print(f"  {name:<22} {lo[0]:.4g} at ({lo[1]:.3g}, {lo[2]:.3g}) .. {hi[0]:.4g} at ({hi[1]:.3g}, {hi[2]:.3g}) "
              f"{METRICS[name]}")


if __name__ == "__main__":
    main()
