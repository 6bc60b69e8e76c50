"""The web app's session with grasp suggestions and online identification (no browser; the real MPPI)."""

from __future__ import annotations

import numpy as np

from app.session import Session
from control.loop import LoopSettings


def _session(stiffness_scale: float = 0.7, rollouts: int = 12, horizon: int = 3) -> Session:
    s = LoopSettings.for_device("cpu").with_value("mppi", "rollouts", rollouts).with_value("mppi", "horizon", horizon)
    s = s.with_value("mppi", "stiffness_scale", stiffness_scale)
    return Session("patch", settings=s, realtime=False, check_reach=False)


def _target(s: Session, xy, goal_offset_mm) -> None:
    v = s.scene.surface_vertices
    top = np.flatnonzero(v[:, 2] > 0)
    vertex = int(top[np.argmin(np.linalg.norm(v[top, :2] - np.asarray(xy), axis=1))])
    ok, msg = s.add_target_vertex(vertex)
    assert ok, msg
    s.step_once()
    goal = s.snapshot.targets[0] + np.asarray(goal_offset_mm) * 1e-3
    s.set_goal(0, goal)
    s.step_once()


def test_suggest_a_grasp_take_it_and_the_goal_is_reached():
    s = _session(rollouts=32, horizon=6)
    ok, msg = s.suggest_grasps()
    assert not ok and "target" in msg  # nothing to grasp for yet
    _target(s, (0.0, 0.025), (0.0, 5.0, 0.0))  # beside the default grasp on the +x edge, pulled 5 mm sideways
    assert s.suggest_grasps()[0]
    snap = s.step_once()
    view = snap.grasps
    assert view is not None and all(np.shape(p) == (1, 3) for p in view.points[:3]) and len(view.points) > 5
    assert np.all(np.diff(view.scores[4:]) >= 0) and view.current.sum() == 1  # after the 4 refined: by score
    assert view.reached[0] and view.peak_strain[0] < view.peak_strain[view.current][0]
    ok, msg = s.accept_grasp(0)
    assert ok, msg
    snap = s.step_once()
    np.testing.assert_allclose(s.scene.gripper_points, view.points[0])
    assert snap.grasps is None and len(snap.targets) == 1  # the suggestion is gone, the target and goal stay
    assert not s.accept_grasp(0)[0]
    assert s.start_autonomy()[0]
    for _ in range(60):
        snap = s.step_once()
        if snap.mode != "autonomy":
            break
    assert snap.success, snap.message


def test_identify_stiffness_in_the_app_shows_the_estimate_against_the_plant():
    s = _session(stiffness_scale=0.4)
    _target(s, (0.035, 0.005), (-8.0, 3.0, 0.0))
    assert s.snapshot.stiffness is None
    s.update_setting("identify", "enabled", True)
    assert s.start_autonomy()[0]
    for _ in range(8):
        snap = s.step_once()
    st = snap.stiffness
    assert st is not None and st.true == 20e3
    assert abs(st.estimate / st.true - 1) < 0.15 and 0 < st.std < 0.2 * st.true  # from 0.4 x the plant's E
    assert len(st.history_t) >= 3 and np.all(np.diff(st.history_t) > 0)
    assert st.history_estimate[0] < st.history_estimate[-1]
    # the estimate survives a controller rebuild (a setting changed) and switching identification off and on
    kept = st.estimate
    s.update_setting("mppi", "rollouts", 10)
    s.update_setting("identify", "enabled", False)
    s.update_setting("identify", "enabled", True)
    snap = s.step_once()
    assert s._auto.identify.identifier.estimate().values["youngs_modulus"] != 0.4 * 20e3
    assert abs(s._auto.identify.identifier.youngs_modulus - kept) / kept < 0.2


def test_serve_a_scenario_with_an_inclusion_and_an_auto_grasp(tmp_path, capsys):
    """``serve --scenario``: the [inclusion] is in the plant only (the controller's scene has none) and a
    ``point = "auto"`` gripper gets its grasp selected before the app opens, as ``tissue-mppi run`` does."""
    from app.serve import make_app
    from tests.test_app_matches_run import _free_port

    path = tmp_path / "inclusion.toml"
    path.write_text(
        'scene = "patch"\n[[grippers]]\npoint = "auto"\n'
        "[[targets]]\npoint = [0.035, 0.005, 0.0]\ngoal_offset_mm = [-9.0, 3.0, 0.0]\n"
        "[inclusion]\ncenter = [0.03, 0.0, 0.0]\nradius_mm = 15\nfactor = 4.0\n"
        '[controller]\nrollouts = 12\nhorizon = 3\n[run]\ndevice = "cpu"\n'
        "check_reach = false\n"  # the goal is beside the point: the inclusion reaches the plant, not the controller
    )
    app = make_app(scenario=path, device="cpu", port=_free_port(), realtime=False)
    try:
        s = app.session
        assert "grasp selected at" in capsys.readouterr().out
        scale = s.plant.model.tet_stiffness_scale.numpy()
        assert scale.max() == 4.0 and scale.min() == 1.0  # the plant has the inclusion
        assert s.scene.tet_stiffness_scale is None
        s.step_once()
        assert s.start_autonomy()[0]
        s.step_once()
        mppi = s._auto.loop.controller
        assert mppi.scene.tet_stiffness_scale is None  # the controller does not know it
        assert mppi.scene.material == s.plant.scene.material
        s.update_setting("plant", "youngs_modulus", 30e3)  # a rebuilt plant keeps its inclusion
        s.step_once()
        assert s.plant.model.tet_stiffness_scale.numpy().max() == 4.0
    finally:
        app.server.stop()
