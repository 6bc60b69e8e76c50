"""The plant: the "real" tissue (one world) that the controller drives, simulated with accurate settings."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import warp as wp

from control.settings import setting, validate
from sim.checks import POISSON_RATIO_MAX
from sim.scenes import Scene
from sim.solver import XPBDSolver
from sim.types import Control, State, make_control, make_state

# Plant defaults: many iterations per substep so that each step is close to the converged implicit
# step (a truncated XPBD solve is softer than the material; the plant should be the true material).
PLANT_DT = 0.1  # s, one control step
# Measured (bench/solver_convergence.py, patch against P1 FEM): 10 x 10 (h = 10 ms) settles 21% from the FEM
# equilibrium and contracts like nu = 0.31 for a true 0.45; 50 x 2 (h = 2 ms, same cost) is 10.7% off with
# nu = 0.44. The controller's defaults were validated against 10 x 10; with 50 x 2 the liver runs failed
# (the 0.7 x E, 2 x 2 predictor is then further from the plant), so 10 x 10 stays until that is re-tuned.
PLANT_SUBSTEPS = 10
PLANT_ITERATIONS = 10
SETTLE_TOLERANCE = 1e-6  # m: largest node motion in one step that counts as settled
SETTLE_MAX_STEPS = 300


@dataclass(frozen=True)
class PlantDiagnostics:
    """The plant's safety quantities in one state (``Plant.diagnostics``), the same for the headless runner and
    the web app."""

    tet_strain: np.ndarray  # (T,) maximum principal true strain ln(sigma_max) of every tet (the heatmap)
    peak_strain: float  # the tissue strain: the largest tet_strain over the monitored tets (every tissue tet outside
    # the jaws' hold regions, ``Scene.jaw_tets``), the quantity the strain limit applies to
    gripper_force: np.ndarray  # (G, 3) N, force of the tissue on each gripper
    jaw_strain: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (G,) the volume mean of tet_strain over
    # each jaw's hold region (the grasped tissue), the quantity the jaw strain limit applies to
    peak_tet: int = -1  # the tet (model order) of peak_strain

    @property
    def max_jaw_strain(self) -> float:
        """The largest jaw strain (0 with no gripper)."""
        return float(self.jaw_strain.max()) if len(self.jaw_strain) else 0.0

    @property
    def max_force(self) -> float:
        """N, the largest gripper force magnitude (0 with no gripper): the quantity the force limit applies to."""
        return float(np.linalg.norm(self.gripper_force, axis=1).max()) if len(self.gripper_force) else 0.0


@dataclass(frozen=True)
class PlantConfig:
    """The plant's material and solver settings (``Plant``'s keyword arguments of the same names)."""

    # fmt: off
    youngs_modulus: float | None = setting(None, "[10, 1e8]", kind=float, optional=True, unit="Pa",
                                           section="plant", label="Tissue stiffness E", step=100.0,
                                           help="the plant's Young's modulus (None: the scene's)")
    poisson_ratio: float | None = setting(None, f"(0, {POISSON_RATIO_MAX:g}]", kind=float, optional=True,
                                          section="plant", label="Poisson's ratio",
                                          help="the plant's (None: the scene's); nearer 0.5 the solver locks")
    substeps: int = setting(PLANT_SUBSTEPS, "[1, 100]", section="plant", label="Plant substeps",
                            help="XPBD substeps per control step of the plant")
    iterations: int = setting(PLANT_ITERATIONS, "[1, 200]", section="plant", label="Plant iterations",
                              help="XPBD sweeps per substep of the plant")
    # fmt: on

    def __post_init__(self) -> None:
        validate(self, "PlantConfig")


class Plant:
    """The tissue being controlled (W = 1), with its own material and accurate solver settings.

    Args:
        scene: the scene (grippers at ``scene.gripper_points``).
        device: Warp device.
        youngs_modulus / poisson_ratio: plant material (Pa, -); default the scene's.
        substeps / iterations: solver settings of the plant.
        dt: default control step, s.
        settle: step with the grippers held still until the tissue rests under gravity; this settled
            state is the initial state (``reset`` returns to it).
    """

    def __init__(
        self,
        scene: Scene,
        *,
        device: str = "cpu",
        youngs_modulus: float | None = None,
        poisson_ratio: float | None = None,
        substeps: int = PLANT_SUBSTEPS,
        iterations: int = PLANT_ITERATIONS,
        dt: float = PLANT_DT,
        settle: bool = True,
    ) -> None:
        kw = {}
        if youngs_modulus is not None:
            kw["youngs_modulus"] = float(youngs_modulus)
        if poisson_ratio is not None:
            kw["poisson_ratio"] = float(poisson_ratio)
        self.scene = scene.with_material(**kw) if kw else scene
        self.device = device
        self.dt = float(dt)
        self.model = self.scene.build(device=device)
        self.solver = XPBDSolver(self.model, substeps=substeps, iterations=iterations)
        self.state: State = make_state(self.model, 1)
        self._control: Control = make_control(self.model, 1)
        self.settle_steps = 0
        if settle:
            self.settle_steps = self._settle()
        # the initial state (and ``reset``'s) is at rest: the last settling step moved no node by SETTLE_TOLERANCE
        self.settled = bool(settle and self.settle_steps < SETTLE_MAX_STEPS)
        self._jaw = JawStrain(self.model)
        self._initial = make_state(self.model, 1)
        self._initial.assign(self.state)
        self.time = 0.0

    @property
    def num_grippers(self) -> int:
        return self.model.num_grippers

    def _settle(self) -> int:
        """Steps taken until no node moves by ``SETTLE_TOLERANCE`` in one step (``SETTLE_MAX_STEPS``: not settled)."""
        prev = self.state.positions.numpy()[0].copy()
        for k in range(1, SETTLE_MAX_STEPS + 1):
            self.solver.step(self.state, self.state, self._control, self.dt)
            x = self.state.positions.numpy()[0]
            if not np.all(np.isfinite(x)):
                raise FloatingPointError(f"the plant blew up while settling (step {k})")
            if np.abs(x - prev).max() < SETTLE_TOLERANCE:
                return k
            prev = x.copy()
        return SETTLE_MAX_STEPS

    def reset(self) -> None:
        """Back to the settled initial state, grippers at their grasp points."""
        self.state.assign(self._initial)
        wp.copy(self._control.gripper_targets, self._initial.gripper_positions)
        self.time = 0.0

    def step(self, gripper_targets: np.ndarray, dt: float | None = None) -> None:
        """Move the grippers linearly to ``gripper_targets`` (G, 3) m over one control step of ``dt`` s."""
        g = np.asarray(gripper_targets, np.float32).reshape(self.num_grippers, 3)
        if not np.all(np.isfinite(g)):
            raise ValueError("gripper targets must be finite")
        self._control.gripper_targets.assign(g[None])
        dt = self.dt if dt is None else float(dt)
        self.solver.step(self.state, self.state, self._control, dt)
        self.time += dt

    def gripper_positions(self) -> np.ndarray:
        """(G, 3) m."""
        return self.state.gripper_positions.numpy()[0].astype(np.float64)

    def positions(self) -> np.ndarray:
        """(N, 3) m node positions."""
        return self.state.positions.numpy()[0].astype(np.float64)

    def points(self, tet: np.ndarray, weights: np.ndarray, positions: np.ndarray | None = None) -> np.ndarray:
        """(P, 3) m: positions of material points embedded in tets ``tet`` (P,) with barycentric ``weights`` (P, 4),
        in the current state (or in node ``positions`` (N, 3) m of this model)."""
        nodes = self.model.tets_np[np.asarray(tet, int).reshape(-1)]
        x = self.positions() if positions is None else positions
        return np.einsum("pk,pkj->pj", np.asarray(weights, float).reshape(-1, 4), x[nodes])

    def diagnostics(self) -> PlantDiagnostics:
        """What the safety limits apply to, measured on the current state."""
        d = self.solver.compute_diagnostics(self.state)
        strain = d.max_strain.numpy()[0].astype(np.float64)
        safety = d.safety_strain.numpy()[0]
        peak_tet = int(np.argmax(safety))
        return PlantDiagnostics(
            tet_strain=strain,
            peak_strain=float(safety[peak_tet]),
            gripper_force=d.gripper_force.numpy()[0, : self.num_grippers].astype(np.float64),
            jaw_strain=self._jaw(strain),
            peak_tet=peak_tet,
        )

    def is_finite(self) -> bool:
        """False once the simulation produced NaN or inf (a numerical blow-up)."""
        return bool(np.all(np.isfinite(self.state.positions.numpy())))


class JawStrain:
    """Each jaw's strain: the volume mean of the tets' maximum principal strain over its hold region
    (``Model.tet_jaw_np``; ``Scene.jaw_tets``). The mean over a region of fixed size converges as the mesh is
    refined where the largest tet strain next to a rigid grasp does not (docs/strain.md)."""

    def __init__(self, model) -> None:
        jaw = model.tet_jaw_np if model.tet_jaw_np is not None else np.full(model.num_tets, -1)
        vol = np.abs(model.tet_volume.numpy().astype(np.float64))
        self._groups = [(np.flatnonzero(jaw == g), vol[jaw == g]) for g in range(model.num_grippers)]

    def __call__(self, tet_strain: np.ndarray) -> np.ndarray:
        """(G,) the jaw strains of a (T,) field of tet strains (0 for a jaw that holds no tet)."""
        return np.array([float(w @ tet_strain[i] / w.sum()) if len(i) else 0.0 for i, w in self._groups])
