"""The task: material target points embedded in the tissue, their goals, tolerance, limits and cost weights."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from control.settings import setting, validate
from sim.scenes import Scene
from sim.types import Model

# a target point further than this outside the tissue's tets (m) is refused; the liver's smooth display
# surface lies up to 12 mm outside its 18 mm tets (measured), and its vertices must stay valid targets
MAX_TARGET_DISTANCE = 0.015


@dataclass
class CostWeights:
    """Weights of the cost (eq. 1). Tracking is in (m / 1 mm)^2 units so the numbers are readable; the strain and
    force terms act on the squared relative excess over the soft margin, ``hard_penalty`` on a violated limit."""

    # fmt: off
    tracking: float = setting(1.0e6, ">= 0", unit="1/m^2", section="cost", label="Tracking weight",
                              help="Q per target point and step, on |y - y*|^2 (default 1e6: 1 per mm^2)")
    terminal: float = setting(5.0e6, ">= 0", unit="1/m^2", section="cost", label="Terminal weight",
                              help="Phi on |y_H - y*|^2 at the last horizon step")
    control_rate: float = setting(1.0e4, ">= 0", unit="1/m^2", section="cost", label="Control rate weight",
                                  help="R on |v|^2, v the gripper displacement per control step")
    smoothness: float = setting(0.0, ">= 0", unit="1/m^2", section="cost", label="Smoothness weight",
                                help="on |v_t - v_(t-1)|^2 (0 in the plain algorithm)")
    strain: float = setting(1.0e3, ">= 0", section="cost", label="Strain weight",
                            help="on the squared relative excess of the peak strain over its soft margin")
    force: float = setting(1.0e4, ">= 0", section="cost", label="Force weight",
                           help="on the squared relative excess of the gripper force over its soft margin")
    hard_penalty: float = setting(1.0e6, ">= 0", help="added on top of a violated strain or force limit")
    # fmt: on

    def __post_init__(self) -> None:
        validate(self, "CostWeights")


@dataclass
class Task:
    """Target points y_p (embedded in tets), goals y*_p, tolerance and safety limits.

    point_tet: (P,) int, tet indices in the plant model's (colour-sorted) order (MPPI maps them to its predictor's).
    point_weights: (P, 4) barycentric weights. goals: (P, 3) m. rest_points: (P, 3) m at rest.
    The limits and the tolerance are settings (``control.settings.describe(Task)``): success when every
    |y_p - y*_p| < tolerance; strain and force penalties start at strain_margin x their limit.
    """

    point_tet: np.ndarray
    point_weights: np.ndarray
    goals: np.ndarray
    rest_points: np.ndarray
    # fmt: off
    tolerance: float = setting(0.0025, "(0, 0.1]", unit="m", display="mm", section="run", label="Tolerance",
                               step=0.1, help="success when every target is closer than this to its goal")
    strain_limit: float = setting(0.2, "(0, 5]", section="safety", label="Strain limit",
                                  help="largest principal true strain allowed in the tissue (every tissue tet "
                                       "outside the jaws' hold regions and the clamps' first ring)")
    jaw_strain_limit: float = setting(0.3, "(0, 5]", section="safety", label="Jaw strain limit",
                                      help="largest jaw strain allowed: the mean principal true strain of the "
                                           "tissue a jaw holds (its contact patch and 10 mm around it)")
    strain_margin: float = setting(0.8, "(0, 1]", help="the strain and force penalties start at this fraction "
                                   "of their limits")
    force_limit: float = setting(5.0, "> 0", unit="N", section="safety", key="force_limit_n", label="Force limit",
                                 help="largest gripper reaction force allowed")
    # fmt: on
    weights: CostWeights = field(default_factory=CostWeights)

    def __post_init__(self) -> None:
        self.point_tet = np.asarray(self.point_tet, np.int64).reshape(-1)
        self.point_weights = np.asarray(self.point_weights, np.float64).reshape(-1, 4)
        self.goals = np.asarray(self.goals, np.float64).reshape(-1, 3).copy()
        self.rest_points = np.asarray(self.rest_points, np.float64).reshape(-1, 3)
        P = len(self.point_tet)
        if P == 0:
            raise ValueError("a task needs at least one target point")
        if self.point_weights.shape != (P, 4) or self.goals.shape != (P, 3):
            raise ValueError(f"task shapes disagree: {P} tets, weights {self.point_weights.shape}, "
                             f"goals {self.goals.shape}")  # fmt: skip
        if not np.all(np.isfinite(self.goals)):
            raise ValueError("task goals must be finite")
        validate(self, "Task")

    @property
    def num_points(self) -> int:
        return len(self.point_tet)

    # ------------------------------------------------------------------ constructors
    @classmethod
    def from_points(cls, scene: Scene, model: Model, points: np.ndarray, goals: np.ndarray, **kw) -> Task:
        """Targets at material points (P, 3) m (rest configuration) with goals (P, 3) m.

        A point more than ``MAX_TARGET_DISTANCE`` outside the tissue is refused with its distance.
        """
        points = np.asarray(points, float).reshape(-1, 3)
        tet, w = scene.embed(points, model)
        for i, d in enumerate(outside_distance(points, tet, w, model)):
            if d > MAX_TARGET_DISTANCE:
                raise ValueError(f"target point {i} at {np.round(points[i] * 1e3, 2).tolist()} mm is {d * 1e3:.1f} mm "
                                 f"outside the tissue (allowed: {MAX_TARGET_DISTANCE * 1e3:.0f} mm)")  # fmt: skip
        return cls(point_tet=tet, point_weights=w, goals=goals, rest_points=points, **kw)

    @classmethod
    def from_vertices(cls, scene: Scene, model: Model, vertices: np.ndarray, goals: np.ndarray, **kw) -> Task:
        """Targets at display-surface vertices ``scene.surface_vertices[vertices]`` with goals (P, 3) m."""
        vertices = np.asarray(vertices, int).reshape(-1)
        V = len(scene.surface_vertices)
        bad = vertices[(vertices < 0) | (vertices >= V)]
        if len(bad):
            raise ValueError(f"surface vertex {int(bad[0])} does not exist: the scene has vertices 0..{V - 1}")
        return cls.from_points(scene, model, scene.surface_vertices[vertices], goals, **kw)

    # ------------------------------------------------------------------ goals and errors
    def set_goal(self, k: int, xyz) -> None:
        """Move the goal of target ``k`` to ``xyz`` (3,) m."""
        if not 0 <= k < self.num_points:
            raise IndexError(f"target {k} does not exist: the task has targets 0..{self.num_points - 1}")
        xyz = np.asarray(xyz, float).reshape(3)
        if not np.all(np.isfinite(xyz)):
            raise ValueError("goal must be finite")
        self.goals[k] = xyz

    def points_from_positions(self, positions: np.ndarray, model: Model) -> np.ndarray:
        """(P, 3) m: target positions given node positions (N, 3) m."""
        nodes = model.tets_np[self.point_tet]  # (P, 4)
        return np.einsum("pk,pkj->pj", self.point_weights, np.asarray(positions)[nodes])

    def errors(self, points: np.ndarray) -> np.ndarray:
        """(P,) m: |y_p - y*_p| for target positions ``points`` (P, 3) m."""
        return np.linalg.norm(np.asarray(points, float).reshape(-1, 3) - self.goals, axis=1)


def target_label(k: int) -> str:
    """What people call target ``k`` (index from 0): "target k + 1", the same in the app's panel, its scene labels
    and every plot."""
    return f"target {k + 1}"


def outside_distance(points: np.ndarray, tet: np.ndarray, weights: np.ndarray, model: Model) -> np.ndarray:
    """(P,) m: approximate distance of each point outside the tissue (0 inside): the distance to the
    point of its embedding tet with the barycentric weights clamped to >= 0."""
    w = np.clip(weights, 0.0, None)
    w = w / w.sum(axis=1, keepdims=True)
    nodes = model.rest_positions_np[model.tets_np[tet]]  # (P, 4, 3)
    inside = np.einsum("pk,pkj->pj", w, nodes)
    d = np.linalg.norm(np.asarray(points) - inside, axis=1)
    return np.where(weights.min(axis=1) >= -1e-9, 0.0, d)
