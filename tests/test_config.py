"""Run configuration: the nested groups and their checks, the spellings a file and --set may
use (dotted, tables, and the flat names of the run directories' single-table files), and the
case's own parameters (case_params) from TOML and --set, checked against the case and carried
through the resolved config.toml of a run."""

import ast
import dataclasses
import inspect
import tomllib
from pathlib import Path

import pytest

from coaegis.common import config as config_module
from coaegis.common.cases import get_case
from coaegis.common.config import (FLAT_NAMES, GMM_ONLY_FIELDS, GROUPS, OUTER_LOOP_FIELDS, AlgorithmConfig, ConfigError,
                                   EvaluationConfig, RunConfig, TransportConfig, build_config, config_from_dict, nested,
                                   replace, to_toml)
from coaegis.services.cli import parse_set

REPO = Path(__file__).resolve().parents[1]


def test_case_params_reach_the_case_and_survive_the_run_directorys_config(tmp_path):
    (tmp_path / "ppf.toml").write_text('case = "ppf"\n[case_params]\nterminal_penalty = true\n')
    config = build_config("ppf", file=tmp_path / "ppf.toml", overrides={"case_params.beta_dot_weight": 0})
    assert config.case_params == {"terminal_penalty": True, "beta_dot_weight": 0}
    case = get_case(config.case, config.episode_steps, config.case_params)
    batch = case.make_batch(1, [0])
    assert batch.params.terminal_penalty is True and batch.params.beta_dot_weight == 0.0
    # the resolved config.toml of a run reads back to the same config, parameters included
    again = config_from_dict(tomllib.loads(to_toml(config)))
    assert again == config
    assert build_config("ppf").case_params == {}  # the paper's case by default
    assert get_case("ppf").make_batch(1, [0]).params.terminal_penalty is False


def test_an_ideal_torque_source_is_inf_and_survives_the_config_toml():
    config = build_config("ppf", overrides={"case_params.actuator_no_load_speed": float("inf")})
    again = config_from_dict(tomllib.loads(to_toml(config)))
    params = again.case_spec().params
    assert params.actuator_no_load_speed == float("inf") and params.hinge_damping == params.damping_beta
    default = build_config("ppf").case_spec().params
    assert default.hinge_damping == pytest.approx(default.damping_beta + default.t_max / default.actuator_no_load_speed)


@pytest.mark.parametrize("overrides, message", [
    ({"case_params.terminal_penatly": True},
     "case_params.terminal_penatly: unknown field (allowed: actuator_no_load_speed, angle_limit, "),
    ({"case_params.terminal_penalty": 1}, "case_params.terminal_penalty: expected bool, got int 1"),
    ({"case_params.dt": "fast"}, "case_params.dt: expected float, got str 'fast'"),
    ({"case_params.dt": -0.1}, "case_params: PPFParams.dt must be > 0"),
    ({"case_params.wagner": [0.1, 0.2]}, "case_params.wagner: unknown field (allowed: "),
    ({"case_params.actuator_no_load_speed": 0.0}, "case_params: PPFParams.actuator_no_load_speed must be > 0"),
    ({"case_params.actuator_no_load_speed": float("nan")}, "case_params: PPFParams.actuator_no_load_speed must be"),
])
def test_bad_case_params_name_the_field(overrides, message):
    with pytest.raises(ConfigError, match=message.replace(".", r"\.").replace("(", r"\(")):
        build_config("ppf", overrides=overrides)


def test_case_params_of_the_other_cases_are_checked_against_their_own_fields():
    assert build_config("glider", overrides={"case_params.n_updrafts": 4}).case_params == {"n_updrafts": 4}
    with pytest.raises(ConfigError, match=r"case_params\.terminal_penalty: unknown field \(allowed: .*n_updrafts"):
        build_config("glider", overrides={"case_params.terminal_penalty": True})
    with pytest.raises(ConfigError, match=r"case_params\.n_updrafts: unknown field \(allowed: .*f_max"):
        build_config("smd", overrides={"case_params.n_updrafts": 4})
    # built directly (without a run config), the case names its own parameter class
    with pytest.raises(ValueError, match="case_params.n_updrafts: not a settable field of SMDParams"):
        get_case("smd", 0, {"n_updrafts": 4})


def test_the_smd_and_glider_presets_train_at_a_constant_learning_rate_unless_told():
    assert build_config("smd").ppo.anneal_lr is False and build_config("glider").ppo.anneal_lr is False
    assert build_config("ppf").ppo.anneal_lr is True
    told = build_config("smd", overrides={"ppo.anneal_lr": True})
    assert told.ppo.anneal_lr is True
    # a run directory's config.toml keeps what the run used, whatever the preset says later
    assert config_from_dict(tomllib.loads(to_toml(told))).ppo.anneal_lr is True


def test_the_glider_preset_prunes_late_with_adaptive_evaluations_and_the_paper_table_is_kept():
    config = build_config("glider")
    assert (config.algorithm.n_freeze, config.algorithm.n_prune, config.evaluation.eval_max_batches) == (20, 5, 4)
    assert config.freeze_steps == 1_310_720  # the first prune after the policy has left its floor
    paper = build_config("glider", overrides={"algorithm.n_freeze": 10, "algorithm.n_prune": 10,
                                              "evaluation.eval_max_batches": 1, "ppo.anneal_lr": True})
    assert (paper.algorithm.n_freeze, paper.algorithm.n_prune, paper.evaluation.eval_max_batches,
            paper.ppo.anneal_lr) == (10, 10, 1, True)
    ppf = build_config("ppf")  # the other cases keep the paper's schedule
    assert (ppf.algorithm.n_freeze, ppf.algorithm.n_prune, ppf.evaluation.eval_max_batches) == (10, 10, 1)


def test_the_glider_preset_makes_the_final_choice_on_32_missions_and_the_paper_choice_is_an_override():
    config = build_config("glider")
    assert (config.evaluation.final_candidates, config.evaluation.final_episodes, config.evaluation.final_phase) == \
        (16, 32, "sample")
    means_alone = build_config("glider", overrides={"evaluation.final_candidates": 0, "evaluation.final_episodes": 0})
    assert (means_alone.evaluation.final_candidates, means_alone.evaluation.final_episodes) == (0, 0)
    for case in ("smd", "ppf"):  # the cheap cases report Algorithm 1's means
        assert (build_config(case).evaluation.final_candidates, build_config(case).evaluation.final_episodes) == (0, 0)


def test_the_glider_preset_lets_the_final_choice_take_back_a_pruned_design_and_the_others_do_not():
    assert build_config("glider").evaluation.final_pruned is True
    assert build_config("glider", overrides={"evaluation.final_pruned": False}).evaluation.final_pruned is False
    assert not build_config("smd").evaluation.final_pruned and not build_config("ppf").evaluation.final_pruned
    # final_phase=choose reports the design it chose, so the preset's final_pruned must be turned off with it
    with pytest.raises(ConfigError, match="evaluation.final_pruned: cannot be true with evaluation.final_phase=choose"
                                          ".*evaluation.final_pruned=false"):
        build_config("glider", overrides={"evaluation.final_phase": "choose"})
    chosen = build_config("glider", overrides={"evaluation.final_phase": "choose", "evaluation.final_pruned": False})
    assert (chosen.evaluation.final_phase, chosen.evaluation.final_pruned) == ("choose", False)


def test_the_glider_preset_gives_the_ppo_update_two_threads_and_a_bad_count_is_named():
    assert build_config("glider").transport.learner_threads == 2
    assert build_config("smd").transport.learner_threads == 1 and build_config("ppf").transport.learner_threads == 1
    assert build_config("glider", overrides={"transport.learner_threads": 1}).transport.learner_threads == 1
    with pytest.raises(ConfigError, match=r"transport\.learner_threads: must be >= 1 \(got 0\)"):
        build_config("glider", overrides={"transport.learner_threads": 0})
    told = build_config("glider", overrides={"transport.learner_threads": 3})
    assert config_from_dict(tomllib.loads(to_toml(told))).transport.learner_threads == 3


def test_glider_case_params_take_a_spring_model_by_name_and_ranges_as_pairs():
    config = build_config("glider", overrides={"case_params.stiffness_model": "beam",
                                               "case_params.thermal_radius": [10, 20]})
    params = get_case(config.case, config.episode_steps, config.case_params).params
    assert params.stiffness_model == "beam" and params.thermal_radius == (10.0, 20.0)
    with pytest.raises(ConfigError, match="case_params: GliderParams.stiffness_model must be 'paper' or 'beam'"):
        build_config("glider", overrides={"case_params.stiffness_model": "soft"})
    with pytest.raises(ConfigError, match=r"case_params.thermal_radius: expected tuple\[float, float\], got list"):
        build_config("glider", overrides={"case_params.thermal_radius": [10, 20, 30]})
    with pytest.raises(ConfigError, match="case_params: GliderParams.thermal_radius must be"):
        build_config("glider", overrides={"case_params.thermal_radius": [20, 10]})


def test_the_glider_wing_material_is_set_by_name():
    from coaegis.common.cases.glider.params import MATERIALS

    config = build_config("glider", overrides={"case_params.material": "xps_foam"})
    params = get_case(config.case, config.episode_steps, config.case_params).params
    assert params.material == MATERIALS["xps_foam"] and params.material.density == pytest.approx(28.03, abs=0.01)
    assert MATERIALS["xps_foam"].youngs_modulus == pytest.approx(13.79e6, rel=1e-3)  # 2 000 psi
    with pytest.raises(ConfigError, match=r"case_params.material: unknown material 'steel' \(known: balsa, "):
        build_config("glider", overrides={"case_params.material": "steel"})
    with pytest.raises(ConfigError, match="case_params.material: expected str"):
        build_config("glider", overrides={"case_params.material": 2.0e9})


def test_the_glider_mission_is_set_by_case_params_within_the_episode_reporting_rule():
    config = build_config("glider", overrides={"case_params.mission_time": 51.2, "case_params.start_altitude": 40.0,
                                               "case_params.updraft_strength": [1.0, 4.0]})
    case = config.case_spec()
    assert case.episode_steps == 512 and case.params.start_altitude == 40.0
    assert case.params.updraft_strength == (1.0, 4.0)
    config.check_episode_limit(case.episode_steps)  # half an allocation epoch: fine
    longer = build_config("glider", overrides={"case_params.mission_time": 204.8})
    with pytest.raises(ConfigError, match=r"algorithm\.n_step: an allocation epoch of n_inner x n_step = 2 x 512 = 1024"):
        longer.check_episode_limit(longer.case_spec().episode_steps)
    fixed = build_config("glider", overrides={"case_params.mission_time": 204.8, "mode": "fixed",
                                              "design": "feather"})
    fixed.check_episode_limit(fixed.case_spec().episode_steps)  # no epochs to fit in: any mission time
    assert fixed.case_spec().episode_steps == 2048


# --- the nested groups ------------------------------------------------------------------------

@pytest.mark.parametrize("overrides, message", [
    ({"evaluation.n_eval": 0}, "evaluation.n_eval: must be >= 1 (got 0)"),
    ({"n_eval": 0}, "evaluation.n_eval: must be >= 1 (got 0)"),  # named by its dotted name in any spelling
    ({"algorithm.prune_fraction": 1.0}, "algorithm.prune_fraction: must be in [0, 1) (got 1.0)"),
    ({"algorithm.n_freeze": -1}, "algorithm.n_freeze: must be >= 0 (got -1)"),
    ({"algorithm.outer_weights": "ranked"}, "algorithm.outer_weights: must be one of standardised, raw (got 'ranked')"),
    ({"evaluation.eval_z": float("inf")}, "evaluation.eval_z: must be a positive number (got inf)"),
    ({"transport.round_timeout_s": 0}, "transport.round_timeout_s: must be positive (got 0.0)"),
    ({"transport.checkpoint_every": 0}, "transport.checkpoint_every: must be >= 1 (got 0)"),
    ({"ppo.gamma": 0}, "ppo.gamma: invalid value 0.0"),
    ({"episode_steps": -1}, "episode_steps: must be >= 0 (0: the case's own limit) (got -1)"),
    # the checks across fields stay on RunConfig, and name the fields as dotted too
    ({"algorithm.total_steps": 1000}, "algorithm.total_steps: must be a multiple of algorithm.n_env=16 (got 1000)"),
    ({"evaluation.final_phase": "choose"},
     "evaluation.final_candidates: must be >= 1 with evaluation.final_phase=choose"),
])
def test_the_groups_validate_and_name_the_field_by_its_dotted_name(overrides, message):
    with pytest.raises(ConfigError) as refused:
        build_config("smd", overrides=overrides)
    assert str(refused.value).startswith(message), str(refused.value)


def test_a_group_built_on_its_own_checks_itself():
    with pytest.raises(ConfigError, match=r"^evaluation\.eval_max_batches: must be >= 1 \(got 0\)$"):
        EvaluationConfig(eval_max_batches=0)
    with pytest.raises(ConfigError, match=r"^algorithm\.n_env: must be >= 1 \(got 0\)$"):
        AlgorithmConfig(n_env=0)
    with pytest.raises(ConfigError, match=r"^transport\.learner_threads: must be >= 1 \(got 0\)$"):
        TransportConfig(learner_threads=0)
    with pytest.raises(ConfigError, match=r"^algorithm\.total_steps: must be a multiple of algorithm\.n_env=7"):
        RunConfig(algorithm=AlgorithmConfig(n_env=7))
    with pytest.raises(ConfigError, match="^evaluation: expected EvaluationConfig, got dict"):
        RunConfig(evaluation={"n_eval": 4})


@pytest.mark.parametrize("overrides, message", [
    ({"evaluation.final_pruned": 1}, "evaluation.final_pruned: expected bool, got int 1"),
    ({"algorithm.n_env": True}, "algorithm.n_env: expected int, got bool True"),
    ({"algorithm.n_env": 8.0}, "algorithm.n_env: expected int, got float 8.0"),
    ({"evaluation.eval_z": "2"}, "evaluation.eval_z: expected float, got str '2'"),
    ({"evaluation.eval_z": True}, "evaluation.eval_z: expected float, got bool True"),
    ({"evaluation.prune_min_return": False}, "evaluation.prune_min_return: expected float | None, got bool False"),
    ({"ppo.target_kl": "off"}, "ppo.target_kl: expected float | None, got str 'off'"),
    ({"ppo.hidden_sizes": [64, 6.5]}, "ppo.hidden_sizes: expected tuple[int, ...], got list [64, 6.5]"),
    ({"ppo.hidden_sizes": 64}, "ppo.hidden_sizes: expected tuple[int, ...], got int 64"),
    ({"mode": 3}, "mode: expected str, got int 3"),
    ({"seed": "0"}, "seed: expected int, got str '0'"),
    ({"algorithm.outer_weights": ["raw"]}, "algorithm.outer_weights: expected str, got list ['raw']"),
    ({"evaluation": 8}, "evaluation: expected a table, got int 8"),
    ({"evaluation.n_evl": 8}, "evaluation.n_evl: unknown field (allowed: evaluation.eval_margin, "),
    ({"n_evl": 8}, "n_evl: unknown field (allowed: case, mode, design, seed, episode_steps, algorithm.*, "),
    ({"ppo.n_eval": 8}, "ppo.n_eval: unknown field (allowed: ppo.anneal_lr, "),
    ({"learning_rate": 1e-3}, "learning_rate: unknown field"),  # PPO's fields are always ppo.NAME
])
def test_values_are_checked_against_the_dataclasses_type_hints(overrides, message):
    with pytest.raises(ConfigError) as refused:
        build_config("smd", overrides=overrides)
    assert str(refused.value).startswith(message), str(refused.value)


def test_well_typed_values_are_taken_as_their_fields_hold_them():
    config = build_config("smd", overrides={"evaluation.eval_z": 3, "evaluation.prune_min_return": -50,
                                            "ppo.hidden_sizes": [32, 16], "ppo.target_kl": 0.02})
    assert config.evaluation.eval_z == 3.0 and type(config.evaluation.eval_z) is float  # an int is a float
    assert config.evaluation.prune_min_return == -50.0 and type(config.evaluation.prune_min_return) is float
    assert config.ppo.hidden_sizes == (32, 16) and config.ppo.target_kl == 0.02
    assert build_config("smd", overrides={"evaluation.prune_min_return": None}).evaluation.prune_min_return is None
    # a mistyped name suggests the field meant, in its dotted spelling
    with pytest.raises(ConfigError, match=r"did you mean evaluation\.n_eval\?"):
        build_config("smd", overrides={"n_evals": 8})


def test_every_group_field_is_documented_and_every_flat_name_has_one_home():
    source = ast.parse(inspect.getsource(config_module))
    classes = {node.name: node for node in source.body if isinstance(node, ast.ClassDef)}
    for kind in (AlgorithmConfig, EvaluationConfig, TransportConfig, RunConfig):
        body = classes[kind.__name__].body
        for i, node in enumerate(body):
            if isinstance(node, ast.AnnAssign):
                doc = body[i + 1] if i + 1 < len(body) else None
                assert isinstance(doc, ast.Expr) and isinstance(doc.value, ast.Constant) and doc.value.value.strip(), \
                    f"{kind.__name__}.{node.target.id} has no docstring"
    assert "learner_threads" in TransportConfig.__doc__ and "floats" in TransportConfig.__doc__
    # FLAT_NAMES is every field of the three groups, each in its own group, and nothing else
    homes = {f.name: f"{table}.{f.name}" for table in ("algorithm", "evaluation", "transport")
             for f in dataclasses.fields(GROUPS[table])}
    assert FLAT_NAMES == homes
    assert set(OUTER_LOOP_FIELDS) <= set(homes.values()) and set(GMM_ONLY_FIELDS) <= set(OUTER_LOOP_FIELDS)
    assert "evaluation.n_eval" not in OUTER_LOOP_FIELDS  # a fixed run's final episodes default to it
    assert len(OUTER_LOOP_FIELDS) == 18


# --- spellings: tables, dotted names, flat names ----------------------------------------------

NEW_SPELLING = '''case = "ppf"
seed = 3

[algorithm]
n_env = 8
total_steps = 8192
outer_weights = "raw"

[evaluation]
n_eval = 16
final_phase = "fix"
prune_min_return = -10

[transport]
learner_threads = 2

[case_params]
terminal_penalty = true

[ppo]
learning_rate = 1e-3
'''

FLAT_SPELLING = '''case = "ppf"
seed = 3
n_env = 8
total_steps = 8192
outer_weights = "raw"
n_eval = 16
final_phase = "fix"
prune_min_return = -10
learner_threads = 2

[case_params]
terminal_penalty = true

[ppo]
learning_rate = 1e-3
'''

SETS = ["seed=3", "n_env=8", "total_steps=8192", "outer_weights=raw", "n_eval=16", "final_phase=fix",
        "prune_min_return=-10", "learner_threads=2", "case_params.terminal_penalty=true", "ppo.learning_rate=1e-3"]


def test_the_flat_spelling_of_a_file_and_of_set_loads_to_the_same_config_as_the_new(tmp_path):
    (tmp_path / "new.toml").write_text(NEW_SPELLING)
    (tmp_path / "flat.toml").write_text(FLAT_SPELLING)
    new = build_config(file=tmp_path / "new.toml")
    assert (new.case, new.seed, new.algorithm.n_env, new.algorithm.total_steps, new.algorithm.outer_weights) == \
        ("ppf", 3, 8, 8192, "raw")
    assert (new.evaluation.n_eval, new.evaluation.final_phase, new.evaluation.prune_min_return) == (16, "fix", -10.0)
    assert new.transport.learner_threads == 2 and new.ppo.learning_rate == 1e-3
    assert new.case_params == {"terminal_penalty": True}
    assert build_config(file=tmp_path / "flat.toml") == new
    assert build_config("ppf", overrides=parse_set(SETS)) == new
    dotted = [f"{FLAT_NAMES.get(k, k)}={v}" for k, v in (s.split("=", 1) for s in SETS)]
    assert any(s.startswith("evaluation.n_eval=") for s in dotted)
    assert build_config("ppf", overrides=parse_set(dotted)) == new
    assert config_from_dict(tomllib.loads(FLAT_SPELLING)) == new == config_from_dict(new.to_dict())
    # the two spellings mix, in one file and on the command line
    mixed = FLAT_SPELLING.replace("n_eval = 16\n", "").replace("[ppo]", "[evaluation]\nn_eval = 16\n\n[ppo]")
    (tmp_path / "mixed.toml").write_text(mixed)
    assert build_config(file=tmp_path / "mixed.toml") == new


def test_an_old_run_directorys_config_toml_loads_resumes_and_is_rewritten_in_the_new_shape(tmp_path):
    """studies/glider/glider-gmm-s0/config.toml is a committed run directory's file in the flat
    spelling, made at an older glider preset: every value in it is the run's, not the preset's."""
    path = REPO / "studies" / "glider" / "glider-gmm-s0" / "config.toml"
    flat = tomllib.loads(path.read_text())
    assert "n_freeze" in flat and "algorithm" not in flat  # the flat spelling
    old = build_config(file=path)
    # where the file and today's glider preset differ, the file wins
    assert (old.algorithm.n_freeze, old.algorithm.n_prune, old.evaluation.eval_max_batches) == (10, 10, 1)
    assert old.ppo.anneal_lr is True and old.transport.learner_threads == 2
    assert (old.algorithm.total_steps, old.algorithm.n_env, old.algorithm.n_step) == (6_000_000, 128, 512)
    # every value of the file is where its flat name says
    for name, value in flat.items():
        if name in FLAT_NAMES:
            table, _, key = FLAT_NAMES[name].partition(".")
            assert getattr(getattr(old, table), key) == value, name
    assert config_from_dict(flat) == old  # as `coaegis evaluate`, `report` and `study` read it
    again = tmp_path / "config.toml"
    again.write_text(to_toml(old))
    assert build_config(file=again) == old and "[algorithm]" in again.read_text()
    assert nested(flat)["algorithm"]["n_freeze"] == 10 and nested(flat)["case"] == "glider"


def test_to_toml_round_trips_through_a_file_in_the_nested_shape(tmp_path):
    config = build_config("glider", overrides={"seed": 4, "algorithm.n_freeze": 12, "evaluation.prune_min_return": 0,
                                               "evaluation.final_phase": "fix", "transport.peer_wait_s": 30,
                                               "case_params.n_updrafts": 4, "ppo.target_kl": 0.015})
    text = to_toml(config)
    data = tomllib.loads(text)
    assert set(data) == {"case", "mode", "design", "seed", "episode_steps", *GROUPS, "case_params"}
    assert data["evaluation"]["prune_min_return"] == 0.0 and data["transport"]["peer_wait_s"] == 30.0
    assert data["algorithm"]["n_freeze"] == 12 and data["case_params"] == {"n_updrafts": 4}
    (tmp_path / "config.toml").write_text(text)
    assert build_config(file=tmp_path / "config.toml") == config
    assert config_from_dict(config.to_dict()) == config
    assert config.to_dict()["evaluation"]["final_phase"] == "fix"
    # a None field (the default: off) is left out, and reads back as None
    assert "prune_min_return" not in to_toml(build_config("smd"))


def test_a_field_given_twice_in_two_spellings_is_refused_naming_both(tmp_path):
    (tmp_path / "twice.toml").write_text('n_eval = 16\n\n[evaluation]\nn_eval = 8\n')
    with pytest.raises(ConfigError, match=r"^evaluation\.n_eval: given twice, as n_eval = 16 and \[evaluation\] n_eval = 8"):
        build_config(file=tmp_path / "twice.toml")
    with pytest.raises(ConfigError, match=r"^algorithm\.n_env: given twice, as n_env = 8 and algorithm\.n_env = 4"):
        build_config("smd", overrides=parse_set(["n_env=8", "algorithm.n_env=4"]))
    with pytest.raises(ConfigError, match=r"given twice, as \[transport\] learner_threads = 2 and learner_threads = 3"):
        config_from_dict({"transport": {"learner_threads": 2}, "learner_threads": 3})
    # the same value twice says one thing; a later layer (--set over the file) overrides, as always
    both = {"n_eval": 4, "evaluation.n_eval": 4}
    assert build_config("smd", overrides=both).evaluation.n_eval == 4
    (tmp_path / "flat.toml").write_text("n_eval = 16\n")
    assert build_config(file=tmp_path / "flat.toml", overrides={"evaluation.n_eval": 8}).evaluation.n_eval == 8


def test_replace_changes_a_groups_fields_by_a_mapping_and_checks_them():
    config = build_config("smd")
    changed = replace(config, seed=3, evaluation={"n_eval": 16, "eval_z": 3}, transport={"learner_threads": 2})
    assert (changed.seed, changed.evaluation.n_eval, changed.evaluation.eval_z) == (3, 16, 3.0)
    assert changed.transport.learner_threads == 2 and changed.transport.peer_wait_s == config.transport.peer_wait_s
    assert changed.evaluation.eval_margin == config.evaluation.eval_margin and changed.algorithm == config.algorithm
    assert (config.seed, config.evaluation.n_eval) == (0, 8)  # a copy
    with pytest.raises(ConfigError,
                       match=r"^n_eval: a field of evaluation: replace\(config, evaluation=\{'n_eval': \.\.\.\}\)"):
        replace(config, n_eval=16)
    with pytest.raises(ConfigError, match=r"^evaluation\.n_eval: must be >= 1 \(got 0\)"):
        replace(config, evaluation={"n_eval": 0})
    with pytest.raises(ConfigError, match=r"^evaluation\.final_candidates: must be >= 1 with evaluation\.final_phase"):
        replace(config, evaluation={"final_phase": "choose"})
    with pytest.raises(ConfigError, match=r"^evaluation\.n_evl: unknown field"):
        replace(config, evaluation={"n_evl": 1})
    with pytest.raises(ConfigError, match=r"^algorithm\.n_env: expected int, got str '8'"):
        replace(config, algorithm={"n_env": "8"})
    assert replace(config, ppo={"learning_rate": 1e-3}).ppo.learning_rate == 1e-3
