"""Replicas: R disjoint copies of one tissue model in every world, each with its own grasp and stiffness field.

The simulator shares a model's grasps and per-tet stiffness scale between its worlds (only the material
arrays are per world, ``world % P``). Identification needs hypotheses that differ in the stiffness of a
region (an inclusion, the ligaments), and grasp selection needs candidates that hold the tissue at different
places, so neither fits into worlds of one model. A replica model holds R copies of the mesh side by side
(copies overlap in space but share no node, so they never interact): copy r has its own grasped nodes and
grippers and its own slice of ``tet_stiffness_scale``, and one ``XPBDSolver.step`` advances all R copies of
all W worlds. Copies of a colour are concatenated inside that colour, so each copy is projected in exactly
the base model's Gauss-Seidel order (a copy with the base's grasp and scale computes what the base model
computes).

Index maps (all in the replica model's order): node ``i`` of copy ``r`` is ``r * N + i``; gripper ``g`` of
copy ``r`` is ``r * G + g``; base tet ``t`` (colour ``c``, base colour offsets ``o``) of copy ``r`` is
``R * o[c] + r * (o[c+1] - o[c]) + (t - o[c])`` (``Replicas.tet_index``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import warp as wp

from sim.cpu_threads import cpu_threads, world_chunks
from sim.types import Model, State, rest_gripper_positions

wp.set_module_options({"enable_backward": False})


def copy_world(src: State, dst: State, world: int = 0) -> None:
    """World ``world`` of ``src`` into the one-world state ``dst`` of the same model (positions, velocities, grippers),
    on the device."""
    for a, b in ((src.positions, dst.positions), (src.velocities, dst.velocities),
                 (src.gripper_positions, dst.gripper_positions)):  # fmt: skip
        n = a.shape[1]
        wp.copy(b, a, dest_offset=0, src_offset=world * n, count=n)


def copy_chunks(copies: int, device: str) -> list[tuple[int, int]]:
    """Contiguous copy ranges ``[c0, c1)`` of a batch of copies: one on CUDA (one launch per colour over every
    copy), one per CPU thread (``sim.cpu_threads``) on the CPU, where a world's copies step on one core."""
    return world_chunks(copies, 1 if wp.get_device(device).is_cuda else cpu_threads())


def model_tet_order(model: Model, mesh_tets: np.ndarray) -> np.ndarray:
    """(T,) int: ``idx`` with ``model.tets_np[i] == mesh_tets[idx[i]]`` (the build keeps each tet's node tuple
    and only moves rows into colour order), to carry per-tet values from mesh order to a model's order."""
    mesh_tets = np.asarray(mesh_tets, int)
    if np.array_equal(model.tets_np, mesh_tets):
        return np.arange(len(mesh_tets))
    row = {tuple(t): i for i, t in enumerate(mesh_tets.tolist())}
    try:
        return np.array([row[tuple(t)] for t in np.asarray(model.tets_np).tolist()], int)
    except KeyError:
        raise ValueError("the model's tets are not a permutation of the mesh's tets") from None


@dataclass
class CopyGrasp:
    """The grasp of one copy: ``nodes[g]`` (k_g,) base node indices held by gripper g at ``positions[g]`` (3,) m."""

    nodes: list[np.ndarray]
    positions: np.ndarray  # (G, 3) m

    @classmethod
    def of_model(cls, model: Model) -> CopyGrasp:
        """The base model's own grasp."""
        G = model.num_grippers
        nodes = [model.grasp_node_np[model.grasp_gripper_np == g] for g in range(G)]
        return cls(nodes=nodes, positions=rest_gripper_positions(model))


def _tile_by_colour(a: np.ndarray, offs: np.ndarray, R: int) -> np.ndarray:
    """(R x len(a), ...): ``a``'s rows in replica order, colour by colour (``offs`` (C + 1,)), each colour's block
    repeated R times: ``a[tet_src]`` without the gather (broadcast into one preallocated array: concatenating
    broadcast copies took 4-5x longer, 0.5 s for 320 copies of liver-fine's tets on the 2-core CPU)."""
    out = np.empty((R * len(a), *a.shape[1:]), a.dtype)
    for c in range(len(offs) - 1):
        n = offs[c + 1] - offs[c]
        out[R * offs[c] : R * offs[c + 1]].reshape(R, n, *a.shape[1:])[...] = a[offs[c] : offs[c + 1]]
    return out


def _per_copy_by_colour(a: np.ndarray, offs: np.ndarray) -> np.ndarray:
    """(R x T,): per-copy values ``a`` (R, T) (base tet order) in replica order: ``a[tet_copy, tet_src]`` as one
    slice per colour."""
    return np.concatenate([a[:, offs[c] : offs[c + 1]].ravel() for c in range(len(offs) - 1)])


class Replicas:
    """A replica model of ``base`` with ``copies`` copies (see the module docstring).

    Args:
        base: the model to copy (its mesh, colours, attachments, material, gravity and support).
        copies: R >= 1.
        grasps: one ``CopyGrasp`` per copy (all with the same number of grippers G), or None: the base's
            grasp in every copy.
        tet_scale: (R, T) per-tet factor on E in the base model's tet order, or None: the base's scale.
        strain_monitored: (R, T) bool in base order (the tets the strain limit applies to), or None: the base's.

    Attributes: ``model`` (the replica ``Model``), ``R``, ``N`` (base nodes), ``T`` (base tets), ``G``
    (grippers per copy).
    """

    def __init__(
        self,
        base: Model,
        copies: int,
        *,
        grasps: Sequence[CopyGrasp] | None = None,
        tet_scale: np.ndarray | None = None,
        strain_monitored: np.ndarray | None = None,
    ) -> None:
        R = int(copies)
        if R < 1:
            raise ValueError(f"copies must be >= 1, got {copies}")
        grasps = list(grasps) if grasps is not None else [CopyGrasp.of_model(base)] * R
        if len(grasps) != R:
            raise ValueError(f"{len(grasps)} grasps given for {R} copies")
        G = len(grasps[0].nodes)
        if any(len(g.nodes) != G for g in grasps):
            raise ValueError("every copy needs the same number of grippers")
        self.base, self.R, self.N, self.T, self.G = base, R, base.num_nodes, base.num_tets, G
        N, T = self.N, self.T
        offs = np.asarray(base.tet_colour_offsets, int)
        a_offs = np.asarray(base.attach_colour_offsets, int)
        # replica tet order: colour by colour, the colour's block for copy 0, 1, ..., R-1
        tet_copy = np.concatenate([np.repeat(np.arange(R), offs[c + 1] - offs[c]) for c in range(len(offs) - 1)])
        att_copy = np.concatenate([np.repeat(np.arange(R), a_offs[c + 1] - a_offs[c]) for c in range(len(a_offs) - 1)])
        self._offs = offs

        # per-tet arrays in replica order by tiling each colour's block (a gather of R x T rows took 10x longer)
        tets = _tile_by_colour(base.tets_np, offs, R) + (tet_copy * N)[:, None]
        scale0 = base.tet_stiffness_scale.numpy().astype(np.float64)
        scale = np.tile(scale0, (R, 1)) if tet_scale is None else np.asarray(tet_scale, float).reshape(R, T)
        mon0 = base.tet_strain_monitored_np.astype(bool)
        mon = np.tile(mon0, (R, 1)) if strain_monitored is None else np.asarray(strain_monitored, bool).reshape(R, T)
        self._tet_scale = scale.copy()
        mon_rep = _per_copy_by_colour(mon, offs)

        mass = np.tile(base.node_mass_np, R)
        inv_mass = np.where(mass > 0, 1.0 / np.maximum(mass, 1e-30), 0.0)
        fixed = (base.fixed_np[None, :] + N * np.arange(R)[:, None]).ravel()
        inv_mass[fixed] = 0.0
        g_node, g_grip, g_off = [], [], []
        rest = base.rest_positions_np
        for r, cg in enumerate(grasps):
            pos = np.asarray(cg.positions, float).reshape(G, 3)
            for g, nodes in enumerate(cg.nodes):
                nodes = np.asarray(nodes, int)
                if len(np.intersect1d(nodes, base.fixed_np)):
                    raise ValueError(f"copy {r}: gripper {g} grasps a fixed node")
                g_node.append(nodes + r * N)
                g_grip.append(np.full(len(nodes), r * G + g))
                g_off.append(rest[nodes] - pos[g])
        grasp_node = np.concatenate(g_node) if g_node else np.zeros(0, int)
        grasp_gripper = np.concatenate(g_grip) if g_grip else np.zeros(0, int)
        grasp_offset = np.concatenate(g_off) if g_off else np.zeros((0, 3))
        if len(np.unique(grasp_node)) != len(grasp_node):
            raise ValueError("a node is grasped by two grippers of one copy")
        inv_mass[grasp_node] = 0.0
        self.gripper_positions0 = np.concatenate([np.asarray(g.positions, float).reshape(G, 3) for g in grasps])

        d = base.device

        def f32(a, dtype=float):
            return wp.array(np.ascontiguousarray(a, dtype=np.float32), dtype=dtype, device=d)

        def i32(a, dtype=int):
            return wp.array(np.ascontiguousarray(a, dtype=np.int32), dtype=dtype, device=d)

        att = lambda a: _tile_by_colour(np.asarray(a), a_offs, R)
        self.model = dataclasses.replace(
            base,
            num_nodes=R * N, num_tets=R * T, num_grippers=R * G,
            rest_positions=f32(np.tile(rest, (R, 1)), wp.vec3),
            tets=i32(tets),
            tet_rest_inv=wp.array(_tile_by_colour(base.tet_rest_inv.numpy(), offs, R), dtype=wp.mat33, device=d),
            tet_volume=f32(_tile_by_colour(base.tet_volume.numpy(), offs, R)),
            tet_stiffness_scale=f32(_per_copy_by_colour(scale, offs)),
            tet_strain_monitored=f32(mon_rep),
            node_mass=f32(mass), node_inv_mass=f32(inv_mass),
            grasp_node=i32(grasp_node), grasp_gripper=i32(grasp_gripper),
            grasp_offset=f32(grasp_offset.reshape(-1, 3), wp.vec3),
            attach_nodes_a=i32(att(base.attach_nodes_a.numpy()) + (att_copy * N)[:, None]),
            attach_weights_a=f32(att(base.attach_weights_a.numpy()), wp.vec4),
            attach_nodes_b=i32(att(base.attach_nodes_b.numpy()) + (att_copy * N)[:, None]),
            attach_weights_b=f32(att(base.attach_weights_b.numpy()), wp.vec4),
            tet_colour_offsets=offs * R, attach_colour_offsets=a_offs * R,
            rest_positions_np=np.tile(rest, (R, 1)), tets_np=tets,
            tet_strain_monitored_np=mon_rep, fixed_np=fixed,
            grasp_node_np=grasp_node, grasp_gripper_np=grasp_gripper, grasp_offset_np=grasp_offset.reshape(-1, 3),
            node_mass_np=mass,
        )  # fmt: skip
        self._tet_copy_wp = i32(tet_copy)

    # ------------------------------------------------------------------ index maps
    def tet_index(self, tet: np.ndarray, copy: int | np.ndarray) -> np.ndarray:
        """Replica tet index of base tet(s) ``tet`` (base model order) in copy/copies ``copy`` (broadcast)."""
        tet = np.asarray(tet, int)
        c = np.searchsorted(self._offs, tet, side="right") - 1
        size = self._offs[c + 1] - self._offs[c]
        return self.R * self._offs[c] + np.asarray(copy, int) * size + (tet - self._offs[c])

    def set_tet_scale(self, scale: np.ndarray) -> None:
        """New per-copy stiffness fields (R, T) in base tet order, in place (no rebuild; graph-safe)."""
        scale = np.asarray(scale, float).reshape(self.R, self.T)
        self._tet_scale = scale.copy()
        self.model.tet_stiffness_scale.assign(_per_copy_by_colour(scale, self._offs).astype(np.float32))

    @property
    def tet_scale(self) -> np.ndarray:
        """(R, T) the per-copy stiffness fields in base tet order."""
        return self._tet_scale.copy()

    # ------------------------------------------------------------------ state
    def tile(self, src: State, dst: State, src_world: int = 0) -> None:
        """Every copy of every world of ``dst`` := world ``src_world`` of the base-model state ``src`` (positions,
        velocities and, where the copies' grippers match the base's, gripper positions), on the device."""
        W = dst.num_worlds
        wp.launch(_tile_vec3, dim=(W, self.R, self.N), inputs=[src.positions, src_world], outputs=[dst.positions],
                  device=self.model.device)  # fmt: skip
        wp.launch(_tile_vec3, dim=(W, self.R, self.N), inputs=[src.velocities, src_world], outputs=[dst.velocities],
                  device=self.model.device)  # fmt: skip
        if self.G and src.gripper_positions.shape[1] == self.G:
            wp.launch(_tile_vec3, dim=(W, self.R, self.G), inputs=[src.gripper_positions, src_world],
                      outputs=[dst.gripper_positions], device=self.model.device)  # fmt: skip

    def copy_peak_strain(self, safety_strain: wp.array, out: wp.array) -> None:
        """``out`` (W, R): max over each copy's tets of ``safety_strain`` (W, R*T) (the monitored strain of
        ``compute_diagnostics``; -1 on unmonitored tets)."""
        out.fill_(-1.0e30)
        W = safety_strain.shape[0]
        wp.launch(_copy_max, dim=(W, self.R * self.T), inputs=[self._tet_copy_wp, safety_strain], outputs=[out],
                  device=self.model.device)  # fmt: skip

    def points(self, x: np.ndarray, tet: np.ndarray, weights: np.ndarray) -> np.ndarray:
        """(W, R, P, 3) m: material points embedded in base tets ``tet`` (P,) with weights (P, 4), in every copy
        of positions ``x`` (W, R*N, 3) (host arrays)."""
        x = np.asarray(x).reshape(x.shape[0], self.R, self.N, 3)
        nodes = self.base.tets_np[np.asarray(tet, int)]  # (P, 4) base node indices
        return np.einsum("pk,wrpkj->wrpj", np.asarray(weights, float), x[:, :, nodes])


@wp.kernel
def _tile_vec3(
    # Data in:
    src: wp.array2d(dtype=wp.vec3),
    src_world: int,
    # Data out:
    dst: wp.array2d(dtype=wp.vec3),
):
    """dst[w, r * n + i] = src[src_world, i]: item i of one base world into copy r of world w."""
    w, r, i = wp.tid()
    n = src.shape[1]
    dst[w, r * n + i] = src[src_world, i]


@wp.kernel
def _copy_max(
    # Model:
    tet_copy: wp.array(dtype=int),
    # Data in:
    values: wp.array2d(dtype=float),
    # Data out:
    out: wp.array2d(dtype=float),
):
    """out[w, copy(t)] = max over the copy's tets t of values[w, t]."""
    w, t = wp.tid()
    wp.atomic_max(out, w, tet_copy[t], values[w, t])
