"""One registry of cases: the built-ins in code, installed plugins through the `coaegis.cases`
entry points, read by the config, the CLI, the report and every service.

The plugin is a real installed distribution (a package and its .dist-info with entry_points.txt
on PYTHONPATH, which importlib.metadata reads as it reads site-packages), and its case runs end
to end: config, launcher, optimiser, learner and worker all find it through the registry.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

from coaegis.common.cases import available_cases, case_origins, get_case
from coaegis.common.config import ConfigError, build_config
from coaegis.services.case_hooks import has_analysis, has_report_figures

PLUGIN = '''
import dataclasses

from coaegis.common.cases import get_case


def demo(episode_steps, params):
    """The spring-mass-damper under another name, with a preset of its own: the built-in's, with
    fields set after it by their flat names."""
    base = get_case("smd", episode_steps, params)
    return dataclasses.replace(base, name="demo", title="a spring-mass-damper from a plugin",
                               preset={**base.preset, "total_steps": 8192, "n_env": 8, "n_design": 4,
                                       "n_inner": 1, "n_freeze": 1, "n_prune": 2, "n_eval": 4},
                               ppo_preset={"learning_rate": 1e-3}, analysis=None, report_figures=None)


def wrong_name(episode_steps, params):
    return get_case("smd", episode_steps, params)
'''
ENTRY_POINTS = """[coaegis.cases]
demo = coaegis_demo_case:demo
broken = coaegis_demo_missing:factory
misnamed = coaegis_demo_case:wrong_name
smd = coaegis_demo_case:demo
"""


@pytest.fixture(scope="module")
def plugin_env(tmp_path_factory) -> dict:
    site = tmp_path_factory.mktemp("site")
    (site / "coaegis_demo_case").mkdir()
    (site / "coaegis_demo_case" / "__init__.py").write_text(PLUGIN)
    info = site / "coaegis_demo_case-0.3.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: coaegis-demo-case\nVersion: 0.3\n")
    (info / "entry_points.txt").write_text(ENTRY_POINTS)
    return {**os.environ, "PYTHONPATH": os.pathsep.join([str(site), os.environ.get("PYTHONPATH", "")]).rstrip(os.pathsep)}


def coaegis(*args, env, timeout=120):
    return subprocess.run([sys.executable, "-m", "coaegis.services.cli", *args], capture_output=True, text=True,
                          timeout=timeout, env=env)


def test_the_built_ins_are_registered_in_code_with_their_presets():
    assert {"smd", "ppf", "glider"} <= set(available_cases())
    assert all(case_origins()[name] == ("built-in", None) for name in ("smd", "ppf", "glider"))
    glider = get_case("glider")
    assert glider.preset["algorithm.total_steps"] == 6_000_000 and glider.preset["transport.learner_threads"] == 2
    assert build_config("glider").transport.learner_threads == 2 and build_config("ppf").algorithm.total_steps == 600_000
    assert get_case("smd").ppo_preset == {"anneal_lr": False} and build_config("smd").ppo.anneal_lr is False
    assert get_case("glider").ppo_preset == {"anneal_lr": False} and get_case("ppf").ppo_preset == {}
    assert get_case("glider").named_designs["feather"]
    assert has_analysis(get_case("ppf")) and has_analysis(get_case("glider")) and not has_analysis(get_case("smd"))
    assert has_report_figures(get_case("glider")) and not has_report_figures(get_case("smd"))
    with pytest.raises(ConfigError, match="unknown case 'nope'"):
        build_config("nope")


@pytest.mark.integration
def test_coaegis_cases_lists_plugins_with_their_origin_and_errors(plugin_env):
    result = coaegis("cases", "--json", env=plugin_env)
    assert result.returncode == 0, result.stderr[-2000:]
    listed = {row["case"]: row for row in json.loads(result.stdout)["cases"]}
    assert listed["smd"]["origin"] == "built-in"  # a plugin cannot take a built-in's name ...
    assert listed["demo"]["origin"] == "plugin coaegis-demo-case 0.3"
    assert listed["demo"]["design_space"] == {"k": [-1.0, 1.0], "c": [-1.0, 1.0]}
    assert "coaegis_demo_missing" in listed["broken"]["error"] and "ModuleNotFoundError" in listed["broken"]["error"]
    assert "not a CaseSpec named 'misnamed'" in listed["misnamed"]["error"]
    ignored = json.loads(result.stdout)["ignored"]
    assert len(ignored) == 1 and "'smd'" in ignored[0] and "built-in" in ignored[0]  # ... and says so
    table = coaegis("cases", env=plugin_env)
    assert "| demo | plugin coaegis-demo-case 0.3 | a spring-mass-damper from a plugin |" in table.stdout


@pytest.mark.integration
def test_a_plugin_that_fails_to_import_is_refused_naming_it(plugin_env, tmp_path):
    result = coaegis("run", "broken", "--run-dir", str(tmp_path / "r"), env=plugin_env)
    assert result.returncode == 2
    assert "case 'broken': plugin coaegis-demo-case 0.3 (coaegis_demo_missing:factory) failed to import" \
        in result.stderr, result.stderr[-2000:]
    assert not (tmp_path / "r").exists()  # refused before anything started
    unknown = coaegis("run", "nope", env=plugin_env)
    assert unknown.returncode == 2 and "unknown case 'nope'" in unknown.stderr


@pytest.mark.integration
def test_a_plugin_case_runs_end_to_end_on_its_own_preset(plugin_env, tmp_path):
    run_dir = tmp_path / "demo"
    result = coaegis("run", "demo", "--workers", "1", "--run-dir", str(run_dir), "--no-progress", env=plugin_env,
                     timeout=180)
    assert result.returncode == 0, result.stderr[-3000:]
    summary = json.loads((run_dir / "summary.json").read_text())
    assert summary["case"] == "demo" and summary["total_steps"] == 8192  # the plugin's preset
    assert set(summary["best_design"]) == {"k", "c"}
    assert "learning_rate = 0.001" in (run_dir / "config.toml").read_text()
