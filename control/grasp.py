"""Grasp-point selection on the batched simulator: score candidate grasps by a short plan toward the goals.

Candidates (``candidate_points``, ``control.grasp_candidates``) are points of the reachable tissue surface: vertices of
the display surface (where the scenarios' own grasps lie; a gripper there holds the nodes within the grasp radius)
whose nearest node is a surface node of the manipulated body that faces up or sideways (not its underside), is not
clamped, tied to a support or next to a clamp, and that keep ``target_clearance`` from every target (by default the
grasp radius: a jaw on the target would hold the very tissue to be positioned and hide it); a farthest-point sample
of them, more near the targets, plus the scenario's own grasp.

Scoring (``GraspSelector.score``): every candidate grasp set (one point per gripper) is one copy of the tissue in a
replica model, all copies servoed toward the goals in one batch (``control.grasp_servo``: a probed Jacobian, damped
least squares at the rate limit, Broyden updates, slowing down before a limit) with the predictor's material on the
plant's physics (its original rest shape and gravity, each copy settled on its own grasp first). Every set is scored
with a cheap solver (``substeps`` x ``iterations``: a truncated solve over-strains) and the ``refine`` best, with the
scenario's own grasp, again with the plant's solver settings; those come first in the ranking.

A set's score is ``max(e / tol, 1) + strain_weight max(s / s_lim, j / j_lim) + force_weight f / f_lim`` (+ 10 over a
limit) with e the largest final target error and s, j, f the peak tissue strain, jaw strain and gripper force over
the plan, so every set that reaches the goal within the limits ("reached") beats every one that does not, and among
those that do the gentler one wins. Two grippers: each gripper's candidates are scored with the other at its given
point, and the ``pair_top`` best of each are scored in pairs. A second gripper (``second_gripper``): where no set of
the scene's grippers is predicted to reach the goal, pairs of the best grasps and a second one near each (an
assistant's forceps that share the lift or hold the tissue back) are scored too.
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass

import numpy as np
import warp as wp

from control.grasp_candidates import candidate_points
from control.grasp_servo import ServoContext, ServoResult, run_servo
from control.replicas import copy_world, model_tet_order
from control.settings import setting, validate
from control.task import Task
from sim.scenes import Scene
from sim.solver import rest_at_state, with_own_rest_shape
from sim.types import State, make_state

wp.set_module_options({"enable_backward": False})

# a plan that needs more than ACCEPT_FRACTION of a limit counts as stopped by it (``GraspScore.accepted``; the reach
# check's rule, ``control.reach_check``): on the user-like near suites the closed loop's peak tissue strain came within
# +0.006 (2-core CPU, coarse liver) and +0.013 (H100, liver-fine) of the accepted plan's. A plan within PREFER_FRACTION
# of every limit (``GraspScore.preferred``) leaves the controller its margin (its penalties start at
# ``Task.strain_margin`` of a limit, its safety filter slows the grippers before one) and is chosen before any
# accepted plan closer to a limit: one gripper at 0.94-0.96 of the strain limit stalled 2.8-3.6 mm short on the H100
# where a second gripper's plan at 0.66-0.84 reached; without a preferred single grasp the second gripper is tried
ACCEPT_FRACTION = 0.97
PREFER_FRACTION = 0.9


@dataclass(frozen=True)
class GraspConfig:
    """Grasp-selection settings (SI units); each field's unit, bounds and meaning are its ``setting``
    (``control.settings.describe(GraspConfig)``), checked on construction. ``GraspConfig.gpu()``: 128 + 32
    candidates, 8 refined. Two grippers share the candidate budget (the triangulation took 42-45 s on the 2-core CPU
    with 32 + 16 per gripper, over its 30 s)."""

    # fmt: off
    candidates: int = setting(12, "[1, 4096]", section="grasp", label="Grasp candidates", step=1,
                              help="surface points sampled per selection, split evenly among the grippers whose "
                                   "grasp may change (the scenario's own grasp is added)")
    local_candidates: int = setting(20, "[0, 4096]", section="grasp", step=1,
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
    substeps: int = setting(10, "[1, 100]", section="grasp",
                            help="XPBD substeps of the copies: the plant's 10 (a truncated solve of longer substeps "
                                 "is softer than the plant: at 4 x 4 the plant's settled liver sank 10 mm at a "
                                 "target on its dome within a plan, at 10 x 4 as at the plant's 10 x 10 it stays)")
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
                                           help="the copies' E (None: the tissue's as the scenario states it; the "
                                                "app gives the identified one while identification runs)")
    max_copies: int = setting(512, "[1, 100000]", section="grasp", help="copies per batch (a memory bound)")
    second_gripper: bool = setting(True, section="grasp",
                                   help="with one gripper: where no grasp is predicted to reach the goal, also score "
                                        "pairs (a second gripper that shares the lift or holds the tissue back)")
    pair_radius: float = setting(0.06, "(0, 1]", unit="m", display="mm", section="grasp",
                                 help="a second gripper lies at most this far from the first")
    pairs: int = setting(8, "[1, 4096]", section="grasp", help="pairs scored for a second gripper at most")
    screen_pairs: bool = setting(True, section="grasp",
                                 help="a second gripper's pairs are scored with the cheap solver first and the best "
                                      "refined (off: every pair at the refined solver settings, one batch less: on "
                                      "a GPU a batch takes about as long whatever its size)")
    keep_margin: float = setting(0.5, "[0, 1]", section="grasp",
                                 help="when no grasp set is predicted to reach the goal, the preselected grasp (if "
                                      "predicted within the limits) stays first unless another's predicted final "
                                      "error is at most this fraction of its own (0: the best score is always first)")
    # fmt: on

    @classmethod
    def gpu(cls, **kw) -> GraspConfig:
        """A GPU's budget: 64 + 48 candidates (split among the grippers), the best 6 refined, 16 pairs for a second
        gripper, all refined (the copies at the plant's 10 substeps cost 2.5 x the 4 x 4 steps they took before)."""
        return cls(**{"candidates": 64, "local_candidates": 48, "refine": 6, "pairs": 16, "screen_pairs": False, **kw})

    @classmethod
    def for_device(cls, device: str, **kw) -> GraspConfig:
        return cls.gpu(**kw) if wp.get_device(device).is_cuda else cls(**kw)

    def __post_init__(self) -> None:
        validate(self, "GraspConfig")


@dataclass
class GraspScore:
    """One scored grasp set: ``points`` (G, 3) m, the predicted final target errors (P,) m after the short plan,
    peak tissue strain, jaw strain and gripper force (N) over it, whether it reached the tolerance within the limits,
    its score (lower is better), the gripper displacement the plan used (G, 3) m, why the plan stopped
    (``control.grasp_servo.STOPS``) and the mesh tet of its tissue strain's peak."""

    points: np.ndarray
    final_error: np.ndarray
    peak_strain: float
    peak_force: float
    reached: bool
    score: float
    displacement: np.ndarray
    preselected: bool = False
    refined: bool = False  # scored with the plant's solver settings (GraspConfig.refine)
    peak_jaw: float = 0.0
    stop: str = ""
    site_tet: int = -1
    accepted: bool = False  # reached with every peak within ``ACCEPT_FRACTION`` of its limit (the reach check's rule)
    preferred: bool = False  # accepted with every peak within ``PREFER_FRACTION`` of its limit (chosen first)

    @property
    def num_grippers(self) -> int:
        return len(self.points)

    def to_json(self) -> dict:
        return {
            "points_mm": (self.points * 1e3).round(2).tolist(),
            "final_error_mm": (self.final_error * 1e3).round(3).tolist(),
            "peak_strain": round(self.peak_strain, 4), "peak_jaw_strain": round(self.peak_jaw, 4),
            "peak_force_n": round(self.peak_force, 3), "reached": self.reached, "score": round(self.score, 4),
            "displacement_mm": (self.displacement * 1e3).round(2).tolist(), "preselected": self.preselected,
            "refined": self.refined, "stop": self.stop,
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
        measure = pred_scene.build(device=device).with_material(youngs_modulus=E)
        start = make_state(plant_model, 1)
        copy_world(state, start)
        if cfg.gravity:
            sim = measure
        else:
            sim = with_own_rest_shape(pred_scene.build(device=device, gravity=False).with_material(youngs_modulus=E))
            rest_at_state(sim, measure, start)
        order_plant = model_tet_order(plant_model, scene.mesh.tets)
        order_pred = model_tet_order(sim, scene.mesh.tets)
        inv = np.empty_like(order_pred)
        inv[order_pred] = np.arange(len(order_pred))
        self.ctx = ServoContext(
            scene=scene, sim=sim, measure=measure, start=start, point_tet=inv[order_plant[task.point_tet]],
            point_weights=task.point_weights, order=order_pred, tolerance=task.tolerance,
            strain_limit=task.strain_limit, jaw_strain_limit=task.jaw_strain_limit, force_limit=task.force_limit,
            rate_limit=self.rate_limit, device=device, gravity=cfg.gravity,
        )  # fmt: skip
        self.preselected = np.asarray(scene.gripper_points, float).reshape(-1, 3)
        self.G = len(self.preselected)
        self.last_timing: dict[str, float] = {}
        self._phases: dict[str, float] = {}
        x = start.positions.numpy()[0].astype(np.float64)
        self._start_points = np.einsum("pk,pkj->pj", task.point_weights, x[plant_model.tets_np[task.point_tet]])

    def start_points(self) -> np.ndarray:
        """(P, 3) m: the targets in the state the plans start from."""
        return self._start_points.copy()

    def servo(self, sets: np.ndarray, goals: np.ndarray, solver: tuple[int, int] | None = None, *,
              stop_fraction: float | None = None) -> ServoResult:  # fmt: skip
        """The short plan of grasp sets ``sets`` (C, G, 3) m toward ``goals`` (C, P, 3) m in one batch
        (``control.grasp_servo.run_servo``); ``stop_fraction``: where a copy stops before a limit (default the
        config's)."""
        cfg = self.config if stop_fraction is None else dataclasses.replace(self.config, stop_fraction=stop_fraction)
        substeps, iterations = solver or (cfg.substeps, cfg.iterations)
        return run_servo(self.ctx, cfg, np.asarray(sets, float), np.asarray(goals, float), substeps, iterations,
                         self._phases)  # fmt: skip

    # ------------------------------------------------------------------ one batch
    def score(self, sets: np.ndarray, solver: tuple[int, int] | None = None,
              goals: np.ndarray | None = None) -> list[GraspScore]:  # fmt: skip
        """Score grasp sets ``sets`` (C, G, 3) m (in the order given; every set of one call has G grippers) toward
        the task's goals, or per set ``goals`` (C, P, 3) m; ``solver``: (substeps, iterations) of the copies
        (default the config's)."""
        sets = np.asarray(sets, float)
        sets = sets.reshape(len(sets), -1, 3)
        solver = solver or (self.config.substeps, self.config.iterations)
        goals = np.broadcast_to(self.task.goals, (len(sets), *self.task.goals.shape)) if goals is None else goals
        out: list[GraspScore] = []
        n = self.config.max_copies
        for i in range(0, len(sets), n):
            out.extend(self._score_batch(sets[i : i + n], np.asarray(goals)[i : i + n], *solver))
        return out

    def _score_batch(self, sets: np.ndarray, goals: np.ndarray, substeps: int, iterations: int) -> list[GraspScore]:
        cfg, task = self.config, self.task
        r = self.servo(sets, goals, (substeps, iterations))
        e = r.final_error.max(axis=1)
        s_lim, j_lim, f_lim = task.strain_limit, task.jaw_strain_limit, task.force_limit
        safe = r.within_limits(s_lim, j_lim, f_lim)
        reached = (e < task.tolerance) & safe
        lims = np.array([s_lim, j_lim, f_lim])
        accepted = reached & r.within_limits(*(ACCEPT_FRACTION * lims))
        preferred = accepted & r.within_limits(*(PREFER_FRACTION * lims))
        f_ref = f_lim if np.isfinite(f_lim) else max(float(r.peak_force.max()), 1e-6)
        strain = np.maximum(r.peak_strain / s_lim, r.peak_jaw / j_lim)
        score = np.maximum(e / task.tolerance, 1.0) + cfg.strain_weight * strain
        score += cfg.force_weight * r.peak_force / f_ref + np.where(safe, 0.0, 10.0)  # over a limit: behind the safe
        self.last_timing = r.timing
        return [GraspScore(points=sets[c], final_error=r.final_error[c], peak_strain=float(r.peak_strain[c]),
                           peak_force=float(r.peak_force[c]), reached=bool(reached[c]), score=float(score[c]),
                           displacement=r.displacement[c], preselected=self._is_preselected(sets[c]),
                           peak_jaw=float(r.peak_jaw[c]), stop=r.stop[c], site_tet=int(r.site_tet[c]),
                           accepted=bool(accepted[c]), preferred=bool(preferred[c]))
                for c in range(len(sets))]  # fmt: skip

    def _is_preselected(self, points: np.ndarray) -> bool:
        return points.shape == self.preselected.shape and bool(np.allclose(points, self.preselected))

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
        ranked = self._refine(sorted(scores, key=lambda s: s.score))
        coarse_s = time.perf_counter() - t0
        if cfg.second_gripper and G == 1 and not any(s.preferred for s in ranked):
            pairs = self._pair_sets(ranked, cand)
            if len(pairs):
                if cfg.screen_pairs:
                    two = self._refine(sorted(self.score(pairs), key=lambda s: s.score), keep_preselected=False)
                else:
                    two = self._refined(pairs)
                ranked = sorted([s for s in ranked + two if s.refined], key=lambda s: s.score) + [
                    s for s in ranked + two if not s.refined
                ]
        ranked = self._keep_preselected(ranked)
        # the refined sets the reach check accepts first, those with the margin before the others (a stable sort:
        # best score first in each), then the rest as ranked
        ok = sorted([s for s in ranked if s.refined and s.accepted], key=lambda s: not s.preferred)
        ranked = ok + [s for s in ranked if all(s is not a for a in ok)]
        self.last_timing = {**self.last_timing, "select_s": time.perf_counter() - t0, "coarse_s": coarse_s,
                            "sets": len(ranked), **self._phases}  # fmt: skip
        return ranked

    def _refine(self, ranked: list[GraspScore], keep_preselected: bool = True) -> list[GraspScore]:
        """``ranked`` with its ``refine`` best (and the preselected set) scored again with the plant's solver
        settings, those first."""
        cfg = self.config
        if not cfg.refine:
            return ranked
        top = ranked[: cfg.refine]
        if keep_preselected:
            top += [s for s in ranked if s.preselected and all(s is not t for t in top)]
        return self._refined(np.array([s.points for s in top])) + [s for s in ranked if all(s is not t for t in top)]

    def _refined(self, sets: np.ndarray) -> list[GraspScore]:
        """``sets`` scored with the plant's solver settings, best first."""
        cfg = self.config
        fine = self.score(sets, (cfg.refine_substeps, cfg.refine_iterations))
        for f in fine:
            f.refined = True
        return sorted(fine, key=lambda s: s.score)

    def _pair_sets(self, ranked: list[GraspScore], candidates: np.ndarray) -> np.ndarray:
        """(S, 2, 3) m: two-gripper sets, each of the ``pair_top`` best single grasps with the candidates between two
        grasp radii and ``pair_radius`` from it, nearest the targets first, at most ``pairs`` in all."""
        cfg = self.config
        firsts = [s.points[0] for s in ranked[: cfg.pair_top]]
        pool = np.concatenate([candidates, np.array([s.points[0] for s in ranked])])
        targets = self.task.rest_points
        near_target = np.linalg.norm(pool[:, None] - targets[None], axis=2).min(axis=1)
        per_first = max(1, -(-cfg.pairs // max(len(firsts), 1)))
        out, seen = [], set()
        for a in firsts:
            d = np.linalg.norm(pool - a, axis=1)
            ok = np.flatnonzero((d > 2.0 * self.scene.grasp_radius) & (d <= cfg.pair_radius))
            for b in pool[ok[np.argsort(near_target[ok], kind="stable")]][:per_first]:
                key = tuple(np.round(np.sort(np.stack([a, b]), axis=0).ravel(), 6))
                if key not in seen:
                    seen.add(key)
                    out.append(np.stack([a, b]))
        return np.array(out[: cfg.pairs]).reshape(-1, 2, 3)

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
