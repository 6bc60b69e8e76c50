"""Model / State / Control: the data the simulator works on.

Conventions (SI units throughout):
  * ``N`` nodes, ``T`` tetrahedra, ``G`` grippers, ``K`` grasped nodes, ``A`` soft-soft attachments,
    ``W`` worlds (independent copies simulated in one launch), ``P`` material sets.
  * Per-world material parameters have shape ``(P,)`` and world ``w`` reads entry ``w % P``, so one
    value serves every world and ``P == W`` gives each world its own (e.g. randomised rollouts).
  * Warp arrays live on ``Model.device``; ``State`` and ``Control`` arrays on the same device.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import warp as wp


@dataclass
class Model:
    """Static description of the tissue: mesh, masses, constraints, material.

    Everything here is shared by all worlds, except the material arrays, which are indexed by
    ``world % P``.
    """

    device: str
    num_nodes: int
    num_tets: int
    num_grippers: int

    rest_positions: wp.array  # (N,) vec3, m: undeformed node positions
    tets: wp.array  # (T, 4) int32: node indices, tets sorted by colour
    tet_rest_inv: wp.array  # (T,) mat33, 1/m: inverse rest edge matrix Dm^-1
    tet_volume: wp.array  # (T,) float, m^3: rest volume
    tet_stiffness_scale: wp.array  # (T,) float: multiplies E per tet (e.g. a softer fascia layer)
    tet_strain_monitored: wp.array  # (T,) float 1/0: tets the strain safety limit applies to
    node_mass: wp.array  # (N,) float, kg: lumped mass (density * volume / 4 per tet)
    node_inv_mass: wp.array  # (N,) float, 1/kg: 0 for fixed and grasped (kinematic) nodes

    grasp_node: wp.array  # (K,) int32: grasped node indices
    grasp_gripper: wp.array  # (K,) int32: gripper that holds each grasped node
    grasp_offset: wp.array  # (K,) vec3, m: node position minus gripper position at grasp time (eq. 7)

    attach_nodes_a: wp.array  # (A, 4) int32: body-A tet nodes of each soft-soft attachment (eq. 6)
    attach_weights_a: wp.array  # (A,) vec4: barycentric weights alpha
    attach_nodes_b: wp.array  # (A, 4) int32: body-B tet nodes
    attach_weights_b: wp.array  # (A,) vec4: barycentric weights beta

    youngs_modulus: wp.array  # (P,) float, Pa
    poisson_ratio: wp.array  # (P,) float
    damping: wp.array  # (P,) float, 1/s: velocity damping rate

    gravity: tuple[float, float, float]  # m/s^2
    support_height: float  # m: z of the support plane; -inf disables contact
    support_friction: float  # Coulomb coefficient of the support contact

    # host-side bookkeeping (numpy), used to launch colour by colour and to build views
    # colour c: tets[tet_colour_offsets[c]:tet_colour_offsets[c+1]] and the attachments
    # attach_colour_offsets[c]:attach_colour_offsets[c+1] share no node (one parallel phase of a sweep)
    tet_colour_offsets: np.ndarray  # (C + 1,) int
    attach_colour_offsets: np.ndarray  # (C + 1,) int
    rest_positions_np: np.ndarray  # (N, 3) m
    tets_np: np.ndarray  # (T, 4) int
    tet_strain_monitored_np: np.ndarray  # (T,) bool
    fixed_np: np.ndarray  # (F,) int: fixed (clamped) node indices
    grasp_node_np: np.ndarray  # (K,) int
    grasp_gripper_np: np.ndarray  # (K,) int
    grasp_offset_np: np.ndarray  # (K, 3) m
    node_mass_np: np.ndarray  # (N,) kg
    density: float  # kg/m^3
    # (T,) int: the gripper whose hold region (the grasped tissue: its jaw strain) holds each tet, -1 for none
    tet_jaw_np: np.ndarray | None = None

    @property
    def num_materials(self) -> int:
        return self.youngs_modulus.shape[0]

    def with_material(
        self,
        youngs_modulus: float | np.ndarray | None = None,
        poisson_ratio: float | np.ndarray | None = None,
        damping: float | np.ndarray | None = None,
    ) -> Model:
        """A copy sharing the mesh and constraints but with other material arrays.

        Each argument is a scalar (one value for all worlds) or an array of shape ``(P,)``; ``None``
        keeps the current value. Used to give the MPPI predictor its own (mismatched) stiffness.
        """

        def arr(value, current):
            if value is None:
                return current
            a = np.atleast_1d(np.asarray(value, dtype=np.float32))
            return wp.array(a, dtype=float, device=self.device)

        return dataclasses.replace(
            self,
            youngs_modulus=arr(youngs_modulus, self.youngs_modulus),
            poisson_ratio=arr(poisson_ratio, self.poisson_ratio),
            damping=arr(damping, self.damping),
        )

    def material_np(self) -> dict[str, np.ndarray]:
        """Material arrays as numpy, shape (P,) each."""
        return {
            "youngs_modulus": self.youngs_modulus.numpy(),
            "poisson_ratio": self.poisson_ratio.numpy(),
            "damping": self.damping.numpy(),
        }


@dataclass
class State:
    """Dynamic state of ``W`` worlds."""

    positions: wp.array  # (W, N) vec3, m
    velocities: wp.array  # (W, N) vec3, m/s
    gripper_positions: wp.array  # (W, G) vec3, m: where each gripper is

    @property
    def num_worlds(self) -> int:
        return self.positions.shape[0]

    def assign(self, other: State) -> None:
        """Copy ``other`` into this state (same shapes), on the device."""
        wp.copy(self.positions, other.positions)
        wp.copy(self.velocities, other.velocities)
        wp.copy(self.gripper_positions, other.gripper_positions)

    def positions_np(self, world: int = 0) -> np.ndarray:
        """(N, 3) m: positions of one world, copied to the host (a copy, not a view)."""
        return self.positions.numpy()[world].copy()


@dataclass
class Control:
    """Commands for ``W`` worlds over one control step."""

    gripper_targets: wp.array  # (W, G) vec3, m: gripper positions to reach at the end of the step


def make_state(model: Model, num_worlds: int = 1) -> State:
    """A state of ``num_worlds`` worlds at rest, grippers at their grasp positions."""
    rest = np.broadcast_to(model.rest_positions_np, (num_worlds, model.num_nodes, 3))
    grip = np.broadcast_to(rest_gripper_positions(model), (num_worlds, model.num_grippers, 3))
    return State(
        positions=wp.array(np.ascontiguousarray(rest), dtype=wp.vec3, device=model.device),
        velocities=wp.zeros((num_worlds, model.num_nodes), dtype=wp.vec3, device=model.device),
        gripper_positions=wp.array(np.ascontiguousarray(grip), dtype=wp.vec3, device=model.device),
    )


def make_control(model: Model, num_worlds: int = 1) -> Control:
    """A control holding every gripper at its grasp position."""
    grip = np.broadcast_to(rest_gripper_positions(model), (num_worlds, model.num_grippers, 3))
    return Control(wp.array(np.ascontiguousarray(grip), dtype=wp.vec3, device=model.device))


def rest_gripper_positions(model: Model) -> np.ndarray:
    """(G, 3) m: gripper positions that hold their grasped nodes exactly at rest (eq. 7 with a = offset)."""
    out = np.zeros((model.num_grippers, 3))
    for g in range(model.num_grippers):
        sel = model.grasp_gripper_np == g
        if np.any(sel):
            nodes = model.grasp_node_np[sel]
            out[g] = (model.rest_positions_np[nodes] - model.grasp_offset_np[sel]).mean(axis=0)
    return out
