"""Unchecked loads and stores of contiguous Warp arrays, for the tet projection (the GPU solver's hot path).

Warp's ``a[i, j]`` wraps negative indices and multiplies 64-bit byte strides: about seven integer instructions
per index. These read element ``i * shape[1] + j`` of a contiguous array with 32-bit index arithmetic instead:
the tet projection drops from 1000 to 880 sm_90 instructions (its floating point stays at 493; counted in the
cuobjdump of a one-tet kernel, fast math, 3 polar steps). Valid for non-negative indices in range of contiguous
arrays only (every model and state array is; ``XPBDSolver.step`` checks the state's).
"""

from __future__ import annotations

import warp as wp

_FLAT2 = "(unsigned)i * (unsigned)a.shape[1] + (unsigned)j"


@wp.func_native("return ((int*)a.data)[" + _FLAT2 + "];")
def load_int2(a: wp.array2d(dtype=int), i: int, j: int) -> int:
    """``a[i, j]`` of a contiguous (n, m) int array."""
    ...


@wp.func_native("return ((float*)a.data)[(unsigned)i];")
def load_float(a: wp.array(dtype=float), i: int) -> float:
    """``a[i]`` of a contiguous float array."""
    ...


@wp.func_native("return ((wp::mat33*)a.data)[(unsigned)i];")
def load_mat33(a: wp.array(dtype=wp.mat33), i: int) -> wp.mat33:
    """``a[i]`` of a contiguous mat33 array."""
    ...


@wp.func_native("return ((wp::vec3*)a.data)[" + _FLAT2 + "];")
def load_vec3(a: wp.array2d(dtype=wp.vec3), i: int, j: int) -> wp.vec3:
    """``a[i, j]`` of a contiguous (n, m) vec3 array."""
    ...


@wp.func_native("((wp::vec3*)a.data)[" + _FLAT2 + "] = v;")
def store_vec3(a: wp.array2d(dtype=wp.vec3), i: int, j: int, v: wp.vec3):
    """``a[i, j] = v`` of a contiguous (n, m) vec3 array."""
    ...


@wp.func_native("return ((wp::vec2*)a.data)[" + _FLAT2 + "];")
def load_vec2(a: wp.array2d(dtype=wp.vec2), i: int, j: int) -> wp.vec2:
    """``a[i, j]`` of a contiguous (n, m) vec2 array."""
    ...


@wp.func_native("((wp::vec2*)a.data)[" + _FLAT2 + "] = v;")
def store_vec2(a: wp.array2d(dtype=wp.vec2), i: int, j: int, v: wp.vec2):
    """``a[i, j] = v`` of a contiguous (n, m) vec2 array."""
    ...
