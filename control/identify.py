"""Online stiffness identification on the batched simulator: a Gauss-Newton (extended Kalman) fit on finite
differences across replica copies.

What is estimated (log-parameters ``theta``, relative to the scene's nominal values):

* ``youngs_modulus``: the tissue's E (Pa);
* ``attachment``: a factor on the stiffness of the tets that hold the tissue and are not part of it (the
  fascia bed or ligament bodies, ``attachment_mask``), where the scene has them;
* ``inclusion``: a factor on the stiffness of the tets of a region at a known place (``inclusion_mask``),
  e.g. a tumour 5-10x stiffer than the liver around it.

Each control iteration the identifier replays the step the plant just took: R = 1 + n hypotheses of the tissue
(probes, below, add more): for E alone R worlds of the plant's model, E being per world (on CUDA one thread
block each), otherwise R copies in one world (``control.replicas``: the copies differ in their stiffness
field); all reset to the plant's state before the step (the state the controller's rollouts start from), are
advanced through the command the plant received. Hypothesis 0 is the estimate, hypothesis i the estimate with
parameter i raised by ``fd_step``. What they predict is compared with what is observed after the step: the
positions of tracked points on the tissue surface (``observed_nodes``, noise ``position_noise``) and the
gripper reaction force (noise ``force_noise`` + ``force_noise_rel`` x |F|). The finite differences give the
Jacobian H of the observations in theta; one Gauss-Newton step in information form with the prior as the
previous estimate is an extended Kalman filter update (a random walk of ``process_std`` per iteration lets it
follow a tissue whose stiffness changes):

    P^-1 <- (P + Q)^-1 + H^T H,    theta <- theta + P H^T r        (r, H scaled by the noise)

The posterior P gives the uncertainty. Why this and not a particle filter or CEM: the gripper force is
proportional to E for a given deformation, so the problem is close to linear in log E and Gauss-Newton steps
from 0.4x or 2.5x land within a few percent in two or three iterations, with R = 1 + n hypotheses (2 for E
alone, 4 for E, attachment and inclusion; plus the probes). A particle filter needs its particles to cover the
prior at the accuracy wanted (10% in E over a 0.4-2.5x prior is ~20 particles per parameter, 8000 for three)
or many resampling rounds, and CEM needs several batches per estimate; both cost 10-1000x the worlds for the
same accuracy here, and their spread is a worse uncertainty estimate than the Gauss-Newton posterior of a
nearly linear problem.

Where the tissue rests on a support, one step's response is not a smooth function of the stiffness: a node at
the contact (or a thin patch at the edge of buckling) goes one way or the other, and a change of E by 1e-6
moves such nodes by up to a millimetre and the gripper force by several percent (measured on patch_3, in the
plant too). No stiffness predicts that part, and fitted as signal it made the patch's estimate wander by
several percent while the grippers held still (10.3% high after 20 iterations in a CUDA run). ``probe_copies``
more hypotheses replay the step with the estimate moved by ``probe_step`` (1e-4: a smooth response moves by
1e-4 of its finite-difference change); the largest change they show in an observation is taken as model error
of that observation, added in quadrature to its noise. A position coordinate that a probe moves more than
``CHAOS_RATIO`` times what a smooth response would (+ ``CHAOS_FLOOR``) is left out of the fit: its finite
difference is no slope. The update is iterated (``gauss_newton_iterations``, ``Identifier.update``).

The hypotheses use the plant's solver settings by default: a truncated XPBD solve behaves like a softer
material (docs/simulator.md, "XPBD bias"), and a fit with the predictor's 2 x 2 substeps would absorb that bias into E.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np
import warp as wp

from control.plant import PLANT_ITERATIONS, PLANT_SUBSTEPS
from control.replicas import Replicas, copy_chunks, copy_world, model_tet_order
from control.settings import setting, validate
from sim.cpu_threads import in_parallel
from sim.scenes import Scene
from sim.solver import XPBDSolver, reset_worlds
from sim.types import Control, Model, State, make_state

PARAMETERS = ("youngs_modulus", "attachment", "inclusion")
CHAOS_RATIO, CHAOS_FLOOR = 10.0, 1e-7  # a probe's change over the smooth one's, + m: a chaotic coordinate
RELINEARIZE_TOL = 0.02  # log-parameter: an update that moves the estimate more is linearized again there
OBSERVE = ("surface", "nodes")


# ---------------------------------------------------------------------------------------------------- regions
def tissue_tet_mask(scene: Scene) -> np.ndarray:
    """(T,) bool in mesh order: tets of the manipulated body (all nodes in ``scene.tissue_nodes``)."""
    tets = scene.mesh.tets
    if scene.tissue_nodes is None:
        return np.ones(len(tets), bool)
    return np.all(np.isin(tets, scene.tissue_nodes), axis=1)


def attachment_mask(scene: Scene) -> np.ndarray:
    """(T,) bool in mesh order: the tets that hold the tissue and are not part of it (the liver's fascia bed or
    ligament bodies); all False where the scene has none."""
    return ~tissue_tet_mask(scene)


def inclusion_mask(scene: Scene, center: np.ndarray, radius: float) -> np.ndarray:
    """(T,) bool in mesh order: tissue tets whose centroid lies within ``radius`` (m) of ``center`` (3,) m.

    Raises ValueError naming the region when it holds no tet."""
    center = np.asarray(center, float).reshape(3)
    if not radius > 0:
        raise ValueError(f"inclusion radius must be > 0 m, got {radius}")
    centres = scene.mesh.nodes[scene.mesh.tets].mean(axis=1)
    mask = tissue_tet_mask(scene) & (np.linalg.norm(centres - center, axis=1) <= radius)
    if not mask.any():
        raise ValueError(f"the inclusion at {np.round(center * 1e3, 1).tolist()} mm with radius {radius * 1e3:g} mm "
                         "holds no tissue tet (is the centre inside the tissue?)")  # fmt: skip
    return mask


def with_inclusion(scene: Scene, center: np.ndarray, radius: float, factor: float) -> Scene:
    """A copy of ``scene`` whose tets within ``radius`` of ``center`` are ``factor`` x stiffer (the plant of an
    inclusion scenario)."""
    if not factor > 0:
        raise ValueError(f"inclusion factor must be > 0, got {factor}")
    mask = inclusion_mask(scene, center, radius)
    scale = np.ones(len(scene.mesh.tets)) if scene.tet_stiffness_scale is None else scene.tet_stiffness_scale.copy()
    scale[mask] *= float(factor)
    return dataclasses.replace(scene, tet_stiffness_scale=scale)


def as_known(plant_scene: Scene, nominal: Scene) -> Scene:
    """The plant's scene as the controller knows it: the plant's material and grasp, ``nominal``'s stiffness field
    (an inclusion that only the plant has stays hidden: ``nominal`` is the scene before ``with_inclusion``)."""
    return dataclasses.replace(plant_scene, tet_stiffness_scale=nominal.tet_stiffness_scale)


# ---------------------------------------------------------------------------------------------------- settings
def _parameters_ok(value) -> bool:
    return isinstance(value, tuple) and 1 <= len(value) == len(set(value)) and all(p in PARAMETERS for p in value)


@dataclass(frozen=True)
class IdentifyConfig:
    """Identifier settings (SI units; log-parameters are natural logs of factors); each field's unit, bounds and
    meaning are its ``setting`` (``control.settings.describe(IdentifyConfig)``), checked on construction.

    ``parameters``: which of ``PARAMETERS`` to estimate (``attachment`` is dropped where the scene has no attachment
    tets; ``inclusion`` needs ``Identifier(inclusion=...)``).
    """

    # fmt: off
    enabled: bool = setting(False, section="identification", label="Identify stiffness",
                            help="fit the tissue's stiffness to what the plant does and give it to the predictor")
    parameters: tuple = setting(("youngs_modulus",), kind=tuple, check=_parameters_ok,
                                allowed=f"a tuple of distinct names from {PARAMETERS}",
                                help="what to estimate: youngs_modulus, attachment (the tets holding the tissue), "
                                     "inclusion (a region at a known place)")
    substeps: int = setting(PLANT_SUBSTEPS, "[1, 100]", section="identification", label="Identifier substeps",
                            help="XPBD substeps of the copies (the plant's: a truncated solve is a softer material, "
                                 "which the fit would take into E)")
    iterations: int = setting(PLANT_ITERATIONS, "[1, 200]", section="identification", label="Identifier iterations",
                              help="XPBD sweeps per substep of the copies")
    position_noise: float = setting(0.0005, "(0, 0.05]", unit="m", display="mm", section="identification",
                                    label="Tracking noise", help="sigma of a tracked point's coordinate")
    force_noise: float = setting(0.02, "(0, 10]", unit="N", section="identification", label="Force noise",
                                 help="sigma of a gripper force component (plus force_noise_rel x |F|)")
    force_noise_rel: float = setting(0.02, "[0, 1]", section="identification",
                                     help="relative part of the force noise")
    prior_std: float = setting(float(np.log(3.0)), "(0, 5]", section="identification",
                               help="sigma of the prior in log-parameter (log 3: within 1/3-3x at 1 sigma)")
    process_std: float = setting(0.02, "[0, 1]", section="identification",
                                 help="random walk per iteration in log-parameter: how fast a change is followed")
    fd_step: float = setting(0.15, "(0, 0.5]", section="identification",
                             help="finite-difference step in log-parameter (wide enough to step over the small "
                                  "jumps of the patch's one-step response)")
    gauss_newton_iterations: int = setting(3, "[1, 10]", section="identification",
                                           help="replays per update at most: linearized again at the new "
                                                "estimate while it moves by more than 2% (an iterated EKF)")
    probe_copies: int = setting(2, "[0, 4]", section="identification",
                                help="hypotheses that replay the step with the estimate moved by probe_step: what such "
                                     "an imperceptible change moves (a node at a contact or buckling bifurcation) "
                                     "is weighted as model error (0: off)")
    probe_step: float = setting(1e-4, "(0, 0.01]", section="identification",
                                help="the probes' step in log-parameter (a smooth response moves by ~1e-4 of its "
                                     "finite-difference change; a chaotic one by as much as it likes)")
    step_limit: float = setting(0.5, "> 0", section="identification",
                                help="largest change of a log-parameter per update (a trust region)")
    factor_range: float = setting(20.0, "(1, 1000]", section="identification",
                                  help="estimates stay within [1/r, r] x their prior (E) or nominal (factors)")
    observe: str = setting("surface", choices=OBSERVE, section="identification",
                           help="tracked points: the tissue's surface nodes (as a stereo camera sees features), or "
                                "every free tissue node")
    # fmt: on

    def __post_init__(self) -> None:
        validate(self, "IdentifyConfig")


@dataclass
class Observation:
    """What a robot measures after a control step: ``positions`` (O, 3) m of the identifier's tracked points
    (``Identifier.observed_nodes``) and ``force`` (G, 3) N, the tissue's reaction on each gripper."""

    positions: np.ndarray
    force: np.ndarray


@dataclass
class Estimate:
    """The current estimate: ``values`` (Pa for ``youngs_modulus``, factors on the nominal for the others),
    ``std`` (1 sigma, same units, from the log-normal posterior), ``updates`` (how many steps were fitted),
    ``innovation`` (RMS of the noise-scaled residual of the last update before it: about 1 once the model fits)."""

    values: dict[str, float]
    std: dict[str, float]
    updates: int = 0
    innovation: float = float("nan")
    history: list[dict[str, float]] = field(default_factory=list)


def _probe_offsets(copies: int, n: int) -> np.ndarray:
    """(copies, n): the probes' moves of every log-parameter, in probe steps: +1, -1, +2, -2, ..."""
    k = np.arange(copies)
    return np.repeat(((k // 2 + 1) * np.where(k % 2 == 0, 1.0, -1.0))[:, None], n, axis=1)


class _Replay:
    """Hypotheses ``h0..h1`` of the replay: R worlds of the base model that differ in E (``copies`` False), or R
    copies in one world that differ in their stiffness field (``control.replicas``); their solver, state and
    gripper targets."""

    def __init__(self, base: Model, bounds: tuple[int, int], copies: bool, youngs: float, substeps: int,
                 iterations: int) -> None:  # fmt: skip
        self.h0, self.h1 = bounds
        R = self.h1 - self.h0
        self.rep = Replicas(base, R) if copies else None
        self.model = self.rep.model if copies else base.with_material(youngs_modulus=np.full(R, youngs))
        self.state = make_state(self.model, 1 if copies else R)
        # the default schedule: on CUDA the fused one (a world or a few copies per thread block)
        self.solver = XPBDSolver(self.model, substeps=substeps, iterations=iterations)
        self.control = Control(wp.zeros(self.state.gripper_positions.shape, dtype=wp.vec3, device=base.device))
        self.N, self.G = base.num_nodes, base.num_grippers

    def __call__(self, prev: State, command: np.ndarray, youngs: np.ndarray, fields: np.ndarray | None,
                 dt: float) -> tuple[np.ndarray, np.ndarray]:  # fmt: skip
        """From the one-world base state ``prev``, one step of ``dt`` s toward gripper targets ``command`` (G, 3)
        float32 m with every hypothesis's E ``youngs`` (R_all,) Pa, or (copies) its field ``fields`` (R_all, T)
        in base tet order: this chunk's node positions (R, N, 3) m and gripper forces (R, G, 3) N."""
        R, part = self.h1 - self.h0, slice(self.h0, self.h1)
        if self.rep is None:
            self.model.youngs_modulus.assign(np.asarray(youngs[part], np.float32))
            reset_worlds(prev, self.state)
            self.control.gripper_targets.assign(np.tile(command, (R, 1, 1)))
        else:
            self.rep.set_tet_scale(fields[part])
            self.rep.tile(prev, self.state)
            self.control.gripper_targets.assign(np.tile(command, (R, 1))[None])
        self.solver.step(self.state, self.state, self.control, dt)
        force = self.solver.compute_diagnostics(self.state).gripper_force.numpy()
        x = self.state.positions.numpy().reshape(R, self.N, 3)  # worlds or copies, hypothesis-major either way
        f = force[:, : self.G] if self.rep is None else force[0, : R * self.G].reshape(R, self.G, 3)
        return x, f


# ---------------------------------------------------------------------------------------------------- identifier
class Identifier:
    """Online identification of tissue stiffness from observed motion and gripper force (module docstring).

    Args:
        scene: the scene as the controller knows it (nominal material, the plant's grasp; no inclusion).
        config: settings. prior_youngs_modulus: the prior E (Pa), default the scene's.
        inclusion: ``(center (3,) m, radius m)`` of a region whose stiffness factor is estimated, or None.
        dt: the control step, s (the plant's). device: Warp device of the plant's state.

    Use: ``remember(plant.state)`` before the plant steps, then ``update(command, observation)`` after it
    (``observe`` builds an observation from the plant); ``apply(mppi)`` hands the estimate to the predictor.
    """

    def __init__(
        self,
        scene: Scene,
        config: IdentifyConfig | None = None,
        *,
        prior_youngs_modulus: float | None = None,
        inclusion: tuple[np.ndarray, float] | None = None,
        dt: float = 0.1,
        device: str = "cpu",
    ) -> None:
        self.config = cfg = config or IdentifyConfig()
        self.scene, self.device, self.dt = scene, device, float(dt)
        T = len(scene.mesh.tets)
        self._nominal_scale = np.ones(T) if scene.tet_stiffness_scale is None else np.asarray(
            scene.tet_stiffness_scale, float)  # fmt: skip
        masks: dict[str, np.ndarray] = {}
        for name in cfg.parameters:
            if name == "attachment":
                m = attachment_mask(scene)
                if m.any():
                    masks[name] = m
            elif name == "inclusion":
                if inclusion is None:
                    raise ValueError("IdentifyConfig.parameters has 'inclusion' but no inclusion region was given")
                masks[name] = inclusion_mask(scene, *inclusion)
            else:
                masks[name] = np.ones(T, bool)
        self.names = list(masks)
        self._masks = np.array([masks[n] for n in self.names], float)  # (n, T) mesh order
        self.E0 = float(scene.material.youngs_modulus)
        prior_E = self.E0 if prior_youngs_modulus is None else float(prior_youngs_modulus)
        if not prior_E > 0:
            raise ValueError(f"prior_youngs_modulus must be > 0 Pa, got {prior_youngs_modulus}")
        n = len(self.names)
        self._prior = np.array([np.log(prior_E / self.E0) if k == "youngs_modulus" else 0.0 for k in self.names])
        self.theta = self._prior.copy()
        self.P = np.eye(n) * cfg.prior_std**2
        lo, hi = 1.0 / cfg.factor_range, cfg.factor_range
        self._lo, self._hi = np.full(n, np.log(lo)), np.full(n, np.log(hi))  # factors on the nominal
        if "youngs_modulus" in self.names:  # E's bounds around the prior, which may be far from the nominal
            k = self.names.index("youngs_modulus")
            self._lo[k], self._hi[k] = self._prior[k] + np.log(lo), self._prior[k] + np.log(hi)

        self.base = scene.build(device=device)  # the plant's physics: gravity, the scene's colouring
        self._order = model_tet_order(self.base, scene.mesh.tets)  # base model tet i = mesh tet order[i]
        R = 1 + n + cfg.probe_copies
        # E alone: the hypotheses differ in E only, which is per world, so they are R worlds of the base model
        # (on CUDA one thread block each, side by side; on the CPU the step splits the worlds over the cores);
        # otherwise R copies in one world (control.replicas), on the CPU in one chunk of copies per core
        copies = self.names != ["youngs_modulus"]
        bounds = copy_chunks(R, device) if copies else [(0, R)]
        self._replays = [_Replay(self.base, b, copies, self.E0, cfg.substeps, cfg.iterations) for b in bounds]
        self.replicas = [r.rep for r in self._replays] if copies else None
        self.hypotheses = R
        self._prev = make_state(self.base, 1)
        self._has_prev = False
        self.observed_nodes = self._observed_nodes()
        self.updates = 0
        self.innovation = float("nan")
        self.history: list[dict[str, float]] = []
        self.last_prediction: dict[str, np.ndarray] = {}
        self.last_spread: dict[str, np.ndarray] = {}  # the probes' spread at the last update (update())

    # ------------------------------------------------------------------ observation model
    def _observed_nodes(self) -> np.ndarray:
        """(O,) base node indices of the tracked points: free tissue nodes (on the surface for "surface")."""
        from sim.mesh import surface_nodes

        sc, m = self.scene, self.base
        nodes = surface_nodes(sc.mesh.tets) if self.config.observe == "surface" else np.arange(m.num_nodes)
        if sc.tissue_nodes is not None:
            nodes = np.intersect1d(nodes, sc.tissue_nodes)
        held = np.concatenate([m.fixed_np, m.grasp_node_np])
        return np.setdiff1d(nodes, held).astype(int)

    def observe(self, positions: np.ndarray, force: np.ndarray, rng: np.random.Generator | None = None,
                position_noise: float = 0.0, force_noise: float = 0.0) -> Observation:  # fmt: skip
        """An observation of the plant from its node positions (N, 3) m and gripper forces (G, 3) N, with
        Gaussian noise of ``position_noise`` m per coordinate and ``force_noise`` N per force component."""
        y = np.asarray(positions, float)[self.observed_nodes].copy()
        f = np.asarray(force, float).reshape(-1, 3).copy()
        if rng is not None and position_noise > 0:
            y += rng.normal(0.0, position_noise, y.shape)
        if rng is not None and force_noise > 0:
            f += rng.normal(0.0, force_noise, f.shape)
        return Observation(positions=y, force=f)

    # ------------------------------------------------------------------ the estimate
    def tet_scale(self, theta: np.ndarray | None = None) -> np.ndarray:
        """(T,) mesh order: the stiffness field E(t) / E_nominal of ``theta`` (default the estimate)."""
        theta = self.theta if theta is None else np.asarray(theta, float)
        return self._nominal_scale * np.exp(theta @ self._masks)

    @property
    def youngs_modulus(self) -> float:
        """Estimated E, Pa (the nominal E if E is not estimated)."""
        if "youngs_modulus" not in self.names:
            return self.E0
        return float(self.E0 * np.exp(self.theta[self.names.index("youngs_modulus")]))

    def predictor_scale(self) -> np.ndarray:
        """(T,) mesh order: the per-tet factor on the estimated E (the estimated field without E itself)."""
        theta = self.theta.copy()
        if "youngs_modulus" in self.names:
            theta[self.names.index("youngs_modulus")] = 0.0
        return self.tet_scale(theta)

    def estimate(self) -> Estimate:
        std = np.sqrt(np.clip(np.diag(self.P), 0.0, None))
        values, sd = {}, {}
        for k, name in enumerate(self.names):
            scale = self.E0 if name == "youngs_modulus" else 1.0
            v = scale * np.exp(self.theta[k])
            values[name] = float(v)
            sd[name] = float(v * np.sqrt(np.expm1(std[k] ** 2)))  # log-normal standard deviation
        return Estimate(values=values, std=sd, updates=self.updates, innovation=self.innovation,
                        history=list(self.history))  # fmt: skip

    def reset(self, prior_youngs_modulus: float | None = None) -> None:
        """Back to the prior (optionally a new prior E, Pa); forgets the remembered state."""
        if prior_youngs_modulus is not None and "youngs_modulus" in self.names:
            k = self.names.index("youngs_modulus")
            self._prior[k] = np.log(float(prior_youngs_modulus) / self.E0)
        self.theta = self._prior.copy()
        self.P = np.eye(len(self.names)) * self.config.prior_std**2
        self.updates, self.innovation, self.history, self._has_prev = 0, float("nan"), [], False

    # ------------------------------------------------------------------ the loop
    def remember(self, plant_state: State) -> None:
        """Keep the plant's state before its step (world 0), on the device."""
        copy_world(plant_state, self._prev)
        self._has_prev = True

    def predict(self, command: np.ndarray, thetas: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Replay the remembered step with the gripper ``command`` (G, 3) m for R parameter vectors ``thetas``
        (R, n): predicted tracked positions (R, O, 3) m and gripper forces (R, G, 3) N."""
        R, G = self.hypotheses, self.base.num_grippers
        thetas = np.asarray(thetas, float).reshape(R, -1)
        cmd = np.asarray(command, np.float32).reshape(G, 3)
        # E alone: tet_scale(theta) is the nominal field times exp(theta), i.e. E0 exp(theta)
        youngs = self.E0 * np.exp(thetas[:, 0])
        fields = None if self.replicas is None else np.stack([self.tet_scale(t)[self._order] for t in thetas])
        replay = lambda r: r(self._prev, cmd, youngs, fields, self.dt)
        replayed = in_parallel(self._replays, replay, ("identify", "replay"))
        x = np.concatenate([y for y, _ in replayed])
        f = np.concatenate([f for _, f in replayed])
        return x[:, self.observed_nodes].astype(np.float64), f.astype(np.float64)

    def update(self, command: np.ndarray, observation: Observation) -> Estimate:
        """Fit the step the plant took from the remembered state under ``command`` (G, 3) m to ``observation``;
        returns the new estimate. Without a remembered state the estimate is returned unchanged.

        An iterated EKF update: Gauss-Newton on the prior and this step's observations, the replay linearized
        again at the new estimate while it moves by more than ``RELINEARIZE_TOL`` (at most
        ``gauss_newton_iterations`` replays). One linearization lands short from above: the force grows as
        exp(theta), so a secant step from 2.5x covers about two thirds of log 2.5, and the posterior would
        shrink as if it had landed."""
        if not self._has_prev:
            return self.estimate()
        cfg = self.config
        z_y = np.asarray(observation.positions, float).reshape(-1, 3)
        z_f = np.asarray(observation.force, float).reshape(-1, 3)
        prior = self.theta
        P_prior_inv = np.linalg.inv(self.P + np.eye(len(prior)) * cfg.process_std**2)
        lin = prior
        for k in range(cfg.gauss_newton_iterations):
            r, H, replayed = self._linearize(command, lin, z_y, z_f)
            if k == 0:
                self.innovation = float(np.sqrt(np.mean(r**2)))
                self.last_prediction = replayed
            P = np.linalg.inv(P_prior_inv + H.T @ H)
            raw = P @ (H.T @ (r + H @ (lin - prior)))  # the step from the prior mean
            theta = np.clip(prior + np.clip(raw, -cfg.step_limit, cfg.step_limit), self._lo, self._hi)
            moved, lin = np.abs(theta - lin).max(), theta
            if moved < RELINEARIZE_TOL:
                break
        # a step cut short by the trust region or the bounds leaves the rest of the way uncertain
        self.P = P + np.diag((prior + raw - theta) ** 2)
        self.theta = theta
        self.updates += 1
        self._has_prev = False
        est = self.estimate()
        self.history.append({**est.values, **{f"{k}_std": v for k, v in est.std.items()}})
        return est

    def _linearize(self, command: np.ndarray, theta: np.ndarray, z_y: np.ndarray, z_f: np.ndarray):
        """The noise-scaled residual r (m,) of the observation (``z_y`` (O, 3) m, ``z_f`` (G, 3) N) at ``theta``,
        its Jacobian H (m, n) by finite differences, and the replay at ``theta`` (tracked positions, forces), from
        one replay of the remembered step."""
        cfg = self.config
        n = len(self.names)
        thetas = np.tile(theta, (self.hypotheses, 1))
        thetas[1 : n + 1] += np.eye(n) * cfg.fd_step
        thetas[n + 1 :] += cfg.probe_step * _probe_offsets(cfg.probe_copies, n)
        y, f = self.predict(command, thetas)
        if z_y.shape != y.shape[1:] or z_f.shape != f.shape[1:]:
            raise ValueError(f"observation shapes {z_y.shape} / {z_f.shape} do not match the identifier's "
                             f"{y.shape[1:]} tracked points / {f.shape[1:]} gripper forces")  # fmt: skip
        sig_f = cfg.force_noise + cfg.force_noise_rel * np.linalg.norm(z_f, axis=1, keepdims=True)  # (G, 1)
        # the probes' spread: the part of the one-step response that no stiffness can predict (model error)
        spread_y = np.abs(y[n + 1 :] - y[0]).max(axis=0, initial=0.0)  # (O, 3) m
        spread_f = np.abs(f[n + 1 :] - f[0]).max(axis=0, initial=0.0)  # (G, 3) N
        sig_y = np.hypot(cfg.position_noise, spread_y)
        sig_f = np.hypot(sig_f, spread_f)
        if cfg.probe_copies:  # moved far more than a smooth response would: its finite difference is no slope
            scale = cfg.probe_step * ((cfg.probe_copies + 1) // 2) / cfg.fd_step
            smooth_y = np.abs(y[1 : n + 1] - y[0]).max(axis=0) * scale
            sig_y[spread_y > CHAOS_RATIO * smooth_y + CHAOS_FLOOR] = np.inf
        self.last_spread = {"positions": spread_y, "force": spread_f}
        pred = np.concatenate([(y[: n + 1] / sig_y).reshape(n + 1, -1),
                               (f[: n + 1] / sig_f).reshape(n + 1, -1)], axis=1)  # fmt: skip
        z = np.concatenate([(z_y / sig_y).ravel(), (z_f / sig_f).ravel()])
        return z - pred[0], ((pred[1:] - pred[0]) / cfg.fd_step).T, {"positions": y[0], "force": f[0]}

    # ------------------------------------------------------------------ the predictor
    def apply(self, mppi) -> None:
        """Hand the estimate to an ``MPPI`` controller: its predictor's E and per-tet stiffness field."""
        mppi.set_material(youngs_modulus=self.youngs_modulus, tet_scale=self.predictor_scale())
