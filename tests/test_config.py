"""Run configuration: the case's own parameters (case_params) from TOML and --set, checked
against the case and carried through the resolved config.toml of a run."""

import pytest

from coaegis.common.cases import get_case
from coaegis.common.config import ConfigError, build_config, config_from_dict, to_toml


def test_case_params_reach_the_case_and_survive_the_run_directorys_config(tmp_path):
    (tmp_path / "ppf.toml").write_text('case = "ppf"\n[case_params]\nterminal_penalty = true\n')
    config = build_config("ppf", file=tmp_path / "ppf.toml", overrides={"case_params.beta_dot_weight": 0})
    assert config.case_params == {"terminal_penalty": True, "beta_dot_weight": 0}
    case = get_case(config.case, config.episode_steps, config.case_params)
    batch = case.make_batch(1, [0])
    assert batch.params.terminal_penalty is True and batch.params.beta_dot_weight == 0.0
    # the resolved config.toml of a run reads back to the same config, parameters included
    import tomllib

    again = config_from_dict(tomllib.loads(to_toml(config)))
    assert again == config
    assert build_config("ppf").case_params == {}  # the paper's case by default
    assert get_case("ppf").make_batch(1, [0]).params.terminal_penalty is False


def test_an_ideal_torque_source_is_inf_and_survives_the_config_toml():
    import tomllib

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
    import tomllib

    # a run directory's config.toml keeps what the run used, whatever the preset says later
    assert config_from_dict(tomllib.loads(to_toml(told))).ppo.anneal_lr is True


def test_the_glider_preset_prunes_late_with_adaptive_evaluations_and_the_paper_table_is_kept():
    config = build_config("glider")
    assert (config.n_freeze, config.n_prune, config.eval_max_batches) == (20, 5, 4)
    assert config.freeze_steps == 1_310_720  # the first prune after the policy has left its floor
    paper = build_config("glider", overrides={"n_freeze": 10, "n_prune": 10, "eval_max_batches": 1,
                                              "ppo.anneal_lr": True})
    assert (paper.n_freeze, paper.n_prune, paper.eval_max_batches, paper.ppo.anneal_lr) == (10, 10, 1, True)
    ppf = build_config("ppf")  # the other cases keep the paper's schedule
    assert (ppf.n_freeze, ppf.n_prune, ppf.eval_max_batches) == (10, 10, 1)


def test_the_glider_preset_makes_the_final_choice_on_32_missions_and_the_paper_choice_is_an_override():
    config = build_config("glider")
    assert (config.final_candidates, config.final_episodes, config.final_phase) == (16, 32, "sample")
    means_alone = build_config("glider", overrides={"final_candidates": 0, "final_episodes": 0})
    assert (means_alone.final_candidates, means_alone.final_episodes) == (0, 0)
    for case in ("smd", "ppf"):  # the cheap cases report Algorithm 1's means
        assert (build_config(case).final_candidates, build_config(case).final_episodes) == (0, 0)


def test_the_glider_preset_lets_the_final_choice_take_back_a_pruned_design_and_the_others_do_not():
    assert build_config("glider").final_pruned is True
    assert build_config("glider", overrides={"final_pruned": False}).final_pruned is False
    assert not build_config("smd").final_pruned and not build_config("ppf").final_pruned
    # final_phase=choose reports the design it chose, so the preset's final_pruned must be turned off with it
    with pytest.raises(ConfigError, match="final_pruned: cannot be true with final_phase=choose.*final_pruned=false"):
        build_config("glider", overrides={"final_phase": "choose"})
    chosen = build_config("glider", overrides={"final_phase": "choose", "final_pruned": False})
    assert (chosen.final_phase, chosen.final_pruned) == ("choose", False)


def test_the_glider_preset_gives_the_ppo_update_two_threads_and_a_bad_count_is_named():
    assert build_config("glider").learner_threads == 2
    assert build_config("smd").learner_threads == 1 and build_config("ppf").learner_threads == 1
    assert build_config("glider", overrides={"learner_threads": 1}).learner_threads == 1
    with pytest.raises(ConfigError, match="learner_threads: must be >= 1"):
        build_config("glider", overrides={"learner_threads": 0})
    import tomllib

    told = build_config("glider", overrides={"learner_threads": 3})
    assert config_from_dict(tomllib.loads(to_toml(told))).learner_threads == 3


def test_glider_case_params_take_a_spring_model_by_name_and_ranges_as_pairs():
    config = build_config("glider", overrides={"case_params.stiffness_model": "beam",
                                               "case_params.thermal_radius": [10, 20]})
    params = get_case(config.case, config.episode_steps, config.case_params).params
    assert params.stiffness_model == "beam" and params.thermal_radius == (10.0, 20.0)
    with pytest.raises(ConfigError, match="case_params: GliderParams.stiffness_model must be 'paper' or 'beam'"):
        build_config("glider", overrides={"case_params.stiffness_model": "soft"})
    with pytest.raises(ConfigError, match=r"case_params.thermal_radius: expected tuple\[float,float\], got list"):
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
    with pytest.raises(ConfigError, match=r"n_step: an allocation epoch of n_inner x n_step = 2 x 512 = 1024 steps"):
        longer.check_episode_limit(longer.case_spec().episode_steps)
    fixed = build_config("glider", overrides={"case_params.mission_time": 204.8, "mode": "fixed",
                                              "design": "feather"})
    fixed.check_episode_limit(fixed.case_spec().episode_steps)  # no epochs to fit in: any mission time
    assert fixed.case_spec().episode_steps == 2048
