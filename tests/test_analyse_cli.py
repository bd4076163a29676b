"""`coaegis analyse`: the design analyses a user runs, as a user runs them (a process)."""

import json
import math

import pytest
from runs import coaegis

from coaegis.common.cases.glider.params import GliderParams
from coaegis.common.cases.glider.performance import glide_polar, roll_mode
from coaegis.common.cases.glider.wing_modes import wing_modes

pytestmark = pytest.mark.integration


def test_analyse_glider_json_reports_the_library_numbers_for_a_named_design():
    result = coaegis("analyse", "glider", "--design", "feather", "--json", timeout=120)
    assert result.returncode == 0, result.stderr
    out = json.loads(result.stdout)
    assert out["design"] == {"s_ref": 0.24, "aspect_ratio": 17.25}
    polar = glide_polar(0.24, 17.25)
    assert out["stall_speed_m_s"] == polar.stall_speed and out["best_glide_ratio"] == polar.best_glide_ratio
    assert out["min_sink_rate_m_s"] == polar.min_sink_rate and out["mass_kg"] == polar.mass
    best = polar.best_trim
    assert out["glide_1g"]["tip_deflection_m"] == best.tip_deflection
    assert out["roll_mode"]["time_constant_s"] == roll_mode(0.24, 17.25, elevon=best.elevon).time_constant
    assert out["wing_modes_hz"]["physical_bending"] == wing_modes(0.24, 17.25).physical_bending_hz
    assert len(out["trims"]) == len(polar.trims) and all(t["failure"] is None for t in out["trims"])
    # Feather cannot roll to 45 deg in the model: null with the reason, never a number
    assert out["roll_to_45_deg"]["time_s"] is None and "largest bank reached" in out["roll_to_45_deg"]["failure"]
    turn = out["turn_45_deg"]
    assert turn["failure"] is None and turn["radius_m"] > 0 and turn["load_factor"] > 1.0


def test_analyse_glider_reports_the_manoeuvres_of_the_library():
    import numpy as np

    from coaegis.common.cases.glider.manoeuvres import fastest_rolls

    result = coaegis("analyse", "glider", "--design", "s_ref=0.08,aspect_ratio=24", "--json", timeout=120)
    assert result.returncode == 0, result.stderr
    out = json.loads(result.stdout)
    polar = glide_polar(0.08, 24.0)
    best = polar.best_trim
    roll = fastest_rolls(np.array([[0.08, 24.0]]), np.array([best.elevon]), GliderParams())[0]
    assert out["roll_to_45_deg"]["time_s"] == roll.time and roll.time is not None


def test_analyse_glider_table_and_bad_designs_named():
    result = coaegis("analyse", "glider", "--design", "s_ref=0.133,aspect_ratio=6.05", timeout=120)
    assert result.returncode == 0, result.stderr
    for label in ("stall speed", "best glide", "minimum sink", "roll mode", "wing modes", "roll to 45 deg",
                  "45 deg turn", "radius"):
        assert label in result.stdout
    for design, name in (("s_ref=0.5,aspect_ratio=10", "s_ref"), ("s_ref=0.2,aspect_ratio=40", "aspect_ratio"),
                         ("glidey", "feather")):
        bad = coaegis("analyse", "glider", "--design", design, timeout=60)
        assert bad.returncode == 1 and name in bad.stderr and "Traceback" not in bad.stderr


def test_analyse_ppf_json_and_a_bad_speed_limit():
    result = coaegis("analyse", "ppf", "--design", "x_cg_w=-0.54,k_alpha=254.16,k_beta=30", "--json", timeout=120)
    assert result.returncode == 0, result.stderr
    out = json.loads(result.stdout)
    assert {"flutter", "divergence", "reversal", "design"} <= set(out)
    assert all(math.isfinite(f["speed"]) for f in out["flutter"])
    bad = coaegis("analyse", "ppf", "--design", "x_cg_w=-0.54,k_alpha=254.16,k_beta=30", "--u-max", "-1")
    assert bad.returncode == 1 and "--u-max" in bad.stderr


def test_analyse_glider_grid_writes_the_metrics_and_maps_of_every_design(tmp_path):
    from coaegis.common.cases.glider.flight_metrics import METRICS, design_metrics

    out = tmp_path / "maps"
    result = coaegis("analyse", "glider", "--grid", "2x2", "--out", str(out), timeout=180)
    assert result.returncode == 0, result.stderr
    saved = json.loads((out / "glider_metrics.json").read_text())
    assert saved["grid"] == [2, 2] and saved["units"] == METRICS and len(saved["designs"]) == 4
    corners = {(d["s_ref"], d["aspect_ratio"]) for d in saved["designs"]}
    assert corners == {(0.04, 4.0), (0.3, 4.0), (0.04, 24.0), (0.3, 24.0)}
    again = design_metrics([[0.3, 24.0]])[0]
    [row] = [d for d in saved["designs"] if (d["s_ref"], d["aspect_ratio"]) == (0.3, 24.0)]
    for name in METRICS:
        assert row[name] == again[name], name  # the batched grid gives the one-design numbers
    assert (out / "glider_maps.png").stat().st_size > 10_000
    for grid in ("3", "1x5", "3x30", "axb"):
        bad = coaegis("analyse", "glider", "--grid", grid, "--out", str(tmp_path / "bad"), timeout=60)
        assert bad.returncode == 1 and "--grid" in bad.stderr and not (tmp_path / "bad").exists()
