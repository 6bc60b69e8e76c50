"""Reach before autonomy: whether the goals set can be reached with the grasp set, within the limits, and if not
which limit stops it and where.

The check servos one copy of the tissue from the plant's current state straight toward the goals
(``control.grasp_servo``: the grasp selector's short plan) with the controller's knowledge, not the plant's: the
predictor's material on the plant's physics (rest shape, gravity) at the plant's solver settings. A goal is
reachable when the plan brings every target within the tolerance with the tissue strain, the jaw strain and the
gripper force each at most ``ACCEPT_FRACTION`` of its limit (``control.grasp``: what the closed loop's peaks
exceeded the plan's by; the grasp choice prefers a plan within ``PREFER_FRACTION``, which leaves the controller its
margin).

``ReachRegion`` answers the same question for many goals of one target at once (the app colours a goal marker while
it is dragged): one batch of copies drives the target as far as it goes along ``directions`` and keeps, per direction,
the distance reached within the limits and what stopped it there. Lengths in m.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from control.grasp import ACCEPT_FRACTION, GraspScore, GraspSelector
from sim.scenes import Scene

SITE_RADIUS = 0.02  # m: a peak this close to a jaw's hold region, a clamp or a tie is "next to" it
REGION_DISTANCE = 0.035  # m: how far along each direction ``ReachRegion`` drives the target (a user-like goal's most)

LIMIT_NAMES = {"strain": "the tissue strain limit", "jaw": "the jaw strain limit", "force": "the gripper force limit",
               "workspace": "the workspace's edge", "stalled": "the tissue (the targets stop following the grippers)",
               "steps": "the plan's length"}  # fmt: skip


def strain_site(scene: Scene, tet: int, grasp_points: np.ndarray) -> str:
    """Where tet ``tet`` (mesh order) lies, in words: next to a gripper's jaw, at a clamp, at a tie to a support
    (the ligament), or in the tissue (with its position at rest, mm)."""
    if tet < 0:
        return "in the tissue"
    c = scene.mesh.nodes[scene.mesh.tets[tet]].mean(axis=0)
    pts = np.asarray(grasp_points, float).reshape(-1, 3)
    if len(pts):
        d = np.linalg.norm(pts - c, axis=1)
        g = int(np.argmin(d))
        if d[g] <= scene.jaw_radius + SITE_RADIUS:
            return f"next to gripper {g + 1}'s jaw" if len(pts) > 1 else "next to the jaw"
    tissue_fixed = scene.fixed if scene.tissue_nodes is None else np.intersect1d(scene.fixed, scene.tissue_nodes)
    if len(tissue_fixed) and np.linalg.norm(scene.mesh.nodes[tissue_fixed] - c, axis=1).min() <= SITE_RADIUS:
        return "at a clamp"
    tied = np.unique(np.asarray(scene.attachments.nodes_a, int).ravel())
    if len(tied) and np.linalg.norm(scene.mesh.nodes[tied] - c, axis=1).min() <= SITE_RADIUS:
        return "at the ligament (where the tissue is tied to its support)"
    return f"in the tissue at ({', '.join(f'{v * 1e3:.0f}' for v in c)}) mm"


@dataclass
class ReachVerdict:
    """Whether a grasp set reaches the goals within the limits, as the plan predicts. Lengths in m, forces in N."""

    reachable: bool
    limit: str  # "" or the one that stops it (a key of ``LIMIT_NAMES``)
    where: str  # where the tissue strain peaks (``strain_site``), for a strain limit
    final_error: np.ndarray  # (P,) m
    peak_strain: float
    peak_jaw: float
    peak_force: float
    seconds: float
    points: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # (G, 3) m the grasp checked
    travel: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))  # (G, 3) m the plan's gripper travel

    def to_json(self) -> dict:
        return {"reachable": self.reachable, "limit": self.limit, "where": self.where,
                "final_error_mm": (self.final_error * 1e3).round(3).tolist(), "peak_strain": round(self.peak_strain, 4),
                "peak_jaw_strain": round(self.peak_jaw, 4), "peak_force_n": round(self.peak_force, 3),
                "seconds": round(self.seconds, 3), "points_mm": (self.points * 1e3).round(2).tolist(),
                "message": self.message()}  # fmt: skip

    def message(self) -> str:
        """One sentence for the user."""
        left = ", ".join(f"{e * 1e3:.1f}" for e in self.final_error)
        peaks = f"tissue strain {self.peak_strain:.3f}, jaw strain {self.peak_jaw:.3f}, force {self.peak_force:.1f} N"
        if self.reachable:
            return f"reachable with this grasp (predicted: within {left} mm, {peaks})"
        why = LIMIT_NAMES.get(self.limit, self.limit)
        where = f" {self.where}" if self.limit in ("strain", "jaw") and self.where else ""
        return (
            f"out of reach with this grasp: {why} stops it{where} with the targets {left} mm from their goals ({peaks})"
        )


def verdict_of(score: GraspScore, scene: Scene, task, seconds: float = 0.0) -> ReachVerdict:
    """The verdict of one scored grasp set (``GraspSelector.score``) for ``task``'s tolerance and limits."""
    f = ACCEPT_FRACTION
    ratios = {"strain": score.peak_strain / task.strain_limit, "jaw": score.peak_jaw / task.jaw_strain_limit,
              "force": score.peak_force / task.force_limit}  # fmt: skip
    over = [k for k, r in ratios.items() if r > f]
    close = bool(score.final_error.max() < task.tolerance)
    if close and not over:
        limit = ""
    elif over:
        limit = max(over, key=lambda k: ratios[k])
    else:
        limit = score.stop if score.stop in LIMIT_NAMES else "stalled"
    where = strain_site(scene, score.site_tet, score.points) if limit in ("strain", "stalled") else ""
    if limit == "jaw":
        where = "in the tissue a jaw holds"
    return ReachVerdict(reachable=not limit, limit=limit, where=where, final_error=score.final_error,
                        peak_strain=score.peak_strain, peak_jaw=score.peak_jaw, peak_force=score.peak_force,
                        seconds=seconds, points=score.points, travel=score.displacement)  # fmt: skip


def check_reach(selector: GraspSelector, points: np.ndarray | None = None) -> ReachVerdict:
    """The verdict for grasp ``points`` (G, 3) m (default the selector's preselected grasp) toward the selector's
    task, planned at the refined (plant's) solver settings."""
    t0 = time.perf_counter()
    pts = selector.preselected if points is None else np.asarray(points, float).reshape(-1, 3)
    cfg = selector.config
    score = selector.score(pts[None], (cfg.refine_substeps, cfg.refine_iterations))[0]
    return verdict_of(score, selector.scene, selector.task, time.perf_counter() - t0)


def sphere_directions(count: int = 14, upper_only: bool = False) -> np.ndarray:
    """(K, 3) unit vectors spread over the sphere (a Fibonacci lattice; with ``upper_only`` the upper half,
    z >= -0.2)."""
    k = np.arange(count) + 0.5
    z = 1.0 - (1.2 if upper_only else 2.0) * k / count
    phi = np.pi * (3.0 - np.sqrt(5.0)) * k
    r = np.sqrt(np.clip(1.0 - z * z, 0.0, None))
    return np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def circle_directions(count: int = 16) -> np.ndarray:
    """(K, 3) unit vectors spread over the xy plane (a planar scene's)."""
    phi = 2.0 * np.pi * np.arange(count) / count
    return np.stack([np.cos(phi), np.sin(phi), np.zeros(count)], axis=1)


@dataclass
class ReachRegion:
    """How far target ``target`` goes from ``origin`` along each of ``directions`` (K, 3) with the grasp
    ``points``: ``distance`` (K,) m within the limits (at most ``REGION_DISTANCE``) and ``stop`` (K,) the limit
    (``LIMIT_NAMES``) that ended the drive, "" where it went the whole way."""

    target: int
    origin: np.ndarray  # (3,) m
    directions: np.ndarray  # (K, 3)
    distance: np.ndarray  # (K,) m
    stop: list[str]
    seconds: float
    points: np.ndarray  # (G, 3) m

    @classmethod
    def compute(cls, selector: GraspSelector, target: int = 0, points: np.ndarray | None = None,
                directions: np.ndarray | None = None) -> ReachRegion:  # fmt: skip
        """Drive ``target`` of the selector's task along each direction (default: 14 over the sphere, 16 in the plane
        on a planar scene; the other targets held at their goals)."""
        t0 = time.perf_counter()
        pts = selector.preselected if points is None else np.asarray(points, float).reshape(-1, 3)
        if directions is None:
            directions = circle_directions() if selector.scene.planar else sphere_directions()
        dirs = np.asarray(directions, float)
        dirs = dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
        origin = selector.start_points()[target]
        goals = np.tile(selector.task.goals, (len(dirs), 1, 1))
        goals[:, target] = origin + REGION_DISTANCE * dirs
        cfg = selector.config
        res = selector.servo(np.tile(pts[None], (len(dirs), 1, 1)), goals, (cfg.substeps, cfg.iterations),
                             stop_fraction=ACCEPT_FRACTION)  # fmt: skip
        task, f = selector.task, ACCEPT_FRACTION
        moved = ((res.final_points[:, target] - origin) * dirs).sum(axis=1)
        stop = []
        for c in range(len(dirs)):
            over = (res.peak_strain[c] > f * task.strain_limit or res.peak_jaw[c] > f * task.jaw_strain_limit
                    or res.peak_force[c] > f * task.force_limit)  # fmt: skip
            stop.append("" if res.stop[c] == "reached" and not over else res.stop[c])
        distance = np.clip(moved, 0.0, REGION_DISTANCE)
        return cls(target, origin, dirs, distance, stop, time.perf_counter() - t0, pts)

    def reach(self, goal: np.ndarray) -> float:
        """m: how far the target goes toward ``goal`` (3,) m (the directions near it, weighted by closeness)."""
        v = np.asarray(goal, float) - self.origin
        n = np.linalg.norm(v)
        if n < 1e-9:
            return float(self.distance.max())
        w = np.clip(self.directions @ (v / n), 0.0, None) ** 8
        return float((w * self.distance).sum() / max(w.sum(), 1e-12))

    def contains(self, goal: np.ndarray) -> tuple[bool, str]:
        """Whether ``goal`` (3,) m lies within the reached region, and the limit that bounds it in its direction."""
        v = np.asarray(goal, float) - self.origin
        n = float(np.linalg.norm(v))
        d = self.directions @ (v / max(n, 1e-12))
        return n <= self.reach(goal), self.stop[int(np.argmax(d))]
