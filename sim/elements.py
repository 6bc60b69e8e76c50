"""Element functions of the XPBD tissue solver, shared by every kernel that steps or measures the tissue.

Two layers, all ``wp.func``:

* element math on one tet: Lame parameters, the deformation gradient F (rest_inv = Dm^-1), the polar
  rotation, ln(sigma_max) (closed form), the elastic corner forces of the corotated model and the XPBD
  projection of one constraint;
* element operations on one (world, element): predict a node, place a grasped node, solve a tet, an
  attachment (eq. 6) or a node's support contact. The parallel kernels (``sim.kernels``, one thread per
  element), the serial per-world kernel and the fused GPU solver (``sim.solver_gpu``) all call these, so the
  three compute the same projections.

Units: SI (m, Pa, kg, s).
"""

from __future__ import annotations

import warp as wp

from sim.fast_index import load_float, load_int2, load_mat33, load_vec2, load_vec3, store_vec2, store_vec3


@wp.func
def lame_parameters(youngs: float, poisson: float):
    """Lame parameters from E (Pa) and nu (eq. 5): mu = E / (2 (1 + nu)), lambda = E nu / ((1 + nu)(1 - 2 nu))."""
    mu = youngs / (2.0 * (1.0 + poisson))
    lam = youngs * poisson / ((1.0 + poisson) * (1.0 - 2.0 * poisson))
    return mu, lam


@wp.func
def tet_lame(
    w: int, t: int, youngs: wp.array(dtype=float), poisson: wp.array(dtype=float),
    stiffness_scale: wp.array(dtype=float),
):  # fmt: skip
    """(mu, lambda), Pa, of tet ``t`` in world ``w``: the world's material (``w % P``), E times the tet's scale."""
    return lame_parameters(youngs[w % youngs.shape[0]] * stiffness_scale[t], poisson[w % poisson.shape[0]])


@wp.func
def deformation_gradient(x0: wp.vec3, x1: wp.vec3, x2: wp.vec3, x3: wp.vec3, rest_inv: wp.mat33) -> wp.mat33:
    """F = Ds Dm^-1 with Ds = [x1 - x0, x2 - x0, x3 - x0] (columns)."""
    ds = wp.matrix_from_cols(x1 - x0, x2 - x0, x3 - x0)
    return ds @ rest_inv


@wp.func
def cofactor(f: wp.mat33) -> wp.mat33:
    """cof(F) = d det(F) / dF: columns f1 x f2, f2 x f0, f0 x f1 (f_k the columns of F)."""
    c0 = wp.vec3(f[0, 0], f[1, 0], f[2, 0])
    c1 = wp.vec3(f[0, 1], f[1, 1], f[2, 1])
    c2 = wp.vec3(f[0, 2], f[1, 2], f[2, 2])
    return wp.matrix_from_cols(wp.cross(c1, c2), wp.cross(c2, c0), wp.cross(c0, c1))


POLAR_NEWTON_ITERATIONS = 3  # scaled Newton steps: float32 rounding for stretches in [0.67, 1.5], 2e-5 in [0.5, 2]


@wp.func
def polar_rotation(f: wp.mat33) -> wp.mat33:
    """Rotation R of the polar decomposition F = R S (S symmetric positive definite), det F > 0.

    Higham's scaled Newton iteration X <- (z X + X^-T / z) / 2, z = |det X|^(-1/3), X_0 = F, with
    X^-T = cof(X) / det(X): quadratic convergence; 3 fixed steps reach float32 rounding for principal
    stretches in [0.67, 1.5] (true strain +-0.4, twice the tissue's strain limit) and 2e-5 in [0.5, 2]
    (tests/test_solver.py checks both against a float64 SVD; a 4th step would cost instructions for nothing in
    that range: docs/gpu.md). Its dependent chain is a fraction of ``wp.svd3``'s, which matters
    because one tet projection is the critical path of every barrier phase on the GPU.
    Nearly flat or inverted elements (det F <= 0.05) take the SVD with proper U, V (R = U V^T, the
    closest rotation), which an iteration on F cannot give.
    """
    det = wp.determinant(f)
    if det <= 0.05:
        u = wp.mat33()
        sigma = wp.vec3()
        v = wp.mat33()
        wp.svd3(f, u, sigma, v)
        return u @ wp.transpose(v)
    x = f
    for _k in range(POLAR_NEWTON_ITERATIONS):
        z = wp.pow(wp.abs(det), -1.0 / 3.0)
        x = (x * z + cofactor(x) * (1.0 / (det * z))) * 0.5
        det = wp.determinant(x)
    return x


@wp.func
def max_log_stretch(f: wp.mat33) -> float:
    """ln(sigma_max) of F (the maximum principal true strain): half the log of the largest eigenvalue of C = F^T F
    in closed form (Smith's trigonometric solution of the symmetric 3x3 eigenproblem): a short dependent chain
    where ``wp.svd3`` iterates. In float64: near a repeated largest eigenvalue acos(r), r -> -1, amplifies the
    rounding to its square root (float32: up to 5e-5 in strain; tests/test_solver.py checks it against a float64
    SVD)."""
    fd = wp.mat33d(f)
    c = wp.transpose(fd) @ fd
    q = (c[0, 0] + c[1, 1] + c[2, 2]) / wp.float64(3.0)
    p1 = c[0, 1] * c[0, 1] + c[0, 2] * c[0, 2] + c[1, 2] * c[1, 2]
    d0 = c[0, 0] - q
    d1 = c[1, 1] - q
    d2 = c[2, 2] - q
    p2 = d0 * d0 + d1 * d1 + d2 * d2 + wp.float64(2.0) * p1
    lam = q
    if p2 > wp.float64(1.0e-30) * q * q:  # else C = q I to rounding
        p = wp.sqrt(p2 / wp.float64(6.0))
        b = (c - wp.identity(n=3, dtype=wp.float64) * q) * (wp.float64(1.0) / p)
        r = wp.clamp(wp.float64(0.5) * wp.determinant(b), wp.float64(-1.0), wp.float64(1.0))
        lam = q + wp.float64(2.0) * p * wp.cos(wp.acos(r) / wp.float64(3.0))
    return float(wp.float64(0.5) * wp.log(wp.max(lam, wp.float64(1.0e-12))))


@wp.func
def max_stretch_squared_estimate(f: wp.mat33) -> float:
    """sigma_max^2 of F (the largest eigenvalue of C = F^T F) by ``max_log_stretch``'s closed form in float32: a
    screening estimate, cheap beside the float64 original. Its error is at most p = |dev C| / sqrt(6) (the root lies
    in [q + p, q + 2 p] whatever the trigonometric part gives) and about 1e-3 p near a repeated largest eigenvalue,
    where acos amplifies the rounding of r (``sim.peaks.SCREEN_MARGIN`` covers it)."""
    c = wp.transpose(f) @ f
    q = (c[0, 0] + c[1, 1] + c[2, 2]) / 3.0
    p1 = c[0, 1] * c[0, 1] + c[0, 2] * c[0, 2] + c[1, 2] * c[1, 2]
    d0 = c[0, 0] - q
    d1 = c[1, 1] - q
    d2 = c[2, 2] - q
    p2 = d0 * d0 + d1 * d1 + d2 * d2 + 2.0 * p1
    lam = q
    if p2 > 1.0e-20 * q * q:
        p = wp.sqrt(p2 / 6.0)
        b = (c - wp.identity(n=3, dtype=float) * q) * (1.0 / p)
        r = wp.clamp(0.5 * wp.determinant(b), -1.0, 1.0)
        lam = q + 2.0 * p * wp.cos(wp.acos(r) / 3.0)
    return lam


@wp.func
def elastic_corner_forces(f: wp.mat33, r: wp.mat33, rest_inv: wp.mat33, volume: float, mu: float, lam: float):
    """Elastic forces (N) on corners 1..3 of a tet from the first Piola stress of eq. (4),
    P = 2 mu (F - R) + lambda (det F - 1) cof(F): f_i = -V P Dm^-T e_i; corner 0 gets -(f_1 + f_2 + f_3)."""
    stress = (f - r) * (2.0 * mu) + cofactor(f) * (lam * (wp.determinant(f) - 1.0))
    h = stress @ wp.transpose(rest_inv) * (-volume)
    return wp.vec3(h[0, 0], h[1, 0], h[2, 0]), wp.vec3(h[0, 1], h[1, 1], h[2, 1]), wp.vec3(h[0, 2], h[1, 2], h[2, 2])


@wp.func
def project_constraint(
    dcdf: wp.mat33,
    c: float,
    alpha_tilde: float,
    lam: float,
    rest_inv: wp.mat33,
    w0: float,
    w1: float,
    w2: float,
    w3: float,
):
    """One XPBD projection of a scalar tet constraint C(F).

    grad_i C = (dC/dF) Dm^-T e_i for i = 1..3, grad_0 C = -(grad_1 + grad_2 + grad_3)
    dlambda = (-C - alpha~ lambda) / (sum_i w_i |grad_i C|^2 + alpha~),   dx_i = w_i grad_i C dlambda
    Returns (dx0, dx1, dx2, dx3, dlambda).
    """
    h = dcdf @ wp.transpose(rest_inv)
    g1 = wp.vec3(h[0, 0], h[1, 0], h[2, 0])
    g2 = wp.vec3(h[0, 1], h[1, 1], h[2, 1])
    g3 = wp.vec3(h[0, 2], h[1, 2], h[2, 2])
    g0 = -(g1 + g2 + g3)
    denom = w0 * wp.dot(g0, g0) + w1 * wp.dot(g1, g1) + w2 * wp.dot(g2, g2) + w3 * wp.dot(g3, g3) + alpha_tilde
    dlam = 0.0
    if denom > 1.0e-20:
        dlam = (-c - alpha_tilde * lam) / denom
    return g0 * (w0 * dlam), g1 * (w1 * dlam), g2 * (w2 * dlam), g3 * (w3 * dlam), dlam


@wp.func
def corotated_tet_corrections(
    x0: wp.vec3,
    x1: wp.vec3,
    x2: wp.vec3,
    x3: wp.vec3,
    w0: float,
    w1: float,
    w2: float,
    w3: float,
    rest_inv: wp.mat33,
    volume: float,
    mu: float,
    lam: float,
    inv_h2: float,
    lambdas: wp.vec2,
):
    """Fixed-corotated energy (eq. 4) psi = mu |F - R|^2 + lambda/2 (det F - 1)^2 as two XPBD constraints.

    Deviatoric:  C_D = |F - R|_F,  dC_D/dF = (F - R) / C_D  (the R-derivative term vanishes),
                 energy V mu C_D^2 = C_D^2 / (2 alpha_D)  =>  alpha_D = 1 / (2 mu V).
    Hydrostatic: C_H = det F - 1,  dC_H/dF = cof(F),
                 energy V lambda/2 C_H^2  =>  alpha_H = 1 / (lambda V).
    alpha~ = alpha / h^2. R is the rotation of the polar decomposition F = R S (``polar_rotation``); for
    an inverted element it is U V^T with U, V proper, so C_D and C_H both push it back to positive volume.
    The two are solved in sequence (deviatoric first), the second seeing the first's update.
    Returns (dx0, dx1, dx2, dx3, new lambdas).
    """
    # deviatoric
    f = deformation_gradient(x0, x1, x2, x3, rest_inv)
    r = polar_rotation(f)
    c_dev = wp.sqrt(wp.ddot(f - r, f - r))
    d0 = wp.vec3()
    d1 = wp.vec3()
    d2 = wp.vec3()
    d3 = wp.vec3()
    lam_dev = lambdas[0]
    if c_dev > 1.0e-9:
        alpha_dev = inv_h2 / (2.0 * mu * volume)
        d0, d1, d2, d3, dl = project_constraint((f - r) / c_dev, c_dev, alpha_dev, lam_dev, rest_inv, w0, w1, w2, w3)
        lam_dev = lam_dev + dl
    # hydrostatic, from the updated positions
    f = deformation_gradient(x0 + d0, x1 + d1, x2 + d2, x3 + d3, rest_inv)
    c_vol = wp.determinant(f) - 1.0
    alpha_vol = inv_h2 / (lam * volume)
    e0, e1, e2, e3, dlv = project_constraint(cofactor(f), c_vol, alpha_vol, lambdas[1], rest_inv, w0, w1, w2, w3)
    return d0 + e0, d1 + e1, d2 + e2, d3 + e3, wp.vec2(lam_dev, lambdas[1] + dlv)


# ---------------------------------------------------------------------------------------------------
# Element operations. Each works on one (world, element) and is shared by the parallel kernels (one
# thread per element, GPU) and the serial per-world kernel (one thread per world, CPU).
# ---------------------------------------------------------------------------------------------------


@wp.func
def predict_node(
    w: int,
    i: int,
    # Model:
    inv_mass: wp.array(dtype=float),
    damping: wp.array(dtype=float),
    gravity: wp.vec3,
    h: float,
    # Data out:
    x: wp.array2d(dtype=wp.vec3),
    v: wp.array2d(dtype=wp.vec3),
    x_prev: wp.array2d(dtype=wp.vec3),
):
    """Predict x~ = x + h v with v <- v / (1 + c h) + h g.

    Implicit velocity damping at rate c (1/s); gravity is added after damping so that the static
    equilibrium does not depend on c.
    """
    xi = x[w, i]
    x_prev[w, i] = xi
    if inv_mass[i] > 0.0:
        c = damping[w % damping.shape[0]]
        vi = v[w, i] / (1.0 + c * h) + gravity * h
        x[w, i] = xi + vi * h


@wp.func
def place_grasped_node(
    w: int,
    k: int,
    # Model:
    grasp_node: wp.array(dtype=int),
    grasp_gripper: wp.array(dtype=int),
    grasp_offset: wp.array(dtype=wp.vec3),
    # Data in:
    gripper_start: wp.array2d(dtype=wp.vec3),
    gripper_end: wp.array2d(dtype=wp.vec3),
    blend: float,
    # Data out:
    x: wp.array2d(dtype=wp.vec3),
):
    """Soft-rigid grasp (eq. 7 with R = I): x_s = p(t) + a, with p(t) moving linearly over the control step."""
    g = grasp_gripper[k]
    p = gripper_start[w, g] + (gripper_end[w, g] - gripper_start[w, g]) * blend
    x[w, grasp_node[k]] = p + grasp_offset[k]


@wp.func
def world_lame(w: int, youngs: wp.array(dtype=float), poisson: wp.array(dtype=float)):
    """(mu, lambda), Pa, of world ``w``'s material (``w % P``) before the per-tet stiffness scale."""
    return lame_parameters(youngs[w % youngs.shape[0]], poisson[w % poisson.shape[0]])


@wp.func
def solve_tet(
    w: int,
    t: int,
    # Model:
    tets: wp.array2d(dtype=int),
    rest_inv: wp.array(dtype=wp.mat33),
    volume: wp.array(dtype=float),
    stiffness_scale: wp.array(dtype=float),
    inv_mass: wp.array(dtype=float),
    mu_w: float,
    lam_w: float,
    inv_h2: float,
    # Data out:
    x: wp.array2d(dtype=wp.vec3),
    lambdas: wp.array2d(dtype=wp.vec2),
):
    """Gauss-Seidel projection of one tet (both fixed-corotated constraints), written back at once; ``mu_w``,
    ``lam_w``: the world's Lame parameters (``world_lame``, taken once per world by the serial and fused solvers).
    The loads and stores are ``sim.fast_index``'s (contiguous arrays, no index wrapping): this is the GPU solver's
    hot path."""
    i0 = load_int2(tets, t, 0)
    i1 = load_int2(tets, t, 1)
    i2 = load_int2(tets, t, 2)
    i3 = load_int2(tets, t, 3)
    scale = load_float(stiffness_scale, t)
    x0 = load_vec3(x, w, i0)
    x1 = load_vec3(x, w, i1)
    x2 = load_vec3(x, w, i2)
    x3 = load_vec3(x, w, i3)
    d0, d1, d2, d3, lnew = corotated_tet_corrections(
        x0, x1, x2, x3,
        load_float(inv_mass, i0), load_float(inv_mass, i1), load_float(inv_mass, i2), load_float(inv_mass, i3),
        load_mat33(rest_inv, t), load_float(volume, t), mu_w * scale, lam_w * scale, inv_h2, load_vec2(lambdas, w, t),
    )  # fmt: skip
    store_vec3(x, w, i0, x0 + d0)
    store_vec3(x, w, i1, x1 + d1)
    store_vec3(x, w, i2, x2 + d2)
    store_vec3(x, w, i3, x3 + d3)
    store_vec2(lambdas, w, t, lnew)


@wp.func
def solve_attachment(
    w: int,
    a: int,
    # Model:
    nodes_a: wp.array2d(dtype=int),
    weights_a: wp.array(dtype=wp.vec4),
    nodes_b: wp.array2d(dtype=int),
    weights_b: wp.array(dtype=wp.vec4),
    inv_mass: wp.array(dtype=float),
    # Data out:
    x: wp.array2d(dtype=wp.vec3),
):
    """Soft-soft attachment (eq. 6), hard: C = sum_i alpha_i v_i - sum_i beta_i w_i = 0 (vector).

    grad_{v_i} C = alpha_i I, grad_{w_i} C = -beta_i I, so with
    s = sum alpha_i^2 m_vi^-1 + sum beta_i^2 m_wi^-1:  v_i -= m_vi^-1 alpha_i C / s,  w_i += m_wi^-1 beta_i C / s.
    """
    wa = weights_a[a]
    wb = weights_b[a]
    xa = wp.vec3()
    xb = wp.vec3()
    s = 0.0
    for k in range(4):
        xa += x[w, nodes_a[a, k]] * wa[k]
        xb += x[w, nodes_b[a, k]] * wb[k]
        s += wa[k] * wa[k] * inv_mass[nodes_a[a, k]] + wb[k] * wb[k] * inv_mass[nodes_b[a, k]]
    if s > 0.0:
        c = (xa - xb) / s
        for k in range(4):
            na = nodes_a[a, k]
            nb = nodes_b[a, k]
            x[w, na] = x[w, na] - c * (inv_mass[na] * wa[k])
            x[w, nb] = x[w, nb] + c * (inv_mass[nb] * wb[k])


@wp.func
def contact_node(
    w: int,
    i: int,
    # Model:
    inv_mass: wp.array(dtype=float),
    height: float,
    friction: float,
    # Data in:
    x_prev: wp.array2d(dtype=wp.vec3),
    # Data out:
    x: wp.array2d(dtype=wp.vec3),
):
    """Unilateral plane contact z >= height with position-based Coulomb friction.

    Penetration d = height - z is removed along +z; tangential motion over the substep is cancelled
    when shorter than friction * d (static), else shortened by friction * d (kinetic).
    """
    xi = x[w, i]
    if inv_mass[i] > 0.0 and xi[2] < height:
        d = height - xi[2]
        xi = wp.vec3(xi[0], xi[1], height)
        if friction > 0.0:
            p = x_prev[w, i]
            tangent = wp.vec3(xi[0] - p[0], xi[1] - p[1], 0.0)
            slip = wp.length(tangent)
            limit = friction * d
            if slip <= limit:
                xi = wp.vec3(p[0], p[1], height)
            else:
                xi = xi - tangent * (limit / slip)
        x[w, i] = xi
