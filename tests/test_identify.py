"""Online stiffness identification: replica copies, the estimator against a known plant, noise, an inclusion,
and the predictor taking the estimate."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from control import MPPI, MPPIConfig, Plant, Task
from control.identify import Identifier, IdentifyConfig, inclusion_mask, with_inclusion
from control.replicas import CopyGrasp, Replicas, model_tet_order
from sim import XPBDSolver, make_scene
from sim.types import make_control, make_state

PATCH_E = 20e3


@pytest.fixture(scope="module")
def patch():
    return make_scene("patch")


def _pull(plant: Plant, step_mm=(-2.0, 0.5, 0.0)) -> np.ndarray:
    """The next command of a scripted pull of the patch's gripper (m)."""
    return plant.gripper_positions() + np.asarray(step_mm) * 1e-3


def _identify(scene, plant, prior_E, steps, config=None, noise=0.0, inclusion=None, seed=0):
    """Drive the plant with a scripted pull for ``steps`` steps while the identifier watches; its estimates."""
    idf = Identifier(scene, config, prior_youngs_modulus=prior_E, inclusion=inclusion, dt=plant.dt)
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(steps):
        cmd = _pull(plant)
        idf.remember(plant.state)
        plant.step(cmd)
        force = plant.diagnostics().gripper_force
        obs = idf.observe(plant.positions(), force, rng, position_noise=noise, force_noise=0.01 if noise else 0.0)
        out.append(idf.update(cmd, obs))
    return out


def test_a_copy_with_the_base_grasp_and_scale_steps_exactly_like_the_base(patch):
    base = patch.build()
    rep = Replicas(base, 3)
    solver, rsolver = XPBDSolver(base, substeps=2, iterations=2), XPBDSolver(rep.model, substeps=2, iterations=2)
    st, rst = make_state(base, 1), make_state(rep.model, 1)
    ctrl, rctrl = make_control(base, 1), make_control(rep.model, 1)
    g = ctrl.gripper_targets.numpy() + np.array([-0.003, 0.001, 0.0], np.float32)
    ctrl.gripper_targets.assign(g)
    rctrl.gripper_targets.assign(np.tile(g, (1, 3, 1)))
    for _ in range(3):
        solver.step(st, st, ctrl, 0.1)
        rsolver.step(rst, rst, rctrl, 0.1)
    x = st.positions.numpy()[0]
    xr = rst.positions.numpy()[0].reshape(3, base.num_nodes, 3)
    assert np.abs(x - base.rest_positions_np).max() > 1e-3  # it moved
    for r in range(3):
        np.testing.assert_array_equal(xr[r], x)
    f = solver.compute_diagnostics(st).gripper_force.numpy()[0]
    fr = rsolver.compute_diagnostics(rst).gripper_force.numpy()[0]
    for r in range(3):
        np.testing.assert_array_equal(fr[r], f[0])


def test_copies_have_their_own_grasp_and_stiffness(patch):
    """Copy 1 grasped elsewhere and twice as stiff equals a model built with that grasp and E x 2."""
    base = patch.build()
    point = np.array([[0.0, 0.05, 0.0]])
    other = patch.with_grippers(point).with_material(youngs_modulus=2 * PATCH_E).build()
    grasp = CopyGrasp(nodes=[patch.grasped_nodes(point[0])], positions=point)
    scale = np.ones((2, base.num_tets))
    scale[1] *= 2.0
    rep = Replicas(base, 2, grasps=[CopyGrasp.of_model(base), grasp], tet_scale=scale)
    solvers = [XPBDSolver(m, substeps=2, iterations=2) for m in (rep.model, other, base)]
    states = [make_state(m, 1) for m in (rep.model, other, base)]
    g = make_control(rep.model, 1).gripper_targets.numpy()
    g[0, 1] += [0.002, -0.003, 0.0]
    controls = [make_control(m, 1) for m in (rep.model, other, base)]
    controls[0].gripper_targets.assign(g)
    controls[1].gripper_targets.assign(g[:, 1:])
    for _ in range(3):
        for solver, st, ctrl in zip(solvers, states, controls, strict=False):
            solver.step(st, st, ctrl, 0.1)
    xr = states[0].positions.numpy()[0].reshape(2, base.num_nodes, 3)
    np.testing.assert_allclose(xr[1], states[1].positions.numpy()[0], atol=1e-6)
    np.testing.assert_array_equal(xr[0], states[2].positions.numpy()[0])  # copy 0: the base, gripper held still
    # tet_index: a base tet's strain is found at its replica index in each copy
    strain = solvers[0].compute_diagnostics(states[0]).max_strain.numpy()[0]
    t = np.arange(base.num_tets)
    other_strain = solvers[1].compute_diagnostics(states[1]).max_strain.numpy()[0]
    np.testing.assert_allclose(strain[rep.tet_index(t, 1)], other_strain, atol=1e-5)
    np.testing.assert_array_equal(
        strain[rep.tet_index(t, 0)], solvers[2].compute_diagnostics(states[2]).max_strain.numpy()[0]
    )


@pytest.mark.parametrize("prior_factor", [0.4, 2.5])
def test_identifies_a_known_plant_youngs_modulus_not_its_prior(patch, prior_factor):
    """The plant is 1.6 x the nominal E; from a prior 0.4 x / 2.5 x that, the estimate is within 5% after 8 steps of
    a scripted pull (an estimator that returned its prior would be 60% / 150% off)."""
    true_E = 1.6 * PATCH_E
    plant = Plant(patch.with_material(youngs_modulus=true_E))
    est = _identify(patch, plant, prior_factor * true_E, steps=8)
    E = est[-1].values["youngs_modulus"]
    assert abs(E / true_E - 1) < 0.05, [e.values for e in est]
    assert 0 < est[-1].std["youngs_modulus"] < 0.1 * true_E
    assert est[-1].updates == 8


@pytest.mark.parametrize("prior_factor", [0.4, 2.5])
def test_the_iterated_update_lands_where_one_linearization_falls_short(patch, prior_factor):
    """From exact observations of a scripted pull: the update linearized again at its new estimate (the default, up
    to 3 replays) is at least 3x closer to the plant's E after two steps than one linearization (measured: 2.7% /
    5.5% against 11.3% / 19.7% off from 0.4x / 2.5x; the first step is the trust region's)."""
    off = {}
    for gn in (1, 3):
        plant = Plant(patch)
        config = IdentifyConfig(gauss_newton_iterations=gn)
        est = _identify(patch, plant, prior_factor * PATCH_E, steps=2, config=config)
        off[gn] = abs(est[-1].values["youngs_modulus"] / PATCH_E - 1)
    assert off[3] < off[1] / 3, off


def test_identifies_with_half_a_millimetre_of_position_noise(patch):
    """0.5 mm Gaussian noise on every tracked coordinate (and 0.01 N on the force): within 10% after 10 steps."""
    true_E = 0.7 * PATCH_E
    plant = Plant(patch.with_material(youngs_modulus=true_E))
    est = _identify(patch, plant, 2.5 * true_E, steps=10, noise=0.0005, seed=3)
    E = est[-1].values["youngs_modulus"]
    assert abs(E / true_E - 1) < 0.1, [e.values for e in est]
    assert 0.5 < est[-1].innovation < 2.0  # the residual is the noise: the model fits


@pytest.mark.parametrize("parameters", [("youngs_modulus",), ("youngs_modulus", "inclusion")])
def test_the_replay_at_the_plants_stiffness_is_the_plants_step_bit_for_bit(patch, parameters):
    """E alone replays in worlds of the base model, E with a region in copies of one world: either way the
    hypothesis at the plant's own stiffness computes the plant's step exactly, and a stiffer one a larger force."""
    plant = Plant(patch)
    idf = Identifier(patch, IdentifyConfig(parameters=parameters), inclusion=(np.array([0.03, 0.0, 0.0]), 0.015),
                     dt=plant.dt)  # fmt: skip
    assert (idf.replicas is None) == (len(parameters) == 1)
    for _ in range(3):
        cmd = _pull(plant)
        idf.remember(plant.state)
        plant.step(cmd)
    thetas = np.zeros((idf.hypotheses, len(parameters)))
    thetas[1, 0] = 0.3
    y, f = idf.predict(cmd, thetas)
    np.testing.assert_array_equal(y[0], plant.positions()[idf.observed_nodes])
    np.testing.assert_array_equal(f[0], plant.diagnostics().gripper_force)
    np.testing.assert_array_equal(y[2], y[0])  # an untouched hypothesis of the batch
    assert np.linalg.norm(f[1]) > 1.1 * np.linalg.norm(f[0])


def test_copies_split_among_cpu_threads_replay_as_one_piece(patch, monkeypatch):
    """E, the attachment-free patch's inclusion: the R = 5 copies in one chunk per CPU thread (1, 2 and 3 chunks)
    replay bit for bit what one chunk does, every hypothesis with its own stiffness field."""
    from sim import cpu_threads as ct

    plant = Plant(patch)
    for _ in range(2):
        cmd = _pull(plant)
        plant.step(cmd)
    before, cmd = plant.state, _pull(plant)
    out = {}
    for n in (1, 2, 3):
        monkeypatch.setenv(ct.ENV, str(n))
        idf = Identifier(patch, IdentifyConfig(parameters=("youngs_modulus", "inclusion")),
                         inclusion=(np.array([0.03, 0.0, 0.0]), 0.015), dt=plant.dt)  # fmt: skip
        assert len(idf.replicas) == n and idf.hypotheses == 5
        idf.remember(before)
        thetas = np.linspace(-0.5, 0.5, 2 * idf.hypotheses).reshape(idf.hypotheses, 2)
        for _ in range(2):  # the second call runs the chunks on threads (the first loads the kernels in one piece)
            out[n] = idf.predict(cmd, thetas)
    f = out[1][1]
    assert np.all(np.abs(np.diff(np.linalg.norm(f, axis=2)[:, 0])) > 1e-4)  # every hypothesis its own force
    for n in (2, 3):
        np.testing.assert_array_equal(out[n][0], out[1][0])
        np.testing.assert_array_equal(out[n][1], out[1][1])


def _push_and_hold(patch, probe_copies: int, step_mm, push: int = 8, hold: int = 12):
    """Exact observations of a scripted move of the patch's gripper for ``push`` steps, then ``hold`` steps still,
    from a prior 0.4 x the plant's E: the estimates / true E (push + hold,) and the probes' largest position
    spread (m) of every update."""
    plant = Plant(patch)
    idf = Identifier(patch, IdentifyConfig(probe_copies=probe_copies), prior_youngs_modulus=0.4 * PATCH_E, dt=plant.dt)
    ratio, spread = [], []
    for k in range(push + hold):
        cmd = plant.gripper_positions() + (np.asarray(step_mm) * 1e-3 if k < push else 0.0)
        idf.remember(plant.state)
        plant.step(cmd)
        est = idf.update(cmd, idf.observe(plant.positions(), plant.diagnostics().gripper_force))
        ratio.append(est.values["youngs_modulus"] / PATCH_E)
        spread.append(idf.last_spread["positions"].max(initial=0.0))
    return np.array(ratio), np.array(spread)


def test_probes_find_where_a_step_is_chaotic_and_keep_the_estimate_through_a_hold(patch):
    """Pushing the patch (resting on its support) toward its clamped corners brings nodes to a contact / buckling
    bifurcation: a 1e-4 change of E then moves some by up to a millimetre, in the plant too. The probes see it in
    most steps of the push and in almost none of a pull; with that part weighted as model error the estimate from
    exact observations stays within 2.5% of the plant's E through the hold (1.4% measured; 2.9% without probes)."""
    _, pull_spread = _push_and_hold(patch, 2, (-2.0, 0.5, 0.0))
    assert np.median(pull_spread) < 5e-6  # smooth: ~1e-4 of a finite-difference change of ~0.1 mm
    ratio, push_spread = _push_and_hold(patch, 2, (2.0, 0.5, 0.0))
    assert np.median(push_spread) > 1e-4
    assert np.abs(ratio[8:] - 1).max() < 0.025, ratio


def test_identifies_the_factor_of_a_stiff_inclusion(patch):
    center, radius = np.array([0.03, 0.0, 0.0]), 0.015
    plant = Plant(with_inclusion(patch, center, radius, 5.0))
    cfg = IdentifyConfig(parameters=("inclusion",))
    est = _identify(patch, plant, PATCH_E, steps=10, config=cfg, inclusion=(center, radius))
    assert abs(est[-1].values["inclusion"] / 5.0 - 1) < 0.15, [e.values for e in est]
    assert est[0].values["inclusion"] != 1.0


def test_the_predictor_takes_the_estimate_in_place(patch):
    plant = Plant(patch)
    p = np.array([[0.035, 0.005, 0.0]])
    task = Task.from_points(patch, plant.model, p, p + 0.003)
    mppi = MPPI(patch, task, MPPIConfig(rollouts=4, horizon=2))
    E_arr, scale_arr = mppi.model.youngs_modulus, mppi.model.tet_stiffness_scale
    mask = inclusion_mask(patch, np.array([0.0, 0.0, 0.0]), 0.02)
    mppi.set_material(youngs_modulus=12e3, tet_scale=np.where(mask, 4.0, 1.0))
    assert mppi.model.youngs_modulus is E_arr and mppi.model.tet_stiffness_scale is scale_arr  # no rebuild
    assert mppi.model.youngs_modulus.numpy()[0] == pytest.approx(12e3)
    order = model_tet_order(mppi.model, patch.mesh.tets)
    np.testing.assert_allclose(mppi.model.tet_stiffness_scale.numpy(), np.where(mask, 4.0, 1.0)[order])
    with pytest.raises(ValueError, match="tet_scale must be"):
        mppi.set_material(tet_scale=np.ones(3))


def test_settings_are_checked(patch):
    with pytest.raises(ValueError, match="IdentifyConfig.parameters"):
        IdentifyConfig(parameters=("stiffness",))
    with pytest.raises(ValueError, match="no inclusion region"):
        Identifier(patch, IdentifyConfig(parameters=("inclusion",)))
    with pytest.raises(ValueError, match="holds no tissue tet"):
        inclusion_mask(patch, np.array([1.0, 1.0, 1.0]), 0.01)
    cfg = dataclasses.replace(IdentifyConfig(), parameters=("youngs_modulus", "attachment"))
    assert Identifier(patch, cfg).names == ["youngs_modulus"]  # the patch has no attachment tets


def test_scenario_keys_identify_and_add_an_inclusion():
    from control.runner import build_scenario, run_scenario
    from control.scenario import ScenarioError, parse_scenario

    data = {
        "scene": "patch",
        "grippers": [{"point": [0.05, 0.0, 0.0]}],
        "targets": [{"point": [0.035, 0.005, 0.0], "goal_offset_mm": [-9.0, 3.0, 0.0]}],
        "predictor": {"stiffness_scale": 0.4},
        "identification": {"enabled": True},
        "controller": {"rollouts": 12, "horizon": 3},
        "run": {"max_iterations": 12, "check_reach": False},  # what matters here is the estimate, not the goal
    }
    r = run_scenario(parse_scenario(data))
    ident = r.identification
    assert ident["parameters"] == ["youngs_modulus"] and len(ident["estimate"]) == r.iterations
    assert abs(ident["final"]["youngs_modulus"] / PATCH_E - 1) < 0.1, ident["estimate"]  # from 0.4 x
    # the inclusion is in the plant only; the controller's scene does not have it
    inclusion = {"center": [0.03, 0.0, 0.0], "radius_mm": 15, "factor": 4.0}
    sc = parse_scenario({**data, "inclusion": inclusion})
    assert sc.inclusion["radius"] == pytest.approx(0.015)
    scene, plant, task, cfg = build_scenario(sc)
    mask = inclusion_mask(scene, np.array(inclusion["center"]), 0.015)
    order = model_tet_order(plant.model, scene.mesh.tets)
    np.testing.assert_allclose(plant.model.tet_stiffness_scale.numpy(), np.where(mask, 4.0, 1.0)[order])
    assert scene.tet_stiffness_scale is None
    for bad, match in (({"center": [0, 0, 0], "radius_mm": 10}, "needs factor"),
                       ({"center": [0, 0, 0], "radius_mm": 10, "factor": -1}, "inclusion.factor"),
                       ({"centre": [0, 0, 0]}, "unknown key inclusion.'centre'")):  # fmt: skip
        with pytest.raises(ScenarioError, match=match):
            parse_scenario({**data, "inclusion": bad})
    with pytest.raises(ScenarioError, match="identification"):
        parse_scenario({**data, "identification": {"enable": True}})
