"""Grasp selection and online identification in the session: "Suggest grasp" (``control.grasp``: the scored grasps,
kept until a grasp is taken or the scene changes), taking a grasp (a suggested one, or a surface vertex picked by
hand: the scene they reset to), and the identified stiffness against the plant's with its history.

``Assist`` holds that state for one ``app.session.Session``; its ``suggest`` and ``stiffness`` run in the session's
loop thread, ``take`` and ``grasp_at_vertex`` on the request side (they only read). Units: SI (m, Pa).
"""

from __future__ import annotations

import collections
import dataclasses
import time

import numpy as np

import sim
from app.session_publish import HISTORY_LEN
from app.session_types import GraspView, StiffnessView, Target
from control.grasp import GraspConfig, GraspSelector
from control.identify import Identifier, as_known
from control.loop import LoopSettings
from control.plant import Plant
from control.task import Task

# the titles of a suggestion's outcome (the app replaces its "scoring..." notification with either)
SUGGESTED, SUGGEST_FAILED = "Grasps suggested", "Cannot suggest a grasp"


def suggest_grasps(plant: Plant, task: Task, settings: LoopSettings, identifier: Identifier | None, version: int,
                   config: GraspConfig | None = None,
                   nominal: sim.Scene | None = None) -> tuple[GraspView, str]:  # fmt: skip
    """Score candidate grasps for ``task`` from the plant's current state; the ranked view and a line for the user.
    ``config``: the selector's settings (default: the device's); its E is the identified one when ``identifier``
    has one, else ``config.youngs_modulus`` if set, else the tissue's (the scene's material, as the plant states
    it: the predictor's ``stiffness_scale`` is MPPI's model mismatch, not the planner's). ``nominal``: the scene as the
    controller knows it (``control.identify.as_known``: a plant-only inclusion stays hidden; default the plant's).
    Raises ValueError where no grasp is reachable."""
    mppi = settings.mppi
    config = config or GraspConfig.for_device(plant.device)
    scene = plant.scene if nominal is None else as_known(plant.scene, nominal)
    E = config.youngs_modulus or scene.material.youngs_modulus  # the tissue's, as stated (not MPPI's mismatch)
    if identifier is not None and identifier.updates:
        E = identifier.youngs_modulus
    config = dataclasses.replace(config, youngs_modulus=E)
    t0 = time.perf_counter()
    sel = GraspSelector(scene, task, plant.state, config, device=plant.device, rate_limit=mppi.rate_limit)
    ranked = sel.select()
    secs = time.perf_counter() - t0
    view = GraspView(
        version=version, points=tuple(r.points for r in ranked), scores=np.array([r.score for r in ranked]),
        reached=np.array([r.accepted for r in ranked]), peak_strain=np.array([r.peak_strain for r in ranked]),
        current=np.array([r.preselected for r in ranked]), seconds=secs,
    )  # fmt: skip
    best, cur = ranked[0], next(r for r in ranked if r.preselected)
    pos = int(np.flatnonzero(view.current)[0]) + 1
    short = "reaches the goal" if best.accepted else f"{best.final_error.max() * 1e3:.1f} mm short"
    text = (f"{len(ranked)} grasps scored in {secs:.1f} s. Best: {short}, peak strain {best.peak_strain:.3f}; the "
            f"current grasp ranks #{pos} ({'reaches' if cur.accepted else 'does not reach'}, strain "
            f"{cur.peak_strain:.3f}). Click a sphere (or Use best grasp) to take it.")  # fmt: skip
    return view, text


def stiffness_view(identifier: Identifier | None, plant: Plant, t: float,
                   history: collections.deque) -> StiffnessView | None:  # fmt: skip
    """The identified E (Pa) with its 1 sigma against the plant's (which only a simulation knows), appending
    ``(t, estimate, sigma, true)`` to ``history`` once per time ``t``; None before the first fitted step."""
    if identifier is None or identifier.updates == 0:
        return None
    est = identifier.estimate()
    E, sd = est.values["youngs_modulus"], est.std["youngs_modulus"]
    true = float(plant.model.youngs_modulus.numpy()[0])
    if not history or history[-1][0] != t:
        history.append((t, E, sd, true))
    h = np.array(history, float).reshape(-1, 4)
    other = {k: (v, est.std[k]) for k, v in est.values.items() if k != "youngs_modulus"}
    return StiffnessView(E, sd, true, h[:, 0], h[:, 1], h[:, 2], h[:, 3], other)


def grasp_at_vertex(scene: sim.Scene, vertex: int, clamped: np.ndarray) -> tuple[sim.Scene | None, str]:
    """``scene`` with the gripper nearest display-surface ``vertex`` grasping there (its rest position), and a line
    for the user; None (and why) where ``vertex`` is not on the surface or is clamped (``clamped``: (V,) bool)."""
    if not 0 <= vertex < len(scene.surface_vertices):
        return None, f"vertex {vertex} is not on the surface"
    if clamped[vertex]:
        return None, f"vertex {vertex} is clamped: it cannot be grasped"
    p = scene.surface_vertices[vertex]
    pts = scene.gripper_points.copy()
    g = int(np.argmin(np.linalg.norm(pts - p, axis=1)))
    pts[g] = p
    return scene.with_grippers(pts), f"gripper {g + 1} grasps at vertex {vertex}; scene reset"


class Assist:
    """One session's grasp suggestions and stiffness readout: ``grasps``, the last "Suggest grasp" (None until one
    succeeds, and again after a grasp is taken or the scene changes: ``forget_grasps``), and the identified
    stiffness's history (``HISTORY_LEN`` samples ``(t, E, sigma, true E)``)."""

    def __init__(self, config: GraspConfig | None = None) -> None:
        self.config = config  # the selector's settings (None: the device's defaults)
        self.grasps: GraspView | None = None
        self._version = 0  # of the suggestions (the render side redraws when it changes)
        self._history: collections.deque = collections.deque(maxlen=HISTORY_LEN)

    def forget_grasps(self) -> None:
        """The suggestions were for the old grasp (a new scene, or a grasp taken)."""
        self.grasps = None

    def suggest(self, plant: Plant, targets: list[Target], settings: LoopSettings, identifier: Identifier | None,
                nominal: sim.Scene | None = None) -> tuple[str, str, str] | None:  # fmt: skip
        """Score candidate grasps from the plant's current state for ``targets`` and their goals (``suggest_grasps``;
        ``identifier``: the identified E to predict with, if any; ``nominal``: the scene as the controller knows
        it); on success they become ``grasps``. Returns the notification ``(title, body, level)``; None with no
        target (nothing to say)."""
        if not targets:
            return None
        task = settings.make_task([t.tet for t in targets], np.stack([t.weights for t in targets]),
                                  np.stack([t.goal for t in targets]), np.stack([t.rest for t in targets]))  # fmt: skip
        self._version += 1
        try:
            view, text = suggest_grasps(plant, task, settings, identifier, self._version, self.config, nominal)
        except ValueError as e:
            return SUGGEST_FAILED, str(e), "warning"
        self.grasps = view
        return SUGGESTED, text, "info"

    def take(self, scene: sim.Scene, c: int) -> tuple[sim.Scene | None, str]:
        """``scene`` with the grippers at suggested grasp set ``c`` (an index into ``grasps``) and a line for the
        user; None (and why) where there is no such suggestion."""
        view = self.grasps
        if view is None or not 0 <= c < len(view.points):
            return None, "no such suggested grasp (press Suggest grasp first)"
        pts = view.points[c]
        where = "; ".join(f"({', '.join(f'{v * 1e3:.0f}' for v in p)}) mm" for p in pts)
        return scene.with_grippers(pts), f"grasp #{c + 1} taken at {where}; scene reset"

    def stiffness(self, identifier: Identifier | None, plant: Plant, t: float, enabled: bool) -> StiffnessView | None:
        """The identifier's estimate against the plant's E at the plots' time ``t`` s, with its history (None while
        identification is not ``enabled``, or before its first fitted step). The history starts again when the
        plots' clock does."""
        if not enabled:
            return None
        if self._history and t < self._history[-1][0]:  # the plots' clock restarted
            self._history.clear()
        return stiffness_view(identifier, plant, t, self._history)
