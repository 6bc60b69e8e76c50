"""Autonomy in the app: the closed loop on the session's plant and targets (rebuilt when they or the settings
change, restarted at each hand-over), the reach check before a run starts, one step of a run (``Autonomy.advance``)
and the words a finished (or failed) run ends with.

The session (``app/session.py``) calls these from its loop thread only; the physics and the optimisation are
``control.ClosedLoop``'s. Units: SI.
"""

from __future__ import annotations

import time
import traceback
from dataclasses import dataclass

import numpy as np

from app.session_types import Target
from control.identify_loop import IdentifyingFactory
from control.loop import STALL_WINDOW, ClosedLoop, ControllerFactory, LoopSettings, LoopStep
from control.plant import Plant


@dataclass(frozen=True)
class Outcome:
    """How an autonomy run ended: the session's success flag and message, and its notification."""

    success: bool
    message: str
    title: str
    level: str  # info, success, warning or error


def outcome(step: LoopStep, loop: ClosedLoop) -> Outcome | None:
    """The end of a run after ``step`` (None while it runs, or after a blow-up: the session resets then)."""
    if not step.finite or not (step.converged or step.exhausted or step.stalled):
        return None
    tol = loop.task.tolerance * 1e3
    errs = ", ".join(f"{e * 1e3:.1f}" for e in step.errors)
    if step.converged:
        msg = f"converged: all targets within {tol:g} mm after {step.iteration} iterations"
        return Outcome(True, msg, "Autonomy finished", "success")
    if step.stalled:
        if step.stalled == "progress":
            msg = f"stopped: no progress in {loop.patience} iterations, error {errs} mm"
            return Outcome(False, msg, "Autonomy stopped", "warning")
        limit = {"strain": "tissue strain", "jaw": "jaw strain"}.get(step.stalled, "gripper force")
        msg = (f"stopped: held at the {limit} limit without progress for {STALL_WINDOW} iterations, error {errs} mm: "
               "the goal is out of reach")  # fmt: skip
        return Outcome(False, msg, "Goal out of reach", "warning")
    msg = f"stopped at the iteration limit ({loop.max_iterations}): error {errs} mm (goal unreachable?)"
    return Outcome(False, msg, "Autonomy stopped", "warning")


@dataclass(frozen=True)
class Advance:
    """One autonomy step in the session (``Autonomy.advance``)."""

    step: LoopStep | None  # None: the controller failed (``end`` says how)
    stepped: bool  # the plant took a step (a controller iteration)
    ms: float  # the step alone (not the loop's build, nor the reach check), ms; 0 where the plant did not step
    end: Outcome | None  # how the run ended, if it did (``outcome``, or the controller's error)


class Autonomy:
    """The session's closed loop.

    Args:
        controller_factory: the closed loop's controller (None: MPPI, with online identification when the settings
            ask for it: ``control.identify_loop.IdentifyingFactory``).
    """

    def __init__(self, controller_factory: ControllerFactory | None) -> None:
        self.controller_factory = controller_factory
        # the default controller: MPPI, identifying the stiffness while ``settings.identify.enabled``; its
        # identifier (and estimate) outlives the loop's rebuilds
        self.identify = IdentifyingFactory()
        self.loop: ClosedLoop | None = None
        self.stale = True  # the settings or the targets changed: rebuild the loop before its next step

    def forget(self) -> None:
        """Drop the loop (a new scene, a controller error or a blow-up): the next run builds a new one."""
        self.loop = None

    def loop_for(self, plant: Plant, targets: list[Target], settings: LoopSettings, *, fresh: bool) -> ClosedLoop:
        """The closed loop on ``plant`` and ``targets``: rebuilt when stale or on another plant, else restarted
        from the plant's current state when ``fresh`` (a hand-over). The caller hands it the goals
        (``ClosedLoop.set_goals``)."""
        goals = np.stack([t.goal for t in targets])
        if self.loop is None or self.stale or self.loop.plant is not plant:
            task = settings.make_task([t.tet for t in targets], np.stack([t.weights for t in targets]), goals,
                                      np.stack([t.rest for t in targets]))  # fmt: skip
            self.identify.config = settings.identify
            self.loop = ClosedLoop.from_settings(plant, task, settings, self.controller_factory or self.identify)
            self.stale = False
        elif fresh:
            self.loop.restart()
        return self.loop

    def advance(self, plant: Plant, targets: list[Target], settings: LoopSettings, *, fresh: bool,
                travel: np.ndarray | None = None) -> Advance:  # fmt: skip
        """One ``ClosedLoop.step`` toward the targets' goals (retargets on the fly; ``fresh``: a hand-over, the loop
        restarts from the plant's state, its controller seeded along the reach check's planned gripper ``travel``
        (G, 3) m if given, as ``run`` does).
        A controller failure ends the run (the loop is dropped; the plant is not reset), not the server."""
        try:
            loop = self.loop_for(plant, targets, settings, fresh=fresh)
            loop.set_goals(np.stack([t.goal for t in targets]))
            if fresh and travel is not None:
                loop.start_along(travel)
            t0 = time.perf_counter()
            before = loop.iteration
            step = loop.last if loop.last.done else loop.step()
        except Exception as e:
            traceback.print_exc()
            self.forget()
            msg = f"autonomy stopped: controller error: {type(e).__name__}: {e}"
            return Advance(None, False, 0.0, Outcome(False, msg, "Controller error", "error"))
        stepped = step.iteration > before
        ms = (time.perf_counter() - t0) * 1e3 if stepped else 0.0
        return Advance(step, stepped, ms, outcome(step, loop))
