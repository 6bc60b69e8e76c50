"""The GPU path, checked on CPU where Warp allows it.

* The fused schedule (one launch per control step, one thread block per world, block barriers
  between colours; sim/solver_gpu.py) computes the Gauss-Seidel step of the serial reference. On CPU
  the block's lanes run as Warp's cooperative fibers (``wp.config.enable_cpu_blocks``), which run a
  lane until it reaches a barrier: a missing barrier reorders projections and changes the result,
  so this test can fail.
* The fused kernel compiles for sm_90 (Hopper) with Warp's NVRTC, no GPU needed.
* Both fused variants: positions in global memory, or in the block's shared memory.
* On CUDA only: fused == parallel, and a captured CUDA graph replays the step exactly.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import warp as wp
from aot import compile_for_hopper

from sim.scenes import make_scene
from sim.solver import XPBDSolver
from sim.types import make_control, make_state

CUDA = wp.is_cuda_available()


def _run(model, schedule: str, device: str, block_dim: int | None = None, shared: bool = False, fast: bool = False,
         max_registers: int | None = None, steps: int = 3, worlds: int = 3, planar: bool = False,
         shared_bytes: int | None = None):  # fmt: skip
    """Positions (W, N, 3) after ``steps`` control steps with the grippers moving differently per world."""
    fused = {} if schedule != "fused" else dict(fused_block_dim=block_dim, fused_shared=shared, fused_fast_math=fast,
                                                fused_max_registers=max_registers,
                                                fused_shared_bytes=shared_bytes)  # fmt: skip
    solver = XPBDSolver(model, substeps=2, iterations=2, schedule=schedule, **fused)
    state, ctl = make_state(model, worlds), make_control(model, worlds)
    g0 = ctl.gripper_targets.numpy()
    # in-plane on the patch, as its grippers move: lifting the thin patch off its support makes the result
    # hinge on contact decisions at rounding level, so kernels that contract FMAs differently part ways
    push = np.array([0.004, -0.002, 0.0 if planar else 0.001], np.float32)
    for k in range(1, steps + 1):
        ctl.gripper_targets.assign(g0 + push * k * np.arange(1, worlds + 1, dtype=np.float32)[:, None, None])
        solver.step(state, state, ctl, 0.05)
    return state.positions.numpy(), state.velocities.numpy()


@pytest.mark.parametrize("scene", ["patch", "liver"])
@pytest.mark.parametrize("shared", [False, True], ids=["global", "shared"])
def test_fused_matches_serial_on_cpu_fibers(scene, shared, cpu_blocks):
    # per-world material (P == W) exercises the w % P indexing of the fused kernel too
    model = make_scene(scene).build("cpu").with_material(youngs_modulus=np.array([4e3, 8e3, 16e3]))
    x_ref, v_ref = _run(model, "serial", "cpu")
    x, v = _run(model, "fused", "cpu", block_dim=8, shared=shared)
    assert np.all(np.isfinite(x))
    moved = np.abs(x_ref - model.rest_positions_np).max()
    assert moved > 1e-3  # the grippers really deformed the tissue
    # the same element operations in the same colour order, the same code on the CPU: bit for bit
    np.testing.assert_array_equal(x, x_ref)
    np.testing.assert_array_equal(v, v_ref)


def test_fused_schedule_refused_for_jacobi():
    model = make_scene("patch").build("cpu")
    with pytest.raises(ValueError, match="fused"):
        XPBDSolver(model, method="jacobi", schedule="fused")


def test_fused_kernel_compiles_for_hopper(tmp_path):
    import sim.solver_gpu as sg

    paths = compile_for_hopper(sg, 128, tmp_path)
    assert paths and all(p.exists() and p.stat().st_size > 0 for p in paths)


def test_fused_register_cap_is_checked():
    from sim.solver_gpu import fused_kernel

    with pytest.raises(ValueError, match="fused_max_registers"):
        fused_kernel(True, False, 8)


def test_fused_shared_refuses_a_mesh_too_large_for_shared_memory():
    from sim.solver_gpu import SHARED_NODE_CAPACITY

    model = make_scene("patch").build("cpu")
    model.num_nodes = SHARED_NODE_CAPACITY + 1  # a copy would do; only the count is checked
    with pytest.raises(ValueError, match="num_nodes"):
        XPBDSolver(model, schedule="fused", fused_shared=True)


@pytest.mark.skipif(not CUDA, reason="needs a CUDA device")
@pytest.mark.parametrize("scene", ["patch", "liver"])
@pytest.mark.parametrize(("shared", "fast", "regs"), [(False, False, None), (True, False, None), (True, True, None),
                                                      (True, False, 112)],
                         ids=["global", "shared", "shared_fast_math", "shared_112_registers"])  # fmt: skip
def test_fused_matches_parallel_on_cuda(scene, shared, fast, regs):
    model = make_scene(scene).build("cuda").with_material(youngs_modulus=np.array([4e3, 8e3, 16e3]))
    planar = make_scene(scene).planar
    if planar:
        # the patch slides on its support: with friction each node's stick / slip decision hinges on rounding
        # (measured on an H100: 4.8e-6 m apart after 3 steps, 1.3e-4 of the motion), so compare frictionless
        model = dataclasses.replace(model, support_friction=0.0)
    x_ref, _ = _run(model, "parallel", "cuda", planar=planar)
    x, _ = _run(model, "fused", "cuda", shared=shared, fast=fast, max_registers=regs, planar=planar)
    moved = np.abs(x_ref - model.rest_positions_np).max()
    assert moved > 1e-3
    # IEEE: the same operations in the same order (FMA contraction may differ between the kernels, and
    # Gauss-Seidel amplifies the difference: H100, patch without friction, 8.7e-7 m = 2.4e-5 of the motion);
    # fast math: approximate division / square root, so a looser bound, still far below the motion
    tol = (1e-3 if fast else 1e-4) * moved
    np.testing.assert_allclose(x, x_ref, rtol=0, atol=tol)


@pytest.mark.skipif(not CUDA, reason="needs a CUDA device")
@pytest.mark.parametrize("schedule", ["parallel", "fused", "fused_shared"])
def test_graph_capture_replays_the_step_on_cuda(schedule):
    model = make_scene("liver").build("cuda")
    fused = {"fused_shared": schedule.endswith("_shared")} if schedule.startswith("fused") else {}
    solver = XPBDSolver(model, substeps=2, iterations=2, schedule=schedule.replace("_shared", ""), **fused)
    W = 4
    ctl = make_control(model, W)
    ctl.gripper_targets.assign(ctl.gripper_targets.numpy() + np.float32(0.003))
    direct, graphed = make_state(model, W), make_state(model, W)
    solver.step(direct, direct, ctl, 0.05)  # also loads the modules before capture
    solver.step(direct, direct, ctl, 0.05)
    start = make_state(model, W)
    graphed.assign(start)
    with wp.ScopedCapture(device="cuda") as cap:
        solver.step(graphed, graphed, ctl, 0.05)
    graphed.assign(start)  # capture does not execute; replay twice from the start
    wp.capture_launch(cap.graph)
    wp.capture_launch(cap.graph)
    np.testing.assert_allclose(graphed.positions.numpy(), direct.positions.numpy(), rtol=0, atol=1e-6)


@pytest.mark.parametrize("peaks_in_step", [False, True], ids=["peaks_apart", "peaks_in_step"])
def test_mppi_command_is_the_same_with_the_fused_schedule(peaks_in_step, cpu_blocks):
    from control.mppi import MPPI, MPPIConfig
    from control.task import Task

    scene = make_scene("patch")
    probe = scene.build("cpu")
    p = scene.surface_vertices[np.argmin(np.linalg.norm(scene.surface_vertices - scene.gripper_points[0], axis=1))]
    commands = {}
    for schedule in ("serial", "fused"):
        task = Task.from_points(scene, probe, p[None], (p + np.array([0.0, 0.01, 0.0]))[None])
        cfg = MPPIConfig(rollouts=4, horizon=2, seed=3, peaks_in_step=peaks_in_step)
        mppi = MPPI(scene, task, cfg, device="cpu")
        mppi.solver.set_schedule(schedule, fused_block_dim=8 if schedule == "fused" else None)
        plant = make_state(mppi.model, 1)
        commands[schedule] = [mppi.command(plant) for _ in range(2)]
    moved = np.abs(commands["serial"][1] - commands["serial"][0]).max()
    np.testing.assert_allclose(commands["fused"], commands["serial"], rtol=0, atol=1e-6 + 1e-4 * moved)


def test_bench_harness_reports_a_row(tmp_path):
    import json

    from bench import bench_mppi as mod

    rows = mod.run(("patch",), (2,), "cpu", ("serial",), ("mppi", "sim"), 1, tmp_path, quiet=True)
    assert [r.error for r in rows] == ["", ""]
    for r in rows:
        assert r.median_s > 0 and r.tet_projections == 2 * r.horizon * r.substeps * r.iterations * r.tets
    saved = json.loads((tmp_path / "bench_mppi.json").read_text())
    assert len(saved["rows"]) == 2 and (tmp_path / "bench_mppi.md").exists()
    with pytest.raises(ValueError, match="schedule"):
        mod.parse_schedule("fused:zero")


def _fine_model(cell: float = 0.01, max_colour_size: int | None = 128, device: str = "cpu"):
    """A paper-scale world: a 24 x 12 x 6 cm block on a 1 cm grid (2275 nodes, 10368 tets: more nodes than the
    static shared buffer holds), clamped at x = 0, one gripper holding the far end, liver material, its tets in
    DSATUR colours of at most ``max_colour_size`` (the fine liver's predictor at 128 lanes per world)."""
    from sim.builder import Grasp, build_model
    from sim.mesh import grid_tet_mesh

    counts = (round(0.24 / cell), round(0.12 / cell), round(0.06 / cell))
    nodes, tets = grid_tet_mesh(counts, [0.0, -0.06, 0.0], [0.24, 0.06, 0.06])
    fixed = np.flatnonzero(nodes[:, 0] < 1e-9)
    end = np.flatnonzero(nodes[:, 0] > 0.24 - 1e-9)
    return build_model(nodes, tets, youngs_modulus=5e3, poisson_ratio=0.45, density=1060.0, fixed=fixed,
                       grasps=[Grasp(nodes=end, position=nodes[end].mean(axis=0))], colouring="dsatur",
                       max_colour_size=max_colour_size, device=device)  # fmt: skip


@pytest.mark.parametrize("multipliers", [True, False], ids=["positions_and_multipliers", "positions"])
def test_fused_dynamic_shared_matches_serial_bitwise_on_a_fine_world(multipliers, cpu_blocks):
    from sim.solver_gpu import SHARED_NODE_CAPACITY, shared_bytes_needed

    model = _fine_model().with_material(youngs_modulus=np.array([4e3, 8e3]))
    assert model.num_nodes > SHARED_NODE_CAPACITY and model.num_tets > 6000
    sizes = np.diff(model.tet_colour_offsets) + np.diff(model.attach_colour_offsets)
    assert sizes.max() <= 128 and len(sizes) < 100  # the cap holds, in fewer colours than 64 lanes would take
    x_ref, v_ref = _run(model, "serial", "cpu", steps=2, worlds=2)
    nbytes = shared_bytes_needed(model, multipliers=multipliers)
    x, v = _run(model, "fused", "cpu", block_dim=128, shared=True, shared_bytes=nbytes, steps=2, worlds=2)
    assert np.abs(x_ref - model.rest_positions_np).max() > 1e-3
    # the same element operations in the same order, whichever memory holds the world: bit for bit
    np.testing.assert_array_equal(x, x_ref)
    np.testing.assert_array_equal(v, v_ref)


def test_fused_dynamic_shared_bytes_are_checked():
    from sim.solver_gpu import shared_bytes_needed

    model = make_scene("patch").build("cpu")
    small = shared_bytes_needed(model, multipliers=False) - 16
    with pytest.raises(ValueError, match="fused_shared_bytes"):
        XPBDSolver(model, schedule="fused", fused_shared_bytes=small)
    with pytest.raises(ValueError, match="fused_shared_bytes"):
        XPBDSolver(model, schedule="fused", fused_shared=False, fused_shared_bytes=4096)


@pytest.mark.skipif(not CUDA, reason="needs a CUDA device")
@pytest.mark.parametrize(("block_dim", "multipliers"), [(128, True), (128, False), (256, True)],
                         ids=["128_all", "128_positions", "256_all"])  # fmt: skip
def test_fused_dynamic_shared_matches_parallel_on_cuda(block_dim, multipliers):
    from sim.solver_gpu import shared_bytes_needed

    model = _fine_model(max_colour_size=block_dim, device="cuda")
    x_ref, _ = _run(model, "parallel", "cuda", steps=2, worlds=2)
    nbytes = shared_bytes_needed(model, multipliers=multipliers)
    x, _ = _run(model, "fused", "cuda", block_dim=block_dim, shared=True, fast=True, shared_bytes=nbytes, steps=2,
                worlds=2)  # fmt: skip
    moved = np.abs(x_ref - model.rest_positions_np).max()
    assert moved > 1e-3
    np.testing.assert_allclose(x, x_ref, rtol=0, atol=1e-3 * moved)


def test_colour_cap_plan_follows_mesh_size_and_worlds():
    from sim.mesh import grid_tet_mesh
    from sim.solver_gpu import choose_colour_cap, colour_plan, resident_worlds

    assert [resident_worlds(b) for b in (64, 128, 256)] == [1056, 528, 264]  # 125 registers per thread, 132 SMs
    coarse = make_scene("liver").build("cpu")
    plan = colour_plan(coarse.tets_np, np.hstack([coarse.attach_nodes_a.numpy(), coarse.attach_nodes_b.numpy()]))
    # the coarse liver: at M = 2 the cap of the fewest colours (ties to the smaller); past one wave of 128-lane
    # worlds (528) the 64-lane worlds that fit twice as many win unless their colours are twice as many
    fewest = min(plan, key=lambda c: (plan[c][0], c))
    assert choose_colour_cap(plan, 2) == fewest
    assert choose_colour_cap(plan, 4096) == 64 and plan[64][0] < 2 * plan[128][0]
    _, tets = grid_tet_mesh((20, 10, 5), [0.0, 0.0, 0.0], [0.24, 0.12, 0.06])  # 6000 tets
    plan = colour_plan(tets, np.zeros((0, 8), int))
    assert plan[64][0] > plan[128][0] > plan[256][0]  # a larger cap, fewer colours
    assert choose_colour_cap(plan, 2) == 256  # one wave either way: the fewest colours
    assert choose_colour_cap(plan, 300) == 128  # 300 > 264 resident at 256 lanes: two waves


def test_lanes_per_world_widen_to_128_while_one_wave_holds_every_world():
    from sim.solver_gpu import resident_worlds, world_lanes

    one_wave = resident_worlds(128)  # 528
    assert world_lanes(94) == 96 and world_lanes(48) == 64 and world_lanes(200) == 224  # the colour, to a warp
    assert world_lanes(94, 300) == 128 and world_lanes(48, one_wave) == 128  # one wave at 128 lanes: widened
    assert world_lanes(94, one_wave + 1) == 96 and world_lanes(48, 700) == 64  # two waves: the colour's width
    assert world_lanes(128, 300) == 128 and world_lanes(200, 300) == 224  # never narrower than the colour
    assert world_lanes(1, 1) == 128 and world_lanes(1) == 32


def test_fused_places_a_node_held_by_two_grippers_as_the_serial_kernel(cpu_blocks):
    """Node i's lane places it (sim.solver_gpu.node_grasp_map): a node that two grippers hold ends where the serial
    kernel's placement in grasp order leaves it (its last grasp), bit for bit, with the grippers moving apart."""
    import dataclasses

    from sim.solver_gpu import node_grasp_map

    base = make_scene("triangulation").build("cpu")
    nodes = np.append(base.grasp_node_np, base.grasp_node_np[0]).astype(np.int32)  # grasp 0's node, held again
    grip = np.append(base.grasp_gripper_np, base.num_grippers - 1).astype(np.int32)  # by the last gripper
    offset = np.vstack([base.grasp_offset_np, base.grasp_offset_np[:1]]).astype(np.float32)
    model = dataclasses.replace(
        base, grasp_node=wp.array(nodes, dtype=int), grasp_gripper=wp.array(grip, dtype=int),
        grasp_offset=wp.array(offset, dtype=wp.vec3), grasp_node_np=nodes, grasp_gripper_np=grip,
        grasp_offset_np=offset,
    )  # fmt: skip
    assert base.grasp_gripper_np[0] != base.num_grippers - 1  # the two grasps of the node are different grippers
    assert node_grasp_map(model)[nodes[0]] == len(nodes) - 1
    x_ref, v_ref = _run(model, "serial", "cpu")
    x, v = _run(model, "fused", "cpu", block_dim=8, shared=True)
    assert np.abs(x_ref - model.rest_positions_np).max() > 1e-3
    np.testing.assert_array_equal(x, x_ref)
    np.testing.assert_array_equal(v, v_ref)
