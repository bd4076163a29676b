"""One glider model per batch: designs written into the compiled MjModel in place.

The in-place fields must equal a fresh MJCF compile bit for bit, a reused batch must fly
exactly as a fresh one, and a layout the model must not hold is refused before anything is
written, naming the slot and the field.
"""

import dataclasses

import mujoco
import numpy as np
import pytest

from coaegis.common.cases import get_case
from coaegis.common.cases.glider import GliderParams, ThermalGliderBatch
from coaegis.common.cases.glider import batch as batch_module
from coaegis.common.cases.glider.layout import glider_layout
from coaegis.common.cases.glider.mjcf import glider_xml
from coaegis.common.cases.glider.model_fields import DesignFields
from coaegis.common.config import build_config
from coaegis.services.design_optimiser.core import OptimiserCore
from coaegis.services.learner.core import LearnerCore
from coaegis.services.rollout_worker.core import WorkerCore

# The compiler's statistics (rendering scale, and the constraint solver's tolerance scale that a
# model without contacts or constraints never reads) and the light's offset from the centre of
# mass (read only by lights that track it; the glider's is fixed) keep the first compile's values.
NOT_WRITTEN = {"stat", "light_poscom0"}


def random_designs(rng, n):
    space = ThermalGliderBatch.design_space
    return rng.uniform(space.lower, space.upper, (n, space.dim))


def model_arrays(m: mujoco.MjModel) -> dict[str, np.ndarray]:
    out = {}
    for name in dir(m):
        if name.startswith("_") or name in NOT_WRITTEN:
            continue
        try:
            value = getattr(m, name)
        except Exception:  # noqa: BLE001 (properties that need a context)
            continue
        if isinstance(value, np.ndarray):
            out[name] = value.copy()
    for sub in ("opt", "vis"):
        for name in dir(getattr(m, sub)):
            value = getattr(getattr(m, sub), name)
            if not name.startswith("_") and isinstance(value, (int, float, np.ndarray)):
                out[f"{sub}.{name}"] = np.array(value)
    return out


@pytest.mark.parametrize("draw", range(3))
def test_in_place_fields_equal_a_fresh_compile_bit_for_bit(draw):
    p, n = GliderParams(), 6
    rng = np.random.default_rng(draw)
    first = [glider_layout(s, a, p) for s, a in random_designs(rng, n)]
    second = [glider_layout(s, a, p) for s, a in random_designs(rng, n)]
    model = mujoco.MjModel.from_xml_string(glider_xml(first, p))
    data = mujoco.MjData(model)
    before = model_arrays(model)
    qpos = data.qpos.copy()
    DesignFields(model, n, p).write(data, second)
    np.testing.assert_array_equal(data.qpos, qpos)
    got, want = model_arrays(model), model_arrays(mujoco.MjModel.from_xml_string(glider_xml(second, p)))
    assert got.keys() == want.keys()
    differ = [k for k in want if not np.array_equal(got[k], want[k])]
    # The bodies' inverse weights (read by the constraint solver and mouse perturbations only,
    # neither of which a glider without contacts has) are computed per glider: to an ulp.
    assert set(differ) <= {"body_invweight0"}
    np.testing.assert_allclose(got["body_invweight0"], want["body_invweight0"], rtol=4e-16, atol=0)
    # ... and the write did change the model (the designs differ in every glider).
    assert not np.array_equal(before["body_mass"], got["body_mass"])
    assert not np.array_equal(before["jnt_stiffness"], got["jnt_stiffness"])


def fly(b: ThermalGliderBatch, steps: int, seed: int) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(steps):
        obs, rewards, terminated, truncated, final_obs = b.step(rng.uniform(-1, 1, (b.n_slots, 2)))
        out += [obs, rewards, terminated, truncated, final_obs, b.data.qpos.copy(), b.data.qvel.copy()]
    return out


def test_a_reused_batch_flies_exactly_as_a_fresh_one_without_recompiling():
    n, rng = 5, np.random.default_rng(7)
    used = ThermalGliderBatch(n, seeds=list(range(n)))
    used.set_designs(np.arange(n), random_designs(rng, n))
    used.reset(np.arange(n))
    fly(used, 40, seed=1)  # crashes, auto-resets, flexed wings: a history to leave behind
    model = used.model
    seeds, designs = [11, 12, 13, 14, 15], random_designs(rng, n)
    used.reseed(np.arange(n), seeds)
    used.set_designs(np.arange(n), designs)
    obs_used = used.reset(np.arange(n))
    fresh = ThermalGliderBatch(n, seeds=seeds)
    fresh.set_designs(np.arange(n), designs)
    obs_fresh = fresh.reset(np.arange(n))
    assert used.model is model  # written in place, not recompiled
    np.testing.assert_array_equal(obs_used, obs_fresh)
    for a, b in zip(fly(used, 60, seed=2), fly(fresh, 60, seed=2)):
        np.testing.assert_array_equal(a, b)


def test_designs_changed_mid_flight_keep_every_gliders_state():
    n, rng = 4, np.random.default_rng(3)
    b = ThermalGliderBatch(n, seeds=list(range(n)))
    b.set_designs(np.arange(n), random_designs(rng, n))
    b.reset(np.arange(n))
    fly(b, 5, seed=0)
    qpos, qvel, t = b.data.qpos.copy(), b.data.qvel.copy(), b.t.copy()
    new = random_designs(rng, 2)
    b.set_designs([1, 3], new)
    b._ensure_model()
    np.testing.assert_array_equal(b.data.qpos, qpos)
    np.testing.assert_array_equal(b.data.qvel, qvel)
    np.testing.assert_array_equal(b.t, t)
    L = glider_layout(*new[1], b.params)
    body = mujoco.mj_name2id(b.model, mujoco.mjtObj.mjOBJ_BODY, "g3s4")
    assert b.model.body_mass[body] == L.section_mass
    np.testing.assert_array_equal(b.model.body_inertia[body], L.section_inertia)


def test_a_design_outside_the_space_is_refused_by_name_before_anything_is_written():
    b = ThermalGliderBatch(2, seeds=[0, 1])
    b.set_designs([0, 1], [[0.2, 10.0], [0.1, 12.0]])
    b.reset([0, 1])
    masses = b.model.body_mass.copy()
    with pytest.raises(ValueError, match="aspect_ratio"):
        b.set_designs([1], [[0.1, 99.0]])
    b.step(np.zeros((2, 2)))
    np.testing.assert_array_equal(b.model.body_mass, masses)


def test_an_inconsistent_layout_names_the_slot_and_the_field_and_the_model_never_steps(monkeypatch):
    b = ThermalGliderBatch(3, seeds=[0, 1, 2])
    b.set_designs([0, 1, 2], [[0.2, 10.0], [0.1, 12.0], [0.15, 8.0]])
    b.reset([0, 1, 2])
    b.step(np.zeros((3, 2)))
    masses, qpos = b.model.body_mass.copy(), b.data.qpos.copy()
    real = batch_module.glider_layout

    def broken(s_ref, aspect_ratio, params):  # a layout no physical glider has
        layout = real(s_ref, aspect_ratio, params)
        return dataclasses.replace(layout, section_mass=0.0) if aspect_ratio == 20.0 else layout

    monkeypatch.setattr(batch_module, "glider_layout", broken)
    b.set_designs([2], [[0.15, 20.0]])
    for _ in range(2):  # it stays refused: the model never steps with it
        with pytest.raises(ValueError, match=r"glider slot 2: body_mass = 0\.0"):
            b.step(np.zeros((3, 2)))
    np.testing.assert_array_equal(b.model.body_mass, masses)
    np.testing.assert_array_equal(b.data.qpos, qpos)


def test_design_fields_check_inertia_and_springs_by_slot():
    p = GliderParams()
    layouts = [glider_layout(0.2, 10.0, p), glider_layout(0.1, 12.0, p)]
    model = mujoco.MjModel.from_xml_string(glider_xml(layouts, p))
    fields = DesignFields(model, 2, p)
    bad_inertia = [layouts[0], dataclasses.replace(layouts[1], section_inertia=(1e-6, 1e-6, 1.0))]
    with pytest.raises(ValueError, match="glider slot 1: body_inertia .* triangle inequality"):
        fields.write(mujoco.MjData(model), bad_inertia)
    with pytest.raises(ValueError, match="glider slot 0: twist_damping = -1.0"):
        fields.write(mujoco.MjData(model), [dataclasses.replace(layouts[0], d_twist=-1.0), layouts[1]])
    with pytest.raises(ValueError, match="expected 2 layouts"):
        fields.write(mujoco.MjData(model), layouts[:1])


def worker_fragments(reuse: bool):
    """Two workers' worth of rounds over three allocation epochs, each with new designs."""
    config = build_config("glider", overrides={"algorithm.n_env": 3, "algorithm.n_step": 8, "algorithm.n_inner": 1,
                                               "algorithm.n_design": 2, "algorithm.total_steps": 72, "evaluation.n_eval": 2})
    case = config.case_spec()
    learner, optimiser = LearnerCore(config, case), OptimiserCore(config, case)
    worker = WorkerCore("w", config, case, reuse_sims=reuse)
    worker.handle_weights(learner.weights_message())
    out = []
    for version in range(3):
        allocation = optimiser.new_allocation(version)
        plan = learner.plan_round(["w"], allocation)
        [(fragment, _)] = worker.handle_round(plan)
        learner.add_fragment(fragment)
        learner.update()
        worker.handle_weights(learner.weights_message())
        out.append(fragment)
    request = {"request": 1, "version": worker.policy_version, "incarnation": worker.incarnation,
               "designs": allocation["designs"], "seeds": np.array([5, 6, 7]),
               "assignment": {"w": np.arange(3, dtype=np.int32)}}
    [first] = worker.handle_eval(request)  # 3 items: one block
    worker.eval_cache = {}
    [second] = worker.handle_eval(dict(request, request=2))
    evals = [first, second]
    return out, evals, worker.sims.built


@pytest.mark.integration
def test_a_worker_builds_its_models_once_and_its_results_do_not_change():
    reused, reused_evals, built_reused = worker_fragments(reuse=True)
    fresh, fresh_evals, built_fresh = worker_fragments(reuse=False)
    # Reused: one model for training, one for evaluations (the training slots keep theirs while
    # an evaluation runs between rounds); fresh: one per epoch (3) and per evaluation (2).
    assert built_reused == 2 and built_fresh == 5
    for a, b in zip(reused, fresh):
        assert a.keys() == b.keys()
        for key in a:
            if key in ("timeline", "sim_s", "policy_s", "incarnation"):  # timings; a new learner
                continue
            np.testing.assert_array_equal(a[key], b[key], err_msg=key)
    assert not np.array_equal(reused[0]["designs"], reused[1]["designs"])  # the designs did change
    for a, b in zip(reused_evals, fresh_evals):
        np.testing.assert_array_equal(a["returns"], b["returns"])
        np.testing.assert_array_equal(a["lengths"], b["lengths"])
    np.testing.assert_array_equal(reused_evals[0]["returns"], reused_evals[1]["returns"])
    assert get_case("glider").make_batch(1, [0]).reusable
