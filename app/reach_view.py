"""Reach in the app: each target's reachable region (``control.reach_check.ReachRegion``) for the goal markers, and
the reach check before autonomy starts (``control.reach_check.check_reach``).

A region is computed one target at a time while the tissue rests (a few seconds on the 2-core CPU, a quarter of a
second on CUDA), for the grasp and the tissue state of that moment; in the app on the CPU on a worker thread of its
own (``background``), so that the page stays live meanwhile (the selector copies the tissue state first, in the loop
thread). A new grasp, a new scene, a reset or an autonomy run makes the regions stale (a region finished after that
is dropped). The goal marker of a target is green while its goal lies inside the region, red outside it, and keeps
its colour while the region is being computed. Units: SI.
"""

from __future__ import annotations

import dataclasses
import logging
import threading

import numpy as np

from app.session_types import Target
from control.grasp import GraspConfig, GraspSelector
from control.loop import LoopSettings
from control.plant import Plant
from control.reach_check import LIMIT_NAMES, ReachRegion, ReachVerdict, check_reach
from sim.scenes import Scene

IN, OUT, UNKNOWN = "in", "out", ""
log = logging.getLogger(__name__)


def _selector(plant: Plant, scene: Scene, targets: list[Target], settings: LoopSettings,
              config: GraspConfig | None) -> GraspSelector:  # fmt: skip
    """A selector of the current grasp, targets and goals from the plant's state, with the controller's E."""
    task = settings.make_task([t.tet for t in targets], np.stack([t.weights for t in targets]),
                              np.stack([t.goal for t in targets]), np.stack([t.rest for t in targets]))  # fmt: skip
    config = config or GraspConfig.for_device(plant.device)
    E = config.youngs_modulus or plant.scene.material.youngs_modulus  # the tissue as stated (not MPPI's mismatch)
    config = dataclasses.replace(config, youngs_modulus=E)
    return GraspSelector(scene, task, plant.state, config, device=plant.device, rate_limit=settings.mppi.rate_limit)


class ReachAdvisor:
    """One session's reachable regions (by target vertex) and its reach check.

    Args:
        config: the grasp selector's settings (its solver and plan), default the device's.
        enabled: off: no regions and no check (a plant that is not a ``control.Plant`` is never checked).
    """

    def __init__(self, config: GraspConfig | None = None, enabled: bool = True, background: bool = False) -> None:
        self.config, self.enabled, self.background = config, enabled, background
        self._regions: dict[int, ReachRegion | None] = {}  # None: its computation failed (not tried again)
        self._epoch = 0  # bumps whenever the regions go stale
        self._lock = threading.Lock()
        self._job: threading.Thread | None = None
        self._fresh = False  # a background region finished since the last ``collect``

    def forget(self) -> None:
        """The grasp, the scene or the tissue's state changed: every region is stale."""
        with self._lock:
            self._regions.clear()
            self._epoch += 1

    def pending(self, targets: list[Target]) -> Target | None:
        """The next target (a display vertex) without a region, or None."""
        with self._lock:
            return next((t for t in targets if t.vertex is not None and t.vertex not in self._regions), None)

    def busy(self) -> bool:
        """Whether a background region is being computed."""
        return self._job is not None and self._job.is_alive()

    def collect(self) -> bool:
        """Whether a background region finished since the last call (the marks may have changed)."""
        with self._lock:
            fresh, self._fresh = self._fresh, False
        return fresh

    def compute(self, plant: Plant, scene: Scene, targets: list[Target], settings: LoopSettings) -> None:
        """The region of the next pending target (loop thread, the tissue at rest): computed here, or with
        ``background`` started on a worker thread (nothing while one runs)."""
        t = self.pending(targets)
        if t is None or not self.enabled or not settings.run.check_reach or not isinstance(plant, Plant):
            return
        if self.busy():
            return
        k = targets.index(t)
        sel = _selector(plant, scene, targets, settings, self.config)  # copies the tissue state
        if not self.background:
            self._regions[t.vertex] = ReachRegion.compute(sel, target=k)
            return
        epoch = self._epoch

        def work() -> None:
            try:
                region = ReachRegion.compute(sel, target=k)
            except Exception:  # a failed region leaves the marker uncoloured; the reach check still runs on Start
                log.exception("the reachable region of target %d failed", k + 1)
                region = None
            with self._lock:
                if epoch == self._epoch:
                    self._regions[t.vertex] = region
                    self._fresh = True

        self._job = threading.Thread(target=work, name="reach-region", daemon=True)
        self._job.start()

    def marks(self, targets: list[Target]) -> tuple[str, ...]:
        """Per target: ``IN`` where its goal lies in its region, ``OUT`` where not, ``UNKNOWN`` without a region."""
        out = []
        for t in targets:
            region = self._regions.get(t.vertex) if t.vertex is not None else None
            out.append(UNKNOWN if region is None else IN if region.contains(t.goal)[0] else OUT)
        return tuple(out)

    def why_out(self, targets: list[Target]) -> str:
        """A line on the targets whose goals lie outside their regions (what bounds each there), or ""."""
        parts = []
        for k, t in enumerate(targets):
            region = self._regions.get(t.vertex) if t.vertex is not None else None
            if region is None:
                continue
            inside, stop = region.contains(t.goal)
            if not inside:
                reach = region.reach(t.goal) * 1e3
                parts.append(f"target {k + 1}: {reach:.0f} mm in that direction ({LIMIT_NAMES.get(stop, stop)})")
        return "; ".join(parts)

    def check(self, plant: Plant, scene: Scene, targets: list[Target], settings: LoopSettings) -> ReachVerdict | None:
        """The reach check of the current grasp toward every goal (None where it does not apply, or where the
        setting ``run.check_reach`` is off)."""
        if not self.enabled or not settings.run.check_reach or not isinstance(plant, Plant) or not targets:
            return None
        return check_reach(_selector(plant, scene, targets, settings, self.config))
