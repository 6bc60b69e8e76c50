"""``tissue-mppi serve`` (the default command): the web app on viser.

Wiring: ``Session`` (plant + controller + targets, one background thread) -> ``Snapshot`` ->
``SceneView`` (3-D scene) and ``Panel`` (GUI, plots), pushed by the render loop here at ``fps``
frames per second. Between two plant states the displayed mesh is interpolated linearly over the
measured interval between them, so the motion stays smooth while an MPPI iteration takes longer
than a frame.
"""

from __future__ import annotations

import contextlib
import dataclasses
import io
import signal
import socket
import sys
import threading
import time
from pathlib import Path

import numpy as np
import viser

from app.access import DEFAULT_MAX_CLIENTS, Gate, choose_token, guarded_server, open_urls
from app.assist import SUGGEST_FAILED, SUGGESTED
from app.cli_settings import keys, parse_sets, set_flag, with_settings_help
from app.gui import Panel, notify
from app.mesh_flags import MeshArg, MeshFlags, given
from app.operator_control import Control
from app.scene_edit import MARK_FIXED, SceneEditor
from app.scene_view import SceneView
from app.session import Session, Snapshot
from sim.files import atomic_write
from sim.scenes import SCENE_NAMES

# the settings a session takes (identification and grasp selection are the headless runner's)
SET_KEYS = keys(("plant", "predictor", "controller", "cost", "safety", "run"), exclude=("run.device",))

# frames per second the render loop pushes while something moves: on CUDA above the 30 mesh updates per second the
# GPU issue asks for; on the CPU fewer (each frame costs a software-rendered tab CPU the controller needs)
DISPLAY_FPS = {"cpu": 20.0, "cuda": 40.0}


class App:
    """One viser server showing one session (every tab shares both)."""

    def __init__(self, server: viser.ViserServer, session: Session, *, scene_options: tuple[str, ...] = SCENE_NAMES,
                 record_path: Path | None = None, fps: float | None = None,
                 welcome: tuple[str, str] | None = None) -> None:  # fmt: skip
        self.server = server
        self.session = session
        self.fps = float(fps or DISPLAY_FPS["cuda" if session.device.startswith("cuda") else "cpu"])
        self.view = SceneView(server, session)
        self.record_path = record_path
        self._serializer = None
        self._last_frame = time.perf_counter()
        self.panel = Panel(server, session, scene_options, on_heatmap=self._heatmap, on_record=self._record)
        # one operator drives, other tabs watch; each tab's control line goes under the Device line
        self.control = Control(server, order=self.panel.scene.order - 0.5)
        self.scene_edit = SceneEditor(server, session)  # mark fixed regions, Save scenario (app/scene_edit.py)
        self._note_seq = 0
        self._shown: Snapshot | None = None
        self._from = self._to = None
        self._t_from = 0.0
        self._interval = 0.1
        self._last_version = -1
        self._last_panel = 0.0
        self.frames_pushed = 0
        self._framed_scene = -1
        self._view_key: tuple = ()
        self._arrived = True
        server.scene.on_click()(self._on_click)
        self.welcome = welcome  # (title, body): a notification for every tab that opens
        server.on_client_connect(self._on_connect)

    # ------------------------------------------------------------------ callbacks
    def _on_connect(self, client) -> None:
        if self.welcome is not None:
            notify(self.server, *self.welcome, "info", client, seconds=15.0)

    def _on_click(self, event) -> None:
        """A click in the 3-D view: ray-cast the current deformed surface (never blocks the loop)."""
        from app.picking import pick_vertex

        mode = self.panel.click_mode.value
        if mode == "camera only":
            return
        snap = self.session.snapshot
        if snap is None:
            return
        c = self._grasp_hit(snap, np.asarray(event.ray_origin, float), np.asarray(event.ray_direction, float))
        if c is not None:  # a suggested grasp's sphere: take it
            ok, msg = self.session.accept_grasp(c)
            notify(self.server, "Grasp" if ok else "No grasp", msg, "success" if ok else "warning", event.client)
            return
        hit = pick_vertex(np.asarray(event.ray_origin), np.asarray(event.ray_direction), snap.surface,
                          self.session.scene.surface_faces)  # fmt: skip
        if hit is None:
            return  # a click on empty space does nothing
        vertex, _ = hit
        if mode == MARK_FIXED:
            ok, msg = self.scene_edit.mark_fixed(vertex)
        elif mode == "pick target":
            ok, msg = self.session.add_target_vertex(vertex)
        else:
            ok, msg = self.session.pick_grasp_vertex(vertex)
        notify(self.server, "Picked" if ok else "Not allowed", msg, "info" if ok else "warning", event.client)

    def _grasp_hit(self, snap: Snapshot, origin: np.ndarray, direction: np.ndarray) -> int | None:
        """The suggested grasp set whose sphere the click ray hits first (None: none, or no suggestion shown)."""
        from app.scene_view import MAX_GRASPS_DRAWN, grasp_marker_radius

        view = snap.grasps
        if view is None:
            return None
        d = direction / max(np.linalg.norm(direction), 1e-12)
        best, best_t = None, np.inf
        for c in range(min(len(view.points), MAX_GRASPS_DRAWN)):
            r = 1.3 * grasp_marker_radius(self.view.marker_radius, c)  # a little generous for a small sphere
            for p in view.points[c]:
                t = float(np.dot(p - origin, d))
                if t > 0 and np.linalg.norm(origin + t * d - p) <= r and t < best_t:
                    best, best_t = c, t
        return best

    def _heatmap(self, on: bool) -> None:
        self.view.heatmap = on

    def _record(self, on: bool, client=None) -> None:
        if on and self._serializer is None:
            self._serializer = self.server.get_scene_serializer()
            notify(self.server, "Recording", "the scene is being recorded", "info", client)
        elif not on and self._serializer is not None:
            path = self.save_recording()
            notify(self.server, "Recording saved", str(path), "success", client)

    def save_recording(self) -> Path:
        """Stop recording and write the .viser file (``record_path`` or a timestamped name)."""
        ser, self._serializer = self._serializer, None
        path = self.record_path or Path(f"tissue-mppi-{time.strftime('%Y%m%d-%H%M%S')}.viser")
        atomic_write(path, ser.serialize())
        return path

    def stop(self) -> None:
        """Stop the viser server (without its "Server stopped" line)."""
        with contextlib.redirect_stdout(io.StringIO()):
            self.server.stop()

    @property
    def recording(self) -> bool:
        return self._serializer is not None

    # ------------------------------------------------------------------ render loop
    def _interpolated(self, snap: Snapshot, now: float) -> Snapshot:
        if snap.version != self._last_version:
            if self._to is not None and self._to.scene_version == snap.scene_version:
                shown = self._current(now)
                self._from = shown
                self._interval = 0.7 * self._interval + 0.3 * min(2.0, max(1e-3, now - self._t_from))
            else:
                self._from = snap
            self._to = snap
            self._t_from = now
            self._last_version = snap.version
        return self._current(now)

    def _current(self, now: float) -> Snapshot:
        a, b = self._from, self._to
        if a is b or a.surface.shape != b.surface.shape or a.targets.shape != b.targets.shape:
            self._arrived = True
            return b
        s = min(1.0, (now - self._t_from) / (1.25 * self._interval))  # a little slower: rarely stalls
        self._arrived = s >= 1.0
        mix = lambda x, y: x + s * (y - x)
        return dataclasses.replace(b, surface=mix(a.surface, b.surface), targets=mix(a.targets, b.targets),
                                   grippers=mix(a.grippers, b.grippers))  # fmt: skip

    def frame(self) -> None:
        """Push one frame: the scene while something changes (a new plant state, the display still interpolating
        towards the newest, the heatmap switched), status and plots (4 Hz), notifications, recording clock.
        While the session is at rest nothing is pushed."""
        now = time.perf_counter()
        self.control.tick()
        snap = self.session.snapshot
        if snap is not None:
            view_key = (snap.version, self.view.heatmap)
            if view_key != self._view_key or not self._arrived:
                shown = self._interpolated(snap, now)
                self.view.sync(shown)
                self.frames_pushed += 1
                self._view_key = view_key
                if self.view.scene_version != self._framed_scene:
                    self.view.frame_camera()
                    self._framed_scene = self.view.scene_version
            if now - self._last_panel > 0.25:
                self.panel.update(snap)
                self._last_panel = now
        for seq, title, body, level in self.session.notifications_since(self._note_seq):
            if title in (SUGGESTED, SUGGEST_FAILED) or level == "error":  # the scoring is over
                self.panel.end_scoring()
            notify(self.server, title, body, level)
            self._note_seq = seq
        if self._serializer is not None:
            self._serializer.insert_sleep(now - self._last_frame)
        self._last_frame = now

    def run(self, duration_s: float | None = None, stop: threading.Event | None = None) -> None:
        """Frames at ``fps`` until interrupted (or for ``duration_s``, or until ``stop`` is set)."""
        t_end = None if duration_s is None else time.perf_counter() + duration_s
        period = 1.0 / self.fps
        while (t_end is None or time.perf_counter() < t_end) and not (stop is not None and stop.is_set()):
            t0 = time.perf_counter()
            try:
                self.frame()
            except Exception as e:  # a drawing error must not end the server
                import traceback

                traceback.print_exc()
                notify(self.server, "Display error", f"{type(e).__name__}: {e}", "error")
            time.sleep(max(0.0, period - (time.perf_counter() - t0)))


def _port_free(host: str, port: int) -> bool:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        try:
            s.bind((host, port))
        except OSError:
            return False
    return True


# the paper-scale demo the app opens on when neither --scene nor --scenario is given: this scenario's target and goal
# on the default liver of the device (sim.scenes.default_scene: liver on the CPU, liver-fine on CUDA)
DEMO_SCENARIO = "liver_1"


def demo_scenario(device: str):
    """The default demo: ``DEMO_SCENARIO`` on ``default_scene(device)``, run on ``device``."""
    from control.scenario import load_scenario
    from sim.scenes import default_scene

    sc = load_scenario(DEMO_SCENARIO)
    return dataclasses.replace(sc, scene=default_scene(device)).with_overrides(device=device)


def make_app(scene: str | None = None, *, device: str | None = None, host: str = "127.0.0.1", port: int = 8080,
             record: Path | None = None, scenario: Path | None = None, realtime: bool = True,
             sets: dict | None = None, token: str | None = None,
             max_clients: int = DEFAULT_MAX_CLIENTS, mesh: MeshFlags | None = None) -> App:  # fmt: skip
    """Build the server, the session and the app (not yet running). With ``scenario``, its scene, settings
    and targets (``control.runner.scenario_setup`` / ``scenario_targets``, as ``tissue-mppi run`` has them);
    with neither ``scene`` nor ``scenario``, the paper-scale demo (``demo_scenario``). ``sets``: settings as a
    scenario file gives them (section -> key -> value: ``--set``), over the scenario's or the defaults. ``token``:
    what every request must carry (``app/access.py``; None: nothing asked); ``max_clients``: open tabs at most."""
    import sim
    from control.runner import loop_settings
    from sim.checks import check_device
    from sim.files import output_path

    if not 1 <= port <= 65535:
        raise SystemExit(f"error: --port {port} is not a TCP port: use 1..65535 (a busy one moves to the next free)")
    if device is not None:
        check_device(device)
    if record is not None:
        record = output_path(record, ".viser", "--record")
    gate = Gate(token, max_clients)  # checks the token and the limit before anything else
    setup = welcome = None
    mesh = mesh if mesh is not None and given(mesh) else None  # --mesh FILE --unit cm --up y ... (docs/own_organ.md)
    own_mesh = mesh is not None
    if mesh is not None and scenario is None:
        from app.mesh_flags import mesh_scene_from_flags

        scene = mesh_scene_from_flags(mesh)
    if scenario is not None or scene is None:
        from control.runner import scenario_setup, select_grasps
        from control.scenario import ScenarioError, load_scenario

        try:
            if scenario is not None:
                sc = load_scenario(scenario).with_overrides(device=device)
                if mesh is not None:
                    from app.mesh_flags import with_mesh_flags

                    sc = with_mesh_flags(sc, mesh)
                own_mesh = sc.mesh is not None
            else:
                sc = demo_scenario(device or sim.default_device())
            setup = scenario_setup(sc.with_settings(sets or {}))
            if setup.auto_grippers:  # point = "auto": selected once here, as ``tissue-mppi run`` does
                print(f'selecting the grasp of gripper(s) {[g + 1 for g in setup.auto_grippers]} (point = "auto")...')
                setup, picked, verdict = select_grasps(setup)
                print(
                    f"grasp selected at {picked['selected_mm']} mm in {picked['select_s']:.1f} s: {verdict.message()}"
                )
        except ScenarioError as e:
            raise SystemExit(f"error: {e}") from None
        scene, settings = setup.scene, setup.settings
    else:
        if isinstance(scene, str) and scene not in sim.SCENE_NAMES and not Path(scene).suffix:
            raise SystemExit(f"error: --scene {scene!r} is not one of {sim.SCENE_NAMES} nor a mesh path "
                             "(.obj/.stl/.ply/.msh/.vtk)")  # fmt: skip
        sets = sets or {}
        settings = loop_settings({**sets, "run": {**sets.get("run", {}), "device": device or sim.default_device()}})
    try:
        session = Session(scene, settings=settings, realtime=realtime, plant_factory=_plant_factory(setup),
                          reach_in_background=not str(settings.run.device).startswith("cuda"),
                          grasp=setup.grasp if setup is not None else None)  # fmt: skip
    except (ValueError, OSError) as e:
        raise SystemExit(f"error: cannot load scene {getattr(scene, 'name', scene)!r}: {e}") from None
    if own_mesh:  # a user's organ that starts over its limits under gravity is refused, saying where
        from control.settle_check import check_session

        check_session(session)
    if setup is not None:
        welcome = _add_scenario_targets(session, setup, demo=scenario is None)
        if setup.inclusion is not None:
            inc = setup.inclusion
            print(
                f"the plant has a stiff inclusion ({inc['factor']:g} x within {inc['radius'] * 1e3:g} mm of "
                f"{np.round(np.asarray(inc['center']) * 1e3, 1).tolist()} mm); the controller's model does not"
            )
    while not _port_free(host, port) and port < 65535:
        port += 1
    with contextlib.redirect_stdout(io.StringIO()), guarded_server(gate):  # no viser banner: ``serve`` prints the URL
        server = viser.ViserServer(host=host, port=port, verbose=False, label="tissue-mppi")
    name = session.scene.name
    options = sim.SCENE_NAMES if name in sim.SCENE_NAMES else (*sim.SCENE_NAMES, str(scene if isinstance(scene, str)
                                                                                     else name))  # fmt: skip
    app = App(server, session, scene_options=options, record_path=record, welcome=welcome)
    app.gate = gate
    if record is not None:
        app._record(True)
    return app


def _plant_factory(setup):
    """The session's plant factory for a scenario with an ``[inclusion]``: the plant of the scenario's tissue has the
    stiff region (the controller's scene does not: ``Session``), other scenes loaded later do not. None: the
    default (``settings.make_plant``)."""
    if setup is None or setup.inclusion is None:
        return None
    mesh = setup.scene.mesh

    def make(scene, settings):
        if scene.mesh is mesh:  # the scenario's tissue, with any grasp
            scene = setup.with_plant_inclusion(scene)
        return settings.make_plant(scene)

    return make


def _add_scenario_targets(session: Session, setup, *, demo: bool) -> tuple[str, str]:
    """The scenario's targets and goals into the session; its status line says what to do next. Returns the
    notification (title, body) a newly opened tab shows."""
    from control.runner import scenario_targets
    from control.scenario import ScenarioError

    try:
        tets, weights, goals, rests = scenario_targets(setup, session.plant)
    except ScenarioError as e:
        raise SystemExit(f"error: {e}") from None
    for spec, tet, w, goal, rest in zip(setup.targets, tets, weights, goals, rests, strict=True):
        session.add_target(tet, w, rest, goal, vertex=spec.vertex)
    start = session.plant.points(tets, weights)
    dist = ", ".join(f"{d * 1e3:.0f}" for d in np.linalg.norm(goals - start, axis=1))
    K = len(goals)
    which = "target 1 starts" if K == 1 else f"targets 1-{K} start"
    if demo:
        title = "Paper-scale liver demo"
        text = (f"{DEMO_SCENARIO} (the paper's liver task): {which} {dist} mm from the red goal, up and back toward "
                "the diaphragm. Press Start autonomy, or drag the red goal (or click the tissue for a target of "
                "your own)")  # fmt: skip
    else:
        title = f"Scenario {Path(setup.name).stem}"
        text = f"{which} {dist} mm from the red goal{'s' if K > 1 else ''}: press Start autonomy, or drag a red goal"
    session.say(text)
    return title, text


LOOPBACK = ("127.0.0.1", "localhost", "::1")


def exposure_warning(host: str, token: str | None = None) -> str | None:
    """The warning for a server bound to ``host`` beyond this machine with no ``token`` (None for a loopback address,
    or where a token is asked)."""
    if host in LOOPBACK or host.startswith("127.") or token is not None:
        return None
    return (f"warning: --host {host} serves beyond this machine with no token: anyone who can reach it can open the "
            f"app and drive it (there is no login), and its Record toggle writes files into {Path.cwd()}")  # fmt: skip


@with_settings_help(SET_KEYS, "Settings for --set SECTION.KEY=VALUE: the session starts with them (the panel changes "
                    "some live; the keys of a scenario file; lengths in mm where the key ends in _mm):")  # fmt: skip
def serve(
    scene: str | None = None,
    scenario: Path | None = None,
    sets: set_flag("a setting (listed above), as [SECTION] KEY = VALUE in a scenario file, over the scenario's") = (),
    device: str | None = None,
    host: str = "127.0.0.1",
    port: int = 8080,
    record: Path | None = None,
    duration_s: float | None = None,
    fast: bool = False,
    token: str | None = None,
    no_token: bool = False,
    max_clients: int = DEFAULT_MAX_CLIENTS,
    mesh_flags: MeshArg = MeshFlags(),  # noqa: B008 (a frozen dataclass: tyro's flags)
) -> int:
    """Serve the web app: live tissue, pick targets, drag goals, teleoperate, hand over to MPPI.

    Args:
        scene: a scene (patch, liver, liver-fine, triangulation, ...; liver@12mm for another grid) or a mesh path
            (.obj/.stl/.ply/.msh/.vtk), without targets. Default: the paper-scale demo, the default liver of the
            device (liver on the CPU, liver-fine on CUDA) with liver_1's target and goal already set.
        scenario: a scenario TOML (scene, targets, goals, controller settings) to start from.
        mesh_flags: --mesh FILE --unit cm --up y ...: a user's organ mesh as the scene (with --scenario: its [mesh]
            file and keys replaced); click mode "mark fixed region" and "Save scenario" edit and save it
            (docs/own_organ.md).
        device: cpu or cuda (default: cuda when a GPU is present, else cpu).
        host: address to bind (localhost unless you say otherwise).
        port: port to serve on (the next free one is taken if it is busy).
        record: record the scene to this .viser file (written when recording stops or the server exits).
        duration_s: stop after this many seconds (default: run until Ctrl-C).
        fast: start with "As fast as possible" on: the plant steps flat out (default: in real time, one control
            step of plant time per control step of wall time where the controller keeps up; the status line shows
            the real-time factor).
        token: the token every browser must bring (in the URL printed); default: a random one when --host is beyond
            this machine, none on 127.0.0.1 (docs/network.md).
        no_token: beyond this machine, ask no token (anyone who can reach the port can drive the app).
        max_clients: tabs connected at most; one more gets a page saying the app is full.
    """
    values = parse_sets(sets, SET_KEYS, {"run.device": "use --device"}, "tissue-mppi serve")
    token = choose_token(host, token, no_token)
    warning = exposure_warning(host, token)
    if warning:
        print(warning, file=sys.stderr, flush=True)
    app = make_app(scene, device=device, host=host, port=port, record=record, scenario=scenario, sets=values,
                   realtime=not fast, token=token, max_clients=max_clients, mesh=mesh_flags)  # fmt: skip
    srv, session = app.server, app.session
    is_demo = scene is None and scenario is None and not given(mesh_flags)
    demo = f" with {DEMO_SCENARIO}'s target and goal (the paper-scale demo)" if is_demo else ""
    print(f"tissue-mppi: scene {session.scene.name}{demo} on device {session.device} "
          f"({'GPU' if session.device.startswith('cuda') else 'CPU'})", flush=True)  # fmt: skip
    if session.scene.source is not None:  # a scene from a mesh file: what was read and the tets' quality
        from sim.mesh_scene import mesh_report

        print(f"tissue-mppi: {mesh_report(session.scene.source)}", flush=True)
    first, *others = open_urls(host, srv.get_port(), token)
    loud = "  (NO TOKEN: anyone who can reach this port can drive the app)" if warning else ""
    print(f"tissue-mppi: open {first}{loud}", flush=True)
    for url in others:
        print(f"tissue-mppi: or, on this machine, {url}", flush=True)
    print(f"tissue-mppi: one tab drives at a time (Take control), the others watch; {max_clients} tabs at most",
          flush=True)  # fmt: skip
    session.start()

    def _terminate(*_):  # SIGTERM ends like Ctrl-C: the recording is still written
        raise KeyboardInterrupt

    try:
        signal.signal(signal.SIGTERM, _terminate)
    except ValueError:  # not the main thread
        pass
    try:
        app.run(duration_s)
    except KeyboardInterrupt:
        pass
    finally:
        session.close()
        if app.recording:
            print(f"tissue-mppi: recording written to {app.save_recording()}", flush=True)
        app.stop()
    return 0
