"""Points embedded in tets (the task's targets): y_p = sum_k beta_k x[tet_p, k], per world.

``XPBDSolver.step(..., points=...)`` writes them for the new positions: the fused schedule at the end of its step,
from the block's own positions (no launch of their own), the other schedules by ``embed_points`` after the step.
The MPPI rollout's costs are then one kernel after the horizon (``control.kernels.horizon_cost``) instead of two
graph nodes per step: the coarse liver's iteration at M = 300 and 128 lanes went from 1.525 to 1.477 ms on an H200
(a1e89e0 against f5a64d5, two processes on two leases: bench/results/mppi_iteration/h200-f206b5b.md). Units: m.
"""

from __future__ import annotations

import numpy as np
import warp as wp

wp.set_module_options({"enable_backward": False})


@wp.struct
class PointInputs:
    """What the embedded points read and where they go (one struct: one parameter of the fused step's kernels).
    ``on`` 0: nothing is written."""

    on: int
    tets: wp.array2d(dtype=int)
    point_tet: wp.array(dtype=int)
    point_weights: wp.array(dtype=wp.vec4)
    out: wp.array2d(dtype=wp.vec3)  # (W, P) m


@wp.func
def embedded_point(
    tets: wp.array2d(dtype=int),
    point_tet: wp.array(dtype=int),
    point_weights: wp.array(dtype=wp.vec4),
    x: wp.array2d(dtype=wp.vec3),
    w: int,
    p: int,
) -> wp.vec3:
    """y_p = sum_k beta_k x[w, tet_k] (barycentric), m."""
    t = point_tet[p]
    b = point_weights[p]
    return x[w, tets[t, 0]] * b[0] + x[w, tets[t, 1]] * b[1] + x[w, tets[t, 2]] * b[2] + x[w, tets[t, 3]] * b[3]


@wp.func
def block_points(w: int, lane: int, nb: int, p: PointInputs, x: wp.array2d(dtype=wp.vec3)):
    """Write world ``w``'s points of positions ``x``, split over the ``nb`` lanes of its block (``p.on`` != 0)."""
    for k in range(lane, p.out.shape[1], nb):
        p.out[w, k] = embedded_point(p.tets, p.point_tet, p.point_weights, x, w, k)


@wp.kernel
def embed_points(p: PointInputs, x: wp.array2d(dtype=wp.vec3)):
    """Thread (w, k): point k of world w."""
    w, k = wp.tid()
    p.out[w, k] = embedded_point(p.tets, p.point_tet, p.point_weights, x, w, k)


class EmbeddedPoints:
    """The task's points of one model: ``point_tet`` (P,) tet indices and ``point_weights`` (P, 4) barycentric
    weights; ``inputs(out)`` the kernels' struct writing into ``out`` (W, P) vec3 (kept per output array, so that a
    launch or a graph capture reuses one struct), ``launch(x, out)`` one launch for positions ``x`` (W, N)."""

    def __init__(self, tets: wp.array, point_tet: np.ndarray | wp.array, point_weights: np.ndarray | wp.array) -> None:
        dev = tets.device
        self.tets = tets
        self.point_tet = point_tet if isinstance(point_tet, wp.array) else wp.array(point_tet, dtype=int, device=dev)
        self.point_weights = (point_weights if isinstance(point_weights, wp.array)
                              else wp.array(point_weights, dtype=wp.vec4, device=dev))  # fmt: skip
        self._inputs: dict[int, PointInputs] = {}

    def inputs(self, out: wp.array) -> PointInputs:
        if out.shape[1] != self.point_tet.shape[0]:
            raise ValueError(f"points out must be (W, {self.point_tet.shape[0]}), got {out.shape}")
        if out.ptr not in self._inputs:
            p = PointInputs()
            p.on = 1
            p.tets, p.point_tet, p.point_weights, p.out = self.tets, self.point_tet, self.point_weights, out
            self._inputs[out.ptr] = p
        return self._inputs[out.ptr]

    def launch(self, x: wp.array, out: wp.array) -> None:
        """``out`` (W, P) m: the points of positions ``x`` (W, N) vec3. No host sync."""
        wp.launch(embed_points, dim=out.shape, inputs=[self.inputs(out), x], device=x.device)


def no_points(device) -> PointInputs:
    """The fused step's ``points`` argument when none are wanted (``on`` 0, one-element arrays)."""
    key = str(wp.get_device(device))
    if key not in _NONE:
        p = PointInputs()
        p.on = 0
        p.tets = wp.zeros((1, 4), dtype=int, device=device)
        p.point_tet = wp.zeros(1, dtype=int, device=device)
        p.point_weights = wp.zeros(1, dtype=wp.vec4, device=device)
        p.out = wp.zeros((1, 1), dtype=wp.vec3, device=device)
        _NONE[key] = p
    return _NONE[key]


_NONE: dict[str, PointInputs] = {}
