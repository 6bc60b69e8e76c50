"""Embedded points written by the step (sim/points.py): the fused step's epilogue and the other schedules' launch
give the barycentric points of the state the step left."""

from __future__ import annotations

import numpy as np
import pytest
import warp as wp

from sim.points import EmbeddedPoints
from sim.scenes import make_scene
from sim.solver import XPBDSolver
from sim.types import make_control, make_state

CUDA = wp.is_cuda_available()
WORLDS = 3


def _stepped_with_points(model, schedule: str, device: str, **fused):
    """Two control steps of WORLDS worlds pushed apart, with P = 5 points asked of the step; the points it wrote
    and those of the final positions computed here (float64)."""
    rng = np.random.default_rng(0)
    tet = rng.choice(model.num_tets, 5, replace=False).astype(np.int32)
    w = rng.dirichlet(np.ones(4), 5).astype(np.float32)
    points = EmbeddedPoints(model.tets, tet, w)
    out = wp.full((WORLDS, 5), wp.vec3(7.0, 7.0, 7.0), dtype=wp.vec3, device=device)  # every entry is written
    solver = XPBDSolver(model, substeps=2, iterations=2, schedule=schedule, **fused)
    state, ctl = make_state(model, WORLDS), make_control(model, WORLDS)
    g0 = ctl.gripper_targets.numpy()
    push = np.array([0.003, -0.0015, 0.001], np.float32)
    for k in (1, 2):
        ctl.gripper_targets.assign(g0 + push * k * np.arange(1, WORLDS + 1, dtype=np.float32)[:, None, None])
        solver.step(state, state, ctl, 0.05, points=(points, out))
    x = state.positions.numpy().astype(np.float64)
    ref = np.einsum("pk,wpkj->wpj", w.astype(np.float64), x[:, model.tets_np[tet]])
    return out.numpy(), ref


@pytest.mark.parametrize("shared", ["global", "shared", "dynamic"])
def test_fused_step_epilogue_writes_the_embedded_points_on_cpu_fibers(shared, cpu_blocks):
    from sim.solver_gpu import shared_bytes_needed

    model = make_scene("liver").build("cpu")
    fused = {"fused_block_dim": 8, "fused_shared": shared != "global",
             "fused_shared_bytes": shared_bytes_needed(model) if shared == "dynamic" else None}  # fmt: skip
    y, ref = _stepped_with_points(model, "fused", "cpu", **fused)
    assert np.ptp(ref, axis=0).max() > 1e-4  # the worlds moved apart: each world's points are its own
    np.testing.assert_allclose(y, ref, rtol=0, atol=1e-7)


@pytest.mark.parametrize("schedule", ["serial", "parallel"])
def test_other_schedules_write_the_embedded_points_after_the_step(schedule):
    model = make_scene("patch").build("cpu")
    y, ref = _stepped_with_points(model, schedule, "cpu")
    assert np.ptp(ref, axis=0).max() > 1e-5
    np.testing.assert_allclose(y, ref, rtol=0, atol=1e-7)


def test_points_refuse_an_output_of_another_point_count():
    model = make_scene("patch").build("cpu")
    points = EmbeddedPoints(model.tets, np.array([0, 1], np.int32), np.full((2, 4), 0.25, np.float32))
    with pytest.raises(ValueError, match=r"\(W, 2\)"):
        points.inputs(wp.zeros((3, 5), dtype=wp.vec3, device="cpu"))


@pytest.mark.skipif(not CUDA, reason="needs a CUDA device")
def test_fused_step_epilogue_writes_the_embedded_points_on_cuda():
    model = make_scene("liver").build("cuda")
    y, ref = _stepped_with_points(model, "fused", "cuda", fused_block_dim=128, fused_shared=True,
                                  fused_fast_math=True)  # fmt: skip
    assert np.ptp(ref, axis=0).max() > 1e-4
    np.testing.assert_allclose(y, ref, rtol=0, atol=1e-7)
