"""Autonomy in the app: the closed loop on the session's plant and targets (rebuilt when they or the settings
change, restarted at each hand-over), the reach check before a run starts, one step of a run (``Autonomy.advance``)
and the words a finished (or failed) run ends with.

The session (``app/session.py``) calls these from its loop thread only; the physics and the optimisation are
``control.ClosedLoop``'s. Units: SI.
"""

from __future__ import annotations

import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from app.session_types import Target
from control.identify_loop import IdentifyingFactory
from control.loop import STALL_WINDOW, ClosedLoop, ControllerFactory, LoopSettings, LoopStep
from control.plant import Plant
from control.reach import ReachProbe, describe_reach

# what stops a probe that means the goal is out of reach (not "steps": the probe only ran out of its budget)
OUT_OF_REACH = ("strain limit", "force limit", "stalled", "workspace")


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
        limit = "strain" if step.stalled == "strain" else "gripper force"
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
    """The session's closed loop and reach probe.

    Args:
        controller_factory: the closed loop's controller (None: MPPI, with online identification when the settings
            ask for it: ``control.identify_loop.IdentifyingFactory``).
        check_reach: before a run, drive a shadow of the plant toward the goals (``control.reach.ReachProbe``; a
            plant that is not a ``control.Plant`` is not checked).
    """

    def __init__(self, controller_factory: ControllerFactory | None, check_reach: bool = True) -> None:
        self.controller_factory = controller_factory
        # the default controller: MPPI, identifying the stiffness while ``settings.identify.enabled``; its
        # identifier (and estimate) outlives the loop's rebuilds
        self.identify = IdentifyingFactory()
        self.check_reach = check_reach
        self.loop: ClosedLoop | None = None
        self.stale = True  # the settings or the targets changed: rebuild the loop before its next step
        self._probe: ReachProbe | None = None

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

    def reach_warning(self, plant: Plant, loop: ClosedLoop, rate_limit: float) -> str | None:
        """Drive a shadow of the plant straight toward the loop's goals; if a limit stops it first, the warning to
        show now (rather than after the loop has run into that limit); else None."""
        if not self.check_reach or not isinstance(plant, Plant):
            return None
        if self._probe is None or self._probe.source is not plant:
            self._probe = ReachProbe(plant)
        start_mm = loop.task.errors(plant.points(loop.task.point_tet, loop.task.point_weights)) * 1e3
        r = self._probe.check(loop.task, rate_limit=rate_limit)
        if r.reached or r.why not in OUT_OF_REACH:
            return None
        return (describe_reach(r, start_mm).capitalize() + ". Autonomy runs anyway and stops if it is held at a limit "
                "without progress.")  # fmt: skip

    def advance(self, plant: Plant, targets: list[Target], settings: LoopSettings, *, fresh: bool,
                warn: Callable[[str], None]) -> Advance:  # fmt: skip
        """One ``ClosedLoop.step`` toward the targets' goals (retargets on the fly; ``fresh``: a hand-over, the loop
        restarts from the plant's state and the reach check's warning, if any, goes to ``warn`` before the step).
        A controller failure ends the run (the loop is dropped; the plant is not reset), not the server."""
        try:
            loop = self.loop_for(plant, targets, settings, fresh=fresh)
            loop.set_goals(np.stack([t.goal for t in targets]))
            warning = self.reach_warning(plant, loop, settings.mppi.rate_limit) if fresh else None
            if warning:
                warn(warning)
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
