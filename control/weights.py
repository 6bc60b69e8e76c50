"""MPPI importance weights (eq. 13) by one thread block: the M costs split between the lanes.

One thread looping over M costs for each of the adaptive temperature's bisection steps is a chain of
M x BISECTION_STEPS dependent exponentials (its cost on the GPU: docs/gpu.md); here every step is a
block reduction (``wp.tile_sum``), so the serial part is the bisection itself.
Launch: ``wp.launch_tiled(importance_weights, dim=[1], block_dim=B)``; ``_, lane = wp.tid()``.
"""

from __future__ import annotations

import warp as wp

from control.kernels import (
    STAT_COST_MEAN,
    STAT_COST_MIN,
    STAT_COST_SAMPLE0,
    STAT_ESS,
    STAT_INVALID_ROLLOUTS,
    STAT_TEMPERATURE,
)

BISECTION_STEPS = 32  # log(lambda) bracket of width 40 -> 1e-8 resolution
CUDA_BLOCK_DIM = 256


@wp.func
def usable(j: float, m: int, skip_world: int) -> bool:
    """A cost that takes part: finite, below the 'invalid' sentinel, not the skipped world."""
    return m != skip_world and wp.isfinite(j) and j < 3.0e38


@wp.kernel
def importance_weights(
    # In:
    temperature: float,
    ess_target: float,
    adaptive: int,
    skip_world: int,
    # Data in:
    cost: wp.array(dtype=float),
    # Data out:
    weights: wp.array(dtype=float),
    stats: wp.array(dtype=float),
):
    """w_m = exp(-(J_m - J_min)/lambda) / sum_j exp(-(J_j - J_min)/lambda) (eq. 13).

    Non-finite costs (a rollout that blew up) get weight 0. The weights are finite and sum to 1 for
    any finite costs, however large or equal, because the best sample has exp(0) = 1. With
    ``adaptive``, lambda is found by bisection (in log space) so that the effective sample size
    (sum w)^2 / sum w^2 equals ``ess_target`` (clamped to [1, M]): a temperature normalised by the cost
    spread. If no cost is finite, every weight is 0 (the update leaves the nominal sequence).
    World ``skip_world`` (the drift correction's hold-still reference, -1: none) gets weight 0.
    stats: [J_min, J_mean (finite), lambda, ESS, number of non-finite costs, J_0].
    Every lane reaches every tile reduction (the branches around them are uniform over the block).
    """
    _block, lane = wp.tid()
    nb = wp.block_dim()
    num = cost.shape[0]
    jmin = wp.float32(3.0e38)
    jmax = wp.float32(-3.0e38)
    jsum = wp.float32(0.0)
    count = wp.float32(0.0)
    for m in range(lane, num, nb):
        j = cost[m]
        if usable(j, m, skip_world):
            count += 1.0
            jsum += j
            jmin = wp.min(jmin, j)
            jmax = wp.max(jmax, j)
    jmin = wp.tile_min(wp.tile(jmin))[0]
    jmax = wp.tile_max(wp.tile(jmax))[0]
    jsum = wp.tile_sum(wp.tile(jsum))[0]
    valid = wp.tile_sum(wp.tile(count))[0]
    lam = temperature
    if valid > 0.0 and adaptive != 0:
        spread = wp.max(jmax - jmin, 1.0e-30)
        lo = wp.log(spread) - 30.0
        hi = wp.log(spread) + 10.0
        target = wp.clamp(ess_target, 1.0, valid)
        for _ in range(BISECTION_STEPS):
            mid = 0.5 * (lo + hi)
            inv_lt = wp.exp(-mid)
            s1 = wp.float32(0.0)
            s2 = wp.float32(0.0)
            for m in range(lane, num, nb):
                j = cost[m]
                if usable(j, m, skip_world):
                    q = wp.exp(-(j - jmin) * inv_lt)
                    s1 += q
                    s2 += q * q
            s1 = wp.tile_sum(wp.tile(s1))[0]
            s2 = wp.tile_sum(wp.tile(s2))[0]
            if s1 * s1 / s2 < target:
                lo = mid
            else:
                hi = mid
        lam = wp.exp(hi)
    total = wp.float32(0.0)
    total2 = wp.float32(0.0)
    for m in range(lane, num, nb):
        j = cost[m]
        q = wp.float32(0.0)
        if valid > 0.0 and usable(j, m, skip_world):
            q = wp.exp(-(j - jmin) / lam)
        weights[m] = q
        total += q
        total2 += q * q
    total = wp.tile_sum(wp.tile(total))[0]
    total2 = wp.tile_sum(wp.tile(total2))[0]
    if total > 0.0:
        for m in range(lane, num, nb):  # the entries this lane wrote
            weights[m] = weights[m] / total
    if lane == 0:
        stats[STAT_COST_MIN] = jmin
        stats[STAT_COST_MEAN] = jsum / wp.max(valid, 1.0)
        stats[STAT_TEMPERATURE] = lam
        stats[STAT_ESS] = 0.0
        if total2 > 0.0:
            stats[STAT_ESS] = total * total / total2
        skipped = wp.where(skip_world >= 0 and skip_world < num, 1.0, 0.0)
        stats[STAT_INVALID_ROLLOUTS] = float(num) - valid - skipped
        stats[STAT_COST_SAMPLE0] = cost[0]


def launch_importance_weights(
    temperature: float,
    ess_target: float,
    adaptive: int,
    skip_world: int,
    cost: wp.array,
    weights: wp.array,
    stats: wp.array,
) -> None:
    """Weights (M,) and the stats entries up to ``Stat.COST_SAMPLE0`` (``control.kernels.Stat``) from costs (M,)
    on cost's device; one block (256 lanes on CUDA, one on CPU). No host synchronisation (capturable)."""
    device = cost.device
    wp.launch_tiled(
        importance_weights, dim=[1], block_dim=CUDA_BLOCK_DIM if device.is_cuda else 1,
        inputs=[float(temperature), float(ess_target), int(adaptive), int(skip_world), cost],
        outputs=[weights, stats], device=device,
    )  # fmt: skip
