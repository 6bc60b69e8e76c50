"""Grasp-point selection on the batched simulator: score candidate grasps by a short plan toward the goals.

Candidates (``candidate_points``, ``control.grasp_candidates``) are points of the reachable tissue surface: vertices of
the display surface (where the scenarios' own grasps lie; a gripper there holds the nodes within the grasp radius)
whose nearest node is a surface node of the manipulated body that faces up or sideways (not its underside), is not
clamped, tied to a support or next to a clamp, and that keep ``target_clearance`` from every target (by default the
grasp radius: a jaw on the target would hold the very tissue to be positioned and hide it); a farthest-point sample
of them, plus the scenario's own grasp.

Scoring (``GraspSelector.score``): every candidate grasp set (one point per gripper) is one copy of the tissue
in a replica model (``control.replicas``), all copies simulated in one batch (in chunks, one per CPU thread, on the
CPU: ``control.grasp_batch``) with the predictor's material and
the plant's physics (its original rest shape and gravity, from the plant's current state, each copy settled on its
own grasp first; ``gravity`` off: the plant's state as the rest shape and no gravity, as MPPI's rollouts, which makes
a lobe lifted against its weight look gentler than it is). Every set is scored with a cheap solver (``substeps`` x
``iterations``: a truncated solve over-strains) and the ``refine`` best, with the scenario's own grasp, again with
the plant's solver settings; those come first in the ranking. The short plan is a servo:

1. probe: from the start state, each gripper axis is moved by ``probe`` in a world of its own; the target
   displacements give each copy's Jacobian J (3P x 3G) of targets on gripper positions;
2. servo: up to ``plan_steps`` control steps (until every copy reached its goal or stopped), each moving the
   grippers by the damped least-squares step
   J^T (J J^T + mu I)^-1 (goal - y), shortened to the rate limit and clipped to the workspace; J follows the
   response by Broyden's rank-one update; a copy whose strain or force reaches ``stop_fraction`` of its limit,
   or whose targets are within half the tolerance, holds its grippers from then on, as does one whose step falls
   below ``hold_speed`` of the rate limit (creeping toward a limit, or stuck) or whose largest target error has not
   fallen by a twentieth of the tolerance in ``patience`` steps (a batch runs until its last copy has settled: before
   these two, the few copies creeping at a limit kept every batch of the liver at its full 40 steps);
3. settle: ``settle_steps`` steps holding still.

A candidate's score is ``max(e / tol, 1) + strain_weight s / s_lim + force_weight f / f_lim`` (+ 10 if s or f
went over its limit) with e the largest final target error, s and f the peak strain and gripper force over the
plan (strain as the safety limit measures it, the predictor's material), so every candidate that reaches the goal
within the limits ("reached") beats every one that does not, and among those that do the gentler one wins.
Two grippers: each gripper's candidates are scored with the other at its given point, and the ``pair_top`` best
of each are scored in pairs.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass

import numpy as np
import warp as wp

from control.grasp_batch import CopyChunk, each_chunk
from control.grasp_candidates import candidate_points
from control.replicas import CopyGrasp, Replicas, copy_chunks, copy_world, model_tet_order
from control.settings import setting, validate
from control.task import Task
from sim.scenes import Scene
from sim.solver import rest_at_state, with_own_rest_shape
from sim.types import State, make_state

wp.set_module_options({"enable_backward": False})


@dataclass(frozen=True)
class GraspConfig:
    """Grasp-selection settings (SI units); each field's unit, bounds and meaning are its ``setting``
    (``control.settings.describe(GraspConfig)``), checked on construction. ``GraspConfig.gpu()``: 128 + 32
    candidates, 8 refined. Two grippers share the candidate budget (the triangulation took 42-45 s on the 2-core CPU
    with 32 + 16 per gripper, over its 30 s)."""

    # fmt: off
    candidates: int = setting(32, "[1, 4096]", section="grasp", label="Grasp candidates", step=1,
                              help="surface points sampled per selection, split evenly among the grippers whose "
                                   "grasp may change (the scenario's own grasp is added)")
    local_candidates: int = setting(16, "[0, 4096]", section="grasp", step=1,
                                    help="more candidates sampled near the targets (within local_radius), split "
                                         "as candidates")
    local_radius: float = setting(0.06, "(0, 1]", unit="m", display="mm", section="grasp",
                                  help="how near a target the local candidates lie")
    target_clearance: float | None = setting(None, "[0, 1]", kind=float, optional=True, unit="m", display="mm",
                                             section="grasp", help="candidates keep this far from every target "
                                             "(None: the scene's grasp radius: a jaw does not hold a target itself)")
    plan_steps: int | None = setting(None, "[1, 200]", kind=int, optional=True, section="grasp",
                                     help="servo steps of the short plan at most (None: three times the steps the "
                                          "goal distance takes at the rate limit, plus 4, at most 40)")
    settle_steps: int = setting(3, "[0, 100]", section="grasp", help="steps holding still after the plan")
    probe: float = setting(0.002, "(0, 0.05]", unit="m", display="mm", section="grasp",
                           help="probe displacement of each gripper axis for the first Jacobian")
    damping: float = setting(1e-6, "[0, 1]", unit="m^2", section="grasp", help="mu of the damped least squares")
    stop_fraction: float = setting(1.0, "(0, 1]", section="grasp",
                                   help="a copy stops moving at this fraction of its strain or force limit (it slows "
                                        "down over the last quarter of the limit before)")
    hold_speed: float = setting(0.05, "[0, 1)", section="grasp",
                                help="a copy whose step falls below this fraction of the rate limit (slowed down at "
                                     "a limit, or stuck) holds its grippers from then on (0: only a reached goal or "
                                     "a limit stops it)")
    patience: int = setting(5, "[0, 200]", section="grasp",
                            help="a copy whose largest target error has not fallen by a twentieth of the tolerance "
                                 "in this many steps holds its grippers from then on (0: never)")
    strain_weight: float = setting(0.5, ">= 0", section="grasp", help="weight of peak strain / limit in the score")
    force_weight: float = setting(0.25, ">= 0", section="grasp", help="weight of peak force / limit in the score")
    pair_top: int = setting(6, "[1, 256]", section="grasp",
                            help="two grippers: pairs are formed from this many best candidates of each")
    rate_limit: float | None = setting(None, "(0, 0.05]", kind=float, optional=True, unit="m", display="mm",
                                       section="grasp", help="gripper travel per control step (None: the "
                                       "controller's)")
    substeps: int = setting(4, "[1, 100]", section="grasp",
                            help="XPBD substeps of the copies (the predictor's 2 x 2 put the liver's peak strain "
                                 "on liver_2's grasp at 0.21 where 4 x 4 gives 0.14 and the plant's 10 x 10 0.09: "
                                 "a truncated solve lags the gripper and over-strains)")
    iterations: int = setting(4, "[1, 200]", section="grasp", help="XPBD sweeps per substep of the copies")
    refine: int = setting(3, "[0, 4096]", section="grasp", label="Grasps refined", step=1,
                          help="the best this many (and the scenario's own grasp) are scored again with the plant's "
                               "solver settings (refine_substeps x refine_iterations), and ranked first")
    refine_substeps: int = setting(10, "[1, 100]", section="grasp", help="XPBD substeps of the refined scoring")
    refine_iterations: int = setting(10, "[1, 200]", section="grasp", help="XPBD sweeps of the refined scoring")
    gravity: bool = setting(True, section="grasp",
                            help="the copies are the plant's physics: its original rest shape and gravity, settled "
                                 "on their grasp first (off: the plant's state as their rest shape and no gravity, "
                                 "as MPPI's rollouts: a lobe lifted against its weight then looks gentler than it is)")
    youngs_modulus: float | None = setting(None, "> 0", kind=float, optional=True, unit="Pa", section="grasp",
                                           help="the copies' E (None: the scene's); give the controller's estimate")
    max_copies: int = setting(512, "[1, 100000]", section="grasp", help="copies per batch (a memory bound)")
    keep_margin: float = setting(0.5, "[0, 1]", section="grasp",
                                 help="when no grasp set is predicted to reach the goal, the preselected grasp (if "
                                      "predicted within the limits) stays first unless another's predicted final "
                                      "error is at most this fraction of its own (0: the best score is always first)")
    # fmt: on

    @classmethod
    def gpu(cls, **kw) -> GraspConfig:
        """A GPU's budget: 128 + 32 candidates (split among the grippers), the best 8 refined (on an H200, session 14:
        liver_1 and liver_4 on liver-fine in 1.84 and 1.65 s, the same best grasps as with 256 + 64 and 16 refined in
        1.97 and 2.41 s)."""
        return cls(**{"candidates": 128, "local_candidates": 32, "refine": 8, **kw})

    @classmethod
    def for_device(cls, device: str, **kw) -> GraspConfig:
        return cls.gpu(**kw) if wp.get_device(device).is_cuda else cls(**kw)

    def __post_init__(self) -> None:
        validate(self, "GraspConfig")


@dataclass
class GraspScore:
    """One scored grasp set: ``points`` (G, 3) m, the predicted final target errors (P,) m after the short plan,
    peak strain and gripper force (N) over it, whether it reached the tolerance within the limits, its score (lower
    is better) and the gripper displacement the plan used (G, 3) m."""

    points: np.ndarray
    final_error: np.ndarray
    peak_strain: float
    peak_force: float
    reached: bool
    score: float
    displacement: np.ndarray
    preselected: bool = False
    refined: bool = False  # scored with the plant's solver settings (GraspConfig.refine)

    def to_json(self) -> dict:
        return {
            "points_mm": (self.points * 1e3).round(2).tolist(),
            "final_error_mm": (self.final_error * 1e3).round(3).tolist(),
            "peak_strain": round(self.peak_strain, 4), "peak_force_n": round(self.peak_force, 3),
            "reached": self.reached, "score": round(self.score, 4),
            "displacement_mm": (self.displacement * 1e3).round(2).tolist(), "preselected": self.preselected,
            "refined": self.refined,
        }  # fmt: skip


class GraspSelector:
    """Scores grasp sets for a task from a tissue state (module docstring).

    Args:
        scene: the scene (material: the controller's nominal; grippers: the preselected grasp).
        task: targets (embedded in the plant model of ``scene``: ``Task.point_tet`` in its tet order) and goals.
        state: the tissue state to plan from (a plant state of ``scene``'s model, world 0), e.g. the settled plant.
        config: settings (``config.youngs_modulus``: the copies' E, default the scene's; give the controller's
            estimate). device: Warp device. rate_limit: m per control step (the controller's) unless the config
            sets one. colouring: the copies' Gauss-Seidel colouring (default the scene's, the plant's: the order
            changes a truncated solve's peak strain).
    """

    def __init__(self, scene: Scene, task: Task, state: State, config: GraspConfig | None = None, *,
                 device: str = "cpu", rate_limit: float = 0.0025, colouring: str | None = None) -> None:  # fmt: skip
        self.config = cfg = config or GraspConfig()
        self.scene, self.task, self.device = scene, task, device
        self.rate_limit = float(cfg.rate_limit or rate_limit)
        plant_model = scene.build(device=device)  # the task's tet order
        pred_scene = dataclasses.replace(scene, colouring=colouring or scene.colouring)
        E = cfg.youngs_modulus or scene.material.youngs_modulus
        self._measure = pred_scene.build(device=device).with_material(youngs_modulus=E)
        self._start = make_state(plant_model, 1)
        copy_world(state, self._start)
        if cfg.gravity:
            self._sim = self._measure
        else:
            self._sim = with_own_rest_shape(pred_scene.build(device=device, gravity=False).with_material(
                youngs_modulus=E))  # fmt: skip
            rest_at_state(self._sim, self._measure, self._start)
        order_plant = model_tet_order(plant_model, scene.mesh.tets)
        order_pred = model_tet_order(self._sim, scene.mesh.tets)
        inv = np.empty_like(order_pred)
        inv[order_pred] = np.arange(len(order_pred))
        self._point_tet = inv[order_plant[task.point_tet]]  # the task's tets in the predictor's order
        self._order_pred = order_pred
        self.preselected = np.asarray(scene.gripper_points, float).reshape(-1, 3)
        self.G = len(self.preselected)
        self.last_timing: dict[str, float] = {}
        self._phases: dict[str, float] = {}
        self._far_from_clamps: np.ndarray | None = None  # per mesh tet: monitored as far as the clamps go
        self._near_node: dict[int, np.ndarray] = {}  # grasped node -> the mesh tets within the exclusion radius

    # ------------------------------------------------------------------ one batch
    def score(self, sets: np.ndarray, solver: tuple[int, int] | None = None) -> list[GraspScore]:
        """Score grasp sets ``sets`` (C, G, 3) m (in the order given); ``solver``: (substeps, iterations) of the
        copies (default the config's)."""
        sets = np.asarray(sets, float).reshape(-1, self.G, 3)
        solver = solver or (self.config.substeps, self.config.iterations)
        out: list[GraspScore] = []
        for i in range(0, len(sets), self.config.max_copies):
            out.extend(self._score_batch(sets[i : i + self.config.max_copies], *solver))
        return out

    def _score_batch(self, sets: np.ndarray, substeps: int, iterations: int) -> list[GraspScore]:
        cfg, sc, task = self.config, self.scene, self.task
        t0 = time.perf_counter()
        C, G = len(sets), self.G
        grasps, monitored = [], []
        for s in sets:
            nodes, taken = [], set()
            for p in s:
                n = np.array([k for k in sc.grasped_nodes(p) if k not in taken], int)
                taken |= set(n.tolist())
                nodes.append(n)
            grasps.append(CopyGrasp(nodes=nodes, positions=s))
            monitored.append(self._monitored(np.concatenate(nodes))[self._order_pred])
        mon = np.array(monitored)
        grip0 = sets.copy()  # (C, G, 3)
        # the strain and force are measured with the predictor's material on the plant's physics: with gravity that
        # is the copies' own model (building a second replica model of hundreds of copies cost as much again)
        chunks = [CopyChunk(self._sim, self._measure, grasps, mon, b, grip0, substeps, iterations, self.device)
                  for b in copy_chunks(C, self.device)]  # fmt: skip
        axes = np.eye(3)[:2] if sc.planar else np.eye(3)
        D = len(axes)
        P = task.num_points
        goals = task.goals.reshape(1, P, 3)
        lo, hi = (np.asarray(b, float) for b in sc.workspace)
        setup_s = time.perf_counter() - t0
        self._add_time("models_s", setup_s)

        # 0. with gravity: each copy settles on its own grasp first (the plant's state settled on another one)
        for ch in chunks:
            self._tile(ch.rep, ch.st1)

        def settle(ch: CopyChunk) -> None:
            for _ in range(cfg.settle_steps if cfg.gravity else 0):
                ch.step()

        each_chunk(chunks, settle, "settle")
        # 1. probe: world 0 holds, world 1 + g * D + a moves gripper g along axis a (one chunk after the other: the
        # probe's worlds split among the CPU's threads already)
        Wp = 1 + G * D
        targets = np.tile(grip0[None], (Wp, 1, 1, 1))  # (W, C, G, 3)
        for g in range(G):
            for a in range(D):
                targets[1 + g * D + a, :, g] += cfg.probe * axes[a]
        y = np.concatenate([self._points(ch.rep, ch.probe(targets)) for ch in chunks], axis=1)  # (W, C, P, 3)
        t_servo = time.perf_counter()
        self._add_time("settle_probe_s", t_servo - t0 - setup_s)
        J = np.zeros((C, 3 * P, 3 * G))
        for g in range(G):
            for a in range(D):
                J[:, :, g * 3 + np.argmax(axes[a])] = (y[1 + g * D + a] - y[0]).reshape(C, 3 * P) / cfg.probe

        # 2. servo and 3. settle, one world
        grip = grip0.copy()
        y = np.concatenate([self._points(ch.rep, ch.st1)[0] for ch in chunks])
        peak_s = np.full(C, -1.0)
        peak_f = np.zeros(C)
        speed_s, speed_f = np.ones(C), np.ones(C)
        s_lim, f_lim = task.strain_limit, task.force_limit
        dist = float(np.linalg.norm(goals - y, axis=2).max())
        plan_steps = cfg.plan_steps or min(40, int(np.ceil(3.0 * dist / self.rate_limit)) + 4)
        # each copy's result is taken ``settle_steps`` after it last moved (or at the end): a copy's plan does not
        # depend on the others of its batch, though the batch runs until the last one has settled
        last_move = np.full(C, -1)
        held = np.zeros(C, bool)
        e_hist: list[np.ndarray] = []  # (C,) largest target error before each plan step
        y_hist, g_hist, s_hist, f_hist = [], [], [], []
        k = 0
        while k < plan_steps + cfg.settle_steps:
            err = (goals - y).reshape(C, 3 * P)
            e_now = np.linalg.norm(err.reshape(C, P, 3), axis=2).max(axis=1)  # (C,) largest target error
            if k < plan_steps:
                JJt = J @ np.swapaxes(J, 1, 2) + cfg.damping * np.eye(3 * P)[None]
                d = (np.swapaxes(J, 1, 2) @ np.linalg.solve(JJt, err[..., None]))[..., 0].reshape(C, G, 3)
                if sc.planar:
                    d[..., 2] = 0.0
                # the rate limit, slowed down over the last quarter of a limit before stop_fraction of it, where it
                # stops (as the controller's safety filter lets the plant approach a limit)
                rate = self.rate_limit * np.minimum(speed_s, speed_f)[:, None, None]
                norm = np.linalg.norm(d, axis=2, keepdims=True)
                d *= np.minimum(1.0, rate / np.maximum(norm, 1e-12))
                done = e_now < 0.5 * task.tolerance
                d[done] = 0.0
            else:
                d = np.zeros((C, G, 3))
            new = np.clip(grip + d, lo, hi)
            d = new - grip
            if k < plan_steps:  # creeping toward a limit, stuck or not getting closer: the rest changes little
                held |= (np.linalg.norm(d, axis=2).max(axis=1) < cfg.hold_speed * self.rate_limit) & ~done
                e_hist.append(e_now)
                if cfg.patience and k >= cfg.patience:
                    held |= e_hist[-1] > e_hist[-1 - cfg.patience] - 0.05 * task.tolerance
                d[held] = 0.0
                new = grip + d
            last_move[np.abs(d).reshape(C, -1).max(axis=1) > 1e-7] = k

            def advance(ch: CopyChunk, new: np.ndarray = new) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
                ch.move(new)
                return (self._points(ch.rep, ch.st1)[0], *ch.peaks())  # targets (c, P, 3), strain, force (c,)

            out = each_chunk(chunks, advance, "servo")
            y_new, s, f = (np.concatenate(part) for part in zip(*out, strict=True))
            if k < plan_steps:  # Broyden: J += (dy - J d) d^T / |d|^2
                dd = d.reshape(C, 3 * G)
                dy = (y_new - y).reshape(C, 3 * P)
                n2 = (dd * dd).sum(axis=1)
                ok = n2 > 1e-12
                corr = (
                    (dy - (J @ dd[..., None])[..., 0])[:, :, None]
                    * dd[:, None, :]
                    / np.maximum(n2, 1e-12)[:, None, None]
                )
                J[ok] += corr[ok]
            grip, y = new, y_new
            y_hist.append(y)
            g_hist.append(grip)
            s_hist.append(s)
            f_hist.append(f)
            speed_s = np.minimum(speed_s, np.clip((cfg.stop_fraction * s_lim - s) / (0.25 * s_lim), 0.0, 1.0))
            speed_f = np.minimum(speed_f, np.clip((cfg.stop_fraction * f_lim - f) / (0.25 * f_lim), 0.0, 1.0))
            k += 1
            if k - 1 - int(last_move.max()) >= cfg.settle_steps:  # every copy has settled after its last move
                break
        self._add_time("servo_s", time.perf_counter() - t_servo)
        self._add_time("servo_steps", k)
        end = np.minimum(last_move + cfg.settle_steps, k - 1)  # (C,) the step whose state counts for each copy
        c_idx = np.arange(C)
        y = np.array(y_hist)[end, c_idx]  # (C, P, 3)
        grip = np.array(g_hist)[end, c_idx]
        upto = np.arange(k)[:, None] <= end[None, :]  # (k, C)
        peak_s = np.maximum(peak_s, np.where(upto, np.array(s_hist), -np.inf).max(axis=0))
        peak_f = np.maximum(peak_f, np.where(upto, np.array(f_hist), 0.0).max(axis=0))
        final = np.linalg.norm(goals - y, axis=2)  # (C, P)
        e = final.max(axis=1)
        safe = (peak_s <= s_lim) & (peak_f <= f_lim)
        reached = (e < task.tolerance) & safe
        f_ref = f_lim if np.isfinite(f_lim) else max(float(peak_f.max()), 1e-6)
        score = np.maximum(e / task.tolerance, 1.0) + cfg.strain_weight * peak_s / s_lim
        score += cfg.force_weight * peak_f / f_ref + np.where(safe, 0.0, 10.0)  # over a limit: behind every safe plan
        self.last_timing = {"setup_s": setup_s, "total_s": time.perf_counter() - t0, "copies": C, "steps": k}
        pre = [bool(np.allclose(s, self.preselected)) for s in sets]
        return [GraspScore(points=sets[c], final_error=final[c], peak_strain=float(peak_s[c]),
                           peak_force=float(peak_f[c]), reached=bool(reached[c]), score=float(score[c]),
                           displacement=grip[c] - grip0[c], preselected=pre[c]) for c in range(C)]  # fmt: skip

    def _add_time(self, key: str, value: float) -> None:
        self._phases[key] = self._phases.get(key, 0.0) + value

    def _monitored(self, grasped: np.ndarray) -> np.ndarray:
        """(T,) bool mesh order: ``Scene.strain_monitored_tets`` of the clamps and these grasped nodes. The clamps'
        part is computed once per selector, and per node the tets whose centre lies within the exclusion radius
        (hundreds of copies share a few hundred grasped nodes: 0.25 s for the GPU's 321 sets before, one box test
        and distance pass per set)."""
        sc = self.scene
        if self._far_from_clamps is None:
            tets = sc.mesh.tets
            self._centres = sc.mesh.nodes[tets].mean(axis=1)
            self._tissue = (np.ones(len(tets), bool) if sc.tissue_nodes is None
                            else np.all(np.isin(tets, sc.tissue_nodes), axis=1))  # fmt: skip
            fixed = sc.mesh.nodes[np.unique(sc.fixed)]
            fixed_distance = np.full(len(tets), np.inf)  # per mesh tet: distance to the nearest clamped node
            for i in range(0, len(fixed), 64):  # chunks: (T, 64) at a time
                d = np.linalg.norm(self._centres[:, None] - fixed[None, i : i + 64], axis=2).min(axis=1)
                fixed_distance = np.minimum(fixed_distance, d)
            self._far_from_clamps = self._tissue & (fixed_distance >= sc.strain_exclusion_radius)
        far = self._far_from_clamps.copy()
        for node in np.unique(grasped).tolist():
            if node not in self._near_node:
                d = np.linalg.norm(self._centres - sc.mesh.nodes[node], axis=1)
                self._near_node[node] = np.flatnonzero(d < sc.strain_exclusion_radius)
            far[self._near_node[node]] = False
        return far if far.any() else self._tissue

    def _tile(self, rep: Replicas, st: State) -> None:
        rep.tile(self._start, st)
        g = np.tile(np.asarray(rep.gripper_positions0, np.float32)[None], (st.num_worlds, 1, 1))
        st.gripper_positions.assign(g)

    def _points(self, rep: Replicas, st: State) -> np.ndarray:
        """(W, C, P, 3) m: the task's targets in every copy."""
        return rep.points(st.positions.numpy(), self._point_tet, self.task.point_weights)

    # ------------------------------------------------------------------ selection
    def select(self, candidates: np.ndarray | None = None, grippers: list[int] | None = None) -> list[GraspScore]:
        """Ranked grasp sets (best first), the preselected one among them. One gripper: the candidates (C, 3) m
        (default ``candidate_points``) each alone; two or more: each gripper's candidates with the others at their
        preselected points, then pairs (for G = 2) of the ``pair_top`` best of each. ``grippers``: the grippers
        whose grasp may change (default all; the others keep their preselected points)."""
        cfg = self.config
        t0 = time.perf_counter()
        self._phases: dict[str, float] = {}  # seconds per phase over the batches (models, settle + probe, servo)
        G = self.G
        free = list(range(G)) if grippers is None else sorted(set(int(g) for g in grippers))
        if not free or not all(0 <= g < G for g in free):
            raise ValueError(f"grippers {grippers} must name some of the scene's grippers 0..{G - 1}")
        if candidates is None:  # the budget is the selection's: split among the grippers whose grasp may change
            n = len(free)
            candidates = candidate_points(self.scene, -(-cfg.candidates // n), self.task.rest_points,
                                          cfg.target_clearance, -(-cfg.local_candidates // n),
                                          cfg.local_radius)  # fmt: skip
        cand = np.asarray(candidates, float).reshape(-1, 3)
        sets = [self.preselected]
        for g in free:
            for p in cand[~np.all(np.isclose(cand, self.preselected[g], rtol=0.0, atol=1e-9), axis=1)]:  # once
                s = self.preselected.copy()
                s[g] = p
                sets.append(s)
        scores = self.score(np.array(sets))
        if G == 2 and len(free) == 2:
            best = []
            for g in range(G):
                mine = [
                    s for s in scores[1:] if np.allclose(np.delete(s.points, g, 0), np.delete(self.preselected, g, 0))
                ]
                best.append([s.points[g] for s in sorted(mine, key=lambda s: s.score)[: cfg.pair_top]])
            gap = 2.0 * self.scene.grasp_radius
            pairs = [np.stack([a, b]) for a in best[0] for b in best[1] if np.linalg.norm(a - b) > gap]
            if pairs:
                scores += self.score(np.array(pairs))
        ranked = sorted(scores, key=lambda s: s.score)
        coarse_s = time.perf_counter() - t0
        if cfg.refine:  # the best few and the preselected grasp again, with the plant's solver: ranked first
            top = ranked[: cfg.refine]
            top += [s for s in ranked if s.preselected and all(s is not t for t in top)]
            fine = self.score(np.array([s.points for s in top]), (cfg.refine_substeps, cfg.refine_iterations))
            for f in fine:
                f.refined = True
            rest = [s for s in ranked if all(s is not t for t in top)]
            ranked = sorted(fine, key=lambda s: s.score) + rest
        ranked = self._keep_preselected(ranked)
        self.last_timing = {**self.last_timing, "select_s": time.perf_counter() - t0, "coarse_s": coarse_s,
                            "sets": len(ranked), **self._phases}  # fmt: skip
        return ranked

    def _keep_preselected(self, ranked: list[GraspScore]) -> list[GraspScore]:
        """``ranked`` with the preselected grasp first where no set is predicted to reach the goal, the preselected
        one is predicted within the limits and the best one's predicted final error is over ``keep_margin`` times
        its own: a plan that misses the goal says less about the closed loop than one that reaches it, and a change
        of grasp should be clearly better (with the tet-node candidates of b46d46a, hidden case anterior_right: the best
        6.62 mm against the preselected 9.31 mm, both missed; in the plant the preselected grasp reached, the other
        did not; right_dome's 4.32 against 15.14 mm and left_dome's 4.54 against 15.85 mm still change grasp)."""
        margin, task = self.config.keep_margin, self.task
        pre = next((s for s in ranked if s.preselected), None)
        if not margin or pre is None or ranked[0] is pre or any(s.reached for s in ranked):
            return ranked
        if pre.peak_strain > task.strain_limit or pre.peak_force > task.force_limit:
            return ranked
        if ranked[0].final_error.max() <= margin * pre.final_error.max():
            return ranked
        return [pre] + [s for s in ranked if s is not pre]
