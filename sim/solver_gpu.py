"""Fused XPBD control step: one launch per control step, one thread block per world.

The ``"parallel"`` schedule of :class:`sim.solver.XPBDSolver` launches one kernel per colour, per
sweep, per substep (colours x iterations x substeps launches per control step, sim.mesh.colour_constraints),
and at a few hundred worlds the GPU spends its time on launch gaps. ``"fused"`` runs the whole
control step in ONE launch: block ``w`` owns world ``w``; its threads split each colour's elements
between them (a colour's elements share no node, so they do not race), and a block-wide barrier
separates colours. The element operations are
the very ``@wp.func`` functions of ``sim/kernels.py``, in the same colour order, so the result is
the serial / parallel Gauss-Seidel result to rounding (bit-identical on CPU).

State stays in global memory (a world is a few kB and stays in L1/L2), or, with
``XPBDSolver(..., fused_shared=True)`` (the CUDA default where a world fits), the positions (the data every
phase reads and writes) and, where they fit as well, the XPBD multipliers sit in the block's shared memory for
the step (``step_worlds_fused_shared``). The barrier is
``__syncthreads()`` on CUDA; on CPU it is Warp's cooperative-fiber barrier when
``wp.config.enable_cpu_blocks`` is True (that is how the tests check the barriers), otherwise the
CPU block has one lane and the kernel is the serial kernel.

Launch: ``wp.launch_tiled(step_worlds_fused, dim=[W], block_dim=B)``; ``w, lane = wp.tid()``.
The per-iteration critical path is the chain of barrier phases (substeps x (1 + iterations x
(colours + contact)) + 1 per control step: the node phases need no barrier among themselves, since node i
has one lane in all of them), each about one dependent tet projection per lane: the projections, not the
barriers, set its length (the measurements are in docs/gpu.md).
"""

from __future__ import annotations

import numpy as np
import warp as wp

from sim.elements import contact_node, place_grasped_node, predict_node, solve_attachment, solve_tet, world_lame
from sim.launch import kernel_inputs
from sim.peaks import PeakInputs, block_peaks, no_peaks
from sim.points import PointInputs, block_points, no_points

wp.set_module_options({"enable_backward": False})


@wp.func_native("WP_TILE_SYNC();")
def block_sync():
    """Barrier over the threads of one block (``__syncthreads()`` on CUDA, fiber barrier on CPU)."""
    ...


SHARED_NODE_CAPACITY = 2048  # nodes whose positions fit the static shared buffer (24 kB per block)
SHARED_BYTES = wp.constant(SHARED_NODE_CAPACITY * 12)


@wp.func_native(
    """
#if defined(__CUDA_ARCH__)
__shared__ float tissue_mppi_shared_x[2048 * 3];
#else
static float tissue_mppi_shared_x[2048 * 3];  // CPU: the blocks of a launch run one after another
#endif
return (uint64_t)(&tissue_mppi_shared_x[0]);
"""
)
def shared_positions_ptr() -> wp.uint64:
    """Address of this block's static shared buffer of SHARED_NODE_CAPACITY vec3 (float x 3)."""
    ...


CPU_DYNAMIC_SHARED_BYTES = 256 * 1024  # the CPU stand-in for a block's dynamic shared memory


@wp.func_native(
    """
#if defined(__CUDA_ARCH__)
extern __shared__ char dynamic_smem_base[];  // every extern __shared__ array starts at the dynamic base
return (uint64_t)(&dynamic_smem_base[0]);
#else
static float tissue_mppi_dynamic_shared[256 * 1024 / 4];  // CPU: the blocks of a launch run one after another
return (uint64_t)(&tissue_mppi_dynamic_shared[0]);
#endif
"""
)
def dynamic_shared_ptr() -> wp.uint64:
    """Address of this block's dynamic shared memory (CUDA), whose size the kernel's reserving tile sets."""
    ...


@wp.func
def fused_control_step(
    w: int,
    lane: int,
    nb: int,
    # Model:
    inv_mass: wp.array(dtype=float),
    damping: wp.array(dtype=float),
    gravity: wp.vec3,
    grasp_node: wp.array(dtype=int),
    grasp_gripper: wp.array(dtype=int),
    grasp_offset: wp.array(dtype=wp.vec3),
    node_grasp: wp.array(dtype=int),
    tets: wp.array2d(dtype=int),
    tet_colour_offsets: wp.array(dtype=int),
    rest_inv: wp.array(dtype=wp.mat33),
    volume: wp.array(dtype=float),
    stiffness_scale: wp.array(dtype=float),
    youngs: wp.array(dtype=float),
    poisson: wp.array(dtype=float),
    nodes_a: wp.array2d(dtype=int),
    weights_a: wp.array(dtype=wp.vec4),
    nodes_b: wp.array2d(dtype=int),
    weights_b: wp.array(dtype=wp.vec4),
    attach_colour_offsets: wp.array(dtype=int),
    support_height: float,
    support_friction: float,
    use_support: int,
    # In:
    h: float,
    substeps: int,
    iterations: int,
    # Data in:
    gripper_start: wp.array2d(dtype=wp.vec3),
    gripper_end: wp.array2d(dtype=wp.vec3),
    # Data out:
    x: wp.array2d(dtype=wp.vec3),
    v: wp.array2d(dtype=wp.vec3),
    x_prev: wp.array2d(dtype=wp.vec3),
    lambdas: wp.array2d(dtype=wp.vec2),
):
    """One control step of world ``w`` by the ``nb`` threads of its block (same operation order as
    ``step_worlds_serial``). Per-node phases (predict, contact, velocity) map node i to lane
    i % nb in all of them, so they need no barrier among themselves; every phase that reads what
    another lane wrote is preceded by ``block_sync()``. All threads reach every barrier (the loop
    bounds of the barrier loops are uniform over the block)."""
    num_nodes = x.shape[1]
    num_tets = tets.shape[0]
    num_colours = tet_colour_offsets.shape[0] - 1  # attach_colour_offsets has as many colours
    inv_h2 = 1.0 / (h * h)
    mu_w, lam_w = world_lame(w, youngs, poisson)
    for sub in range(substeps):
        blend = float(sub + 1) / float(substeps)
        # node i's lane predicts it and, if grasped, places it (the last grasp of the node, as the serial kernel's
        # placement in grasp order leaves it): no barrier between the two
        for i in range(lane, num_nodes, nb):
            predict_node(w, i, inv_mass, damping, gravity, h, x, v, x_prev)
            k = node_grasp[i]
            if k >= 0:
                place_grasped_node(w, k, grasp_node, grasp_gripper, grasp_offset, gripper_start, gripper_end, blend,
                                   x)  # fmt: skip
        for t in range(lane, num_tets, nb):
            lambdas[w, t] = wp.vec2()
        block_sync()
        for _it in range(iterations):
            for c in range(num_colours):
                # one phase per colour: its tets and then its attachments, split over the lanes as one list
                t0 = tet_colour_offsets[c]
                num_t = tet_colour_offsets[c + 1] - t0
                a0 = attach_colour_offsets[c] - num_t
                for j in range(lane, num_t + attach_colour_offsets[c + 1] - attach_colour_offsets[c], nb):
                    if j < num_t:
                        t = t0 + j
                        solve_tet(
                            w, t, tets, rest_inv, volume, stiffness_scale, inv_mass, mu_w, lam_w, inv_h2, x, lambdas
                        )
                    else:
                        solve_attachment(w, a0 + j, nodes_a, weights_a, nodes_b, weights_b, inv_mass, x)
                block_sync()
            if use_support != 0:
                for i in range(lane, num_nodes, nb):
                    contact_node(w, i, inv_mass, support_height, support_friction, x_prev, x)
                block_sync()
        for i in range(lane, num_nodes, nb):
            v[w, i] = (x[w, i] - x_prev[w, i]) / h
        # the next substep's predict of node i is by the same lane: no barrier until the step's end
    block_sync()


@wp.func
def fused_step_end(
    w: int,
    lane: int,
    nb: int,
    peaks: PeakInputs,
    points: PointInputs,
    x: wp.array2d(dtype=wp.vec3),
    gripper_end: wp.array2d(dtype=wp.vec3),
    gripper_out: wp.array2d(dtype=wp.vec3),
    num_grippers_out: int,
):
    """After ``fused_control_step`` (which ends with a barrier): the safety peaks of positions ``x`` where
    ``peaks.on`` (uniform over the block, so every lane reaches the reductions) and the embedded points where
    ``points.on``, then the grippers' new positions (every lane is done with gripper_start, which may be the same
    array)."""
    if peaks.on != 0:
        block_peaks(w, lane, nb, peaks, x)
    if points.on != 0:
        block_points(w, lane, nb, points, x)
    for k in range(lane, num_grippers_out, nb):
        gripper_out[w, k] = gripper_end[w, k]


def step_worlds_fused(
    # Model:
    inv_mass: wp.array(dtype=float),
    damping: wp.array(dtype=float),
    gravity: wp.vec3,
    grasp_node: wp.array(dtype=int),
    grasp_gripper: wp.array(dtype=int),
    grasp_offset: wp.array(dtype=wp.vec3),
    node_grasp: wp.array(dtype=int),
    tets: wp.array2d(dtype=int),
    tet_colour_offsets: wp.array(dtype=int),
    rest_inv: wp.array(dtype=wp.mat33),
    volume: wp.array(dtype=float),
    stiffness_scale: wp.array(dtype=float),
    youngs: wp.array(dtype=float),
    poisson: wp.array(dtype=float),
    nodes_a: wp.array2d(dtype=int),
    weights_a: wp.array(dtype=wp.vec4),
    nodes_b: wp.array2d(dtype=int),
    weights_b: wp.array(dtype=wp.vec4),
    attach_colour_offsets: wp.array(dtype=int),
    support_height: float,
    support_friction: float,
    use_support: int,
    # In:
    h: float,
    substeps: int,
    iterations: int,
    # Data in:
    gripper_start: wp.array2d(dtype=wp.vec3),
    gripper_end: wp.array2d(dtype=wp.vec3),
    # Data out:
    x: wp.array2d(dtype=wp.vec3),
    v: wp.array2d(dtype=wp.vec3),
    x_prev: wp.array2d(dtype=wp.vec3),
    lambdas: wp.array2d(dtype=wp.vec2),
    # Safety peaks at the step's end (sim.peaks.PeakInputs: the MPPI rollouts'; peaks.on 0: none):
    peaks: PeakInputs,
    # The embedded points at the step's end (sim.points.PointInputs: the MPPI rollouts' targets; points.on 0: none):
    points: PointInputs,
    # The grippers' new positions (gripper_end), written last; 0 grippers: none (XPBDSolver.step's copy, in-kernel):
    gripper_out: wp.array2d(dtype=wp.vec3),
    num_grippers_out: int,
):
    """Block ``w`` advances world ``w`` by one control step, positions in global memory."""
    w, lane = wp.tid()
    nb = wp.block_dim()
    fused_control_step(
        w, lane, nb, inv_mass, damping, gravity, grasp_node, grasp_gripper, grasp_offset, node_grasp, tets,
        tet_colour_offsets, rest_inv, volume, stiffness_scale, youngs, poisson, nodes_a, weights_a, nodes_b,
        weights_b, attach_colour_offsets, support_height, support_friction, use_support, h, substeps, iterations,
        gripper_start, gripper_end, x, v, x_prev, lambdas,
    )  # fmt: skip
    fused_step_end(w, lane, nb, peaks, points, x, gripper_end, gripper_out, num_grippers_out)


def step_worlds_fused_shared(
    # Model:
    inv_mass: wp.array(dtype=float),
    damping: wp.array(dtype=float),
    gravity: wp.vec3,
    grasp_node: wp.array(dtype=int),
    grasp_gripper: wp.array(dtype=int),
    grasp_offset: wp.array(dtype=wp.vec3),
    node_grasp: wp.array(dtype=int),
    tets: wp.array2d(dtype=int),
    tet_colour_offsets: wp.array(dtype=int),
    rest_inv: wp.array(dtype=wp.mat33),
    volume: wp.array(dtype=float),
    stiffness_scale: wp.array(dtype=float),
    youngs: wp.array(dtype=float),
    poisson: wp.array(dtype=float),
    nodes_a: wp.array2d(dtype=int),
    weights_a: wp.array(dtype=wp.vec4),
    nodes_b: wp.array2d(dtype=int),
    weights_b: wp.array(dtype=wp.vec4),
    attach_colour_offsets: wp.array(dtype=int),
    support_height: float,
    support_friction: float,
    use_support: int,
    # In:
    h: float,
    substeps: int,
    iterations: int,
    # Data in:
    gripper_start: wp.array2d(dtype=wp.vec3),
    gripper_end: wp.array2d(dtype=wp.vec3),
    # Data out:
    x: wp.array2d(dtype=wp.vec3),
    v: wp.array2d(dtype=wp.vec3),
    x_prev: wp.array2d(dtype=wp.vec3),
    lambdas: wp.array2d(dtype=wp.vec2),
    # Safety peaks at the step's end (sim.peaks.PeakInputs: the MPPI rollouts'; peaks.on 0: none):
    peaks: PeakInputs,
    # The embedded points at the step's end (sim.points.PointInputs: the MPPI rollouts' targets; points.on 0: none):
    points: PointInputs,
    # The grippers' new positions (gripper_end), written last; 0 grippers: none (XPBDSolver.step's copy, in-kernel):
    gripper_out: wp.array2d(dtype=wp.vec3),
    num_grippers_out: int,
):
    """As ``step_worlds_fused``, with the world's positions in the block's shared memory during the
    step (loaded first, stored back last), and the multipliers too where both fit (liver: 6 + 12 kB).
    The view ``xs`` is offset so that ``xs[w, i]`` is shared element ``i``: the element operations index
    it exactly as the global array. Needs
    ``num_nodes <= SHARED_NODE_CAPACITY``."""
    w, lane = wp.tid()
    nb = wp.block_dim()
    num_worlds = x.shape[0]
    num_nodes = x.shape[1]
    num_tets = lambdas.shape[1]
    shared = shared_positions_ptr()
    xs = wp.array(ptr=shared - wp.uint64(w * num_nodes * 12), shape=(num_worlds, num_nodes), dtype=wp.vec3)
    # the XPBD multipliers are scratch of one substep (zeroed at its start): where they fit, they live in
    # the shared buffer after the positions, sparing every projection a round trip to L2
    lam = lambdas
    lam_offset = (num_nodes * 12 + 7) // 8 * 8
    if lam_offset + num_tets * 8 <= SHARED_BYTES:
        lam = wp.array(ptr=shared + wp.uint64(lam_offset) - wp.uint64(w * num_tets * 8),
                       shape=(num_worlds, num_tets), dtype=wp.vec2)  # fmt: skip
    for i in range(lane, num_nodes, nb):
        xs[w, i] = x[w, i]
    block_sync()
    fused_control_step(
        w, lane, nb, inv_mass, damping, gravity, grasp_node, grasp_gripper, grasp_offset, node_grasp, tets,
        tet_colour_offsets, rest_inv, volume, stiffness_scale, youngs, poisson, nodes_a, weights_a, nodes_b,
        weights_b, attach_colour_offsets, support_height, support_friction, use_support, h, substeps, iterations,
        gripper_start, gripper_end, xs, v, x_prev, lam,
    )  # fmt: skip
    fused_step_end(w, lane, nb, peaks, points, xs, gripper_end, gripper_out, num_grippers_out)
    for i in range(lane, num_nodes, nb):
        x[w, i] = xs[w, i]


def _dynamic_shared_py(num_bytes: int):
    """The fused step with a dynamic shared buffer of ``num_bytes`` per block (positions first, then the XPBD
    multipliers where they fit): for worlds the static 24 kB buffer cannot hold. The reserving tile makes Warp
    ask the driver for that much dynamic shared memory (up to the device's opt-in maximum, 227 kB on Hopper);
    ``dynamic_shared_ptr`` is its address (the tile is the kernel's only shared allocation, at offset 0)."""
    num_floats = num_bytes // 4

    def step_worlds_fused_dynamic(
        # Model:
        inv_mass: wp.array(dtype=float),
        damping: wp.array(dtype=float),
        gravity: wp.vec3,
        grasp_node: wp.array(dtype=int),
        grasp_gripper: wp.array(dtype=int),
        grasp_offset: wp.array(dtype=wp.vec3),
        node_grasp: wp.array(dtype=int),
        tets: wp.array2d(dtype=int),
        tet_colour_offsets: wp.array(dtype=int),
        rest_inv: wp.array(dtype=wp.mat33),
        volume: wp.array(dtype=float),
        stiffness_scale: wp.array(dtype=float),
        youngs: wp.array(dtype=float),
        poisson: wp.array(dtype=float),
        nodes_a: wp.array2d(dtype=int),
        weights_a: wp.array(dtype=wp.vec4),
        nodes_b: wp.array2d(dtype=int),
        weights_b: wp.array(dtype=wp.vec4),
        attach_colour_offsets: wp.array(dtype=int),
        support_height: float,
        support_friction: float,
        use_support: int,
        # In:
        h: float,
        substeps: int,
        iterations: int,
        # Data in:
        gripper_start: wp.array2d(dtype=wp.vec3),
        gripper_end: wp.array2d(dtype=wp.vec3),
        # Data out:
        x: wp.array2d(dtype=wp.vec3),
        v: wp.array2d(dtype=wp.vec3),
        x_prev: wp.array2d(dtype=wp.vec3),
        lambdas: wp.array2d(dtype=wp.vec2),
        # Safety peaks at the step's end (sim.peaks.PeakInputs: the MPPI rollouts'; peaks.on 0: none):
        peaks: PeakInputs,
        # The embedded points at the step's end (points.on 0: none):
        points: PointInputs,
        # The grippers' new positions (gripper_end), written last; 0 grippers: none:
        gripper_out: wp.array2d(dtype=wp.vec3),
        num_grippers_out: int,
    ):
        w, lane = wp.tid()
        nb = wp.block_dim()
        reserve = wp.tile_zeros(shape=num_floats, dtype=float, storage="shared")  # noqa: F841  (reserves it)
        num_worlds = x.shape[0]
        num_nodes = x.shape[1]
        num_tets = lambdas.shape[1]
        shared = dynamic_shared_ptr()
        xs = wp.array(ptr=shared - wp.uint64(w * num_nodes * 12), shape=(num_worlds, num_nodes), dtype=wp.vec3)
        lam = lambdas
        lam_offset = (num_nodes * 12 + 7) // 8 * 8
        if lam_offset + num_tets * 8 <= num_floats * 4:
            lam = wp.array(ptr=shared + wp.uint64(lam_offset) - wp.uint64(w * num_tets * 8),
                           shape=(num_worlds, num_tets), dtype=wp.vec2)  # fmt: skip
        block_sync()  # the reserving tile's zero fill is done before the positions overwrite it
        for i in range(lane, num_nodes, nb):
            xs[w, i] = x[w, i]
        block_sync()
        fused_control_step(
            w, lane, nb, inv_mass, damping, gravity, grasp_node, grasp_gripper, grasp_offset, node_grasp, tets,
            tet_colour_offsets, rest_inv, volume, stiffness_scale, youngs, poisson, nodes_a, weights_a, nodes_b,
            weights_b, attach_colour_offsets, support_height, support_friction, use_support, h, substeps,
            iterations, gripper_start, gripper_end, xs, v, x_prev, lam,
        )  # fmt: skip
        fused_step_end(w, lane, nb, peaks, points, xs, gripper_end, gripper_out, num_grippers_out)
        for i in range(lane, num_nodes, nb):
            x[w, i] = xs[w, i]

    return step_worlds_fused_dynamic


_fused_global_py = step_worlds_fused
_fused_shared_py = step_worlds_fused_shared
step_worlds_fused = wp.kernel(_fused_global_py)
step_worlds_fused_shared = wp.kernel(_fused_shared_py)
# the same two kernels compiled with fast math (approximate division and square roots: results differ
# from the reference in the last bits; a separate module since fast_math is a module option)
_FAST = {"fast_math": True, "enable_backward": False}
step_worlds_fused_fast = wp.kernel(_fused_global_py, name="step_worlds_fused_fast", module="unique",
                                   module_options=_FAST)  # fmt: skip
step_worlds_fused_shared_fast = wp.kernel(_fused_shared_py, name="step_worlds_fused_shared_fast", module="unique",
                                          module_options=_FAST)  # fmt: skip
KERNELS = {  # (shared positions, fast math, register cap or None, dynamic shared bytes or None) -> kernel
    (False, False, None, None): step_worlds_fused,
    (True, False, None, None): step_worlds_fused_shared,
    (False, True, None, None): step_worlds_fused_fast,
    (True, True, None, None): step_worlds_fused_shared_fast,
}


def fused_kernel(shared: bool, fast_math: bool, max_registers: int | None = None, shared_bytes: int | None = None):
    """The fused kernel variant; one with a register cap (``__maxnreg__``: more resident worlds per SM, at the risk
    of spills) or a dynamic shared buffer of ``shared_bytes`` per block (``shared`` then too) is built on first use
    in a module of its own."""
    key = (bool(shared), bool(fast_math), int(max_registers) if max_registers else None,
           int(shared_bytes) if shared_bytes else None)  # fmt: skip
    if key not in KERNELS:
        if key[2] is not None and not 16 <= key[2] <= 255:
            raise ValueError(f"fused_max_registers must lie in [16, 255], got {max_registers}")
        if key[3] is not None and not (shared and 0 < key[3] <= CPU_DYNAMIC_SHARED_BYTES and key[3] % 16 == 0):
            raise ValueError(f"fused_shared_bytes must be a multiple of 16 in (0, {CPU_DYNAMIC_SHARED_BYTES}] with "
                             f"fused_shared, got {shared_bytes}")  # fmt: skip
        if key[3] is not None:
            py = _dynamic_shared_py(key[3])
            name = f"step_worlds_fused_dynamic{key[3]}"
        else:
            py = _fused_shared_py if shared else _fused_global_py
            name = py.__name__
        name += ("_fast" if fast_math else "") + (f"_r{key[2]}" if key[2] else "")
        options = {"name": name, "module": "unique", "module_options": {"fast_math": bool(fast_math),
                   "enable_backward": False}}  # fmt: skip
        if key[2]:
            options["cuda_max_registers"] = key[2]
        KERNELS[key] = wp.kernel(py, **options)
    return KERNELS[key]


def shared_bytes_needed(model, multipliers: bool = True) -> int:
    """Bytes of a world's positions (and XPBD multipliers) in the fused kernel's shared buffer, rounded up to 16."""
    n = (model.num_nodes * 12 + 7) // 8 * 8 + (model.num_tets * 8 if multipliers else 0)
    return -(-n // 16) * 16


def max_shared_bytes(device) -> int:
    """The device's opt-in maximum of shared memory per block (227 kB on Hopper); the CPU stand-in's size on CPU."""
    d = wp.get_device(device)
    return CPU_DYNAMIC_SHARED_BYTES if d.is_cpu else int(d.max_shared_memory_per_block)


def fits_shared(model) -> bool:
    """Whether a world's positions fit the fused kernel's static shared buffer (``SHARED_NODE_CAPACITY`` nodes)."""
    return model.num_nodes <= SHARED_NODE_CAPACITY


def default_block_dim(model, device: str, num_worlds: int | None = None) -> int:
    """Threads per world: the largest colour rounded up to a warp (32), at most 256, and at least ``WIDE_LANES`` where
    the card holds all ``num_worlds`` worlds at once at that width (one wave); 1 on CPU unless
    ``wp.config.enable_cpu_blocks`` (then 8, enough to exercise the barriers).

    Why wider than the largest colour: the node phases (predict, contact, velocity) take nodes / lanes rounds, and
    while one wave holds every world the extra warps cost nothing else. Measured on an H200 (f5a64d5,
    bench/results/mppi_iteration/h200-f206b5b.md), MPPI iteration: the coarse liver at M = 300 1.48-1.53 ms at 128
    lanes against 1.52-1.57 at its 96, the patch 0.72 against 0.81 at its 64; at M = 700 (two waves at 128 lanes)
    128 was the slower: 2.96 against 2.16 ms, 1.29 against 0.97."""
    if wp.get_device(device).is_cpu:
        return 8 if wp.config.enable_cpu_blocks else 1
    largest = int((np.diff(model.tet_colour_offsets) + np.diff(model.attach_colour_offsets)).max(initial=1))
    return world_lanes(largest, num_worlds)


WIDE_LANES = 128


def world_lanes(largest: int, num_worlds: int | None = None) -> int:
    """``default_block_dim`` of a colouring whose largest colour (tets + attachments) has ``largest`` elements."""
    lanes = int(min(256, max(32, -(-int(largest) // 32) * 32)))
    if num_worlds is not None and lanes < WIDE_LANES and num_worlds <= resident_worlds(WIDE_LANES):
        lanes = WIDE_LANES
    return lanes


# Hopper occupancy, for choosing lanes per world (bench/fused_sass.py counts the fused kernels: 125 registers per
# thread at any lane count, sm_90, Warp 1.19.0)
FUSED_REGISTERS = 125
HOPPER_SMS, HOPPER_REGISTERS_PER_SM, HOPPER_THREADS_PER_SM = 132, 65536, 2048


def resident_worlds(lanes: int, registers: int = FUSED_REGISTERS, sms: int = HOPPER_SMS) -> int:
    """Worlds (blocks of ``lanes`` threads) a Hopper card holds at once, by registers and threads per SM."""
    warps = -(-lanes // 32)
    regs_per_warp = -(-registers * 32 // 256) * 256
    per_sm = min(HOPPER_REGISTERS_PER_SM // (regs_per_warp * warps), HOPPER_THREADS_PER_SM // (warps * 32), 32)
    return int(per_sm * sms)


def colour_plan(tets: np.ndarray, attachment_nodes: np.ndarray, caps=(64, 128, 256),
                colouring: str = "dsatur") -> dict[int, tuple[int, int]]:  # fmt: skip
    """cap -> (colours, lanes per world) of the predictor's colouring of a mesh at each colour cap (lanes: the
    largest colour rounded up to a warp)."""
    from sim.mesh import colour_constraints

    plan = {}
    for cap in caps:
        _, t_off, _, a_off = colour_constraints(tets, attachment_nodes, colouring, cap)
        sizes = np.diff(t_off) + np.diff(a_off)
        plan[cap] = (len(sizes), int(min(1024, max(32, -(-int(sizes.max(initial=1)) // 32) * 32))))
    return plan


def choose_colour_cap(plan: dict[int, tuple[int, int]], num_worlds: int) -> int:
    """The cap of ``colour_plan`` with the shortest critical path for M = ``num_worlds`` on a Hopper card.

    The fused step's critical path per sweep is taken as waves x colours (one dependent projection per lane per
    colour; waves = ceil(M / ``resident_worlds`` of the cap's lanes)): a first-order model that leaves out that a
    phase takes longer on a fuller SM (docs/gpu.md), to be checked by the GPU bench. Ties go to the smaller
    cap (fewer idle lanes in the per-node loops)."""
    return min(plan, key=lambda c: (-(-int(num_worlds) // resident_worlds(plan[c][1])) * plan[c][0], c))


def node_grasp_map(model) -> np.ndarray:
    """(N,) int32: the grasp k that places node i (the last of its grasps, as the serial kernel's placement in grasp
    order leaves it), -1 for a free node."""
    node_grasp = np.full(model.num_nodes, -1, np.int32)
    for k, node in enumerate(np.asarray(model.grasp_node_np, int)):
        node_grasp[node] = k
    return node_grasp


class FusedStepper:
    """The fused schedule's kernel and launch settings for one model (built by ``XPBDSolver.set_schedule``).

    Args:
        model: the scene.
        block_dim: threads per world (1..1024; default ``default_block_dim`` of each launch's world count).
        shared: positions (and multipliers where they fit) in shared memory: the static 24 kB buffer
            (``fits_shared(model)``), or a dynamic one of ``shared_bytes``.
        fast_math: the kernel compiled with fast math.
        max_registers: register cap per thread (16..255) or None.
        shared_bytes: a dynamic shared buffer of this many bytes per block (a multiple of 16, at most the device's
            ``max_shared_bytes``; ``shared_bytes_needed(model)`` holds positions and multipliers) instead of the
            static one; it must hold the positions. None: the static buffer.
    """

    def __init__(
        self,
        model,
        *,
        block_dim: int | None = None,
        shared: bool = False,
        fast_math: bool = False,
        max_registers: int | None = None,
        shared_bytes: int | None = None,
    ) -> None:
        if block_dim is not None and not 1 <= block_dim <= 1024:
            raise ValueError(f"fused_block_dim must lie in [1, 1024], got {block_dim}")
        if shared_bytes is not None:
            limit = max_shared_bytes(model.device)
            if not shared:
                raise ValueError("fused_shared_bytes needs fused_shared")
            if not shared_bytes_needed(model, multipliers=False) <= shared_bytes <= limit:
                raise ValueError(f"fused_shared_bytes = {shared_bytes} must hold the positions "
                                 f"({shared_bytes_needed(model, multipliers=False)} B) and at most {limit} B "
                                 f"(this device's shared memory per block)")  # fmt: skip
        elif shared and not fits_shared(model):
            raise ValueError(f"fused_shared needs num_nodes <= {SHARED_NODE_CAPACITY} (the static buffer), the model "
                             f"has {model.num_nodes}: give fused_shared_bytes for a dynamic one")  # fmt: skip
        self.model = model
        self.block_dim = int(block_dim) if block_dim else None  # None: default_block_dim by the launch's worlds
        self._lanes: dict[int, int] = {}  # world count -> default_block_dim
        self.shared = bool(shared)
        self.shared_bytes = shared_bytes
        self.kernel = fused_kernel(self.shared, fast_math, max_registers, shared_bytes)
        self.node_grasp = wp.array(node_grasp_map(model), dtype=int, device=model.device)

    def launch(self, num_worlds: int, arguments: dict, peaks: PeakInputs | None = None,
               points: PointInputs | None = None) -> None:  # fmt: skip
        """One control step of every world in one launch; ``arguments``: ``XPBDSolver.step_arguments``; ``peaks``:
        ``sim.peaks.WorldPeaks.inputs`` to end the step with the safety peaks (its lanes, from the block's positions:
        no launch and no reload of the positions of their own), or None; ``points``: ``sim.points.EmbeddedPoints.
        inputs`` to end it with the embedded points as well, or None."""
        peaks = peaks or no_peaks(self.model.device)
        points = points or no_points(self.model.device)
        inputs = kernel_inputs(self.kernel, **arguments, peaks=peaks, points=points, node_grasp=self.node_grasp)
        lanes = self.block_dim or self._lanes.get(num_worlds)
        if lanes is None:  # (once per world count: the colour sizes are the model's)
            lanes = self._lanes[num_worlds] = default_block_dim(self.model, self.model.device, num_worlds)
        wp.launch_tiled(self.kernel, dim=[num_worlds], block_dim=lanes, device=self.model.device,
                        inputs=inputs)  # fmt: skip
