"""Launch arguments by name (sim/launch.py): every whole-control-step kernel (serial and each fused variant) takes
``XPBDSolver.step_arguments``, with the same names and types (the fused ones also their own ``FUSED_ONLY``), and the
fused kernels hand them to
``fused_control_step`` in its own order. Checked on the CPU: the fused kernels run only on CUDA, so a drift in their
30-argument lists would otherwise show only on a GPU."""

from __future__ import annotations

import ast
import inspect

import pytest

from sim import kernels, solver_gpu
from sim.launch import kernel_inputs, kernel_params
from sim.peaks import no_peaks
from sim.points import no_points
from sim.scenes import make_scene
from sim.solver import XPBDSolver


def _fused_kernels():
    out = dict(solver_gpu.KERNELS)
    out["dynamic shared"] = solver_gpu.fused_kernel(True, False, None, 16 * 1024)
    out["register cap"] = solver_gpu.fused_kernel(False, False, 64)
    return out


def _types(kernel) -> dict:
    """parameter -> its type, arrays as (array kind, dtype, ndim) (Warp makes an array type object per use)."""
    return {a.label: (type(a.type).__name__, a.type.dtype, a.type.ndim) if hasattr(a.type, "ndim") else a.type
            for a in kernel.adj.args}  # fmt: skip


# the fused kernels' own parameters: the node -> grasp map (node i's lane places it), the safety peaks and the
# embedded points of their epilogue (sim.peaks, sim.points) and the grippers' end positions they write last
FUSED_ONLY = {"node_grasp", "peaks", "points", "gripper_out", "num_grippers_out"}


def test_every_step_kernel_takes_the_step_arguments_by_the_same_names_and_types():
    scene = make_scene("patch")
    model = scene.build(device="cpu")
    solver = XPBDSolver(model, substeps=2, iterations=1)
    s = solver.scratch(2)
    args = solver.step_arguments(0.01, s, s.gripper_start, s.x_prev, s.x_prev)
    serial = kernels.step_worlds_serial
    assert set(kernel_params(serial)) == set(args)
    fused_args = {
        **args,
        "peaks": no_peaks("cpu"),
        "points": no_points("cpu"),
        "node_grasp": 0,
        "gripper_out": 0,
        "num_grippers_out": 0,
    }
    first = None
    for name, kernel in _fused_kernels().items():
        params = kernel_params(kernel)
        assert [p for p in params if p not in FUSED_ONLY] == kernel_params(serial), name
        assert set(params) - set(kernel_params(serial)) == FUSED_ONLY, name
        types = _types(kernel)
        assert {k: v for k, v in types.items() if k not in FUSED_ONLY} == _types(serial), name
        assert types == (first := first or types), name  # every variant the same signature
        assert len(kernel_inputs(kernel, **fused_args)) == len(fused_args)


def test_fused_kernels_pass_their_parameters_to_the_step_in_order():
    """The fused kernels call ``fused_control_step(w, lane, nb, <their parameters>)`` positionally: the call's
    arguments must be the kernel's own parameter names in the function's order (the shared-memory variants pass
    their views ``xs`` / ``lam`` for ``x`` / ``lambdas``), so a swap of two same-typed arguments fails here."""
    step = list(solver_gpu.fused_control_step.input_types)
    serial = kernel_params(kernels.step_worlds_serial)
    assert step[:3] == ["w", "lane", "nb"] and [p for p in step[3:] if p != "node_grasp"] == serial
    assert step.index("node_grasp") == step.index("grasp_offset") + 1
    fused = kernel_params(solver_gpu.step_worlds_fused)
    assert step[3:] == [p for p in fused if p in set(step)]  # the kernels' parameters in the function's order
    views = {"xs": "x", "lam": "lambdas"}
    calls = [node for node in ast.walk(ast.parse(inspect.getsource(solver_gpu)))
             if isinstance(node, ast.Call) and getattr(node.func, "id", "") == "fused_control_step"]  # fmt: skip
    assert len(calls) == 3  # global, static shared and dynamic shared positions
    for call in calls:
        names = [views.get(a.id, a.id) for a in call.args if isinstance(a, ast.Name)]
        assert len(names) == len(call.args) and not call.keywords
        assert names == step, ast.unparse(call)


def test_kernel_inputs_refuses_missing_and_unknown_names():
    kernel = kernels.step_worlds_serial
    names = kernel_params(kernel)
    full = {n: i for i, n in enumerate(names)}
    assert kernel_inputs(kernel, **dict(reversed(full.items()))) == list(range(len(names)))  # order by signature
    with pytest.raises(TypeError, match=r"missing arguments \['lambdas'\]"):
        kernel_inputs(kernel, **{n: 0 for n in names if n != "lambdas"})
    with pytest.raises(TypeError, match=r"unknown arguments \['lambda'\]"):
        kernel_inputs(kernel, **full, **{"lambda": 0})
