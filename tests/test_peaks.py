"""XPBDSolver.world_peaks (sim/peaks.py, one launch) against the five-launch path it replaces in the MPPI
rollout: compute_diagnostics (its safety_strain and gripper_force) + control.kernels.world_peaks.

On CPU with one lane per world and with 8 cooperative lanes (``wp.config.enable_cpu_blocks``: the
tile reductions really combine lanes), for the three scenes, 8 grippers and a node held by two of
them; on CUDA (skipped without a device) with several block sizes.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import warp as wp
from aot import compile_for_hopper

from control import kernels as K
from sim.peaks import grasp_pairs
from sim.scenes import make_scene
from sim.solver import XPBDSolver
from sim.types import make_control, make_state

CUDA = wp.is_cuda_available()
WORLDS = 3


def _deformed(model, steps: int = 3):
    """A solver and a state of WORLDS worlds whose grippers moved differently (world w by (w + 1) x push)."""
    solver = XPBDSolver(model, substeps=2, iterations=2)
    state, ctl = make_state(model, WORLDS), make_control(model, WORLDS)
    g0 = ctl.gripper_targets.numpy()
    push = np.array([0.003, -0.0015, 0.001], np.float32)
    for k in range(1, steps + 1):
        ctl.gripper_targets.assign(g0 + push * k * np.arange(1, WORLDS + 1, dtype=np.float32)[:, None, None])
        solver.step(state, state, ctl, 0.05)
    return solver, state


def _old_peaks(solver, state):
    """The rollout's former path: five launches, per-tet and per-gripper fields, then a max per world."""
    dev = solver.model.device
    d = solver.compute_diagnostics(state)
    strain, force = d.safety_strain, d.gripper_force
    s = wp.zeros(state.num_worlds, dtype=float, device=dev)
    f = wp.zeros(state.num_worlds, dtype=float, device=dev)
    wp.launch(K.world_peaks, dim=state.num_worlds, inputs=[strain, force], outputs=[s, f], device=dev)
    return s.numpy(), f.numpy()


def _new_peaks(solver, state, block_dim=None):
    dev = solver.model.device
    if block_dim is not None:  # the same model and settings, another number of lanes per world
        solver = XPBDSolver(solver.model, substeps=solver.substeps, iterations=solver.iterations,
                            peaks_block_dim=block_dim)  # fmt: skip
    s = wp.full(state.num_worlds, 123.0, dtype=float, device=dev)  # every entry must be written
    f = wp.full(state.num_worlds, 123.0, dtype=float, device=dev)
    solver.world_peaks(state, s, f)
    return s.numpy(), f.numpy()


def _check(solver, state, block_dim=None, rtol=1e-5):
    s_ref, f_ref = _old_peaks(solver, state)
    s, f = _new_peaks(solver, state, block_dim)
    assert np.all(np.isfinite(s_ref)) and len(set(np.round(s_ref, 6))) == WORLDS  # distinct deformations
    assert np.all(f_ref > 0.0) and len(set(np.round(f_ref, 6))) == WORLDS
    np.testing.assert_allclose(s, s_ref, rtol=rtol, atol=1e-7)
    # the force sums run in another order (per tet and lane instead of per node): rounding of the sum
    np.testing.assert_allclose(f, f_ref, rtol=rtol, atol=rtol * f_ref.max())


@pytest.mark.parametrize("scene", ["patch", "liver", "triangulation"])
def test_world_peaks_match_the_diagnostics_path_on_cpu(scene):
    model = make_scene(scene).build("cpu")
    _check(*_deformed(model))


@pytest.mark.parametrize("scene", ["patch", "liver", "triangulation"])
def test_world_peaks_match_with_cooperative_cpu_lanes(scene, cpu_blocks):
    # per-world material (P == W) checks the w % P indexing too
    model = make_scene(scene).build("cpu").with_material(youngs_modulus=np.array([4e3, 8e3, 16e3]))
    solver, state = _deformed(model)
    _check(solver, state)  # 8 lanes (the CPU default with cpu blocks)
    _check(solver, state, block_dim=3)  # lanes that own no tet of a gripper's list, uneven split


def _regrouped(model, num_grippers: int):
    """The model with its grasps dealt round-robin to ``num_grippers`` grippers, and grasp 0 also held by
    the last gripper (a node two grippers share)."""
    nodes = np.append(model.grasp_node_np, model.grasp_node_np[0]).astype(np.int32)
    grip = np.append(np.arange(len(model.grasp_node_np)) % num_grippers, num_grippers - 1).astype(np.int32)
    offset = np.vstack([model.grasp_offset_np, model.grasp_offset_np[:1]]).astype(np.float32)
    dev = model.device
    return dataclasses.replace(
        model, num_grippers=num_grippers, grasp_node=wp.array(nodes, dtype=int, device=dev),
        grasp_gripper=wp.array(grip, dtype=int, device=dev), grasp_offset=wp.array(offset, dtype=wp.vec3, device=dev),
        grasp_node_np=nodes, grasp_gripper_np=grip, grasp_offset_np=offset,
    )  # fmt: skip


@pytest.mark.parametrize("blocks", [False, True], ids=["one_lane", "cpu_blocks"])
def test_world_peaks_with_eight_grippers_and_a_shared_node(blocks):
    old = wp.config.enable_cpu_blocks
    wp.config.enable_cpu_blocks = blocks
    try:
        base = make_scene("triangulation").build("cpu")
        _, state = _deformed(base)  # deformed by the scene's 2 grippers; the peaks only read positions
        model = _regrouped(base, 8)
        solver = XPBDSolver(model, substeps=2, iterations=2)
        pair_tet, weight, offsets = grasp_pairs(model)
        assert np.all(np.diff(offsets) > 0)  # every gripper holds some tet
        # every (grasp, tet with the grasped node) incidence is counted once, the shared node's twice
        assert weight.sum() == sum(np.count_nonzero(model.tets_np == n) for n in model.grasp_node_np)
        _check(solver, state)
    finally:
        wp.config.enable_cpu_blocks = old


def test_grasp_pairs_refuses_a_gripper_the_model_lacks():
    model = make_scene("patch").build("cpu")
    bad = dataclasses.replace(model, grasp_gripper_np=model.grasp_gripper_np + 1)
    with pytest.raises(ValueError, match="gripper"):
        grasp_pairs(bad)


def test_world_peaks_without_monitored_tets_is_the_old_floor():
    model = make_scene("patch").build("cpu")
    none = np.zeros(model.num_tets, np.float32)
    model = dataclasses.replace(
        model, tet_strain_monitored=wp.array(none, dtype=float), tet_strain_monitored_np=none > 0
    )
    solver, state = _deformed(model, steps=1)
    s_ref, f_ref = _old_peaks(solver, state)
    s, f = _new_peaks(solver, state)
    np.testing.assert_array_equal(s, s_ref)  # -1: what the max of safety_strain gives
    np.testing.assert_allclose(f, f_ref, rtol=1e-5, atol=1e-5 * f_ref.max())


def test_mppi_rollout_peaks_are_the_diagnostics_peaks():
    # after an iteration, the last rollout step's per-world peaks are those of the final predictor state
    from control.mppi import MPPI, MPPIConfig
    from control.task import Task

    scene = make_scene("patch")
    probe = scene.build("cpu")
    p = scene.surface_vertices[np.argmin(np.linalg.norm(scene.surface_vertices - scene.gripper_points[0], axis=1))]
    task = Task.from_points(scene, probe, p[None], (p + np.array([0.0, 0.01, 0.0]))[None])
    mppi = MPPI(scene, task, MPPIConfig(rollouts=4, horizon=2, seed=3, noise_std=0.003), device="cpu")
    plant = make_state(mppi.model, 1)
    for _ in range(2):
        mppi.command(plant)
    s_ref, f_ref = _old_peaks(mppi._measure_solver, mppi.state)  # measured on the original rest shape
    np.testing.assert_allclose(mppi._step_strain.numpy()[-1], s_ref, rtol=1e-5, atol=1e-7)
    np.testing.assert_allclose(mppi._step_force.numpy()[-1], f_ref, rtol=1e-5, atol=1e-5 * f_ref.max())


def test_world_peaks_kernel_compiles_for_hopper(tmp_path):
    import sim.peaks as sp

    paths = compile_for_hopper(sp, sp.DEFAULT_CUDA_BLOCK_DIM, tmp_path)
    assert paths and all(p.exists() and p.stat().st_size > 0 for p in paths)


@pytest.mark.skipif(not CUDA, reason="needs a CUDA device")
@pytest.mark.parametrize("scene", ["patch", "liver", "triangulation"])
@pytest.mark.parametrize("block_dim", [None, 32, 64, 256])
def test_world_peaks_match_the_diagnostics_path_on_cuda(scene, block_dim):
    model = make_scene(scene).build("cuda").with_material(youngs_modulus=np.array([4e3, 8e3, 16e3]))
    solver, state = _deformed(model)
    # the same operations; FMA contraction may differ between the two kernels
    _check(solver, state, block_dim=block_dim)


@pytest.mark.skipif(not CUDA, reason="needs a CUDA device")
def test_world_peaks_with_eight_grippers_on_cuda():
    base = make_scene("triangulation").build("cuda")
    _, state = _deformed(base)
    _check(XPBDSolver(_regrouped(base, 8), substeps=2, iterations=2), state)


@pytest.mark.skipif(not CUDA, reason="needs a CUDA device")
def test_world_peaks_replay_in_a_cuda_graph():
    model = make_scene("liver").build("cuda")
    solver, state = _deformed(model)
    s_ref, f_ref = _new_peaks(solver, state)  # also loads the module before capture
    s = wp.zeros(WORLDS, dtype=float, device="cuda")
    f = wp.zeros(WORLDS, dtype=float, device="cuda")
    with wp.ScopedCapture(device="cuda") as cap:
        solver.world_peaks(state, s, f)
    wp.capture_launch(cap.graph)
    np.testing.assert_array_equal(s.numpy(), s_ref)
    np.testing.assert_array_equal(f.numpy(), f_ref)


def _stepped_with_peaks(model, schedule: str, device: str, **fused):
    """Three control steps of WORLDS worlds with the rollout's peaks asked of the step; the peaks it wrote after
    the last step, and those world_peaks measures of that state (one separate launch)."""
    solver = XPBDSolver(model, substeps=2, iterations=2, schedule=schedule, **fused)
    measure = XPBDSolver(model, substeps=1, iterations=1, peaks_block_dim=fused.get("fused_block_dim"))
    state, ctl = make_state(model, WORLDS), make_control(model, WORLDS)
    s = wp.full(WORLDS, 123.0, dtype=float, device=device)  # every entry must be written
    f = wp.full(WORLDS, 123.0, dtype=float, device=device)
    g0 = ctl.gripper_targets.numpy()
    push = np.array([0.003, -0.0015, 0.001], np.float32)
    for k in range(1, 4):
        ctl.gripper_targets.assign(g0 + push * k * np.arange(1, WORLDS + 1, dtype=np.float32)[:, None, None])
        solver.step(state, state, ctl, 0.05, peaks=(measure.peak_lists(), s, f))
    s_ref = wp.zeros(WORLDS, dtype=float, device=device)
    f_ref = wp.zeros(WORLDS, dtype=float, device=device)
    measure.world_peaks(state, s_ref, f_ref)
    return (s.numpy(), f.numpy()), (s_ref.numpy(), f_ref.numpy())


@pytest.mark.parametrize("shared", ["global", "shared", "dynamic"])
def test_fused_step_epilogue_writes_the_world_peaks_on_cpu_fibers(shared, cpu_blocks):
    """The fused step's peaks (computed by its lanes at the end of the step, from shared memory where the positions
    are) are world_peaks of the state the step left, for every memory variant; the serial schedule's fallback too."""
    from sim.solver_gpu import shared_bytes_needed

    model = make_scene("liver").build("cpu").with_material(youngs_modulus=np.array([4e3, 8e3, 16e3]))
    fused = {"fused_block_dim": 8, "fused_shared": shared != "global",
             "fused_shared_bytes": shared_bytes_needed(model) if shared == "dynamic" else None}  # fmt: skip
    (s, f), (s_ref, f_ref) = _stepped_with_peaks(model, "fused", "cpu", **fused)
    assert len(set(np.round(s_ref, 6))) == WORLDS and np.all(f_ref > 0.0)  # distinct deformations, forces
    # the same code, lanes and reduction order: bit for bit
    np.testing.assert_array_equal(s, s_ref)
    np.testing.assert_array_equal(f, f_ref)
    (s, f), (s_ref, f_ref) = _stepped_with_peaks(model, "serial", "cpu")
    np.testing.assert_array_equal(s, s_ref)
    np.testing.assert_array_equal(f, f_ref)


@pytest.mark.skipif(not CUDA, reason="needs a CUDA device")
@pytest.mark.parametrize("scene", ["liver", "liver-fine"])
def test_fused_step_epilogue_writes_the_world_peaks_on_cuda(scene):
    from sim.solver_gpu import fits_shared, shared_bytes_needed

    model = make_scene(scene).build("cuda")
    fused = {"fused_block_dim": 128, "fused_shared": True, "fused_fast_math": True,
             "fused_shared_bytes": None if fits_shared(model) else shared_bytes_needed(model)}  # fmt: skip
    (s, f), (s_ref, f_ref) = _stepped_with_peaks(model, "fused", "cuda", **fused)
    assert len(set(np.round(s_ref, 6))) == WORLDS and np.all(f_ref > 0.0)
    np.testing.assert_allclose(s, s_ref, rtol=1e-5, atol=1e-6)  # fast math in the step's kernel, not in world_peaks
    np.testing.assert_allclose(f, f_ref, rtol=1e-4, atol=1e-4 * f_ref.max())


def _screened_and_not(scene: str, device: str):
    """(strain, force) peaks of WorldPeaks with and without screening, on deformed worlds and world 0 stretched by
    1.1 in x and y and 0.8 in z (the same largest stretch, twice, in every tet: every tet is a candidate)."""
    from sim.peaks import WorldPeaks

    model = make_scene(scene).build(device)
    _, state = _deformed(model)
    x = state.positions.numpy()
    x[0] = model.rest_positions_np * np.array([1.1, 1.1, 0.8], np.float32)
    state.positions.assign(x)
    out = {}
    for screen in (True, False):
        s = wp.full(WORLDS, 123.0, dtype=float, device=device)
        f = wp.full(WORLDS, 123.0, dtype=float, device=device)
        WorldPeaks(model, screen=screen).launch(state.positions, s, f)
        out[screen] = (s.numpy(), f.numpy())
    assert len(set(np.round(out[False][0], 6))) == WORLDS
    assert abs(out[False][0][0] - np.log(1.1)) < 1e-4
    return out


@pytest.mark.parametrize("scene", ["liver", "triangulation"])
@pytest.mark.parametrize("blocks", [False, True], ids=["one_lane", "cpu_blocks"])
def test_screened_strain_peaks_are_the_unscreened_ones(scene, blocks):
    """WorldPeaks' screening (the float64 strain only near the float32 estimate's maximum) returns the peak of the
    full pass bit for bit."""
    old = wp.config.enable_cpu_blocks
    wp.config.enable_cpu_blocks = blocks
    try:
        out = _screened_and_not(scene, "cpu")
    finally:
        wp.config.enable_cpu_blocks = old
    np.testing.assert_array_equal(out[True][0], out[False][0])
    np.testing.assert_array_equal(out[True][1], out[False][1])


@pytest.mark.skipif(not CUDA, reason="needs a CUDA device")
@pytest.mark.parametrize("scene", ["liver", "liver-fine"])
def test_screened_strain_peaks_are_the_unscreened_ones_on_cuda(scene):
    out = _screened_and_not(scene, "cuda:0")
    np.testing.assert_array_equal(out[True][0], out[False][0])
    np.testing.assert_array_equal(out[True][1], out[False][1])
