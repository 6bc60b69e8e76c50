"""MPPI controller: importance weights, zero noise, determinism, the predictor is the simulator, bounds."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import warp as wp

from control import MPPI, MPPIConfig, Plant, Task
from control import kernels as K
from control.task import CostWeights
from control.weights import launch_importance_weights
from sim import make_scene
from sim.types import make_control, make_state


def _seed(s: int = 0) -> None:
    np.random.seed(s)


@pytest.fixture(scope="module")
def scene():
    return make_scene("patch")


@pytest.fixture(scope="module")
def plant(scene):
    return Plant(scene)


def _task(scene, plant, offset_mm=(6.0, -3.0, 0.0)) -> Task:
    p = np.array([[0.035, 0.005, 0.0]])
    start = Task.from_points(scene, plant.model, p, p).points_from_positions(plant.positions(), plant.model)
    return Task.from_points(scene, plant.model, p, start + np.asarray(offset_mm) * 1e-3)


def _make(scene, plant, **overrides) -> MPPI:
    cfg = dataclasses.replace(MPPIConfig(rollouts=8, horizon=3), **overrides)
    return MPPI(scene, _task(scene, plant), cfg)


def _weights(costs, temperature=1.0, adaptive=0, ess=4.0, skip=-1):
    cost = wp.array(np.asarray(costs, np.float32), dtype=float, device="cpu")
    w = wp.zeros(len(costs), dtype=float, device="cpu")
    stats = wp.zeros(len(K.Stat), dtype=float, device="cpu")
    launch_importance_weights(temperature, ess, adaptive, skip, cost, w, stats)
    return w.numpy().astype(np.float64), stats.numpy()


# ---------------------------------------------------------------------------------------------------- weights
@pytest.mark.parametrize("adaptive", [0, 1])
@pytest.mark.parametrize(
    "costs",
    [
        [5.0] * 16,  # all equal
        [1e30, 2e30, 3e30, 1e30],  # huge
        [0.0, 1e37, 3e38, 1e-30],  # extreme spread
        [1.0, 1.0 + 1e-6, 1.0 + 2e-6],  # tiny spread
        [3.0, float("inf"), float("nan"), 4.0],  # blown-up rollouts
    ],
)
def test_weights_finite_and_normalised(costs, adaptive):
    w, stats = _weights(costs, temperature=0.5, adaptive=adaptive)
    assert np.all(np.isfinite(w))
    assert np.all(w >= 0)
    assert w.sum() == pytest.approx(1.0, abs=1e-5)
    finite = np.isfinite(costs)
    assert np.all(w[~finite] == 0)
    best = int(np.nanargmin(np.where(finite, costs, np.inf)))
    assert w[best] == pytest.approx(w.max())


def test_weights_equal_costs_are_uniform():
    w, _ = _weights([7.0] * 10, adaptive=1)
    np.testing.assert_allclose(w, 0.1, atol=1e-6)


def test_weights_match_eq13():
    # eq. (13): w_m = exp(-(J_m - J_min)/lambda) / sum_j exp(-(J_j - J_min)/lambda)
    costs = np.array([3.0, 1.0, 2.5, 10.0])
    lam = 0.7
    w, stats = _weights(costs, temperature=lam, adaptive=0)
    ref = np.exp(-(costs - costs.min()) / lam)
    np.testing.assert_allclose(w, ref / ref.sum(), rtol=1e-5)
    assert stats[K.Stat.COST_MIN] == pytest.approx(1.0)


def test_adaptive_temperature_hits_ess_target():
    rng = np.random.default_rng(1)
    costs = rng.uniform(0, 1e4, 64)
    w, stats = _weights(costs, adaptive=1, ess=8.0)
    assert 1.0 / np.sum(w**2) == pytest.approx(8.0, rel=0.02)
    assert stats[K.Stat.ESS] == pytest.approx(8.0, rel=0.02)


def test_hold_world_gets_no_weight():
    w, stats = _weights([5.0, 1.0, 3.0], adaptive=1, skip=1)
    assert w[1] == 0 and w.sum() == pytest.approx(1.0, abs=1e-6) and w[2] > w[0]
    assert stats[K.Stat.INVALID_ROLLOUTS] == 0 and stats[K.Stat.COST_MIN] == pytest.approx(3.0)


def test_no_finite_cost_leaves_weights_zero():
    w, stats = _weights([float("nan"), float("inf")])
    assert np.all(w == 0)
    assert stats[K.Stat.INVALID_ROLLOUTS] == 2


# ---------------------------------------------------------------------------------------------------- controller
def test_zero_noise_leaves_nominal_sequence(scene, plant):
    _seed()
    mppi = _make(scene, plant, noise_std=0.0)
    u = np.zeros((3, 1, 3), np.float32)
    u[:, 0, 0] = [-0.001, -0.0005, 0.0002]
    mppi._nominal.assign(u)
    cmd = mppi.command(plant.state)
    np.testing.assert_allclose(cmd, plant.gripper_positions() + u[0], atol=1e-7)
    # shifted by one, last entry repeated (shift_fill = "last")
    np.testing.assert_allclose(mppi.nominal()[:, 0], u[[1, 2, 2], 0], atol=1e-7)
    assert mppi.weights().sum() == pytest.approx(1.0, abs=1e-5)


def test_a_seeded_nominal_steps_at_the_rate_limit_along_the_plan_then_holds(scene, plant):
    mppi = _make(scene, plant, noise_std=0.0)  # H = 3, rate limit 2.5 mm
    mppi.seed_nominal(np.array([[0.006, -0.0, 0.0]]))
    np.testing.assert_allclose(mppi.nominal()[:, 0, 0], [0.0025, 0.0025, 0.001], atol=1e-7)
    mppi.seed_nominal(np.array([[0.003, 0.004, 0.0]]))  # 5 mm: two steps along the travel's direction
    np.testing.assert_allclose(mppi.nominal()[:, 0], [[0.0015, 0.002, 0], [0.0015, 0.002, 0], [0, 0, 0]], atol=1e-7)
    cmd = mppi.command(plant.state)  # noise-free: the first command is the seeded step
    np.testing.assert_allclose(cmd, plant.gripper_positions() + [[0.0015, 0.002, 0.0]], atol=1e-6)


def test_plain_shift_fills_zero(scene, plant):
    mppi = _make(scene, plant, noise_std=0.0)
    mppi = MPPI(scene, mppi.task, mppi.config.plain())
    u = np.full((3, 1, 3), 0.0005, np.float32)
    u[..., 2] = 0.0
    mppi._nominal.assign(u)
    mppi.command(plant.state)
    np.testing.assert_allclose(mppi.nominal()[:, 0], [u[1, 0], u[2, 0], [0, 0, 0]], atol=1e-7)


def test_fixed_seed_gives_same_run(scene, plant):
    def run(seed):
        m = _make(scene, plant, seed=seed)
        return np.stack([m.command(plant.state) for _ in range(3)])

    a, b, c = run(3), run(3), run(4)
    np.testing.assert_array_equal(a, b)
    assert not np.allclose(a, c)


def test_reset_restarts_the_same_sequence(scene, plant):
    m = _make(scene, plant, seed=5)
    first = [m.command(plant.state) for _ in range(2)]
    m.reset()
    again = [m.command(plant.state) for _ in range(2)]
    np.testing.assert_array_equal(np.stack(first), np.stack(again))


def test_commands_respect_rate_limit_workspace_and_plane(scene, plant):
    m = _make(scene, plant, noise_std=0.02, rate_limit=0.002)
    g0 = plant.gripper_positions()
    for _ in range(3):
        cmd = m.command(plant.state)
        assert np.linalg.norm(cmd - g0, axis=1).max() <= 0.002 + 1e-6
        assert np.all(cmd[:, 2] == pytest.approx(g0[:, 2]))  # patch: planar
        lo, hi = scene.workspace
        assert np.all(cmd >= lo - 1e-7) and np.all(cmd <= hi + 1e-7)
    targets = m._targets.numpy()  # (H, M, G, 3): every sampled path inside the box
    assert np.all(targets >= scene.workspace[0] - 1e-7) and np.all(targets <= scene.workspace[1] + 1e-7)
    steps = np.diff(np.concatenate([np.broadcast_to(g0, (1, *targets.shape[1:])), targets]), axis=0)
    assert np.linalg.norm(steps, axis=-1).max() <= 0.002 + 1e-6


def test_predictor_rollout_matches_plant_without_mismatch(scene, plant):
    """With stiffness_scale 1, the plant's solver settings, colouring and rest shape, world 0 (the nominal sequence)
    of the predictor ends where the plant ends when driven by the same gripper targets: the predictor really is
    the simulator."""
    H = 3
    cfg = MPPIConfig(rollouts=4, horizon=H, noise_std=0.0, stiffness_scale=1.0, substeps=plant.solver.substeps,
                     iterations=plant.solver.iterations, dt=plant.dt, integral_gain=0.0,
                     colouring=scene.colouring, rest_at_plant=False)  # fmt: skip
    m = MPPI(scene, _task(scene, plant), cfg)
    u = np.zeros((H, 1, 3), np.float32)
    u[:, 0] = [-0.002, 0.001, 0.0]
    m._nominal.assign(u)
    m.command(plant.state)
    predicted = m.state.positions.numpy()[0]
    ref_state = make_state(plant.model, 1)
    ref_state.assign(plant.state)
    ctrl = make_control(plant.model, 1)
    p = plant.gripper_positions()
    for t in range(H):
        p = p + u[t]
        ctrl.gripper_targets.assign(p[None].astype(np.float32))
        plant.solver.step(ref_state, ref_state, ctrl, plant.dt)
    ref = ref_state.positions.numpy()[0]
    moved = np.abs(ref - plant.positions()).max()
    assert moved > 1e-3  # the tissue did move
    np.testing.assert_allclose(predicted, ref, atol=1e-6)


def test_predictor_in_another_colour_order_tracks_the_same_material_points(scene, plant):
    """The predictor's colouring (DSATUR by default) orders its tets differently from the plant's: the task's
    target tets are mapped to the same node tuples, so the tracking cost sees the same material points."""
    from control.mppi import same_tets

    task = _task(scene, plant)
    m = MPPI(scene, task, MPPIConfig(rollouts=2, horizon=1))
    assert m.config.colouring != scene.colouring
    assert not np.array_equal(m.model.tets_np, plant.model.tets_np)
    mapped = m._point_tet.numpy()
    np.testing.assert_array_equal(m.model.tets_np[mapped], plant.model.tets_np[task.point_tet])
    np.testing.assert_array_equal(same_tets(task.point_tet, plant.model.tets_np, plant.model.tets_np), task.point_tet)


def test_mismatch_changes_the_prediction(scene, plant):
    def predicted(scale):
        cfg = MPPIConfig(rollouts=2, horizon=2, noise_std=0.0, stiffness_scale=scale)
        m = MPPI(scene, _task(scene, plant), cfg)
        u = np.zeros((2, 1, 3), np.float32)
        u[:, 0] = [-0.002, 0.0, 0.0]
        m._nominal.assign(u)
        m.command(plant.state)
        return m.state.positions.numpy()[0]

    assert np.abs(predicted(1.0) - predicted(0.5)).max() > 1e-6
    assert MPPI(scene, _task(scene, plant), MPPIConfig(stiffness_scale=0.7)).model.youngs_modulus.numpy()[0] == (
        pytest.approx(0.7 * scene.material.youngs_modulus)
    )


@pytest.mark.parametrize("drift", [False, True])
def test_horizon_cost_is_tracking_and_safety_of_the_recorded_steps(scene, plant, drift):
    """With the control weights at 0, every rollout's cost is eq. (1a)'s tracking of the target points its steps
    recorded plus the safety penalties of their peaks, with the drift correction's hold-world offsets: recomputed
    here in float64 from the recorded steps (fails if a step, the terminal weight or the hold world is dropped)."""
    w = CostWeights(control_rate=0.0, smoothness=0.0, strain=5.0e6)
    task = dataclasses.replace(_task(scene, plant, offset_mm=(9.0, -4.0, 0.0)), weights=w)
    cfg = MPPIConfig(rollouts=8, horizon=3, seed=2, noise_std=0.004, drift_correction=drift, strain_correction=0.0)
    m = MPPI(scene, task, cfg)
    for _ in range(2):
        m.command(plant.state)
    H, hold = cfg.horizon, m._hold
    y = m._step_points.numpy().astype(np.float64)  # (H, M, P)
    s, f = (a.numpy().astype(np.float64) for a in (m._step_strain, m._step_force))  # (H, M)
    y_plant = m._y_plant.numpy().astype(np.float64)
    goals = m._goals_eff.numpy().astype(np.float64)
    plant_peaks = m._plant_strain.numpy().astype(np.float64)
    if drift:
        y = y_plant[None, None] + (y - y[:, hold : hold + 1])
        s = plant_peaks[0] + np.maximum(s - s[:, hold : hold + 1], 0.0)
        f = plant_peaks[1] + np.maximum(f - f[:, hold : hold + 1], 0.0)
    weight = np.full(H, w.tracking)
    weight[-1] += w.terminal
    cost = np.einsum("t,tm->m", weight, ((y - goals[None, None]) ** 2).sum(axis=(2, 3)))
    lim, soft = task.strain_limit, task.strain_margin * task.strain_limit
    excess = np.maximum(s - soft, 0.0) / lim
    cost += (w.strain * excess**2 + np.where(s > lim, w.hard_penalty * (1.0 + (s - lim) / lim), 0.0)).sum(axis=0)
    if np.isfinite(task.force_limit):
        fl, fs = task.force_limit, task.strain_margin * task.force_limit
        cost += (w.force * (np.maximum(f - fs, 0.0) / fl) ** 2
                 + np.where(f > fl, w.hard_penalty * (1.0 + (f - fl) / fl), 0.0)).sum(axis=0)  # fmt: skip
    assert np.ptp(cost) > 1.0  # the rollouts differ
    np.testing.assert_allclose(m.costs(), cost, rtol=2e-5)
    np.testing.assert_allclose(m._peak_strain.numpy(), s.max(axis=0), rtol=1e-6)


def test_config_refuses_bad_values():
    with pytest.raises(ValueError, match="rollouts"):
        MPPIConfig(rollouts=1)
    with pytest.raises(ValueError, match="noise_beta"):
        MPPIConfig(noise_beta=1.0)
    with pytest.raises(ValueError, match="shift_fill"):
        MPPIConfig(shift_fill="wrap")


def test_config_safety_filter_values_and_plain():
    assert MPPIConfig().safety_filter and not MPPIConfig().plain().safety_filter
    with pytest.raises(ValueError, match="filter_rate"):
        MPPIConfig(filter_rate=0.0)
    with pytest.raises(ValueError, match="sensitivity_memory"):
        MPPIConfig(sensitivity_memory=1.5)


def _filter_scale(peaks, sensitivity, step, rate=0.5, strain_limit=0.2, force_limit=8.0, use_force=1) -> float:
    """The safety filter's scale for a step of ``step`` (m, one gripper at the origin, along x)."""
    dev = "cpu"
    nominal = wp.array(np.array([[[step, 0.0, 0.0]]], np.float32), dtype=wp.vec3, device=dev)
    start = wp.zeros((1, 1), dtype=wp.vec3, device=dev)
    scale, stats = wp.zeros(1, dtype=float, device=dev), wp.zeros(8, dtype=float, device=dev)
    big = wp.vec3(1.0, 1.0, 1.0)
    wp.launch(K.safety_filter, dim=1,
              inputs=[-big, big, rate, strain_limit, force_limit, use_force,
                      wp.array(np.asarray(peaks, np.float32), dtype=float, device=dev),
                      wp.array(np.asarray(sensitivity, np.float32), dtype=float, device=dev), start, nominal],
              outputs=[scale, stats], device=dev)  # fmt: skip
    assert stats.numpy()[6] == scale.numpy()[0]
    return float(scale.numpy()[0])


def test_safety_filter_is_a_barrier_on_the_measured_rate():
    # sensitivity = [s_prev, f_prev, L_s 1/m, L_f N/m, c_s, c_f N]; strain limit 0.2, force limit 8 N, rate 0.5
    step = 0.002
    assert _filter_scale([0.10, 1.0], [0, 0, 0.0, 0.0, 0.001, 0.04], step) == 1.0  # nothing measured yet
    assert _filter_scale([0.10, 1.0], [0, 0, 20.0, 100.0, 0.001, 0.04], step) == 1.0  # 0.04 <= 0.5 * 0.1 - 0.001
    # near the limit: L a d + c = rate (s_lim - s)
    a = _filter_scale([0.19, 1.0], [0, 0, 20.0, 100.0, 0.001, 0.04], step)
    assert a == pytest.approx((0.5 * 0.01 - 0.001) / (20.0 * step), rel=1e-4)
    assert _filter_scale([0.1985, 1.0], [0, 0, 20.0, 100.0, 0.001, 0.04], step) == 0.0  # even holding is tight
    assert _filter_scale([0.21, 1.0], [0, 0, 20.0, 100.0, 0.001, 0.04], step) == 0.0  # over the limit: hold
    # force binds on its own, and not when the task has no force limit
    a = _filter_scale([0.05, 7.0], [0, 0, 20.0, 400.0, 0.001, 0.04], step)
    assert a == pytest.approx((0.5 * 1.0 - 0.04) / (400.0 * step), rel=1e-4)
    assert _filter_scale([0.05, 7.0], [0, 0, 20.0, 400.0, 0.001, 0.04], step, use_force=0) == 1.0


def test_update_sensitivity_learns_rate_and_drift():
    dev = "cpu"
    sens = wp.array(np.array([0, 0, 0, 0, 0.001, 0.04], np.float32), dtype=float, device=dev)
    prev = wp.zeros(1, dtype=wp.vec3, device=dev)
    counter = wp.zeros(1, dtype=int, device=dev)

    def measure(s, f, x, count=1):
        counter.fill_(count)
        wp.launch(K.update_sensitivity, dim=1,
                  inputs=[0.0005, 0.9, 0.001, 0.04, wp.array([s, f], dtype=float, device=dev),
                          wp.array(np.array([[[x, 0.0, 0.0]]], np.float32), dtype=wp.vec3, device=dev), counter],
                  outputs=[sens, prev], device=dev)  # fmt: skip
        return sens.numpy().astype(np.float64)

    np.testing.assert_allclose(measure(0.05, 1.0, 0.0, count=0), [0.05, 1.0, 0, 0, 0.001, 0.04], atol=1e-7)
    v = measure(0.07, 1.5, 0.002)  # a 2 mm move: +0.02 strain, +0.5 N
    np.testing.assert_allclose(v[2:4], [10.0, 250.0], rtol=1e-4)
    np.testing.assert_allclose(v[4:], [0.001, 0.04], rtol=1e-4)  # the rate explains it all
    v = measure(0.075, 1.5, 0.0021)  # 0.1 mm (under min_step): the rate forgets, the +0.005 is drift
    np.testing.assert_allclose(v[2], 9.0, rtol=1e-4)
    np.testing.assert_allclose(v[4], 0.005 - 9.0 * 0.0001, rtol=1e-3)
    v = measure(0.07, 1.4, 0.0041)  # strain falls: nothing new, both forget
    np.testing.assert_allclose(v[2:4], [8.1, 202.5], rtol=1e-4)
    assert v[4] == pytest.approx(0.9 * (0.005 - 0.0009), rel=1e-3) and v[5] == pytest.approx(0.04, rel=1e-4)


def test_safety_filter_scales_the_applied_step(scene, plant):
    """Just under the strain limit with a measured rate bound, the applied step is cut to what the barrier
    allows; with the filter off (or in the plain variant) the same state gives the planned step."""
    s_now = plant.diagnostics().peak_strain

    def step(filtered: bool) -> float:
        task = _task(scene, plant)
        task.strain_limit = s_now + 0.004
        m = MPPI(scene, task, MPPIConfig(rollouts=8, horizon=3, noise_std=0.0, safety_filter=filtered))
        u = np.zeros((3, 1, 3), np.float32)
        u[:, 0, 0] = -0.002
        m._nominal.assign(u)
        # as if measured: the plant rested here at the last iteration, strain rate bound 10 per m
        m._sensitivity.assign(np.array([s_now, 0.0, 10.0, 0.0, *m._drift0], np.float32))
        m._gripper_prev.assign(plant.gripper_positions().astype(np.float32))
        m._counter.fill_(1)
        cmd = m.command(plant.state)
        return float(np.linalg.norm(cmd - plant.gripper_positions()))

    planned, filtered = step(False), step(True)
    assert planned == pytest.approx(0.002, rel=1e-3)
    allowed = (0.5 * 0.004 - 0.005 * (s_now + 0.004)) / (10.0 * 0.98)  # memory 0.98 forgets a little first
    assert filtered == pytest.approx(allowed, rel=1e-3)


def test_set_goals_and_task_errors(scene, plant):
    m = _make(scene, plant)
    g = m.task.goals + 0.001
    m.set_goals(g)
    np.testing.assert_allclose(m._goals.numpy(), g, atol=1e-7)
    np.testing.assert_allclose(m.task.errors(g), 0.0, atol=1e-12)
    with pytest.raises(IndexError, match="target 3"):
        m.task.set_goal(3, [0, 0, 0])


def test_task_refuses_far_point(scene, plant):
    with pytest.raises(ValueError, match="outside the tissue"):
        Task.from_points(scene, plant.model, [[0.0, 0.0, 0.05]], [[0.0, 0.0, 0.05]])
    with pytest.raises(ValueError, match="surface vertex"):
        Task.from_vertices(scene, plant.model, [10**6], [[0, 0, 0]])


def test_cuda_graph_needs_cuda(scene, plant):
    with pytest.raises(ValueError, match="CUDA"):
        _make(scene, plant, use_cuda_graph=True)


@pytest.mark.skipif(not wp.is_cuda_available(), reason="needs CUDA")
def test_cuda_graph_replay_matches_eager_on_cuda():
    scene = make_scene("patch")
    plant = Plant(scene, device="cuda")

    def run(graph):
        plant.reset()
        task = _task(scene, plant)
        m = MPPI(scene, task, MPPIConfig(rollouts=16, horizon=3, seed=2, use_cuda_graph=graph), device="cuda")
        out = []
        for _ in range(4):
            cmd = m.command(plant.state)
            plant.step(cmd)
            out.append(cmd)
        return np.stack(out)

    np.testing.assert_allclose(run(True), run(False), atol=1e-6)


# ---------------------------------------------------------------------------------------------------- rest at plant
def test_rest_at_state_makes_a_state_stress_free():
    from sim.solver import XPBDSolver, rest_at_state, with_own_rest_shape

    ref = make_scene("patch").build()
    model = with_own_rest_shape(ref)
    state = make_state(model, 1)
    x = state.positions.numpy()
    rng = np.random.default_rng(0)
    state.positions.assign((x + rng.normal(0.0, 2e-4, x.shape)).astype(np.float32))
    strain_before = XPBDSolver(ref).compute_diagnostics(state).max_strain.numpy().max()
    rest_at_state(model, ref, state)
    strain = XPBDSolver(model).compute_diagnostics(state).max_strain
    assert strain_before > 0.01
    assert np.abs(strain.numpy()).max() < 1e-4  # the perturbed shape is now the rest shape
    np.testing.assert_array_equal(ref.tet_rest_inv.numpy(), make_scene("patch").build().tet_rest_inv.numpy())
    with pytest.raises(ValueError, match="own arrays"):
        rest_at_state(ref, ref, state)


@pytest.fixture(scope="module")
def liver():
    scene = make_scene("liver")
    return scene, Plant(scene)


@pytest.mark.parametrize("rest_at_plant", [True, False])
def test_rest_at_plant_keeps_a_held_predictor_at_the_plant_state(liver, rest_at_plant):
    """Grippers held still, from the settled liver: on the plant's state as its rest shape (no gravity) the softer
    predictor stays where the plant is; on its original rest shape it sags away (the drift that distorted its
    response to the grippers). Measured (largest node motion, 2-core CPU): 0.4 mm against 75 mm."""
    scene, plant = liver
    p = scene.mesh.nodes[[100]]
    task = Task.from_points(scene, plant.model, p, p)
    m = MPPI(scene, task, MPPIConfig(rollouts=2, horizon=6, noise_std=0.0, rest_at_plant=rest_at_plant))
    m.command(plant.state)
    drift = np.abs(m.state.positions.numpy() - plant.positions()[None]).max()
    if rest_at_plant:
        assert drift < 1e-3
    else:
        assert drift > 5e-3


def test_gpu_default_chooses_the_colour_cap_by_mesh_and_rollouts():
    """MPPIConfig.gpu() picks the predictor's colour cap from the mesh and M (sim.solver_gpu.choose_colour_cap);
    the CPU default keeps max_colour_size. The fine liver's predictor then has at most that many per colour."""
    assert MPPIConfig.gpu().colour_cap_auto and not MPPIConfig().colour_cap_auto
    scene = make_scene("liver-fine")
    target = scene.surface_vertices[[2161]]
    for m, cap in ((300, 128), (2, 256)):
        config = MPPIConfig.gpu(rollouts=m, horizon=1)
        task = Task.from_points(scene, scene.build(), target, target + 0.01)
        mppi = MPPI(scene, task, config)
        sizes = np.diff(mppi.model.tet_colour_offsets) + np.diff(mppi.model.attach_colour_offsets)
        assert mppi.colour_cap == cap and sizes.max() <= cap
