"""Static equilibrium of a scene with its grippers displaced: the physics seen from outside."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from sim.checks import check_youngs_modulus
from sim.files import atomic_file
from sim.scenes import Scene
from sim.solver import XPBDSolver
from sim.types import make_control, make_state


@dataclass
class SettleResult:
    rest: np.ndarray  # (N, 3) m
    positions: np.ndarray  # (N, 3) m
    tets: np.ndarray  # (T, 4)
    fixed: np.ndarray  # (F,) node indices
    grasped: np.ndarray  # (K,) node indices
    grasped_offset: np.ndarray  # (K, 3) m: displacement imposed on each grasped node
    youngs_modulus: float  # Pa
    poisson_ratio: float
    density: float  # kg/m^3
    gravity: np.ndarray  # (3,) m/s^2
    converged: bool
    steps: int
    final_motion: float  # m: largest node motion over the last step

    def save(self, path: str | Path) -> None:
        """Write an .npz to exactly ``path`` (no extension added), atomically."""
        with atomic_file(path) as f:
            np.savez(
                f, rest=self.rest, positions=self.positions, tets=self.tets, fixed=self.fixed,
                grasped=self.grasped, grasped_offset=self.grasped_offset, youngs_modulus=self.youngs_modulus,
                poisson_ratio=self.poisson_ratio, density=self.density, gravity=self.gravity,
                converged=self.converged, steps=self.steps,
            )  # fmt: skip


def settle(
    scene: Scene,
    gripper_offsets: np.ndarray | None = None,
    *,
    gravity: bool = True,
    youngs_modulus: float | None = None,
    device: str = "cpu",
    tolerance: float = 1e-7,
    dt: float = 0.01,
    substeps: int = 4,
    iterations: int = 30,
    max_steps: int = 4000,
    ramp_steps: int = 20,
    progress=None,
) -> SettleResult:
    """Move each gripper by its offset (G, 3) m over ``ramp_steps`` steps, then step until the largest
    node motion in one step is below ``tolerance`` (m) or ``max_steps`` is reached.

    The solver runs many iterations per substep to bring the fixed point close to the elastic
    equilibrium; it is not exact: a truncated XPBD solve converges to a softer material's equilibrium
    (compliance about alpha + h^2 w |grad C|^2): how far from P1 FEM at which settings is measured by
    bench/solver_convergence.py (docs/simulator.md, "Verification"). More substeps at the same cost come closer, but
    their float32 jitter per step can stay above ``tolerance``.
    """
    if youngs_modulus is not None:
        scene = scene.with_material(youngs_modulus=check_youngs_modulus(youngs_modulus))
    model = scene.build(device=device, gravity=gravity)
    G = model.num_grippers
    offsets = np.zeros((G, 3)) if gripper_offsets is None else np.asarray(gripper_offsets, float).reshape(-1, 3)
    if offsets.shape[0] != G:
        raise ValueError(f"{offsets.shape[0]} gripper offsets given but the scene has {G} grippers")
    solver = XPBDSolver(model, substeps=substeps, iterations=iterations)
    state = make_state(model)
    control = make_control(model)
    start = control.gripper_targets.numpy()[0].copy()
    prev = state.positions.numpy()[0].copy()
    motion = np.inf
    steps = 0
    for steps in range(1, max_steps + 1):
        blend = min(1.0, steps / ramp_steps)
        control.gripper_targets.assign((start + blend * offsets)[None].astype(np.float32))
        solver.step(state, state, control, dt)
        x = state.positions.numpy()[0].copy()
        if not np.all(np.isfinite(x)):
            raise FloatingPointError(f"settle diverged at step {steps}")
        motion = float(np.abs(x - prev).max())
        prev = x
        if progress is not None:
            progress(steps, motion)
        if blend >= 1.0 and motion < tolerance:
            break
    grasped = model.grasp_node_np
    return SettleResult(
        rest=model.rest_positions_np.copy(),
        positions=prev.astype(np.float64),
        tets=model.tets_np.copy(),
        fixed=model.fixed_np.copy(),
        grasped=grasped.copy(),
        grasped_offset=offsets[model.grasp_gripper_np] if len(grasped) else np.zeros((0, 3)),
        youngs_modulus=float(scene.material.youngs_modulus),
        poisson_ratio=float(scene.material.poisson_ratio),
        density=float(scene.material.density),
        gravity=np.array(model.gravity, float),
        converged=bool(motion < tolerance),
        steps=steps,
        final_motion=motion,
    )
