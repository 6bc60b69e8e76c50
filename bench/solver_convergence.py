"""Solver convergence on a fixed settle problem: Gauss-Seidel vs Jacobi, and the fixed-point bias of XPBD.

    python -m bench.solver_convergence                 # both tables, ~3 min on 2 CPU cores
    python -m bench.solver_convergence --quick         # fewer steps

Problem: the ``patch`` scene (600 tets, E 20 kPa, nu 0.45), no gravity, its gripper pulled 0.5 mm along +x
(small strain, so linear elasticity is the reference). Reference: P1 linear-elastic FEM (scikit-fem) on the
same nodes and tets with the same Dirichlet nodes (clamped corners, grasped nodes moved by the offset) and
the frictionless support as a unilateral contact (``bench/fem_reference.py``).

Table 1 (method): relative displacement error || u - u_fem || / || u_fem || after k control steps, for
Gauss-Seidel (graph-coloured) and Jacobi (averaged, relaxation omega), at the same (dt, substeps, iterations).

Table 2 (fixed-point bias): run each (dt, substeps, iterations) until it no longer changes and report its
error against FEM, the gripper reaction force against FEM's (-sum K u over the grasped nodes), the ratio
h^2 w |grad C|^2 / alpha of the deviatoric and hydrostatic constraints for a typical tet (the equilibrium of
a truncated XPBD solve is that of a softer material with compliance about alpha + h^2 w |grad C|^2: when the
ratio is >> 1 the effective material is set by masses and h, not by E and nu), and the effective Poisson
ratio of a stretched bar (true nu 0.3 and 0.45) settled with the same settings. ``vs plant``: distance to
the fixed point of the plant's settings (control/plant.py: dt 0.1 s, 10 substeps, 10 iterations), relative
to the plant's displacement norm: the model error a predictor with those settings starts from.

Table 3 (float32): positions are stored absolute in float32, so when the per-substep gravity increment
h^2 g comes within a few ulp of |z| the sag is quantised: a block's sag against substeps and height.
Accuracy, not speed: the ``s`` column is the wall time only to say what each row costs on this machine.
"""

from __future__ import annotations

import argparse
import platform
import time

import numpy as np
from rich.console import Console
from rich.table import Table

from bench.fem_reference import fem_displacement, fem_nodal_forces
from sim.builder import Grasp, build_model
from sim.mesh import grid_tet_mesh
from sim.scenes import make_scene
from sim.solver import XPBDSolver
from sim.types import make_control, make_state
from sim.warp_setup import configure_warp

OFFSET = np.array([0.5e-3, 0.0, 0.0])  # m


def reference(model, scene):
    """FEM displacement (N, 3) m and the x component of the tissue's force on the gripper (N)."""
    nodes = np.concatenate([model.fixed_np, model.grasp_node_np])
    u_d = np.concatenate([np.zeros((len(model.fixed_np), 3)), np.tile(OFFSET, (len(model.grasp_node_np), 1))])
    mat = scene.material
    u = fem_displacement(model.rest_positions_np, model.tets_np, mat.youngs_modulus, mat.poisson_ratio, nodes, u_d,
                         support_height=model.support_height)  # fmt: skip
    f = fem_nodal_forces(model.rest_positions_np, model.tets_np, mat.youngs_modulus, mat.poisson_ratio, u)
    return u, -f[model.grasp_node_np].sum(axis=0)


def stiffness_ratios(model, scene, h: float) -> tuple[float, float]:
    """Median over tets of h^2 (sum_i w_i |grad_i C|^2) / alpha at rest, for the deviatoric constraint
    (alpha_D = 1 / (2 mu V), unit shear direction dC/dF) and the hydrostatic one (alpha_H = 1 / (lambda V),
    dC/dF = cof I = I). Ratios >> 1: the truncated solve's compliance is set by mass and h, not by E."""
    mat = scene.material
    E, nu = mat.youngs_modulus, mat.poisson_ratio
    mu, lam = E / (2 * (1 + nu)), E * nu / ((1 + nu) * (1 - 2 * nu))
    x = model.rest_positions_np[model.tets_np]
    dm = np.stack([x[:, 1] - x[:, 0], x[:, 2] - x[:, 0], x[:, 3] - x[:, 0]], axis=2)
    dm_inv_t = np.transpose(np.linalg.inv(dm), (0, 2, 1))
    vol = np.abs(np.linalg.det(dm)) / 6
    inv_mass = 1.0 / model.node_mass_np[model.tets_np]  # (T, 4), as if every node were free

    def wg(dcdf):
        grads = np.einsum("ij,tjk->tik", dcdf, dm_inv_t)  # (T, 3, 3): columns grad_1..3
        cols = [grads[:, :, k] for k in range(3)]
        cols.insert(0, -(cols[0] + cols[1] + cols[2]))
        return sum(inv_mass[:, i] * np.einsum("tj,tj->t", cols[i], cols[i]) for i in range(4))

    shear = (np.outer([1, 0, 0], [0, 1, 0]) + np.outer([0, 1, 0], [1, 0, 0])) / np.sqrt(2.0)
    dev = float(np.median(h * h * wg(shear) * 2 * mu * vol))
    hyd = float(np.median(h * h * wg(np.eye(3)) * lam * vol))
    return dev, hyd


def bar_poisson(dt: float, substeps: int, iterations: int, nu: float) -> float:
    """Effective Poisson ratio -eps_lateral / eps_axial in the middle of a bar (0.1 x 0.02 x 0.02 m, 10 x 2 x 2
    cells, E 20 kPa, rho 1000 kg/m^3) clamped at x = 0 and stretched 1 mm at x = L, after settling."""
    L, b, d = 0.10, 0.02, 1e-3
    nodes, tets = grid_tet_mesh((10, 2, 2), [0, -b / 2, -b / 2], [L, b / 2, b / 2])
    end = np.where(nodes[:, 0] > L - 1e-9)[0]
    model = build_model(nodes, tets, youngs_modulus=20e3, poisson_ratio=nu, density=1000.0, damping=140.0,
                        fixed=np.where(nodes[:, 0] < 1e-9)[0], gravity=(0, 0, 0),
                        grasps=[Grasp(nodes=end, position=np.array([L, 0, 0]))])  # fmt: skip
    solver = XPBDSolver(model, substeps=substeps, iterations=iterations)
    state = make_state(model)
    control = make_control(model)
    control.gripper_targets.assign(np.array([[[L + d, 0, 0]]], np.float32))
    for _ in range(max(40, int(round(1.0 / dt)))):  # >= 1 s of settling
        solver.step(state, state, control, dt)
    u = state.positions_np() - nodes

    def mean_at(sel, axis):
        return u[sel, axis].mean()

    at = lambda x0: np.abs(nodes[:, 0] - x0) < 1e-9
    axial = (mean_at(at(0.6 * L), 0) - mean_at(at(0.4 * L), 0)) / (0.2 * L)
    mid = at(0.5 * L)
    hi = [mid & (nodes[:, a] > b / 2 - 1e-9) for a in (1, 2)]
    lo = [mid & (nodes[:, a] < -b / 2 + 1e-9) for a in (1, 2)]
    lateral = np.mean([(mean_at(hi[k], a) - mean_at(lo[k], a)) / b for k, a in enumerate((1, 2))])
    return float(-lateral / axial)


def run(model, dt, substeps, iterations, method="gauss_seidel", omega=1.0, checkpoints=(), max_steps=400, tol=None):
    """Pull the gripper by OFFSET at once and step. Returns ({k: positions at k}, final positions, force, steps, s)."""
    solver = XPBDSolver(model, substeps=substeps, iterations=iterations, method=method, relaxation=omega)
    state = make_state(model)
    control = make_control(model)
    control.gripper_targets.assign((control.gripper_targets.numpy() + OFFSET).astype(np.float32))
    snaps = {}
    prev = state.positions_np()
    t0 = time.perf_counter()
    steps = 0
    window = []
    for steps in range(1, max_steps + 1):
        solver.step(state, state, control, dt)
        x = state.positions_np()
        if steps in checkpoints:
            snaps[steps] = x
        if not np.all(np.isfinite(x)):
            break
        window.append(float(np.abs(x - prev).mean()))
        prev = x
        # converged: mean node motion per step below tol for 5 steps in a row (float32 leaves a noise floor)
        if tol is not None and len(window) >= 5 and max(window[-5:]) < tol:
            break
    force = solver.compute_diagnostics(state).gripper_force
    return snaps, prev, force.numpy()[0, 0], steps, time.perf_counter() - t0


def rel_err(x, rest, u_ref):
    if not np.all(np.isfinite(x)):
        return float("nan")
    return float(np.linalg.norm(x - rest - u_ref) / np.linalg.norm(u_ref))


def main() -> None:
    configure_warp()
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer steps and settings")
    args = ap.parse_args()
    console = Console(width=200)
    scene = make_scene("patch")
    model = scene.build(gravity=False)
    rest = model.rest_positions_np
    u_ref, f_ref = reference(model, scene)
    console.print(
        f"machine: {platform.machine()} {platform.processor() or ''}, Python {platform.python_version()}; "
        f"patch {model.num_tets} tets, offset {OFFSET * 1e3} mm, FEM gripper force x {f_ref[0] * 1e3:.3f} mN"
    )

    # ---------------------------------------------------------------- table 1: Gauss-Seidel vs Jacobi
    ks = (5, 10, 20, 50, 100) if args.quick else (5, 10, 20, 50, 100, 200)
    settings = [(0.01, 4, 30), (0.1, 10, 2)] if not args.quick else [(0.01, 4, 30)]
    methods = [("gauss_seidel", 1.0), ("jacobi", 1.0), ("jacobi", 1.5)]
    t1 = Table(title="error || u - u_fem || / || u_fem || after k steps (patch, 0.5 mm pull, no gravity)")
    for col in ("dt s", "substeps", "iters", "method", "omega", *[f"k={k}" for k in ks], "s"):
        t1.add_column(col, justify="right")
    for dt, sub, it in settings:
        for method, omega in methods:
            snaps, _, _, steps, sec = run(model, dt, sub, it, method, omega, checkpoints=ks, max_steps=max(ks))
            errs = [rel_err(snaps[k], rest, u_ref) if k in snaps else float("nan") for k in ks]
            t1.add_row(f"{dt:g}", str(sub), str(it), method, f"{omega:g}", *[f"{e:.4f}" for e in errs], f"{sec:.1f}")
    console.print(t1)

    # ---------------------------------------------------------------- table 2: fixed-point bias
    plant = (0.1, 10, 10)  # control/plant.py defaults (dt, substeps, iterations)
    _, x_plant, _, _, _ = run(model, *plant, tol=1e-8, max_steps=300)
    configs = [(0.01, 10, 1), (0.01, 10, 2), (0.01, 4, 30), (0.01, 40, 2), (0.1, 10, 10), (0.1, 10, 2),
               (0.1, 2, 2), (0.1, 100, 1)]  # fmt: skip
    if args.quick:
        configs = configs[:3]
    t2 = Table(title="fixed point of XPBD (Gauss-Seidel) against FEM: equilibrium error and gripper force")
    for col in ("dt s", "substeps", "iters", "h s", "h^2w|dC|^2/a dev", "vol", "steps", "disp err", "in-plane err",
                "vs plant", "force / FEM", "nu_eff (0.3)", "nu_eff (0.45)", "s"):  # fmt: skip
        t2.add_column(col, justify="right")
    for dt, sub, it in configs:
        h = dt / sub
        t0 = time.perf_counter()
        _, x, f, steps, sec = run(model, dt, sub, it, tol=1e-8, max_steps=300)
        inplane = np.linalg.norm((x - rest - u_ref)[:, :2]) / np.linalg.norm(u_ref[:, :2])
        r_dev, r_vol = stiffness_ratios(model, scene, h)
        nus = [bar_poisson(dt, sub, it, nu) for nu in (0.3, 0.45)]
        t2.add_row(
            f"{dt:g}",
            str(sub),
            str(it),
            f"{h:.4g}",
            f"{r_dev:.3g}",
            f"{r_vol:.3g}",
            str(steps),
            f"{rel_err(x, rest, u_ref):.4f}",
            f"{inplane:.4f}",
            f"{np.linalg.norm(x - x_plant) / np.linalg.norm(x_plant - rest):.4f}",
            f"{f[0] / f_ref[0]:.3f}",
            f"{nus[0]:.3f}",
            f"{nus[1]:.3f}",
            f"{time.perf_counter() - t0:.1f}",
        )
    console.print(t2)

    # ---------------------------------------------------------------- table 3: float32 quantisation
    t3 = Table(title="float32: block sag / (rho g H^2 / 2E); P1 FEM 0.983")
    for col in ("block base z m", "substeps", "h^2 g m", "ulp(z) m", "sag ratio"):
        t3.add_column(col, justify="right")
    for z0 in (0.0, 0.5):
        for sub in (40, 160):
            ratio = block_sag(z0, sub)
            h = 0.01 / sub
            ulp = float(np.spacing(np.float32(z0 + 0.02)))
            t3.add_row(f"{z0:g}", str(sub), f"{h * h * 9.81:.2e}", f"{ulp:.2e}", f"{ratio:.3f}")
    console.print(t3)


def block_sag(z0: float, substeps: int) -> float:
    """Top sag of a 2 x 2 x 2 cm block (E 20 kPa, nu 0.3, rho 1000) on a frictionless support at z0, over the
    free-column value rho g H^2 / (2E), after 0.4 s at dt 0.01 s with ``substeps`` x 2 iterations."""
    H, E, rho, g = 0.02, 2e4, 1000.0, 9.81
    nodes, tets = grid_tet_mesh((2, 2, 4), [-0.01, -0.01, z0], [0.01, 0.01, z0 + H])
    model = build_model(nodes, tets, youngs_modulus=E, poisson_ratio=0.3, density=rho, damping=200.0,
                        gravity=(0, 0, -g), support_height=z0)  # fmt: skip
    solver = XPBDSolver(model, substeps=substeps, iterations=2)
    state = make_state(model)
    for _ in range(40):
        solver.step(state, state, None, 0.01)
    top = nodes[:, 2] > z0 + H - 1e-9
    return float(-(state.positions_np()[top, 2] - z0 - H).mean() / (rho * g * H * H / (2 * E)))


if __name__ == "__main__":
    main()
