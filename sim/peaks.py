"""Per-world safety peaks in one launch: the worst monitored strain and the largest gripper force.

The MPPI rollout needs, after every control step and for every world ``w``, two numbers:

* ``peak_strain[w]``: max over the monitored tets (``Model.tet_strain_monitored``) of the max principal
  true strain ln(sigma_max), the value ``tet_strain_and_forces`` writes into ``safety_strain``; like the
  maximum of ``safety_strain`` it is at least -1 when some tet is not monitored (-1e30 for an empty mesh);
* ``peak_force[w]``: max over grippers g of |F_g| (N), F_g = sum over the grasped nodes k of g of
  (f_k + m_k gravity), f_k the elastic nodal force of the first Piola stress (``gripper_reaction``).

``XPBDSolver.compute_diagnostics`` + ``world_peaks`` (control/kernels.py) get them in five launches
with global atomics, a stress per tet, and a final pass in which one thread reads all T strains of its
world. Here block ``w`` owns world ``w`` (``wp.launch_tiled``, ``w, lane = wp.tid()``):

1. the lanes split the monitored tets (a compact list: unmonitored tets cost nothing, and the lanes of
   a warp read consecutive entries) and keep a running max of ``elements.max_log_stretch`` (closed form,
   no SVD, float64), reduced with ``wp.tile_max``. Screened (``WorldPeaks(screen=True)``; off by default, being
   slower on an H200 at M = 300: ``WorldPeaks.SCREEN``): a first pass takes the block's max of the float32
   estimate ``elements.max_stretch_squared_estimate``, and only
   the tets whose estimate comes within ``SCREEN_MARGIN`` of it get the float64 value. The tet of the largest
   exact value always does (the estimate's error is far below the margin), so the peak is the unscreened one
   (tests/test_peaks.py checks it) at a few float64 evaluations per world instead of one per monitored tet;
2. only tets with a grasped corner contribute to F_g, so the host lists once per model the
   (gripper, tet) pairs with a vec4 of corner weights (how often each corner is grasped by g, 0 or 1
   unless a grasp is listed twice); per gripper the lanes split its pairs, each sums its weighted
   corner forces, ``wp.tile_sum`` adds the lanes' sums, and the host-precomputed sum_k m_k g is added.

Same element functions as ``sim/kernels.py``, so the results equal the old path's up to the order of
the force summation. Any number of grippers (a loop over them, one block reduction each). On CPU a world
has one thread (``world_peaks_serial``: no tiles, so the worlds split among the cores as the step's) unless
``wp.config.enable_cpu_blocks`` (then a block of 8 cooperative fibers, as in the tests of the fused solver).
"""

from __future__ import annotations

import numpy as np
import warp as wp

from sim.cpu_threads import cut_with_worlds, over_worlds
from sim.elements import (
    deformation_gradient,
    elastic_corner_forces,
    max_log_stretch,
    max_stretch_squared_estimate,
    polar_rotation,
    tet_lame,
)

wp.set_module_options({"enable_backward": False})

# screening: a tet gets the float64 strain if its float32 estimate of sigma_max^2 is within this fraction of
# (1 + the block's largest estimate); the estimate's error is about 1e-3 p (p <= sigma_max^2), 10x and more below
SCREEN_MARGIN = wp.constant(0.01)
DEFAULT_CUDA_BLOCK_DIM = 128  # liver: 1080 monitored tets -> 9 strains per lane; M = 300 blocks fit one wave


@wp.func
def tet_log_strain(w: int, t: int, tets: wp.array2d(dtype=int), rest_inv: wp.array(dtype=wp.mat33),
                   x: wp.array2d(dtype=wp.vec3)) -> float:  # fmt: skip
    """ln(sigma_max) of tet ``t`` in world ``w`` (as ``tet_strain_and_forces``)."""
    f = deformation_gradient(x[w, tets[t, 0]], x[w, tets[t, 1]], x[w, tets[t, 2]], x[w, tets[t, 3]], rest_inv[t])
    return max_log_stretch(f)


@wp.func
def tet_stretch_squared_estimate(w: int, t: int, tets: wp.array2d(dtype=int), rest_inv: wp.array(dtype=wp.mat33),
                                 x: wp.array2d(dtype=wp.vec3)) -> float:  # fmt: skip
    """sigma_max^2 of tet ``t`` in world ``w``, the float32 screening estimate."""
    f = deformation_gradient(x[w, tets[t, 0]], x[w, tets[t, 1]], x[w, tets[t, 2]], x[w, tets[t, 3]], rest_inv[t])
    return max_stretch_squared_estimate(f)


@wp.func
def weighted_corner_force(
    w: int,
    t: int,
    corner_weight: wp.vec4,
    # Model:
    tets: wp.array2d(dtype=int),
    rest_inv: wp.array(dtype=wp.mat33),
    volume: wp.array(dtype=float),
    stiffness_scale: wp.array(dtype=float),
    youngs: wp.array(dtype=float),
    poisson: wp.array(dtype=float),
    # Data in:
    x: wp.array2d(dtype=wp.vec3),
) -> wp.vec3:
    """sum_c corner_weight[c] f_c (N): the elastic nodal forces of tet ``t`` (``elements.elastic_corner_forces``,
    as ``tet_strain_and_forces``)."""
    rinv = rest_inv[t]
    f = deformation_gradient(x[w, tets[t, 0]], x[w, tets[t, 1]], x[w, tets[t, 2]], x[w, tets[t, 3]], rinv)
    mu, lam = tet_lame(w, t, youngs, poisson, stiffness_scale)
    f1, f2, f3 = elastic_corner_forces(f, polar_rotation(f), rinv, volume[t], mu, lam)
    return -(f1 + f2 + f3) * corner_weight[0] + f1 * corner_weight[1] + f2 * corner_weight[2] + f3 * corner_weight[3]


@wp.struct
class PeakInputs:
    """What the per-world peaks read (one struct, so that the fused step's kernels take it as one parameter):
    the measuring model's tets, rest shape and material, the monitored tets, the (gripper, tet) pairs and their
    corner weights (``grasp_pairs``), each gripper's carried weight, and the outputs. ``on`` 0: nothing is
    computed (the fused step without peaks)."""

    on: int
    screen: int  # 1: the float64 strain only where the float32 estimate comes near the block's largest
    tets: wp.array2d(dtype=int)
    rest_inv: wp.array(dtype=wp.mat33)
    volume: wp.array(dtype=float)
    stiffness_scale: wp.array(dtype=float)
    youngs: wp.array(dtype=float)
    poisson: wp.array(dtype=float)
    monitored_tets: wp.array(dtype=int)
    num_monitored: int
    strain_floor: float
    pair_tet: wp.array(dtype=int)
    pair_corner_weight: wp.array(dtype=wp.vec4)
    gripper_pair_offsets: wp.array(dtype=int)
    gripper_weight: wp.array(dtype=wp.vec3)
    num_grippers: int
    peak_strain: wp.array(dtype=float)
    peak_force: wp.array(dtype=float)


@wp.func
def lane_stretch_estimate(w: int, lane: int, nb: int, p: PeakInputs, x: wp.array2d(dtype=wp.vec3)) -> wp.float32:
    """The largest float32 estimate of sigma_max^2 over this lane's share of the monitored tets (0 if none)."""
    est = wp.float32(0.0)  # sigma^2 >= 0
    for j in range(lane, p.num_monitored, nb):
        est = wp.max(est, tet_stretch_squared_estimate(w, p.monitored_tets[j], p.tets, p.rest_inv, x))
    return est


@wp.func
def lane_strain(w: int, lane: int, nb: int, p: PeakInputs, x: wp.array2d(dtype=wp.vec3), near: wp.float32) -> float:
    """The largest ln(sigma_max) over this lane's share of the monitored tets (``p.strain_floor`` if none); screened
    (``p.screen``): only tets whose estimate is not below ``near``."""
    s = p.strain_floor
    for j in range(lane, p.num_monitored, nb):
        tet = p.monitored_tets[j]
        exact = True
        if p.screen != 0:
            if tet_stretch_squared_estimate(w, tet, p.tets, p.rest_inv, x) < near:  # (NaN: the exact path)
                exact = False
        if exact:
            s = wp.max(s, tet_log_strain(w, tet, p.tets, p.rest_inv, x))
    return s


@wp.func
def lane_gripper_force(w: int, lane: int, nb: int, g: int, p: PeakInputs, x: wp.array2d(dtype=wp.vec3)) -> wp.vec3:
    """This lane's share of gripper ``g``'s elastic reaction (N, without the carried weight)."""
    f = wp.vec3()
    for e in range(p.gripper_pair_offsets[g] + lane, p.gripper_pair_offsets[g + 1], nb):
        f += weighted_corner_force(w, p.pair_tet[e], p.pair_corner_weight[e], p.tets, p.rest_inv, p.volume,
                                   p.stiffness_scale, p.youngs, p.poisson, x)  # fmt: skip
    return f


@wp.func
def screen_threshold(largest_estimate: wp.float32) -> wp.float32:
    """Estimates below this get no float64 strain (``SCREEN_MARGIN``)."""
    return largest_estimate * (1.0 - SCREEN_MARGIN) - SCREEN_MARGIN


@wp.func
def block_peaks(w: int, lane: int, nb: int, p: PeakInputs, x: wp.array2d(dtype=wp.vec3)):
    """Write peak_strain[w] and peak_force[w] (N) of positions ``x`` (see the module docstring), computed by the
    ``nb`` lanes of world ``w``'s block. All lanes must call it (it holds block reductions), with ``p.on`` != 0."""
    near = wp.float32(0.0)
    if p.screen != 0:
        near = screen_threshold(wp.tile_max(wp.tile(lane_stretch_estimate(w, lane, nb, p, x)))[0])
    s_max = wp.tile_max(wp.tile(lane_strain(w, lane, nb, p, x, near)))[0]
    f_max = wp.float32(0.0)  # world_peaks starts from 0 N too
    for g in range(p.num_grippers):
        total = wp.tile_sum(wp.tile(lane_gripper_force(w, lane, nb, g, p, x), preserve_type=True))[0]
        f_max = wp.max(f_max, wp.length(total + p.gripper_weight[g]))
    if lane == 0:
        p.peak_strain[w] = s_max
        p.peak_force[w] = f_max


@wp.kernel
def world_peaks_serial(p: PeakInputs, x: wp.array2d(dtype=wp.vec3)):
    """Thread ``w``: peak_strain[w] and peak_force[w], one thread per world and no tile storage (the CPU's launch:
    Warp's CPU tile storage is one static buffer per module, so tiled launches cannot run from several threads)."""
    w = wp.tid()
    near = wp.float32(0.0)
    if p.screen != 0:
        near = screen_threshold(lane_stretch_estimate(w, 0, 1, p, x))
    s = lane_strain(w, 0, 1, p, x, near)
    f_max = wp.float32(0.0)
    for g in range(p.num_grippers):
        f_max = wp.max(f_max, wp.length(lane_gripper_force(w, 0, 1, g, p, x) + p.gripper_weight[g]))
    p.peak_strain[w] = s
    p.peak_force[w] = f_max


@wp.kernel
def world_peaks_tiled(p: PeakInputs, x: wp.array2d(dtype=wp.vec3)):
    """Block ``w``: peak_strain[w] and peak_force[w] (see the module docstring). Every lane reaches every
    tile reduction (the gripper loop bound is uniform over the block)."""
    w, lane = wp.tid()
    block_peaks(w, lane, wp.block_dim(), p, x)


def grasp_pairs(model) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The (gripper, tet) pairs whose tet has a corner grasped by that gripper, sorted by gripper.

    Returns ``pair_tet`` (E,) int, ``corner_weight`` (E, 4) float (how many grasps of the gripper hold
    each corner: the multiplicity ``gripper_reaction`` sums with) and ``offsets`` (G + 1,) int: gripper
    g's pairs are ``offsets[g]:offsets[g + 1]``.
    """
    tets = np.asarray(model.tets_np)
    G = int(model.num_grippers)
    weights: dict[tuple[int, int], np.ndarray] = {}
    for node, g in zip(model.grasp_node_np, model.grasp_gripper_np, strict=True):
        if not 0 <= g < G:
            raise ValueError(f"grasp of node {node} names gripper {g}; the model has {G}")
        for t, c in zip(*np.nonzero(tets == node), strict=True):
            weights.setdefault((int(g), int(t)), np.zeros(4, np.float32))[c] += 1.0
    keys = sorted(weights)
    pair_tet = np.array([t for _, t in keys], np.int32)
    corner_weight = np.array([weights[k] for k in keys], np.float32).reshape(-1, 4)
    offsets = np.searchsorted([g for g, _ in keys], np.arange(G + 1)).astype(np.int32)
    return pair_tet, corner_weight, offsets


def default_block_dim(device) -> int:
    """Lanes per world: DEFAULT_CUDA_BLOCK_DIM on CUDA; on CPU 1, or 8 with ``wp.config.enable_cpu_blocks``."""
    if wp.get_device(device).is_cpu:
        return 8 if wp.config.enable_cpu_blocks else 1
    return DEFAULT_CUDA_BLOCK_DIM


class WorldPeaks:
    """Device-side lists for one model, built once; ``launch`` writes the per-world peaks in one launch.

    Args:
        model: the scene (its ``tets_np``, grasps, node masses, gravity and monitored tets are read here).
        block_dim: lanes per world (default ``default_block_dim``).
        screen: the float64 strain only for the tets whose float32 estimate comes near the world's largest (the
            same peak, fewer float64 evaluations; module docstring); None: ``WorldPeaks.SCREEN`` (None: on CUDA).
    """

    # the default of ``screen``; None: on CUDA only. Off: on the 2-core x86 CPU float64 is as cheap as float32 (the
    # second pass made the liver's peaks 17-35 % slower), and on an H200 (a5269c5,
    # bench/results/gpu_suite/h200-a5269c5.md) the screened MPPI iteration at M = 300 took 4.36-4.43 ms on liver-fine
    # against 3.89-3.94 unscreened, 1.63-1.68 on the coarse liver against 1.59-1.64. A benchmark's switch:
    # bench_mppi --peaks-screened
    SCREEN: bool | None = False

    def __init__(self, model, block_dim: int | None = None, screen: bool | None = None) -> None:
        self.model = model
        default = wp.get_device(model.device).is_cuda if self.SCREEN is None else self.SCREEN
        self.screen = default if screen is None else bool(screen)
        dev = model.device
        self.block_dim = int(block_dim) if block_dim else default_block_dim(dev)
        monitored = np.flatnonzero(np.asarray(model.tet_strain_monitored_np) > 0).astype(np.int32)
        self.num_monitored = len(monitored)
        # max of safety_strain: an unmonitored tet contributes -1, an empty mesh leaves -1e30
        self.strain_floor = -1.0 if self.num_monitored < model.num_tets else -1.0e30
        pair_tet, corner_weight, offsets = grasp_pairs(model)
        self.num_pairs = len(pair_tet)
        G = int(model.num_grippers)
        # sum_k m_k g per gripper (float64 on the host): the grasped nodes' weight the gripper also carries
        grip = np.asarray(model.grasp_gripper_np, int)
        mass = np.bincount(grip, weights=np.asarray(model.node_mass_np)[model.grasp_node_np], minlength=G)[:G]
        weight = mass[:, None] * np.asarray(model.gravity, float)[None, :]
        # Warp arrays of length >= 1 (the kernel reads none of the padding)
        self._monitored = wp.array(np.append(monitored, 0)[: max(len(monitored), 1)], dtype=int, device=dev)
        self._pair_tet = wp.array(np.append(pair_tet, 0)[: max(len(pair_tet), 1)], dtype=int, device=dev)
        cw = corner_weight if len(pair_tet) else np.zeros((1, 4), np.float32)
        self._corner_weight = wp.array(cw, dtype=wp.vec4, device=dev)
        self._offsets = wp.array(offsets, dtype=int, device=dev)
        self._weight = wp.array(weight.astype(np.float32).reshape(-1, 3) if G else np.zeros((1, 3), np.float32),
                                dtype=wp.vec3, device=dev)  # fmt: skip
        self._inputs: dict[tuple[int, int, int, int], PeakInputs] = {}

    def inputs(
        self,
        peak_strain: wp.array,
        peak_force: wp.array,
        youngs: wp.array | None = None,
        poisson: wp.array | None = None,
    ) -> PeakInputs:
        """The kernels' ``PeakInputs`` writing into ``peak_strain`` (W,) and ``peak_force`` (W,) N, with the model's
        material unless ``youngs`` / ``poisson`` are given (kept per set of arrays: a launch or a graph capture then
        reuses one struct)."""
        m = self.model
        youngs = m.youngs_modulus if youngs is None else youngs
        poisson = m.poisson_ratio if poisson is None else poisson
        key = (peak_strain.ptr, peak_force.ptr, youngs.ptr, poisson.ptr)
        if key not in self._inputs:
            p = PeakInputs()
            p.on = 1
            p.screen = int(self.screen)
            p.tets, p.rest_inv, p.volume = m.tets, m.tet_rest_inv, m.tet_volume
            p.stiffness_scale, p.youngs, p.poisson = m.tet_stiffness_scale, youngs, poisson
            p.monitored_tets, p.num_monitored, p.strain_floor = self._monitored, self.num_monitored, self.strain_floor
            p.pair_tet, p.pair_corner_weight = self._pair_tet, self._corner_weight
            p.gripper_pair_offsets, p.gripper_weight = self._offsets, self._weight
            p.num_grippers = int(m.num_grippers)
            p.peak_strain, p.peak_force = peak_strain, peak_force
            self._inputs[key] = p
        return self._inputs[key]

    def launch(self, x: wp.array, peak_strain: wp.array, peak_force: wp.array, block_dim: int | None = None) -> None:
        """peak_strain (W,) and peak_force (W,) N for positions ``x`` (W, N) vec3, m, with ``block_dim`` lanes per world
        (default the lists' own). No host sync."""
        W = x.shape[0]
        lanes = int(block_dim) if block_dim else self.block_dim
        if peak_strain.shape[0] != W or peak_force.shape[0] != W:
            raise ValueError(f"peak arrays must have {W} entries, got {peak_strain.shape} and {peak_force.shape}")
        dev = wp.get_device(self.model.device)
        if dev.is_cpu and lanes == 1:  # one thread per world, the worlds split among the cores
            material = (self.model.youngs_modulus, self.model.poisson_ratio)
            cut = cut_with_worlds([a.shape[0] for a in material], W)  # a material per world is cut with the worlds

            def launch(w0: int, w1: int) -> None:
                part = [a[w0:w1] if c else a for a, c in zip(material, cut or (False, False), strict=True)]
                wp.launch(world_peaks_serial, dim=w1 - w0, device=dev,
                          inputs=[self.inputs(peak_strain[w0:w1], peak_force[w0:w1], *part), x[w0:w1]])  # fmt: skip

            if cut is not None:  # (over_worlds launches a single world in one piece)
                over_worlds(W, launch, ("world_peaks_serial", str(dev)))
            else:
                launch(0, W)
            return
        wp.launch_tiled(world_peaks_tiled, dim=[W], block_dim=lanes, device=dev,
                        inputs=[self.inputs(peak_strain, peak_force), x])  # fmt: skip


def no_peaks(device) -> PeakInputs:
    """``PeakInputs`` of a fused step without peaks (``on`` 0; one-element placeholder arrays)."""
    key = str(wp.get_device(device))
    if key not in _NO_PEAKS:
        p = PeakInputs()
        p.on = 0
        p.screen = 0
        z = lambda dtype, shape=1: wp.zeros(shape, dtype=dtype, device=device)
        p.tets, p.rest_inv, p.volume = z(int, (1, 4)), z(wp.mat33), z(float)
        p.stiffness_scale, p.youngs, p.poisson = z(float), z(float), z(float)
        p.monitored_tets, p.num_monitored, p.strain_floor = z(int), 0, 0.0
        p.pair_tet, p.pair_corner_weight, p.gripper_pair_offsets = z(int), z(wp.vec4), z(int, 2)
        p.gripper_weight, p.num_grippers = z(wp.vec3), 0
        p.peak_strain, p.peak_force = z(float), z(float)
        _NO_PEAKS[key] = p
    return _NO_PEAKS[key]


_NO_PEAKS: dict[str, PeakInputs] = {}
