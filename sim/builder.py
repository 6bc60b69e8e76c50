"""Build a ``Model`` from numpy arrays: masses, rest matrices, colouring, grasps and attachments."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import warp as wp

from sim.mesh import colour_constraints, signed_volumes, validate_tet_mesh
from sim.types import Model

# the plant's colouring: first-fit tets (the order the experiments' goals were made with) with each attachment
# in the first colour free of its nodes (no phases of their own). The MPPI predictor uses DSATUR (fewest phases,
# MPPIConfig.colouring): the order changes a truncated solve's peak strain by up to ~17 % (patch, 10 x 10 iterations).
DEFAULT_COLOURING = "first_fit"


@dataclass
class Grasp:
    """One gripper holding a set of nodes rigidly (eq. 7)."""

    nodes: np.ndarray  # (k,) int: grasped node indices
    position: np.ndarray  # (3,) m: gripper position when it grasps


@dataclass
class Attachments:
    """Soft-soft attachments (eq. 6): point a_i in body A (tet nodes + barycentric weights) tied to b_i in B."""

    nodes_a: np.ndarray = field(default_factory=lambda: np.zeros((0, 4), int))  # (A, 4)
    weights_a: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))  # (A, 4)
    nodes_b: np.ndarray = field(default_factory=lambda: np.zeros((0, 4), int))  # (A, 4)
    weights_b: np.ndarray = field(default_factory=lambda: np.zeros((0, 4)))  # (A, 4)

    def __len__(self) -> int:
        return len(self.nodes_a)


def build_model(
    nodes: np.ndarray,
    tets: np.ndarray,
    *,
    youngs_modulus: float,
    poisson_ratio: float,
    density: float,
    damping: float = 10.0,
    fixed: np.ndarray | None = None,
    grasps: list[Grasp] | None = None,
    attachments: Attachments | None = None,
    tet_stiffness_scale: np.ndarray | None = None,
    strain_monitored: np.ndarray | None = None,
    tet_jaw: np.ndarray | None = None,
    gravity: tuple[float, float, float] = (0.0, 0.0, -9.81),
    support_height: float = -np.inf,
    support_friction: float = 0.0,
    colouring: str = DEFAULT_COLOURING,
    max_colour_size: int | None = None,
    device: str = "cpu",
) -> Model:
    """Assemble a simulation model.

    Args:
        nodes: (N, 3) m rest positions. tets: (T, 4) node indices, positive orientation.
        youngs_modulus: Pa. poisson_ratio: in (0, 0.5). density: kg/m^3. damping: 1/s.
        fixed: clamped node indices. grasps: one per gripper. attachments: soft-soft ties.
        tet_stiffness_scale: (T,) factor on E per tet (default 1).
        strain_monitored: (T,) bool, tets the strain safety limit applies to (default all).
        tet_jaw: (T,) int, the gripper whose hold region (its jaw strain) each tet belongs to, -1 none (default).
        gravity: m/s^2. support_height: z of the support plane (m); -inf for none.
        colouring: how tets and attachments are coloured for the Gauss-Seidel sweep (``sim.mesh.COLOURINGS``);
            it fixes the order of the projections, so models of different colourings differ in rounding-level
            detail of their trajectories, not in physics. max_colour_size: at most this many tets and attachments
            per colour (``sim.mesh.colour_constraints``; None: no cap).
    """
    nodes = np.asarray(nodes, np.float64)
    tets = np.asarray(tets, np.int64)
    validate_tet_mesh(nodes, tets)
    if not 0.0 < poisson_ratio < 0.5:
        raise ValueError(f"poisson_ratio must lie in (0, 0.5), got {poisson_ratio}")
    if youngs_modulus <= 0 or density <= 0:
        raise ValueError("youngs_modulus and density must be positive")
    grasps = grasps or []
    attachments = attachments or Attachments()
    fixed = np.unique(np.asarray(fixed if fixed is not None else [], int))
    scale = np.ones(len(tets)) if tet_stiffness_scale is None else np.asarray(tet_stiffness_scale, float)

    attach_nodes = np.concatenate([attachments.nodes_a, attachments.nodes_b], axis=1)
    order, tet_offsets, a_order, a_offsets = colour_constraints(tets, attach_nodes, colouring, max_colour_size)
    tets = tets[order]
    scale = scale[order]
    monitored = np.ones(len(tets), bool) if strain_monitored is None else np.asarray(strain_monitored, bool)[order]
    jaw = np.full(len(tets), -1, int) if tet_jaw is None else np.asarray(tet_jaw, int)[order]

    x = nodes[tets]
    dm = np.stack([x[:, 1] - x[:, 0], x[:, 2] - x[:, 0], x[:, 3] - x[:, 0]], axis=2)  # columns
    rest_inv = np.linalg.inv(dm)
    vol = signed_volumes(nodes, tets)

    mass = np.zeros(len(nodes))
    np.add.at(mass, tets.ravel(), np.repeat(density * vol / 4.0, 4))

    g_nodes = [np.asarray(g.nodes, int) for g in grasps]
    grasp_node = np.concatenate(g_nodes) if g_nodes else np.zeros(0, int)
    grasp_gripper = np.concatenate([np.full(len(n), i) for i, n in enumerate(g_nodes)]) if g_nodes else np.zeros(0, int)
    grasp_pos = np.array([g.position for g in grasps], float).reshape(-1, 3)
    grasp_offset = nodes[grasp_node] - grasp_pos[grasp_gripper] if len(grasp_node) else np.zeros((0, 3))
    if len(np.intersect1d(grasp_node, fixed)):
        raise ValueError("a grasped node is also fixed")
    if len(np.unique(grasp_node)) != len(grasp_node):
        raise ValueError("a node is grasped by two grippers")

    inv_mass = np.where(mass > 0, 1.0 / np.maximum(mass, 1e-30), 0.0)
    inv_mass[fixed] = 0.0
    inv_mass[grasp_node] = 0.0

    d = device

    def f32(a, dtype=float):
        return wp.array(np.ascontiguousarray(a, dtype=np.float32), dtype=dtype, device=d)

    def i32(a):
        return wp.array(np.ascontiguousarray(a, dtype=np.int32), dtype=int, device=d)

    return Model(
        device=d,
        num_nodes=len(nodes),
        num_tets=len(tets),
        num_grippers=len(grasps),
        rest_positions=f32(nodes, wp.vec3),
        tets=wp.array(np.ascontiguousarray(tets, np.int32), dtype=int, device=d),
        tet_rest_inv=f32(rest_inv, wp.mat33),
        tet_volume=f32(vol),
        tet_stiffness_scale=f32(scale),
        tet_strain_monitored=f32(monitored),
        node_mass=f32(mass),
        node_inv_mass=f32(inv_mass),
        grasp_node=i32(grasp_node),
        grasp_gripper=i32(grasp_gripper),
        grasp_offset=f32(grasp_offset.reshape(-1, 3), wp.vec3),
        attach_nodes_a=wp.array(
            np.ascontiguousarray(attachments.nodes_a[a_order], np.int32).reshape(-1, 4), dtype=int, device=d
        ),
        attach_weights_a=f32(np.asarray(attachments.weights_a)[a_order].reshape(-1, 4), wp.vec4),
        attach_nodes_b=wp.array(
            np.ascontiguousarray(attachments.nodes_b[a_order], np.int32).reshape(-1, 4), dtype=int, device=d
        ),
        attach_weights_b=f32(np.asarray(attachments.weights_b)[a_order].reshape(-1, 4), wp.vec4),
        youngs_modulus=f32([youngs_modulus]),
        poisson_ratio=f32([poisson_ratio]),
        damping=f32([damping]),
        gravity=tuple(float(g) for g in gravity),
        support_height=float(support_height),
        support_friction=float(support_friction),
        tet_colour_offsets=tet_offsets,
        attach_colour_offsets=a_offsets,
        rest_positions_np=nodes,
        tets_np=tets,
        tet_strain_monitored_np=monitored,
        tet_jaw_np=jaw,
        fixed_np=fixed,
        grasp_node_np=grasp_node,
        grasp_gripper_np=grasp_gripper,
        grasp_offset_np=grasp_offset.reshape(-1, 3),
        node_mass_np=mass,
        density=float(density),
    )
