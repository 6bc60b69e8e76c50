"""The session's data: targets and the snapshot the render side draws.

Units: SI (m, s, Pa) unless a name ends in ``_mm`` (millimetres, for display).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from control.loop import LoopSettings


def clamp_to_workspace(scene, p: np.ndarray, z: float) -> tuple[np.ndarray, bool]:
    """Point ``p`` (3,) m clamped to ``scene.workspace``, and on a planar scene kept at height ``z`` m; with whether
    the box moved it (a planar scene's height pin does not count)."""
    lo, hi = scene.workspace
    q = np.clip(p, lo, hi)
    if scene.planar:
        q[2] = z
    moved = bool(np.any(np.abs(q[:2] - p[:2]) > 1e-9) or (not scene.planar and abs(q[2] - p[2]) > 1e-9))
    return q, moved


@dataclass
class Target:
    """A target material point (a display-surface vertex when picked) and its goal."""

    tet: int  # model tet holding the point
    weights: np.ndarray  # (4,) barycentric weights
    rest: np.ndarray  # (3,) m, rest position
    goal: np.ndarray  # (3,) m
    vertex: int | None = None  # display-surface vertex, if it is one


@dataclass(frozen=True)
class StiffnessView:
    """The identified Young's modulus against the plant's (which only a simulation knows), Pa."""

    estimate: float
    std: float  # 1 sigma
    true: float  # the plant's E: a real robot would not know it
    history_t: np.ndarray  # (H,) s, the snapshot's clock
    history_estimate: np.ndarray  # (H,) Pa
    history_std: np.ndarray  # (H,) Pa
    history_true: np.ndarray  # (H,) Pa
    other: dict  # further estimated factors (attachment, inclusion): name -> (value, std)


@dataclass(frozen=True)
class GraspView:
    """Scored grasp sets, best first (``control.grasp``): ``points`` (C,) of (G_c, 3) m (rest positions; one or two
    grippers each: a second gripper where one does not reach), ``scores`` (C,) (lower is better), ``reached`` (C,)
    bool (the short plan got every target within tolerance, within the limits with the reach check's margin:
    ``GraspScore.accepted``), ``peak_strain`` (C,), ``current`` (C,) bool: the grasp held now; ``seconds`` the
    selection took."""

    version: int
    points: tuple
    scores: np.ndarray
    reached: np.ndarray
    peak_strain: np.ndarray
    current: np.ndarray
    seconds: float


@dataclass(frozen=True)
class Snapshot:
    """What the render side draws; produced by the loop thread, never mutated."""

    version: int
    scene_version: int  # bumps when the mesh / grippers / scene change (rebuild the scene graph)
    time_s: float  # s of plant time since the last autonomy start or scene reset (the plots' time axis)
    surface: np.ndarray  # (V, 3) m deformed display surface
    vertex_strain: np.ndarray  # (V,) max principal strain, averaged onto nodes and interpolated to vertices
    vertex_monitored: np.ndarray  # (V,) in [0, 1]: how much the strain limit applies there (0 near grasps, clamps)
    grippers: np.ndarray  # (G, 3) m
    targets: np.ndarray  # (K, 3) m current target positions
    goals: np.ndarray  # (K, 3) m
    target_vertices: tuple  # (K,) display vertex of each target (or None)
    errors_mm: np.ndarray  # (K,)
    mode: str
    stepping: bool  # the plant is being stepped (autonomy, teleop, or the tissue still moving); False: asleep
    iteration: int
    ms_per_iteration: float
    control_hz: float  # loop steps per second while stepping
    realtime_factor: float  # s of plant time per s of wall time while stepping (control_hz x dt)
    realtime: bool  # pacing: the plant advances in real time (True) or as fast as possible (False)
    success: bool | None  # None while no autonomy run has ended
    message: str
    peak_strain: float  # PlantDiagnostics.peak_strain
    max_force_n: float  # PlantDiagnostics.max_force
    history_t: np.ndarray  # (H,) s, same clock as time_s
    history_err_mm: np.ndarray  # (H, K)
    history_cmd_mm: np.ndarray  # (H, G, 3)
    settings: LoopSettings
    stiffness: StiffnessView | None = None  # the identified stiffness (identification on)
    grasps: GraspView | None = None  # the last "Suggest grasp" (until a grasp is taken or the scene changes)
    goal_marks: tuple = ()  # (K,) "in" / "out": the goal inside / outside its target's reachable region; "": unknown
