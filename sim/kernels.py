"""Warp kernels of the batched XPBD tissue solver.

Every kernel is launched over ``(W, n)``: ``w, i = wp.tid()`` is (world, element). Material arrays
are indexed by ``w % P`` (one set for all worlds, or one per world). Arguments are grouped as
``# Model:`` (static), ``# In:`` (scalars of the launch), ``# Data in:`` (per-world state read) and
``# Data out:`` (per-world state written, and read too where the operation updates it), as in mujoco_warp.
The element math and the per-element operations they share are ``sim.elements``.
"""

from __future__ import annotations

import warp as wp

from sim.elements import (
    contact_node,
    corotated_tet_corrections,
    deformation_gradient,
    elastic_corner_forces,
    max_log_stretch,
    place_grasped_node,
    polar_rotation,
    predict_node,
    solve_attachment,
    solve_tet,
    tet_lame,
    world_lame,
)

# ---------------------------------------------------------------------------------------------------
# Parallel kernels: one thread per (world, element).
# ---------------------------------------------------------------------------------------------------


@wp.kernel
def integrate_nodes(
    # Model:
    inv_mass: wp.array(dtype=float),
    damping: wp.array(dtype=float),
    gravity: wp.vec3,
    # In:
    h: float,
    # Data out:
    x: wp.array2d(dtype=wp.vec3),
    v: wp.array2d(dtype=wp.vec3),
    # Data out:
    x_prev: wp.array2d(dtype=wp.vec3),
):
    w, i = wp.tid()
    predict_node(w, i, inv_mass, damping, gravity, h, x, v, x_prev)


@wp.kernel
def place_grasped_nodes(
    # Model:
    grasp_node: wp.array(dtype=int),
    grasp_gripper: wp.array(dtype=int),
    grasp_offset: wp.array(dtype=wp.vec3),
    # Data in:
    gripper_start: wp.array2d(dtype=wp.vec3),
    gripper_end: wp.array2d(dtype=wp.vec3),
    # In:
    blend: float,
    # Data out:
    x: wp.array2d(dtype=wp.vec3),
):
    w, k = wp.tid()
    place_grasped_node(w, k, grasp_node, grasp_gripper, grasp_offset, gripper_start, gripper_end, blend, x)


@wp.kernel
def solve_tetrahedra_gauss_seidel(
    # Model:
    tets: wp.array2d(dtype=int),
    rest_inv: wp.array(dtype=wp.mat33),
    volume: wp.array(dtype=float),
    stiffness_scale: wp.array(dtype=float),
    inv_mass: wp.array(dtype=float),
    youngs: wp.array(dtype=float),
    poisson: wp.array(dtype=float),
    # In:
    tet_offset: int,
    inv_h2: float,
    # Data out:
    x: wp.array2d(dtype=wp.vec3),
    lambdas: wp.array2d(dtype=wp.vec2),
):
    """One colour of a Gauss-Seidel sweep: tets of a colour share no node, so updates do not race."""
    w, j = wp.tid()
    mu_w, lam_w = world_lame(w, youngs, poisson)
    solve_tet(w, tet_offset + j, tets, rest_inv, volume, stiffness_scale, inv_mass, mu_w, lam_w, inv_h2, x, lambdas)


@wp.kernel
def solve_tetrahedra_jacobi(
    # Model:
    tets: wp.array2d(dtype=int),
    rest_inv: wp.array(dtype=wp.mat33),
    volume: wp.array(dtype=float),
    stiffness_scale: wp.array(dtype=float),
    inv_mass: wp.array(dtype=float),
    youngs: wp.array(dtype=float),
    poisson: wp.array(dtype=float),
    # In:
    inv_h2: float,
    # Data in:
    x: wp.array2d(dtype=wp.vec3),
    # Data out:
    lambdas: wp.array2d(dtype=wp.vec2),
    delta: wp.array2d(dtype=wp.vec3),
):
    """Jacobi sweep: every tet projects from the same positions; corrections are summed into ``delta``."""
    w, t = wp.tid()
    i0 = tets[t, 0]
    i1 = tets[t, 1]
    i2 = tets[t, 2]
    i3 = tets[t, 3]
    mu, lam = tet_lame(w, t, youngs, poisson, stiffness_scale)
    d0, d1, d2, d3, lnew = corotated_tet_corrections(
        x[w, i0], x[w, i1], x[w, i2], x[w, i3],
        inv_mass[i0], inv_mass[i1], inv_mass[i2], inv_mass[i3],
        rest_inv[t], volume[t], mu, lam, inv_h2, lambdas[w, t],
    )  # fmt: skip
    wp.atomic_add(delta, w, i0, d0)
    wp.atomic_add(delta, w, i1, d1)
    wp.atomic_add(delta, w, i2, d2)
    wp.atomic_add(delta, w, i3, d3)
    lambdas[w, t] = lnew


@wp.kernel
def apply_jacobi(
    # Model:
    node_constraint_count: wp.array(dtype=float),
    # In:
    relaxation: float,
    # Data out:
    delta: wp.array2d(dtype=wp.vec3),
    x: wp.array2d(dtype=wp.vec3),
):
    """x_i += omega / n_i sum_j dx_ij (averaged, relaxed Jacobi; Macklin et al. 2014), then clear delta."""
    w, i = wp.tid()
    n = node_constraint_count[i]
    if n > 0.0:
        x[w, i] = x[w, i] + delta[w, i] * (relaxation / n)
    delta[w, i] = wp.vec3()


@wp.kernel
def solve_attachments(
    # Model:
    nodes_a: wp.array2d(dtype=int),
    weights_a: wp.array(dtype=wp.vec4),
    nodes_b: wp.array2d(dtype=int),
    weights_b: wp.array(dtype=wp.vec4),
    inv_mass: wp.array(dtype=float),
    # In:
    attach_offset: int,
    # Data out:
    x: wp.array2d(dtype=wp.vec3),
):
    """One colour of attachments (no shared nodes within a colour)."""
    w, j = wp.tid()
    solve_attachment(w, attach_offset + j, nodes_a, weights_a, nodes_b, weights_b, inv_mass, x)


@wp.kernel
def support_contact(
    # Model:
    inv_mass: wp.array(dtype=float),
    height: float,
    friction: float,
    # Data in:
    x_prev: wp.array2d(dtype=wp.vec3),
    # Data out:
    x: wp.array2d(dtype=wp.vec3),
):
    w, i = wp.tid()
    contact_node(w, i, inv_mass, height, friction, x_prev, x)


@wp.kernel
def update_velocities(
    # In:
    inv_h: float,
    # Data in:
    x: wp.array2d(dtype=wp.vec3),
    x_prev: wp.array2d(dtype=wp.vec3),
    # Data out:
    v: wp.array2d(dtype=wp.vec3),
):
    """v = (x - x_prev) / h."""
    w, i = wp.tid()
    v[w, i] = (x[w, i] - x_prev[w, i]) * inv_h


# ---------------------------------------------------------------------------------------------------
# Serial kernel: one thread per world runs a whole control step. Warp's CPU backend runs a launch on
# one thread anyway, so this removes the per-colour launch overhead; the order of the projections is
# the colour order (a colour's tets, then its attachments), so it computes exactly what the parallel
# colour-by-colour launches compute.
# ---------------------------------------------------------------------------------------------------


@wp.kernel
def step_worlds_serial(
    # Model:
    inv_mass: wp.array(dtype=float),
    damping: wp.array(dtype=float),
    gravity: wp.vec3,
    grasp_node: wp.array(dtype=int),
    grasp_gripper: wp.array(dtype=int),
    grasp_offset: wp.array(dtype=wp.vec3),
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
    w = wp.tid()
    num_nodes = x.shape[1]
    num_tets = tets.shape[0]
    inv_h2 = 1.0 / (h * h)
    mu_w, lam_w = world_lame(w, youngs, poisson)
    for sub in range(substeps):
        for i in range(num_nodes):
            predict_node(w, i, inv_mass, damping, gravity, h, x, v, x_prev)
        blend = float(sub + 1) / float(substeps)
        for k in range(grasp_node.shape[0]):
            place_grasped_node(w, k, grasp_node, grasp_gripper, grasp_offset, gripper_start, gripper_end, blend, x)
        for t in range(num_tets):
            lambdas[w, t] = wp.vec2()
        for _it in range(iterations):
            for c in range(tet_colour_offsets.shape[0] - 1):  # colour by colour: a colour's tets, then its attachments
                for t in range(tet_colour_offsets[c], tet_colour_offsets[c + 1]):
                    solve_tet(w, t, tets, rest_inv, volume, stiffness_scale, inv_mass, mu_w, lam_w, inv_h2, x, lambdas)
                for a in range(attach_colour_offsets[c], attach_colour_offsets[c + 1]):
                    solve_attachment(w, a, nodes_a, weights_a, nodes_b, weights_b, inv_mass, x)
            if use_support != 0:
                for i in range(num_nodes):
                    contact_node(w, i, inv_mass, support_height, support_friction, x_prev, x)
        for i in range(num_nodes):
            v[w, i] = (x[w, i] - x_prev[w, i]) / h


@wp.kernel
def tet_strain_and_forces(
    # Model:
    tets: wp.array2d(dtype=int),
    rest_inv: wp.array(dtype=wp.mat33),
    volume: wp.array(dtype=float),
    stiffness_scale: wp.array(dtype=float),
    youngs: wp.array(dtype=float),
    poisson: wp.array(dtype=float),
    # Data in:
    x: wp.array2d(dtype=wp.vec3),
    strain_monitored: wp.array(dtype=float),
    # Data out:
    max_strain: wp.array2d(dtype=float),
    safety_strain: wp.array2d(dtype=float),
    node_force: wp.array2d(dtype=wp.vec3),
):
    """Per-tet maximum principal (logarithmic, 'true') strain ln(sigma_max), and elastic nodal forces.

    ``safety_strain`` is the same strain where ``strain_monitored`` is 1 and -1 elsewhere, so that its
    maximum over tets is the peak strain the safety limit applies to.

    First Piola stress of eq. (4): P = 2 mu (F - R) + lambda (det F - 1) cof(F).
    Nodal forces f_i = -V P Dm^-T e_i (i = 1..3), f_0 = -(f_1 + f_2 + f_3), summed into ``node_force``.
    """
    w, t = wp.tid()
    i0 = tets[t, 0]
    i1 = tets[t, 1]
    i2 = tets[t, 2]
    i3 = tets[t, 3]
    rinv = rest_inv[t]
    f = deformation_gradient(x[w, i0], x[w, i1], x[w, i2], x[w, i3], rinv)
    strain = max_log_stretch(f)  # as the rollout's peaks (sim/peaks.py), with the same rotation below
    max_strain[w, t] = strain
    # the safety measure skips tets next to point grasps and clamps (mesh-dependent singularities)
    safety_strain[w, t] = wp.where(strain_monitored[t] > 0.0, strain, -1.0)
    mu, lam = tet_lame(w, t, youngs, poisson, stiffness_scale)
    f1, f2, f3 = elastic_corner_forces(f, polar_rotation(f), rinv, volume[t], mu, lam)
    wp.atomic_add(node_force, w, i0, -(f1 + f2 + f3))
    wp.atomic_add(node_force, w, i1, f1)
    wp.atomic_add(node_force, w, i2, f2)
    wp.atomic_add(node_force, w, i3, f3)


@wp.kernel
def gripper_reaction(
    # Model:
    grasp_node: wp.array(dtype=int),
    grasp_gripper: wp.array(dtype=int),
    node_mass: wp.array(dtype=float),
    gravity: wp.vec3,
    # Data in:
    node_force: wp.array2d(dtype=wp.vec3),
    # Data out:
    gripper_force: wp.array2d(dtype=wp.vec3),
):
    """Force of the tissue on each gripper, N: quasi-static balance of the grasped nodes,
    F_tissue->gripper = sum_k (f_elastic,k + m_k g)."""
    w, k = wp.tid()
    n = grasp_node[k]
    wp.atomic_add(gripper_force, w, grasp_gripper[k], node_force[w, n] + gravity * node_mass[n])


@wp.kernel
def rest_at_positions(
    # Model:
    tets: wp.array2d(dtype=int),
    rest_inv_ref: wp.array(dtype=wp.mat33),
    volume_ref: wp.array(dtype=float),
    min_volume_ratio: float,
    # Data in:
    x: wp.array2d(dtype=wp.vec3),
    world: int,
    # Data out:
    rest_inv: wp.array(dtype=wp.mat33),
    volume: wp.array(dtype=float),
):
    """Make world ``world``'s positions the rest shape: per tet Dm^-1 and volume (m^3) of its current shape, or
    the reference ones where the tet is flattened below ``min_volume_ratio`` of its reference volume (an
    inverse of a near-flat Dm would make the tet rigid in the wrong shape)."""
    t = wp.tid()
    x0 = x[world, tets[t, 0]]
    dm = wp.matrix_from_cols(x[world, tets[t, 1]] - x0, x[world, tets[t, 2]] - x0, x[world, tets[t, 3]] - x0)
    v = wp.determinant(dm) / 6.0
    if v > min_volume_ratio * volume_ref[t]:
        rest_inv[t] = wp.inverse(dm)
        volume[t] = v
    else:
        rest_inv[t] = rest_inv_ref[t]
        volume[t] = volume_ref[t]


@wp.kernel
def broadcast_world(
    # Data in:
    src: wp.array2d(dtype=wp.vec3),
    src_world: int,
    # Data out:
    dst: wp.array2d(dtype=wp.vec3),
):
    """dst[w, i] = src[src_world, i] for every world w (the MPPI reset, on the device)."""
    w, i = wp.tid()
    dst[w, i] = src[src_world, i]
