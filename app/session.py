"""The live session: threads, requests, modes and snapshots around one ``control.ClosedLoop``.

GUI callbacks only call the request methods here (they take the lock for microseconds and never wait
for the simulation); the loop thread applies the requests between control steps and publishes an
immutable ``Snapshot`` that the render side reads. Several browser tabs share one session. The
physics and the optimisation are the closed loop's (``control/loop.py``): autonomy is
``ClosedLoop.step()``, the same rule as the headless ``tissue-mppi run``.

Modes: ``idle`` (grippers held), ``teleop`` (a gripper is being dragged by hand; it follows the hand at
the rate limit) and ``autonomy`` (the controller commands the grippers every iteration). Taking a
gripper by hand pauses autonomy; "Start autonomy" hands over from the current state with no reset.
While idle the plant is stepped only as long as the tissue still moves; then the loop thread sleeps
until a request arrives.

The snapshot and the plots' history are built by ``app/session_publish.py``; the closed loop's lifecycle (rebuilt
when the settings or targets change, the reach check, how a run ends) is ``app/session_autonomy.py``.

Units: SI inside (m, s, Pa); ``*_mm`` fields are millimetres for display.
"""

from __future__ import annotations

import collections
import dataclasses
import threading
import time
import traceback
from collections.abc import Callable

import numpy as np

import sim
from app import assist
from app.reach_view import ReachAdvisor
from app.session_autonomy import Autonomy
from app.session_publish import Publisher
from app.session_types import Snapshot, Target, clamp_to_workspace
from control.grasp import GraspConfig
from control.loop import ControllerFactory, LoopSettings
from control.plant import Plant
from control.task import target_label

MODES = ("idle", "teleop", "autonomy")
# a snapshot is built at most this often while the plant steps faster (the display draws at most 40 frames/s); every
# plant step still goes into the clock, the plots' history and the rate
SNAPSHOT_MIN_S = 1.0 / 60.0
# idle: the plant is stepped while some node moves more than this in one control step (m; 0.01 mm is far below
# what a screen shows), then the loop sleeps until a request
IDLE_MOTION = 1e-5
IDLE_WAKE_S = 1.0  # s: a sleeping loop looks at its stop flag this often

PlantFactory = Callable[[sim.Scene, LoopSettings], Plant]


def default_plant(scene: sim.Scene, settings: LoopSettings) -> Plant:
    return settings.make_plant(scene)


class Session:
    """Plant + closed loop + targets, advanced by one background thread (``start``) or by ``step_once``.

    Args:
        scene: a scene name or path, or a ``Scene``.
        settings: the loop's settings (default ``LoopSettings.for_device(device)``).
        device: Warp device (replaces ``settings.run.device`` when given).
        controller_factory: the closed loop's controller (default MPPI; tests inject simpler ones).
        plant_factory: ``f(scene, settings) -> plant`` (default ``settings.make_plant``, settled).
        realtime: the thread paces the plant to wall-clock time: one control step (``dt`` s of plant time) per ``dt``
            of wall time at most, in every mode (autonomy too: the control rate is then 1 / dt, or less where an
            iteration takes longer). False: as fast as possible (``set_realtime``); tests step as fast as they like.
        check_reach: each target's reachable region for its goal marker, and before autonomy starts the reach
            check (``app/reach_view.py``): a goal out of reach is refused with the reason, and grasps are suggested
            (a plant that is not a ``control.Plant`` is not checked).
        grasp: "Suggest grasp"'s selector settings (default: the device's, ``GraspConfig.for_device``).
        reach_in_background: compute the reachable regions on a worker thread (the app on the CPU, where a region
            takes seconds: the page stays live meanwhile); off, in the loop thread (on CUDA, where it takes a quarter
            of a second and a second thread's launches could meet the controller's graph capture; and the tests).

    The controller (and "Suggest grasp") knows the tissue as ``scene`` is, with the plant's material: a plant
    factory may give the plant more than that (a stiff inclusion), which then stays hidden from them.
    """

    def __init__(
        self,
        scene: str | sim.Scene = "liver",
        *,
        settings: LoopSettings | None = None,
        device: str | None = None,
        controller_factory: ControllerFactory | None = None,
        plant_factory: PlantFactory | None = None,
        realtime: bool = True,
        check_reach: bool = True,
        grasp: GraspConfig | None = None,
        reach_in_background: bool = False,
    ) -> None:
        settings = settings or LoopSettings.for_device(device or "cpu")
        if device is not None and device != settings.run.device:
            settings = settings.with_value("run", "device", device)
        self.settings = settings
        self.plant_factory = plant_factory or default_plant
        self._realtime = bool(realtime)
        self._last_snapshot = -np.inf  # perf_counter of the last snapshot built
        self._auto = Autonomy(controller_factory)
        self._reach = ReachAdvisor(grasp, enabled=check_reach, background=reach_in_background)
        self._plan_travel: np.ndarray | None = None  # (G, 3) m: the last reach check's planned gripper travel
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._notes: collections.deque = collections.deque(maxlen=50)
        self._note_seq = 0
        self._pub = Publisher()
        self._requests: list[tuple] = []
        self.snapshot: Snapshot | None = None
        self.plant_steps = 0  # plant steps taken by this session (the idle loop takes none)
        self.autonomy_steps = 0  # of which controller iterations (every autonomy run of the session)
        self._assist = assist.Assist(grasp)  # the last "Suggest grasp" and the identified stiffness's history
        self._load_scene(scene if isinstance(scene, sim.Scene) else sim.make_scene(scene))

    @property
    def device(self) -> str:
        return self.settings.run.device

    # ================================================================== requests (any thread, never block)
    def _changed(self) -> None:
        """Called under the lock by every request: the loop publishes (and wakes if it sleeps)."""
        self._dirty = True
        self._wake.set()

    def request_gripper(self, g: int, position: np.ndarray) -> None:
        """Teleop: gripper ``g`` should go to ``position`` (3,) m (at the rate limit). Pauses autonomy."""
        p = np.asarray(position, float).reshape(3)
        if not np.all(np.isfinite(p)) or not 0 <= g < len(self._grip_goal):
            return
        with self._lock:
            self._grip_goal[g] = clamp_to_workspace(self.scene, p, self._grip_goal[g][2])[0]
            if self._mode == "autonomy":
                self._note("Autonomy paused", "A gripper was taken by hand (teleop wins).", "info")
            self._mode = "teleop"
            self._changed()

    def release_gripper(self, g: int) -> None:
        """The hand let go of gripper ``g``: it stays where it is going."""
        with self._lock:
            if self._mode == "teleop":
                self._mode = "idle"
            self._changed()

    def add_target_vertex(self, vertex: int) -> tuple[bool, str]:
        """Make display-surface ``vertex`` a target with its goal at its current position."""
        with self._lock:
            V = len(self.scene.surface_vertices)
            if not 0 <= vertex < V:
                return False, f"vertex {vertex} is not on the surface (0..{V - 1})"
            if self._vertex_clamped[vertex]:
                return False, f"vertex {vertex} is clamped (fixed to the body): a clamped point cannot be a target"
            if any(t.vertex == vertex for t in self._targets):
                return False, f"vertex {vertex} is already a target"
            snap = self.snapshot
            current = snap.surface[vertex] if snap is not None else self.scene.surface_vertices[vertex]
            surf = self._pub.surface
            self._targets.append(Target(int(surf.tet[vertex]), surf.weights[vertex].copy(),
                                        self.scene.surface_vertices[vertex].copy(), np.array(current, float),
                                        vertex))  # fmt: skip
            self._auto.stale = True
            self._changed()
            name = target_label(len(self._targets) - 1)
            self._message = (f"{name} at vertex {vertex}. Its goal (the sphere on it) starts there: drag its gizmo, "
                             "or type the goal in 'Goal, absolute (mm)', then Start autonomy. The sphere turns green "
                             "where the goal is in reach of the grasp, red where it is not")  # fmt: skip
            return True, self._message

    def add_target(self, tet: int, weights: np.ndarray, rest: np.ndarray, goal: np.ndarray,
                   vertex: int | None = None) -> str:  # fmt: skip
        """A target at a material point (tet (int), barycentric ``weights`` (4,), ``rest`` (3,) m) with ``goal``
        (3,) m taken as given (scenario files: ``control.runner.scenario_targets`` resolved it); ``vertex``: the
        display vertex it is, if it is one."""
        with self._lock:
            self._targets.append(Target(int(tet), np.asarray(weights, float), np.asarray(rest, float),
                                        np.asarray(goal, float).copy(), vertex))  # fmt: skip
            self._auto.stale = True
            self._changed()
            return f"{target_label(len(self._targets) - 1)} added"

    def remove_target(self, k: int) -> None:
        with self._lock:
            if 0 <= k < len(self._targets):
                del self._targets[k]
                self._auto.stale = True
                if not self._targets and self._mode == "autonomy":
                    self._mode = "idle"
                self._changed()

    def clear_targets(self) -> None:
        with self._lock:
            self._targets.clear()
            self._auto.stale = True
            if self._mode == "autonomy":
                self._mode = "idle"
            self._changed()

    def set_goal(self, k: int, position: np.ndarray) -> tuple[np.ndarray, bool]:
        """Move goal ``k`` (retargets on the fly), clamped to the workspace (and kept in its plane on a planar
        scene). Returns (goal as stored (3,) m, whether it was clamped)."""
        p = np.asarray(position, float).reshape(3)
        with self._lock:
            if not 0 <= k < len(self._targets):
                return p, False
            t = self._targets[k]
            if not np.all(np.isfinite(p)):
                return t.goal.copy(), True
            q, clamped = clamp_to_workspace(self.scene, p, t.goal[2])
            if clamped:
                self._note("Goal clamped", f"the goal of {target_label(k)} was outside the workspace and was clamped "
                           "to it.", "warning")  # fmt: skip
            t.goal = q
            self._changed()
            return q.copy(), clamped

    def pick_grasp_vertex(self, vertex: int) -> tuple[bool, str]:
        """Move the nearest gripper's grasp to display ``vertex`` (rest position); the scene resets."""
        return self._regrasp(*assist.grasp_at_vertex(self.scene, vertex, self._vertex_clamped))

    def suggest_grasps(self) -> tuple[bool, str]:
        """Score candidate grasps for the current targets and goals (``control.grasp``) in the loop thread; the
        ranked candidates appear in the snapshot (``Snapshot.grasps``). Autonomy pauses while they are scored."""
        with self._lock:
            if not self._targets:
                return False, "pick at least one target and set its goal first"
            if self._mode == "autonomy":
                self._mode = "idle"
        self._push(("suggest",))
        return True, "scoring candidate grasps..."

    def accept_grasp(self, c: int) -> tuple[bool, str]:
        """Take suggested grasp set ``c`` (an index into ``Snapshot.grasps``): the grippers grasp there; the scene
        resets with the targets and goals kept."""
        return self._regrasp(*self._assist.take(self.scene, c))

    def edit_scene(self, scene: sim.Scene) -> None:
        """Reset to an edited version of the current scene (``app/scene_edit.py``: a fixed region more or less), the
        targets and goals at display vertices kept."""
        self._push(("scene", scene, True))

    def _regrasp(self, scene: sim.Scene | None, text: str) -> tuple[bool, str]:
        """Reset to ``scene`` (a new grasp; the targets and goals kept), unless None: refused, ``text`` says why."""
        if scene is not None:
            self._push(("scene", scene, True))
        return scene is not None, text

    def start_autonomy(self) -> tuple[bool, str]:
        """Hand over to the closed loop from the current state (refused with no target, or with every target
        already within tolerance of its goal)."""
        with self._lock:
            if not self._targets:
                return False, "pick at least one target first (click the tissue)"
            snap = self.snapshot
            tol_mm = self.settings.get("task", "tolerance") * 1e3
            # the targets where the last snapshot saw them, against the goals as they are now: a goal moved just
            # before the press (an edit, then Start) counts before the loop thread has published it
            if snap is not None and len(snap.targets) == len(self._targets):
                errs = np.linalg.norm(snap.targets - np.stack([t.goal for t in self._targets]), axis=1) * 1e3
            else:
                errs = None
            if errs is not None and np.all(errs < tol_mm):
                return False, (f"every target is already within {tol_mm:g} mm of its goal: move a goal first (drag "
                               "its gizmo or type Goal (mm))")  # fmt: skip
            self._mode = "autonomy"
            self._success = None
            self._message = "autonomy running"
            self._autonomy_fresh = True
            self._changed()
        return True, "autonomy started"

    def pause(self) -> None:
        with self._lock:
            if self._mode == "autonomy":
                self._mode = "idle"
                self._message = f"paused at iteration {self._iteration}"
            self._changed()

    def reset_scene(self) -> None:
        """Back to rest (targets and goals are kept)."""
        self._push(("reset",))

    def set_scene(self, scene: str | sim.Scene) -> None:
        """Load another scene (targets cleared). Raises ValueError for an unknown scene name."""
        sc = scene if isinstance(scene, sim.Scene) else sim.make_scene(scene)
        self._push(("scene", sc, False))

    def update_setting(self, group: str, name: str, value) -> LoopSettings:
        """Validate and apply one setting (``LoopSettings.with_value``: SI value; ValueError names the setting and
        what is allowed). The controller is rebuilt at its next iteration; a plant setting rebuilds the plant
        from its current deformation."""
        with self._lock:
            new = self.settings.with_value(group, name, value)
            rebuild = group == "plant" or (group == "mppi" and name == "dt")
            self.settings = new
            self._auto.stale = True
            self._changed()
        if rebuild:
            self._push(("plant",))
        return new

    def say(self, message: str) -> None:
        """Show ``message`` on the status line (until the next event replaces it)."""
        with self._lock:
            self._message = message
            self._changed()

    def notifications_since(self, seq: int) -> list[tuple[int, str, str, str]]:
        """Notifications ``(seq, title, body, level)`` newer than ``seq``."""
        with self._lock:
            return [n for n in self._notes if n[0] > seq]

    def set_realtime(self, on: bool) -> None:
        """Pacing: the plant advances in real time (True) or as fast as possible (False)."""
        with self._lock:
            self._realtime = bool(on)
            self._changed()

    @property
    def realtime(self) -> bool:
        return self._realtime

    @property
    def mode(self) -> str:
        return self._mode

    @property
    def stepping(self) -> bool:
        """Whether the loop steps the plant now (autonomy, teleop, or the tissue still moving)."""
        return self._mode != "idle" or self._moving

    @property
    def targets(self) -> list[Target]:
        with self._lock:
            return [dataclasses.replace(t) for t in self._targets]

    # ================================================================== thread
    def start(self) -> None:
        if self._thread is None:
            self._stop.clear()
            self._thread = threading.Thread(target=self._run, name="tissue-session", daemon=True)
            self._thread.start()

    def close(self) -> None:
        self._stop.set()
        self._wake.set()
        if self._thread is not None:
            self._thread.join(timeout=10)
            self._thread = None

    def _run(self) -> None:
        while not self._stop.is_set():
            self._wake.clear()
            t0 = time.perf_counter()
            self.step_once(throttle=True)
            if not self.stepping:  # nothing moves: sleep until a request (or the stop flag)
                self._wake.wait(IDLE_WAKE_S)
            elif self._realtime:  # at most one control step of plant time per dt of wall time
                time.sleep(max(0.0, self.plant.dt - (time.perf_counter() - t0)))
            else:
                time.sleep(0)  # flat out; the render thread may take the GIL here

    def step_once(self, throttle: bool = False) -> Snapshot:
        """One loop iteration: apply requests; one control step of the plant unless idle and at rest; publish a
        snapshot if anything changed (``throttle``: at most every ``SNAPSHOT_MIN_S`` while only the plant moves,
        as the thread does)."""
        self._step_diagnostics = None
        try:
            self._apply_requests()
            if self._mode == "autonomy" and self._autonomy_fresh and self._dirty:
                # a hand-over: show it before the first iteration, which builds the controller and probes the
                # reach (seconds; tens of them on a cold kernel cache)
                self._publish(None)
            if self._mode == "autonomy":
                cmd = self._autonomy_step()
            elif self.stepping:
                cmd = self._hand_step()
            else:
                cmd = None
                self._reach_regions()
            if cmd is not None and not self.plant.is_finite():
                self._blow_up("the plant's state is not finite")
            elif cmd is not None or self._dirty or self.snapshot is None:
                self._publish(cmd, self._step_diagnostics, throttle)
        except Exception as e:  # the server never dies: report, reset, carry on
            traceback.print_exc()
            self._blow_up(f"{type(e).__name__}: {e}")
        return self.snapshot

    # ================================================================== internals (loop thread)
    def _note(self, title: str, body: str, level: str = "info") -> None:
        self._note_seq += 1
        self._notes.append((self._note_seq, title, body, level))

    def _push(self, req: tuple) -> None:
        with self._lock:
            self._requests.append(req)
            self._changed()

    def _load_scene(self, scene: sim.Scene, keep_targets: bool = False) -> None:
        """Build the plant of ``scene`` (outside the lock: it takes a while), then swap it in."""
        plant = self.plant_factory(scene, self.settings)
        with self._lock:
            surf = self._pub.load(scene, plant)
            old = getattr(self, "_targets", [])
            targets = [t for t in old if t.vertex is not None] if keep_targets else []
            for t in targets:
                t.tet, t.weights = int(surf.tet[t.vertex]), surf.weights[t.vertex].copy()
            self.scene, self.plant = scene, plant
            self._auto.identify.nominal = scene  # an inclusion only the plant has stays hidden
            self._vertex_clamped = surf.clamped
            self._targets = targets
            self._grip_goal = [p.copy() for p in plant.gripper_positions()]
            self._mode = "idle"
            self._moving = not plant.settled
            self._iteration = 0
            self._success = None
            self._message = f"scene {scene.name}: click the tissue to pick a target"
            self._auto.forget()
            self._autonomy_fresh = True
            self._iter_ms = 0.0
            self._assist.forget_grasps()  # suggestions were for the old grasp
            self._reach.forget()
            self._dirty = True

    def _apply_requests(self) -> None:
        with self._lock:
            reqs, self._requests = self._requests, []
        for req in reqs:
            if req[0] == "reset":
                self.plant.reset()
                self._grip_goal = [p.copy() for p in self.plant.gripper_positions()]
                with self._lock:
                    self._mode, self._iteration, self._success = "idle", 0, None
                    self._moving = not self.plant.settled
                    self._message = "scene reset"
                    self._pub.reset()
                    self._auto.stale = True
                    self._reach.forget()
            elif req[0] == "scene":
                self._load_scene(req[1], keep_targets=req[2])
            elif req[0] == "suggest":
                self._suggest_grasps()
            elif req[0] == "plant":
                old = self.plant
                new = self.plant_factory(self.scene, self.settings)
                new.state.assign(old.state)  # keep the current deformation
                e = self.settings.plant.youngs_modulus
                with self._lock:
                    self.plant = new
                    self._moving = True  # the new material finds its own equilibrium
                    self._auto.stale = True
                    text = f"plant Young's modulus now {e / 1e3:.3g} kPa" if e else "the scene's material"
                    self._note("Tissue", text)

    def _autonomy_step(self) -> np.ndarray | None:
        """One ``ClosedLoop.step`` (``Autonomy.advance``); the mode goes back to idle when the run ends (done, or a
        controller error). None: no plant step."""
        with self._lock:
            targets = list(self._targets)
        fresh, self._autonomy_fresh = self._autonomy_fresh, False
        if fresh:  # a hand-over: the plots' clock starts again, and a goal out of reach is refused now
            self._pub.timeline.restart()
            if not self._reach_ok(targets):
                return None
        self._reach.forget()  # the tissue moves: the regions were for where it was
        r = self._auto.advance(self.plant, targets, self.settings, fresh=fresh, travel=self._plan_travel)
        if r.stepped:
            self._step_diagnostics = r.step.diagnostics
            self.plant_steps += 1
            self.autonomy_steps += 1
            self._iter_ms = r.ms
            self._grip_goal = [p.copy() for p in r.step.command]
        if r.step is not None:
            self._iteration = r.step.iteration
            self._moving = True  # the tissue settles after the run; the idle loop steps until it rests
        if r.end is not None:
            with self._lock:
                self._mode, self._success, self._message = "idle", r.end.success, r.end.message
                self._note(r.end.title, r.end.message, r.end.level)
                self._dirty = True
        return r.step.command if r.stepped else None

    def _reach_ok(self, targets: list[Target]) -> bool:
        """The reach check before autonomy (``ReachAdvisor.check``); a goal out of reach is refused, with the reason,
        and grasps are suggested for the targets and goals (loop thread)."""
        verdict = self._reach.check(self.plant, self.scene, targets, self.settings)
        self._plan_travel = None if verdict is None else verdict.travel  # the controller starts along the plan
        if verdict is None or verdict.reachable:
            return True
        text = (f"Goal out of reach: {verdict.message().removeprefix('out of reach with this grasp: ')}. Autonomy "
                "did not start. Suggesting grasps for these goals: take one (click a sphere, or Use best grasp), "
                "then Start autonomy.")  # fmt: skip
        with self._lock:
            self._mode, self._success, self._message, self._iteration = "idle", False, text, 0
            self._note("Goal out of reach", text, "warning")
            self._dirty = True
        self._suggest_grasps()
        return False

    def _reach_regions(self) -> None:
        """While the tissue rests: the reachable region of the next target that has none (``ReachAdvisor``; in the
        app on a worker thread, whose result is picked up here)."""
        if self._reach.collect():
            with self._lock:
                self._dirty = True
        with self._lock:
            targets = list(self._targets)
        if self._reach.pending(targets) is None:
            return
        self._reach.compute(self.plant, self.scene, targets, self.settings)
        if not self._reach.background:
            with self._lock:
                self._dirty = True

    def _hand_step(self) -> np.ndarray:
        """Idle / teleop: each gripper moves toward its hand-set goal at the rate limit."""
        cur = self.plant.gripper_positions()
        goal = np.stack(self._grip_goal) if len(self._grip_goal) else cur
        d = goal - cur
        n = np.linalg.norm(d, axis=1, keepdims=True)
        rate = self.settings.mppi.rate_limit
        cmd = cur + d * np.minimum(1.0, rate / np.maximum(n, 1e-12))
        self.plant.step(cmd)
        self.plant_steps += 1
        return cmd

    def _publish(self, cmd: np.ndarray | None, diagnostics=None, throttle: bool = False) -> None:
        """Measure the plant after a step with ``cmd`` (None: no step; ``diagnostics``: the closed loop's of this
        step, if it has them) and publish the next snapshot (``throttle``: only if something else changed, the plant
        did not step or stops stepping, or ``SNAPSHOT_MIN_S`` has passed since the last)."""
        with self._lock:
            targets = list(self._targets)
            dirty, self._dirty = self._dirty, False
        frame = self._pub.measure(self.plant, targets, cmd, autonomy=self._mode == "autonomy", diagnostics=diagnostics)
        if cmd is not None and self._mode != "autonomy" and np.isfinite(frame.motion):
            grip_at_goal = np.allclose(self.plant.gripper_positions(), np.stack(self._grip_goal), atol=1e-7)
            self._moving = self._mode == "teleop" or not (frame.motion < IDLE_MOTION and grip_at_goal)
        now = time.perf_counter()
        recent = now - self._last_snapshot < SNAPSHOT_MIN_S
        if throttle and recent and cmd is not None and not dirty and self.stepping and self.snapshot is not None:
            return
        self._last_snapshot = now
        snap = self._pub.snapshot(
            self.plant, targets, frame, settings=self.settings, stepping=self.stepping, mode=self._mode,
            iteration=self._iteration, ms_per_iteration=self._iter_ms, success=self._success, message=self._message,
            realtime=self._realtime,
            stiffness=self._assist.stiffness(self._auto.identify.identifier, self.plant, self._pub.timeline.time,
                                             self.settings.identify.enabled),
            grasps=self._assist.grasps, goal_marks=self._reach.marks(targets),
        )  # fmt: skip
        with self._lock:
            self.snapshot = snap

    def _suggest_grasps(self) -> None:
        """Score candidate grasps from the plant's current state for the current targets and goals (loop thread).
        The state that asked for them (autonomy paused, or refused for a goal out of reach, and why) is published
        first: the scoring takes seconds (tens of them on a loaded CPU), and the tabs would show the old status."""
        if self._dirty:
            self._publish(None)
        with self._lock:
            targets = list(self._targets)
        identified = self._auto.identify.identifier if self.settings.identify.enabled else None
        note = self._assist.suggest(self.plant, targets, self.settings, identified, self.scene)
        if note is not None:
            with self._lock:
                self._note(*note)
                self._dirty = True

    def _blow_up(self, why: str) -> None:
        with self._lock:
            self._note("Numerical blow-up: scene reset", why, "error")
            self._requests.insert(0, ("reset",))
            self._mode = "idle"
            self._auto.forget()
        try:
            self._apply_requests()
            self._publish(None)
        except Exception:
            traceback.print_exc()


__all__ = ["MODES", "Session", "Snapshot", "Target"]
