"""The limits a GPU figure is read against: work counted per element operation, the card's datasheet and
measured FP32 rate and copy bandwidth, and the fused schedule's dependent phases per MPPI iteration.

Used by ``bench.bench_mppi`` (its FLOP and fraction-of-limit columns).
"""

from __future__ import annotations

import platform
import time

import numpy as np
import warp as wp

# --- work counted per element operation (read off sim/elements.py and Warp's native/svd.h) ---------
# svd3 (McAdams et al. 2011: A^T A, 4 Jacobi sweeps x 3 conjugations of ~62 ops, quaternion -> V,
# B = A V, sort, 3 Givens QR): ~1040 ops. One tet projection (solve_tet): F (54) + polar rotation (det 14
# + 3 scaled Newton steps of ~83: pow, cofactor 27, det 14, reciprocal, 4 x 9 scale / add) ~263 +
# |F - R| and (F - R) / C (~37) + deviatoric gradient and projection (~130) + second F (66) + det and
# cofactor (41) + hydrostatic projection (~110) + sums (12): ~715 ops (~800 with 4 Newton steps before
# 1debee3, ~1500 with svd3 + R before the Newton polar; the bench/results/ tables say which count they used).
# The rollout's safety peaks
# (sim/peaks.py, per world and step): per monitored tet F (54) + F^T F (45) + the closed-form largest
# eigenvalue (~50, acos, cos, sqrt) + log: ~160 ops (1100 with svd3 in the older tables); per (gripper,
# grasped tet) pair F + Newton polar + stress + nodal forces (~560 ops; 1300 with svd3).
# Each mul, add, div or sqrt counts 1 (an FMA counts 2).
FLOP_PER_TET_PROJECTION = 715
FLOP_PER_TET_STRAIN = 160
FLOP_PER_TET_DIAGNOSTIC = 560
# bytes touched per projection if nothing were cached: 4 indices, Dm^-1, volume, scale, 4 inverse
# masses, 4 positions, 2 multipliers, E and nu read (140 B); 4 positions and 2 multipliers written (56 B).
BYTES_PER_TET_PROJECTION = 196
# datasheet FP32 (non-tensor) rates, TFLOP/s, and memory bandwidths, TB/s: leads only (measured below)
DATASHEET = {"H200": (66.9, 4.8), "H100 PCIe": (51.2, 2.0), "H100": (66.9, 3.35)}


def card_name(device: str) -> str:
    d = wp.get_device(device)
    return d.name if d.is_cuda else f"CPU {platform.processor() or platform.machine()}"


def datasheet_limits(device: str) -> tuple[float, float]:
    """(FP32 TFLOP/s, TB/s) from the datasheet table, nan if the card is not in it."""
    name = card_name(device)
    for key, vals in DATASHEET.items():
        if all(k in name for k in key.split()):
            return vals
    return float("nan"), float("nan")


def measure_ceilings(device: str) -> dict:
    """Measured FP32 rate (independent FMA chains) and device-to-device copy bandwidth (CUDA only)."""
    if not wp.get_device(device).is_cuda:
        return {}
    props = wp.get_device(device)
    threads = props.sm_count * 2048 * 4
    n = 8192
    seed = wp.full(1, 1.0, dtype=float, device=device)
    out = wp.empty(threads, dtype=float, device=device)
    wp.launch(_fma_chains, dim=threads, inputs=[n, 0.9999, 1.0e-4, seed, out], device=device)
    wp.synchronize_device(device)
    best = float("inf")
    for _ in range(5):
        t0 = time.perf_counter()
        wp.launch(_fma_chains, dim=threads, inputs=[n, 0.9999, 1.0e-4, seed, out], device=device)
        wp.synchronize_device(device)
        best = min(best, time.perf_counter() - t0)
    fp32 = 2.0 * 8 * n * threads / best * 1e-12
    size = 1 << 28  # floats: 1 GiB
    a = wp.full(size, 1.0, dtype=float, device=device)
    b = wp.empty(size, dtype=float, device=device)
    wp.copy(b, a)
    wp.synchronize_device(device)
    best = float("inf")
    for _ in range(5):
        t0 = time.perf_counter()
        wp.copy(b, a)
        wp.synchronize_device(device)
        best = min(best, time.perf_counter() - t0)
    del a, b
    return {"fp32_tflops": fp32, "bandwidth_tbs": 2.0 * 4 * size / best * 1e-12}


@wp.kernel
def _fma_chains(n: int, b: float, c: float, seed: wp.array(dtype=float), out: wp.array(dtype=float)):
    """8 independent FMA chains of length n per thread: 16 n FLOP per thread."""
    i = wp.tid()
    s = seed[0] + float(i) * 1.0e-9
    a0 = s
    a1 = s + 1.0
    a2 = s + 2.0
    a3 = s + 3.0
    a4 = s + 4.0
    a5 = s + 5.0
    a6 = s + 6.0
    a7 = s + 7.0
    for _k in range(n):
        a0 = a0 * b + c
        a1 = a1 * b + c
        a2 = a2 * b + c
        a3 = a3 * b + c
        a4 = a4 * b + c
        a5 = a5 * b + c
        a6 = a6 * b + c
        a7 = a7 * b + c
    out[i] = a0 + a1 + a2 + a3 + a4 + a5 + a6 + a7


def phases_per_iteration(model, horizon: int, substeps: int, iterations: int) -> int:
    """Block-wide barrier phases of the fused schedule per MPPI iteration (its critical path): per substep the
    node phase and the sweeps' colour (and contact) phases, per step one closing barrier (at da929e8 and before:
    3 per substep, ``horizon x substeps x (3 + iterations x (colours + contact))``)."""
    colours = len(model.tet_colour_offsets) - 1  # a colour's tets and attachments share one phase
    contact = int(np.isfinite(model.support_height))
    return horizon * (substeps * (1 + iterations * (colours + contact)) + 1)
