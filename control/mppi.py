"""MPPI (eqs. 11-14) with the tissue simulator as its predictive model, every step on the device.

One iteration (``MPPI.command``): reset the M predictor worlds to the plant state, sample M perturbed
control sequences over the horizon H, roll them out through the batched XPBD solver while
accumulating each world's cost (tracking, control rate, terminal, strain and force penalties),
compute the importance weights, update the nominal sequence, emit its first control and shift it.
Only the command (G, 3) and a few scalars come back to the host. On CUDA the iteration is captured
once as a CUDA graph and replayed.

Controls are gripper displacements per control step (m). Branches (plain vs improved) are settled in
``__init__``; ``MPPIConfig.plain()`` is eqs. (11)-(14) exactly.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass

import numpy as np
import warp as wp

from control import kernels as K
from control.settings import setting, validate
from control.task import Task
from control.weights import launch_importance_weights
from sim.mesh import COLOURINGS
from sim.peaks import WorldPeaks
from sim.points import EmbeddedPoints
from sim.scenes import Scene
from sim.solver import XPBDSolver, reset_worlds, rest_at_state, with_own_rest_shape
from sim.solver_gpu import choose_colour_cap, colour_plan
from sim.types import Control, State, make_state

SHIFT_FILLS = ("last", "zero")
# safety filter (kernels.update_sensitivity): strain / force rates are learnt from steps of at least this fraction
# of the rate limit (smaller ones mostly show the plant's own drift, learnt as the additive part, whose floor is
# this fraction of the limit)
MIN_MEASURED_STEP = 0.25
MIN_DRIFT = 0.005


def same_tets(tet: np.ndarray, tets_from: np.ndarray, tets_to: np.ndarray) -> np.ndarray:
    """(P,) int: the indices in ``tets_to`` (T, 4) of the tets ``tets_from[tet]``, the same mesh in another colour
    order (each tet's node tuple is kept by the colouring, only the rows move)."""
    if np.array_equal(tets_from, tets_to):
        return np.asarray(tet, int)
    row = {tuple(t): i for i, t in enumerate(np.asarray(tets_to).tolist())}
    return np.array([row[tuple(t)] for t in np.asarray(tets_from)[np.asarray(tet, int)].tolist()], int)


PLANT_PEAK_LANES = 256  # lanes of the plant's one-world safety peaks on CUDA (the most at any register count)


@dataclass
class MPPIConfig:
    """MPPI settings (SI: lengths in m, times in s); each field's unit, bounds and meaning are its ``setting``
    (``control.settings.describe(MPPIConfig)``), checked on construction.

    CPU defaults (this class's defaults) are chosen for a responsive interactive run on a 2-core CPU;
    ``MPPIConfig.gpu()`` gives the paper's M = 300, H = 10 (with ESS 0.05 M for that horizon).
    """

    # fmt: off
    rollouts: int = setting(32, "[2, 100000]", section="controller", label="Rollouts M", step=1,
                            help="sampled control sequences per iteration")
    horizon: int = setting(6, "[1, 200]", section="controller", label="Horizon", step=1,
                           help="H = Np control steps per rollout (Nc = 1)")
    dt: float = setting(0.1, "(0, 1]", unit="s", section="controller", label="Control step",
                        help="one control step; the plant steps the same")
    temperature: float = setting(10.0, "> 0", section="controller", label="Temperature", step=0.1,
                                 help="lambda of eq. (13), in cost units, while the temperature is not adaptive")
    adaptive_temperature: bool = setting(True, section="controller", label="Adaptive temperature",
                                         help="choose lambda each iteration so that the effective sample size is "
                                              "ess_fraction x M (normalised by the cost spread)")
    ess_fraction: float = setting(0.15, "(0, 1]", section="controller", label="Effective sample size / M",
                                  help="target of the adaptive temperature")
    # 0.4 mm: at 1.2 mm (the CPU's default before) MPPI wandered around goals a user sets on the liver (near-s0-t000:
    # 6 -> 3.2 -> 5 mm and stalled where the plan predicted 0.1 mm; at 0.4 mm reached in 5 iterations) and stalled
    # at the strain limit on the triangulation and 4 of 40 patch runs (2-core CPU, a247c1e)
    noise_std: float = setting(0.0004, "[0, 0.05]", unit="m", display="mm", section="controller", label="Noise",
                               step=0.05, help="sigma of the perturbation per axis and control step")
    noise_beta: float = setting(0.7, "[0, 1)", section="controller", label="Noise correlation",
                                help="AR(1) time correlation of the noise (0: i.i.d. as in the paper)")
    zero_sample: bool = setting(True, section="controller", label="Nominal sample",
                                help="rollout 0 is the nominal sequence itself")
    shift_fill: str = setting("last", choices=SHIFT_FILLS,
                              help="after the shift the last control is repeated (last) or zeroed (zero)")
    rate_limit: float = setting(0.0025, "(0, 0.05]", unit="m", display="mm", section="controller",
                                label="Rate limit", step=0.1, help="largest gripper motion per control step")
    substeps: int = setting(2, "[1, 100]", section="predictor", label="Predictor substeps",
                            help="XPBD substeps per control step of the predictor")
    iterations: int = setting(2, "[1, 200]", section="predictor", label="Predictor iterations",
                              help="XPBD sweeps per substep of the predictor")
    stiffness_scale: float = setting(0.7, "[0.05, 20]", section="predictor", label="Predictor mismatch", step=0.05,
                                     help="predictor stiffness / plant stiffness (model-plant mismatch)")
    seed: int = setting(0, "[0, 2147483648)", section="run", label="Seed", step=1, help="seed of the sampling noise")
    safety: bool = setting(True, help="evaluate the strain and force penalties in the rollouts")
    gravity: bool = setting(True, help="the predictor simulates gravity (off: a lighter model; with rest_at_plant "
                                       "the rollouts have none, and this sets only the measured gripper force's "
                                       "weight term)")
    strain_correction: float = setting(0.5, "[0, 1]", help="rate of the online estimate of the predictor's strain "
                                       "over-estimate (0: off; needs zero_sample), kernels.update_strain_bias")
    integral_gain: float = setting(0.3, "[0, 1]", help="integral action on the goals against the steady offset of "
                                   "a mismatched model (0: off), kernels.integrate_goal_offset")
    drift_correction: bool = setting(True, help="the last rollout holds the grippers still; every rollout's "
                                     "targets, strain and force are taken relative to it and added to the plant's "
                                     "measured values (removes the predictor's free drift)")
    integral_radius: float = setting(0.006, "> 0", unit="m", help="the integral acts within this distance of a goal")
    integral_cap: float = setting(0.006, ">= 0", unit="m", help="largest goal offset of the integral action")
    safety_filter: bool = setting(True, help="scale the applied control back so that the plant's measured strain "
                                  "and gripper force approach their limits at most geometrically (a discrete-time "
                                  "barrier on the measured rates, kernels.safety_filter)")
    filter_rate: float = setting(0.5, "(0, 1]", help="the fraction of the remaining margin one step may use")
    sensitivity_memory: float = setting(0.98, "[0, 1]", help="per-iteration forgetting of the measured rate bound "
                                        "(kernels.update_sensitivity)")
    colouring: str = setting("dsatur", choices=COLOURINGS, help="the predictor's Gauss-Seidel colouring (the "
                             "plant keeps its scene's); every colour is one barrier phase of the fused GPU solver")
    max_colour_size: int | None = setting(64, ">= 1", optional=True, help="at most this many tets and attachments "
                                          "per predictor colour (None: no cap); the fused solver gives a world one "
                                          "lane per element of a colour, so 64 puts a liver world in two warps")
    colour_cap_auto: bool = setting(False, help="choose the predictor's colour cap from the mesh and M "
                                    "(sim.solver_gpu.choose_colour_cap: the fewest waves x colours on the card) "
                                    "instead of max_colour_size; the GPU default")
    plan_seed: bool = setting(True, section="controller", label="Start along the plan",
                              help="a run starts its nominal sequence along the reach check's planned gripper travel "
                                   "(MPPI.seed_nominal; off: from zero controls, as the paper)")
    rest_at_plant: bool = setting(True, help="every iteration the predictor's rest shape is the plant's current "
                                  "state, with no gravity (the plant's state carries it): the rollouts see only "
                                  "what the controls change; off: the paper's predictor on its original rest shape")
    peaks_in_step: bool = setting(False, help="the fused schedule computes the rollouts' safety peaks at the end of "
                                  "its step, from shared memory (off: a launch of their own after every step; on in "
                                  "MPPIConfig.gpu(): 1-1.5% faster on an H200)")
    peaks_block_dim: int | None = setting(None, ">= 1", optional=True, help="lanes per world of the rollouts' "
                                          "safety peaks in their own launch (sim.peaks; None: "
                                          "sim.peaks.default_block_dim)")
    use_cuda_graph: bool | None = setting(None, kind=bool, optional=True,
                                          help="capture the iteration as a CUDA graph (None: on CUDA)")
    # fmt: on

    def __post_init__(self) -> None:
        validate(self, "MPPIConfig")

    @classmethod
    def gpu(cls, **kw) -> MPPIConfig:
        """The paper's budget (M = 300, Np = 10) for a GPU, an effective sample size of 0.05 M = 15 samples
        (measured: bench/results/controller_sweep/h100-28d38dd.md) and a predictor of 1 substep x 2 sweeps: on the
        fine liver 2 x 2 took 6.59 / 12.4 / 52.9 ms per iteration at M = 300 / 700 / 4096 on an H100 and 1 x 2 takes
        4.14 / 7.63 / 31.2, with the same success on CUDA (patch 200/200 and 40/40, liver-fine 20/20,
        triangulation-fine 5/5: bench/results/gpu_suite/h100-da929e8.md). The safety peaks in the fused step's
        epilogue: 3.94 against 4.00 ms (fine liver) and 1.58 against 1.60 (coarse) at M = 300 on an H200
        (bench/results/gpu_suite/h200-f00101c.md)."""
        return cls(**{"rollouts": 300, "horizon": 10, "substeps": 1, "ess_fraction": 0.05,
                      "colour_cap_auto": True, "peaks_in_step": True, **kw})  # fmt: skip

    @classmethod
    def for_device(cls, device: str, **kw) -> MPPIConfig:
        return cls.gpu(**kw) if wp.get_device(device).is_cuda else cls(**kw)

    def plain(self) -> MPPIConfig:
        """The same budget with eqs. (11)-(14) exactly: i.i.d. noise, fixed lambda, no nominal sample,
        zero-filled shift, no safety filter, the predictor on its original rest shape, no start along a plan."""
        return dataclasses.replace(
            self, adaptive_temperature=False, noise_beta=0.0, zero_sample=False, shift_fill="zero",
            strain_correction=0.0, integral_gain=0.0, drift_correction=False, safety_filter=False, rest_at_plant=False,
            plan_seed=False,
        )  # fmt: skip


class MPPI:
    """Sampling MPC whose predictor is the batched tissue simulator (M worlds) with its own material.

    Args:
        scene: the scene of the plant (same mesh, grasps and gravity); the predictor's Young's modulus
            is ``config.stiffness_scale x scene.material.youngs_modulus``.
        task: targets, goals, limits and weights.
        config: settings. device: Warp device (the plant state passed to ``command`` must live there).
    """

    def __init__(self, scene: Scene, task: Task, config: MPPIConfig | None = None, *, device: str = "cpu") -> None:
        self.config = cfg = config or MPPIConfig.for_device(device)
        self.scene = scene
        self.task = task
        self.device = device
        self.colour_cap = cfg.max_colour_size
        if cfg.colour_cap_auto:
            attach = np.concatenate([scene.attachments.nodes_a, scene.attachments.nodes_b], axis=1)
            plan = colour_plan(scene.mesh.tets, attach, colouring=cfg.colouring)
            self.colour_cap = choose_colour_cap(plan, cfg.rollouts)
        predictor_scene = dataclasses.replace(scene, colouring=cfg.colouring, max_colour_size=self.colour_cap)
        E = cfg.stiffness_scale * scene.material.youngs_modulus
        # the predictor's material on the original rest shape: the rollouts' strain and gripper force are measured
        # on it (and the drift correction's plant strain); the plant's own model gives the safety filter its
        # strain and force, and the tet order of the task's point_tet
        self._measure_model = predictor_scene.build(device=device, gravity=cfg.gravity).with_material(youngs_modulus=E)
        self._measure_solver = XPBDSolver(
            self._measure_model, substeps=1, iterations=1, peaks_block_dim=cfg.peaks_block_dim
        )
        if cfg.rest_at_plant:
            # rest shape = the plant's state, reset every iteration: no gravity (the plant's state carries it)
            self.model = with_own_rest_shape(predictor_scene.build(device=device, gravity=False).with_material(
                youngs_modulus=E))  # fmt: skip
        else:
            self.model = self._measure_model
        self.solver = XPBDSolver(self.model, substeps=cfg.substeps, iterations=cfg.iterations)
        self._plant_model = scene.build(device=device)
        M, H, G = cfg.rollouts, cfg.horizon, self.model.num_grippers
        if G == 0:
            raise ValueError("the scene has no gripper to control")
        self.num_grippers = G
        lo, hi = (np.asarray(b, float) for b in scene.workspace)
        self._lo, self._hi = wp.vec3(*lo), wp.vec3(*hi)
        self._axis_mask = wp.vec3(1.0, 1.0, 0.0) if scene.planar else wp.vec3(1.0, 1.0, 1.0)
        dev = device
        self.state: State = make_state(self.model, M)
        self._nominal = wp.zeros((H, G), dtype=wp.vec3, device=dev)
        self._eps = wp.zeros((M, H, G), dtype=wp.vec3, device=dev)
        self._targets = wp.zeros((H, M, G), dtype=wp.vec3, device=dev)
        self._controls = [Control(self._targets[t]) for t in range(H)]
        self._cost = wp.zeros(M, dtype=float, device=dev)
        self._weights = wp.zeros(M, dtype=float, device=dev)
        self._stats = wp.zeros(len(K.Stat), dtype=float, device=dev)
        self._peak_strain = wp.zeros(M, dtype=float, device=dev)
        self._peak_force = wp.zeros(M, dtype=float, device=dev)
        self._command = wp.zeros(G, dtype=wp.vec3, device=dev)
        self._last_control = wp.zeros(G, dtype=wp.vec3, device=dev)
        self._counter = wp.zeros(1, dtype=int, device=dev)
        self._strain_bias = wp.zeros(1, dtype=float, device=dev)
        self._predicted_strain = wp.zeros(1, dtype=float, device=dev)
        point_tet = same_tets(task.point_tet, self._plant_model.tets_np, self.model.tets_np)
        self._point_tet = wp.array(point_tet.astype(np.int32), dtype=int, device=dev)
        self._point_weights = wp.array(task.point_weights.astype(np.float32), dtype=wp.vec4, device=dev)
        self._goals = wp.array(task.goals.astype(np.float32), dtype=wp.vec3, device=dev)
        self._goals_eff = wp.array(task.goals.astype(np.float32), dtype=wp.vec3, device=dev)
        self._goal_offset = wp.zeros(task.num_points, dtype=wp.vec3, device=dev)
        self._y_plant = wp.zeros(task.num_points, dtype=wp.vec3, device=dev)
        # what every rollout step leaves for the horizon's cost (K.horizon_cost): the target points (H, M, P) and
        # the worst strain and gripper force (H, M), the fused step writing them at its end
        self._points = EmbeddedPoints(self.model.tets, self._point_tet, self._point_weights)
        self._step_points = wp.zeros((H, M, task.num_points), dtype=wp.vec3, device=dev)
        self._step_strain = wp.zeros((H, M), dtype=float, device=dev)
        self._step_force = wp.zeros((H, M), dtype=float, device=dev)
        self._plant_strain = wp.zeros(2, dtype=float, device=dev)  # [peak strain, peak gripper force N]
        self._plant_peaks = wp.zeros(2, dtype=float, device=dev)  # the same with the plant's material (filter)
        self._plant_strain_views = (self._plant_strain[0:1], self._plant_strain[1:2])  # world_peaks' (1,) outputs
        self._plant_peaks_views = (self._plant_peaks[0:1], self._plant_peaks[1:2])
        # the plant's peaks (predictor's material, plant's): one world, one block for every tet, so the widest block
        self._plant_lanes = PLANT_PEAK_LANES if wp.get_device(dev).is_cuda else None
        self._plant_lists = (self._measure_solver.peak_lists(), WorldPeaks(self._plant_model, self._plant_lanes))
        # [s_prev, f_prev N, L_s 1/m, L_f N/m, c_s, c_f N]
        self._sensitivity = wp.zeros(6, dtype=float, device=dev)
        self._gripper_prev = wp.zeros(G, dtype=wp.vec3, device=dev)
        self._filter_scale = wp.ones(1, dtype=float, device=dev)
        # branches settled here
        self._adaptive = int(cfg.adaptive_temperature)
        self._zero_sample = int(cfg.zero_sample)
        self._fill_last = int(cfg.shift_fill == "last")
        self._ess_target = float(cfg.ess_fraction * M)
        self._hold = M - 1 if cfg.drift_correction else -1
        self._correct_strain = cfg.safety and cfg.zero_sample and cfg.strain_correction > 0 and self._hold < 0
        self._filter = cfg.safety and cfg.safety_filter
        w = task.weights
        self._strain_soft = float(task.strain_margin * task.strain_limit)
        finite_force = np.isfinite(task.force_limit)
        self._force_limit = float(task.force_limit) if finite_force else 1.0
        self._force_soft = float(task.strain_margin * task.force_limit) if finite_force else 1.0
        self._force_weight = float(w.force) if finite_force else 0.0
        self._drift0 = (float(MIN_DRIFT * task.strain_limit), float(MIN_DRIFT * self._force_limit))
        self._sensitivity.assign(np.array([0.0, 0.0, 0.0, 0.0, *self._drift0], np.float32))
        self._use_graph = wp.get_device(dev).is_cuda if cfg.use_cuda_graph is None else bool(cfg.use_cuda_graph)
        if self._use_graph and not wp.get_device(dev).is_cuda:
            raise ValueError("use_cuda_graph needs a CUDA device")
        self._graph = None
        self._graph_key = None
        self._forecast: tuple[State, Control] | None = None  # forecast_force's 2 worlds (command, hold)
        self.iteration = 0
        self.last_iteration_s = float("nan")
        self.last_stats: dict[str, float] = {}

    # ------------------------------------------------------------------ public
    def set_goals(self, goals: np.ndarray) -> None:
        """New goals (P, 3) m for the task's target points (takes effect at the next iteration)."""
        goals = np.asarray(goals, float).reshape(self.task.num_points, 3)
        for k, g in enumerate(goals):
            self.task.set_goal(k, g)
        self._goals.assign(self.task.goals.astype(np.float32))
        self._goal_offset.zero_()

    def set_material(self, youngs_modulus: float | None = None, tet_scale: np.ndarray | None = None) -> None:
        """Give the predictor a Young's modulus (Pa) and/or a per-tet factor on it, ``tet_scale`` (T,) in the scene's
        mesh order (e.g. an identified inclusion), in place: no rebuild, and a captured CUDA graph stays valid. The
        plant's model of the safety filter keeps the plant's material (it stands for the measured strain and force)."""
        from control.replicas import model_tet_order

        models = [self.model] if self.model is self._measure_model else [self.model, self._measure_model]
        for m in models:
            if youngs_modulus is not None:
                if not youngs_modulus > 0:
                    raise ValueError(f"youngs_modulus must be > 0 Pa, got {youngs_modulus}")
                m.youngs_modulus.fill_(float(youngs_modulus))
            if tet_scale is not None:
                scale = np.asarray(tet_scale, float).reshape(-1)
                if scale.shape != (m.num_tets,) or not np.all(scale > 0):
                    raise ValueError(f"tet_scale must be ({m.num_tets},) factors > 0, got shape {scale.shape}")
                m.tet_stiffness_scale.assign(scale[model_tet_order(m, self.scene.mesh.tets)].astype(np.float32))

    def forecast_force(self, plant_state: State, command: np.ndarray) -> float:
        """The controller's forecast of the largest gripper force (N) one control step after ``plant_state`` under
        ``command`` (G, 3) m, computed as the rollouts compute it: the predictor's material on the plant's state plus
        the change the command makes against holding still (drift correction; without it, the rollout's own force).
        Call it after ``command(plant_state)`` (the predictor's rest shape is then that state's)."""
        G = self.num_grippers
        if self._forecast is None:
            self._forecast = (make_state(self.model, 2), Control(wp.zeros((2, G), dtype=wp.vec3, device=self.device)))
        st, ctrl = self._forecast
        reset_worlds(plant_state, st)
        hold = plant_state.gripper_positions.numpy()[0, :G]
        ctrl.gripper_targets.assign(np.stack([np.asarray(command, np.float32).reshape(G, 3), hold]))
        self.solver.step(st, st, ctrl, self.config.dt)
        f = np.linalg.norm(self._measure_solver.compute_diagnostics(st).gripper_force.numpy()[:, :G], axis=2).max(1)
        if self._hold < 0:
            return float(f[0])
        base = self._measure_solver.compute_diagnostics(plant_state).gripper_force.numpy()[0, :G]
        return float(np.linalg.norm(base, axis=1).max() + max(f[0] - f[1], 0.0))

    def reset(self) -> None:
        """Forget the nominal sequence (zero controls) and restart the noise stream."""
        self._nominal.zero_()
        self._last_control.zero_()
        self._counter.zero_()
        self._strain_bias.zero_()
        self._goal_offset.zero_()
        self._sensitivity.assign(np.array([0.0, 0.0, 0.0, 0.0, *self._drift0], np.float32))
        self._filter_scale.fill_(1.0)
        self.iteration = 0

    def seed_nominal(self, travel: np.ndarray) -> None:
        """Start the nominal sequence along a planned gripper travel ``travel`` (G, 3) m (the reach check's plan,
        ``control.grasp_servo``): steps at the rate limit toward it, then holding still. Without it the first
        iterations search for the direction with noise alone (on 25 user-like liver-fine goals the median
        iterations fell from 8 and 5 to 4 and 3 with it, one H100)."""
        H, G = self._nominal.shape
        left = np.asarray(travel, float).reshape(G, 3).copy()
        u = np.zeros((H, G, 3))
        for t in range(H):
            n = float(np.linalg.norm(left, axis=1).max())
            if n < 1e-9:
                break
            u[t] = left * min(1.0, self.config.rate_limit / n)
            left -= u[t]
        self._nominal.assign(u.astype(np.float32))

    def nominal(self) -> np.ndarray:
        """(H, G, 3) m: the current nominal displacement sequence (after the last shift)."""
        return self._nominal.numpy().astype(np.float64)

    def weights(self) -> np.ndarray:
        """(M,) importance weights of the last iteration."""
        return self._weights.numpy().astype(np.float64)

    def costs(self) -> np.ndarray:
        """(M,) accumulated rollout costs of the last iteration."""
        return self._cost.numpy().astype(np.float64)

    def command(self, plant_state: State) -> np.ndarray:
        """One MPPI iteration from ``plant_state`` (world 0); returns absolute gripper targets (G, 3) m."""
        t0 = time.perf_counter()
        if self._use_graph:
            key = (plant_state.positions.ptr, plant_state.velocities.ptr, plant_state.gripper_positions.ptr)
            if self._graph is None or key != self._graph_key:
                if self.iteration == 0 and self._graph is None:
                    self._iterate(plant_state)  # warm-up: loads every kernel module before capture
                    return self._finish(t0)
                with wp.ScopedCapture(device=self.device) as capture:
                    self._iterate(plant_state)
                self._graph, self._graph_key = capture.graph, key
            wp.capture_launch(self._graph)
        else:
            self._iterate(plant_state)
        return self._finish(t0)

    # ------------------------------------------------------------------ the iteration
    def _finish(self, t0: float) -> np.ndarray:
        cmd = self._command.numpy()[: self.num_grippers].astype(np.float64)
        s = self._stats.numpy()
        self.last_iteration_s = time.perf_counter() - t0
        self.iteration += 1
        self.last_stats = {
            "cost_min": float(s[K.Stat.COST_MIN]), "cost_mean": float(s[K.Stat.COST_MEAN]),
            "temperature": float(s[K.Stat.TEMPERATURE]), "ess": float(s[K.Stat.ESS]),
            "invalid_rollouts": float(s[K.Stat.INVALID_ROLLOUTS]), "cost_sample0": float(s[K.Stat.COST_SAMPLE0]),
            "strain_bias": float(self._strain_bias.numpy()[0]) if self._correct_strain else 0.0,
            "filter_scale": float(s[K.Stat.FILTER_SCALE]) if self._filter else 1.0,
            "strain_rate_bound": float(s[K.Stat.STRAIN_RATE_BOUND]),
            "iteration_s": self.last_iteration_s,
        }  # fmt: skip
        return cmd

    def _iterate(self, plant_state: State) -> None:
        """The whole iteration as launches on preallocated buffers (no host sync: capturable)."""
        cfg, task, dev = self.config, self.task, self.device
        w = task.weights
        M, H, G, P = cfg.rollouts, cfg.horizon, self.num_grippers, task.num_points
        self._cost.zero_()
        self._peak_strain.fill_(-1.0e30)
        self._peak_force.zero_()
        reset_worlds(plant_state, self.state)
        if cfg.rest_at_plant:
            rest_at_state(self.model, self._measure_model, plant_state)
        wp.launch(
            K.integrate_goal_offset, dim=P,
            inputs=[self.model.tets, self._point_tet, self._point_weights, float(cfg.integral_gain),
                    float(cfg.integral_radius), float(cfg.integral_cap), self._goals, plant_state.positions],
            outputs=[self._goal_offset, self._goals_eff, self._y_plant], device=dev,
        )  # fmt: skip
        # the plant's peak strain and gripper force now, [strain, force N], each in one launch (world_peaks: the max
        # of compute_diagnostics' safety strain and gripper force, without its per-tet fields)
        if self._hold >= 0 and cfg.safety:
            self._plant_lists[0].launch(plant_state.positions, *self._plant_strain_views, block_dim=self._plant_lanes)
        if self._filter:
            self._plant_lists[1].launch(plant_state.positions, *self._plant_peaks_views)
            wp.launch(
                K.update_sensitivity, dim=1,
                inputs=[float(MIN_MEASURED_STEP * cfg.rate_limit), float(cfg.sensitivity_memory), *self._drift0,
                        self._plant_peaks, plant_state.gripper_positions, self._counter],
                outputs=[self._sensitivity, self._gripper_prev], device=dev,
            )  # fmt: skip
        if self._correct_strain:
            plant_strain = self._measure_solver.compute_diagnostics(plant_state).safety_strain
            wp.launch(
                K.update_strain_bias, dim=1,
                inputs=[float(cfg.strain_correction), plant_strain, self._predicted_strain, self._counter],
                outputs=[self._strain_bias], device=dev,
            )  # fmt: skip
        wp.launch(
            K.sample_controls, dim=(M, G),
            inputs=[self._lo, self._hi, self._axis_mask, int(cfg.seed), float(cfg.noise_std), float(cfg.noise_beta),
                    float(cfg.rate_limit), self._zero_sample, self._hold, float(w.control_rate), float(w.smoothness),
                    self._counter, self._nominal, self._last_control, plant_state.gripper_positions],
            outputs=[self._eps, self._targets, self._cost], device=dev,
        )  # fmt: skip
        # the rollouts' safety peaks after every step, measured on the original rest shape, and the target points
        # (the fused schedule computes both in its step's epilogue); the costs from them after the horizon
        lists = self._measure_solver.peak_lists() if cfg.safety else None
        for t in range(H):
            peaks = (lists, self._step_strain[t], self._step_force[t]) if cfg.safety else None
            in_step = peaks if cfg.peaks_in_step else None
            self.solver.step(self.state, self.state, self._controls[t], cfg.dt, peaks=in_step,
                             points=(self._points, self._step_points[t]))  # fmt: skip
            if peaks and in_step is None:
                lists.launch(self.state.positions, *peaks[1:])
        wp.launch(
            K.horizon_cost, dim=M,
            inputs=[float(w.tracking), float(w.terminal), self._hold, int(cfg.safety), self._strain_soft,
                    float(task.strain_limit), float(w.strain), self._force_soft, self._force_limit, self._force_weight,
                    float(w.hard_penalty), int(self._correct_strain), self._goals_eff, self._y_plant,
                    self._step_points, self._step_strain, self._step_force, self._strain_bias, self._plant_strain],
            outputs=[self._peak_strain, self._peak_force, self._cost, self._predicted_strain], device=dev,
        )  # fmt: skip
        launch_importance_weights(cfg.temperature, self._ess_target, self._adaptive, self._hold, self._cost,
                                  self._weights, self._stats)  # fmt: skip
        wp.launch(
            K.update_nominal, dim=(H, G), inputs=[float(cfg.rate_limit), self._weights, self._eps],
            outputs=[self._nominal], device=dev,
        )  # fmt: skip
        if self._filter:
            wp.launch(
                K.safety_filter, dim=1,
                inputs=[self._lo, self._hi, float(cfg.filter_rate), float(task.strain_limit), self._force_limit,
                        int(self._force_weight > 0.0), self._plant_peaks, self._sensitivity,
                        plant_state.gripper_positions, self._nominal],
                outputs=[self._filter_scale, self._stats], device=dev,
            )  # fmt: skip
        wp.launch(
            K.command_and_shift, dim=G,
            inputs=[self._lo, self._hi, self._fill_last, plant_state.gripper_positions, self._filter_scale],
            outputs=[self._nominal, self._command, self._last_control, self._counter], device=dev,
        )  # fmt: skip
