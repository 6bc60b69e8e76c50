"""The app's scene editing without a browser: ``serve --mesh`` opens a user's organ, a click in "mark fixed region"
clamps the tissue around it, "Save scenario" writes a TOML that rebuilds the same scene, grasp, targets and goals."""

from __future__ import annotations

import types

import numpy as np
import pytest

from app.mesh_flags import MeshFlags
from sim.geometry import ASSET_DIR
from tests.test_app_server import _click

KIDNEY = MeshFlags(mesh=ASSET_DIR / "kidney_cm_yup.obj", unit="cm", up="y", resolution_mm=10.0)


@pytest.fixture(scope="module")
def app():
    from app.serve import make_app

    a = make_app(device="cpu", port=8170, realtime=False, mesh=KIDNEY)
    a.session.step_once()
    a.frame()
    yield a
    a.server.stop()


def _wait_scene(session, old, limit_s: float = 300.0):
    """Step until the session has loaded a scene other than ``old`` (the edit is applied by the loop)."""
    import time

    t0 = time.perf_counter()
    while session.scene is old and time.perf_counter() - t0 < limit_s:
        session.step_once()
    assert session.scene is not old, "the edited scene was not loaded"


def test_mesh_flags_open_the_organ_bare(app):
    s = app.session.scene
    assert s.name == "kidney_cm_yup" and s.source is not None and len(s.fixed) == 0
    np.testing.assert_allclose(np.ptp(s.surface_vertices, axis=0), [0.1094, 0.0536, 0.0398], atol=2e-4)  # y up, cm


def test_mark_fixed_region_then_save_and_reload(app, tmp_path):
    from control.runner import scenario_setup
    from control.scenario import load_scenario

    session = app.session
    snap = session.step_once()
    hilum = np.array([0.0, -0.019, 0.02])
    v = int(np.argmin(np.linalg.norm(snap.surface - hilum, axis=1)))
    camera = snap.surface[v] + [0.0, -0.2, 0.05]
    app.panel.click_mode.value = "mark fixed region"
    app.scene_edit.radius.value = 15.0
    old = session.scene
    _click(app, camera, snap.surface[v] - camera)
    _wait_scene(session, old)
    scene = session.scene
    assert len(scene.source.fixed) == 1 and scene.source.fixed[0].kind == "sphere_mm"
    x = scene.mesh.nodes[scene.fixed]
    np.testing.assert_array_less(np.linalg.norm(x - scene.surface_vertices[v], axis=1), 0.015 + 1e-9)
    # a grasp on the lower pole and a target with a goal 15 mm above it
    app.panel.click_mode.value = "pick grasp point"
    snap = session.step_once()
    g = int(np.argmin(np.linalg.norm(snap.surface - [0.052, 0.0, 0.02], axis=1)))
    old = session.scene
    _click(app, snap.surface[g] + [0.2, 0, 0], [-1.0, 0.0, 0.0])
    _wait_scene(session, old)
    app.panel.click_mode.value = "pick target"
    snap = session.step_once()
    ok, _ = session.add_target_vertex(g)
    assert ok
    goal = session.targets[0].rest + [0.0, 0.0, 0.015]
    session.set_goal(0, goal)
    ok, text = app.scene_edit.save_scenario(str(tmp_path / "my_organ"))
    assert ok, text
    path = tmp_path / "my_organ.toml"
    assert path.exists() and "sphere_mm" in path.read_text()
    setup = scenario_setup(load_scenario(path))
    again = setup.scene
    np.testing.assert_array_equal(again.fixed, session.scene.fixed)
    np.testing.assert_allclose(again.mesh.nodes, session.scene.mesh.nodes)
    np.testing.assert_allclose(again.gripper_points, session.scene.gripper_points, atol=1e-7)
    assert setup.targets[0].vertex == g
    np.testing.assert_allclose(setup.targets[0].goal, goal, atol=1e-6)
    # undo removes the region again
    old = session.scene
    ok, _ = app.scene_edit.undo_fixed()
    assert ok
    _wait_scene(session, old)
    assert len(session.scene.fixed) == 0


def test_mark_fixed_is_refused_on_a_shipped_scene():
    from app.scene_edit import SceneEditor

    editor = SceneEditor.__new__(SceneEditor)
    editor.session = types.SimpleNamespace(scene=types.SimpleNamespace(source=None, name="liver"))
    ok, text = editor.mark_fixed(0)
    assert not ok and "from a mesh file only" in text
