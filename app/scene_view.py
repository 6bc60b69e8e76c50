"""The 3-D scene in the browser: tissue, clamps, support, grippers, targets, goals (viser scene API).

``SceneView.sync(snapshot)`` is called by the render loop only; it builds the scene graph when the
session's scene changes and otherwise pushes small property updates (mesh vertices, marker
positions). Gizmo callbacks only forward requests to the session.

Colours: tissue pink (or a strain heatmap, its scale in the panel), targets green and numbered from 1 as in
the panel, goals red and translucent (a target on its goal stays visible), clamped nodes grey, grippers blue;
for the triangulation task the current triangle is dashed and the desired one solid. Suggested grasps
("Suggest grasp") are spheres on the tissue, the best largest, green to yellow where the short plan reaches the
goal (by rank) and grey where it does not; clicking one takes it (``App._on_click``).
"""

from __future__ import annotations

import numpy as np
import trimesh
import viser

from app.session import Session, Snapshot
from control.task import target_label

TISSUE = (178, 62, 62)
TARGET = (40, 190, 60)
GOAL = (235, 150, 30)  # a goal whose reach is not known yet (amber)
GOAL_IN = (20, 200, 120)  # inside its target's reachable region (green)
GOAL_OUT = (225, 30, 30)  # outside it (red)
GOAL_MARKS = {"in": GOAL_IN, "out": GOAL_OUT}
CLAMP = (90, 90, 90)
GRIPPER = (40, 110, 230)
TRIANGLE = (250, 190, 20)
MAX_GRASPS_DRAWN = 64


def grasp_colours(reached: np.ndarray) -> np.ndarray:
    """(C, 3) uint8 colours of ranked grasp sets: green (best) to yellow among those that reach, grey otherwise (the
    tissue is red)."""
    out = np.tile(np.array([[110, 110, 120]], np.uint8), (len(reached), 1))
    idx = np.flatnonzero(reached)
    for rank, c in enumerate(idx):
        s = rank / max(len(idx) - 1, 1)
        out[c] = (int(40 + 200 * s), int(200 - 20 * s), 40)
    return out


def grasp_marker_radius(marker_radius: float, rank: int) -> float:
    """m: the sphere of the ``rank``-th suggested grasp (the best one larger)."""
    return marker_radius * (1.0 if rank == 0 else 0.6)


# Turbo (Google's rainbow colour map; matplotlib's "turbo") at 17 points from 0 to 1, 0-255, interpolated linearly:
# within 8 of 255 of the full table, without matplotlib (the GPU machine's app runs without it)
_TURBO = np.array([
    [48, 18, 59], [64, 64, 162], [70, 107, 227], [66, 148, 255], [40, 188, 235], [24, 221, 194], [50, 242, 152],
    [109, 254, 98], [164, 252, 60], [205, 236, 52], [238, 207, 58], [253, 172, 52], [251, 126, 33], [235, 80, 14],
    [208, 47, 5], [169, 22, 1], [122, 4, 3],
], float)  # fmt: skip


UNMONITORED = (150.0, 150.0, 150.0)  # the heatmap's colour where the strain limit does not apply
UNMONITORED_MIX = 0.75  # how far toward it (the strain's colour still shows through)


def strain_colours(strain: np.ndarray, limit: float = 0.2, monitored: np.ndarray | None = None) -> np.ndarray:
    """(V,) strain -> (V, 4) uint8 RGBA: the turbo colours, blue (0) through green/yellow to red (>= ``limit``);
    greyed where ``monitored`` (V,) in [0, 1] is below 1 (the limit does not apply next to grasps and clamps)."""
    s = np.clip(np.nan_to_num(np.asarray(strain, float)).reshape(-1) / limit, 0.0, 1.0)
    x = np.linspace(0.0, 1.0, len(_TURBO))
    rgb = np.stack([np.interp(s, x, _TURBO[:, k]) for k in range(3)], axis=1)
    if monitored is not None:
        grey = UNMONITORED_MIX * (1.0 - np.clip(np.asarray(monitored, float).reshape(-1, 1), 0.0, 1.0))
        rgb = rgb * (1.0 - grey) + np.asarray(UNMONITORED) * grey
    return np.concatenate([rgb, np.full((len(s), 1), 255.0)], axis=1).round().astype(np.uint8)


def dashed_segments(points: np.ndarray, dash: float) -> np.ndarray:
    """Closed polygon ``points`` (n, 3) m -> (S, 2, 3) dash segments of length ``dash`` m, gaps alike."""
    out = []
    n = len(points)
    for i in range(n):
        a, b = points[i], points[(i + 1) % n]
        length = float(np.linalg.norm(b - a))
        k = max(1, int(length / (2 * dash)))
        for j in range(k):
            t0, t1 = (2 * j) / (2 * k), (2 * j + 1) / (2 * k)
            out.append([a + (b - a) * t0, a + (b - a) * t1])
    return np.asarray(out, float).reshape(-1, 2, 3)


class SceneView:
    """Draws one session into a viser server's shared scene (every tab sees the same)."""

    def __init__(self, server: viser.ViserServer, session: Session) -> None:
        self.server = server
        self.session = session
        self.heatmap = False
        self.scene_version = -1
        self._handles: dict[str, object] = {}
        self._target_nodes: list = []
        self._goal_markers: list = []  # (K,) the goals' spheres, coloured by ``Snapshot.goal_marks``
        self._marks: tuple = ()
        self._target_key: tuple = ()
        self._dragging: set[int] = set()
        self._goal_dragging: set[int] = set()
        self._heat_shown = False
        self._grasp_nodes: list = []
        self._grasp_version = -1
        server.scene.set_up_direction("+z")
        server.scene.configure_environment_map("studio", environment_intensity=0.4)
        # no shadow maps: nothing here casts one, and they made every frame of a software-rendered tab (headless
        # Chromium, SwiftShader) 5-6x dearer (bench/app_iteration.py)
        server.scene.configure_default_lights(True, cast_shadow=False)

    # ------------------------------------------------------------------ build
    def _clear(self) -> None:
        for h in list(self._handles.values()) + [n for pair in self._target_nodes for n in pair]:
            try:
                h.remove()
            except Exception:
                pass
        self._handles.clear()
        self._target_nodes, self._goal_markers, self._marks = [], [], ()
        self._target_key = ()
        self._clear_grasps()

    def frame_camera(self) -> None:
        """Point the initial camera (and every connected tab's camera) at the tissue."""
        v = self.session.scene.surface_vertices
        lo, hi = v.min(axis=0), v.max(axis=0)
        centre = (lo + hi) / 2
        ext = float(np.max(hi - lo))
        # from the front (-y) and above, the tissue left of centre: the panel covers the right of the page
        look = centre + np.array([0.16 * ext, 0.0, 0.0])
        pos = look + np.array([0.0, -0.62 * ext, 0.5 * ext])
        self.server.initial_camera.position = pos
        self.server.initial_camera.look_at = look
        self.server.initial_camera.near = 0.01 * ext
        for client in self.server.get_clients().values():
            client.camera.position = pos
            client.camera.look_at = look

    def build(self, snap: Snapshot) -> None:
        sc = self.session.scene
        model = self.session.plant.model
        self._clear()
        self.scene_version = snap.scene_version
        v = sc.surface_vertices
        ext = float(np.max(np.ptp(v, axis=0)))
        self.marker_radius = 0.02 * ext
        api = self.server.scene
        self._handles["tissue"] = api.add_mesh_simple(
            "/tissue", vertices=snap.surface, faces=sc.surface_faces, color=TISSUE, side="double",
            flat_shading=False, cast_shadow=False, receive_shadow=False,
        )  # fmt: skip
        self._heat_shown = False
        fixed = model.rest_positions_np[model.fixed_np]
        # only clamps on or near the displayed tissue (the liver's bed and its rim are not drawn)
        d = np.linalg.norm(fixed[:, None, :] - v[None, :: max(1, len(v) // 500), :], axis=2).min(axis=1)
        fixed = fixed[d < 0.05 * ext]
        if len(fixed):
            self._handles["clamps"] = api.add_point_cloud(
                "/clamps", points=fixed.astype(np.float32), colors=CLAMP, point_size=0.5 * self.marker_radius,
                point_shape="circle",
            )  # fmt: skip
        if np.isfinite(sc.support_height):
            lo, hi = sc.workspace
            size = float(max(hi[0] - lo[0], hi[1] - lo[1])) * 1.2
            self._handles["support"] = api.add_grid(
                "/support", width=size, height=size, cell_size=size / 20, section_size=size / 4,
                position=(0.0, 0.0, sc.support_height - 1e-4),
            )  # fmt: skip
        for i, a in enumerate(sc.anchor_points):
            self._handles[f"anchor{i}"] = api.add_icosphere(
                f"/anchors/{i}", radius=0.6 * self.marker_radius, color=CLAMP, position=tuple(a)
            )
        G = len(snap.grippers)
        for g in range(G):
            gizmo = api.add_transform_controls(
                f"/gripper/{g}", scale=0.15 * ext, disable_rotations=True,
                active_axes=(True, True, not sc.planar), position=tuple(snap.grippers[g]), depth_test=False,
            )  # fmt: skip
            api.add_cylinder(
                f"/gripper/{g}/tool", radius=0.5 * self.marker_radius, height=6 * self.marker_radius,
                color=GRIPPER, position=(0.0, 0.0, 3 * self.marker_radius),
            )  # fmt: skip
            self._handles[f"gripper{g}"] = gizmo
            self._bind_gripper(gizmo, g)
        self._handles["links"] = api.add_line_segments(
            "/links", points=np.zeros((1, 2, 3), np.float32), colors=GOAL, thickness=0.35 * self.marker_radius,
            visible=False,
        )  # fmt: skip
        if sc.name == "triangulation":
            self._handles["tri_now"] = api.add_line_segments(
                "/triangle/current", points=np.zeros((1, 2, 3), np.float32), colors=TRIANGLE,
                thickness=0.45 * self.marker_radius, visible=False,
            )  # fmt: skip
            self._handles["tri_goal"] = api.add_line_segments(
                "/triangle/desired", points=np.zeros((1, 2, 3), np.float32), colors=TRIANGLE,
                thickness=0.45 * self.marker_radius, visible=False,
            )  # fmt: skip
        self.update(snap)

    def _bind_gripper(self, gizmo, g: int) -> None:
        @gizmo.on_update
        async def _(event) -> None:
            if event.phase == "start":
                self._dragging.add(g)
            self.session.request_gripper(g, np.asarray(gizmo.position))
            if event.phase == "end":
                self._dragging.discard(g)
                self.session.release_gripper(g)

    def _bind_goal(self, gizmo, k: int) -> None:
        @gizmo.on_update
        async def _(event) -> None:
            if event.phase == "start":
                self._goal_dragging.add(k)
            q, clamped = self.session.set_goal(k, np.asarray(gizmo.position))
            if event.phase == "end":
                self._goal_dragging.discard(k)
                if clamped:
                    gizmo.position = tuple(q)

    def _build_targets(self, snap: Snapshot) -> None:
        for pair in self._target_nodes:
            for n in pair:
                n.remove()
        self._target_nodes, self._goal_markers, self._marks = [], [], ()
        api = self.server.scene
        planar = self.session.scene.planar
        for k in range(len(snap.targets)):
            dot = api.add_icosphere(f"/targets/{k}", radius=self.marker_radius, color=TARGET,
                                    position=tuple(snap.targets[k]))  # fmt: skip
            # numbered as in the panel and the plots (from 1)
            api.add_label(f"/targets/{k}/label", target_label(k), position=(0.0, 0.0, 1.6 * self.marker_radius),
                          anchor="bottom-center")  # fmt: skip
            gizmo = api.add_transform_controls(
                f"/goals/{k}", scale=5 * self.marker_radius, disable_rotations=True,
                active_axes=(True, True, not planar), position=tuple(snap.goals[k]), depth_test=False,
            )  # fmt: skip
            # translucent: the green target stays visible inside its goal while they coincide
            marker = api.add_icosphere(f"/goals/{k}/marker", radius=1.6 * self.marker_radius, color=GOAL,
                                       opacity=0.35, cast_shadow=False, receive_shadow=False)  # fmt: skip
            self._bind_goal(gizmo, k)
            self._target_nodes.append((dot, gizmo))
            self._goal_markers.append(marker)
        self._target_key = snap.target_vertices + (len(snap.targets),)

    # ------------------------------------------------------------------ per frame
    def sync(self, snap: Snapshot | None) -> None:
        if snap is None:
            return
        if snap.scene_version != self.scene_version:
            self.build(snap)
        else:
            self.update(snap)

    def _clear_grasps(self) -> None:
        for n in self._grasp_nodes:
            try:
                n.remove()
            except Exception:
                pass
        self._grasp_nodes = []
        self._grasp_version = -1

    def _sync_grasps(self, snap: Snapshot) -> None:
        """Draw the suggested grasps (rebuilt when a new suggestion arrives, removed when it is gone)."""
        view = snap.grasps
        if view is None:
            if self._grasp_nodes:
                self._clear_grasps()
            return
        if view.version == self._grasp_version:
            return
        self._clear_grasps()
        colours = grasp_colours(view.reached)
        api = self.server.scene
        for c in range(min(len(view.points), MAX_GRASPS_DRAWN)):
            for g, p in enumerate(view.points[c]):
                self._grasp_nodes.append(api.add_icosphere(
                    f"/grasp_candidates/{c}/{g}", radius=grasp_marker_radius(self.marker_radius, c),
                    color=tuple(int(v) for v in colours[c]), position=tuple(p), opacity=0.9,
                ))  # fmt: skip
        self._grasp_version = view.version

    def update(self, snap: Snapshot) -> None:
        self._sync_grasps(snap)
        h = self._handles
        sc = self.session.scene
        if self.heatmap:
            mesh = trimesh.Trimesh(snap.surface, sc.surface_faces, process=False,
                                   vertex_colors=strain_colours(snap.vertex_strain, snap.settings.get("task",
                                                                "strain_limit"), snap.vertex_monitored))  # fmt: skip
            h["heat"] = self.server.scene.add_mesh_trimesh("/tissue_heat", mesh)
            if not self._heat_shown:
                h["tissue"].visible = False
                self._heat_shown = True
        else:
            if self._heat_shown:
                h.pop("heat").remove()
                h["tissue"].visible = True
                self._heat_shown = False
            h["tissue"].vertices = snap.surface.astype(np.float32)
        for g in range(len(snap.grippers)):
            if g not in self._dragging and f"gripper{g}" in h:
                h[f"gripper{g}"].position = tuple(snap.grippers[g])
        key = snap.target_vertices + (len(snap.targets),)
        if key != self._target_key:
            self._build_targets(snap)
        for k, (dot, gizmo) in enumerate(self._target_nodes):
            dot.position = tuple(snap.targets[k])
            if k not in self._goal_dragging:
                gizmo.position = tuple(snap.goals[k])
        if snap.goal_marks != self._marks and len(snap.goal_marks) == len(self._goal_markers):
            for marker, mark in zip(self._goal_markers, snap.goal_marks, strict=True):
                marker.color = GOAL_MARKS.get(mark, GOAL)
            self._marks = snap.goal_marks
        K = len(snap.targets)
        links = h["links"]
        if K:
            links.points = np.stack([snap.targets, snap.goals], axis=1).astype(np.float32)
        links.visible = bool(K)
        if "tri_now" in h:
            show = K >= 2 and len(sc.anchor_points) >= 1
            if show:
                a = sc.anchor_points[0]
                now = np.stack([a, snap.targets[0], snap.targets[1]])
                goal = np.stack([a, snap.goals[0], snap.goals[1]])
                h["tri_now"].points = dashed_segments(now, dash=2.0 * self.marker_radius).astype(np.float32)
                h["tri_goal"].points = np.stack([goal, np.roll(goal, -1, axis=0)], axis=1).astype(np.float32)
            h["tri_now"].visible = show
            h["tri_goal"].visible = show
