"""The app's server side without a browser: scene graph built, clicks ray-cast, heatmap, recording."""

import socket
import types

import numpy as np
import pytest


@pytest.fixture(scope="module")
def app():
    from app.serve import make_app

    a = make_app("patch", device="cpu", port=8150, realtime=False)
    a.session.step_once()
    a.frame()
    yield a
    a.server.stop()


def _click(app, origin, direction):
    app._on_click(types.SimpleNamespace(ray_origin=tuple(origin), ray_direction=tuple(direction), client=None))


def test_scene_graph_built(app):
    h = app.view._handles
    assert {"tissue", "clamps", "support", "gripper0", "links"} <= set(h)
    np.testing.assert_allclose(h["tissue"].vertices, app.session.snapshot.surface, atol=1e-6)
    assert app.server.get_port() >= 8150


def test_click_on_tissue_picks_a_target_and_on_nothing_does_nothing(app):
    s = app.session
    s.clear_targets()
    snap = s.step_once()
    v = int(np.argmin(np.linalg.norm(snap.surface - [0.02, 0.01, 0.01], axis=1)))
    camera = np.array([0.0, -0.1, 0.1])
    _click(app, camera + [10.0, 0, 0], [0.0, 0.0, -1.0])  # empty space
    assert s.targets == []
    _click(app, camera, snap.surface[v] - camera)
    assert [t.vertex for t in s.targets] == [v]
    snap = s.step_once()
    app.frame()
    assert len(app.view._target_nodes) == 1
    np.testing.assert_allclose(app.view._target_nodes[0][1].position, snap.goals[0], atol=1e-6)
    app.panel.click_mode.value = "camera only"
    _click(app, camera, snap.surface[v + 1] - camera)
    assert len(s.targets) == 1
    app.panel.click_mode.value = "pick target"


def test_heatmap_and_plots_and_recording(app, tmp_path):
    s = app.session
    app.view.heatmap = True
    s.step_once()
    app.frame()
    assert "heat" in app.view._handles and not app.view._handles["tissue"].visible
    app.view.heatmap = False
    s.step_once()
    app.frame()
    assert "heat" not in app.view._handles and app.view._handles["tissue"].visible
    app.record_path = tmp_path / "rec.viser"
    app._record(True)
    for _ in range(3):
        s.step_once()
        app.frame()
    app._record(False)
    from app.demo import decode_recording

    meta = decode_recording(app.record_path.read_bytes())
    assert meta["durationSeconds"] > 0 and any(m.get("name") == "/tissue" for _, m in meta["messages"])
    app._last_panel = 0.0
    app.frame()
    assert app.panel.err_plot is not None and "**idle**" in app.panel.status.content


def test_cli_without_subcommand_serves_prints_url_and_records(tmp_path):
    """``tissue-mppi --scene patch ...`` (no subcommand = serve): prints device and URL; --record writes a file."""
    import socket
    import subprocess
    import sys
    from pathlib import Path

    from app.demo import decode_recording

    with socket.socket() as sock:  # a busy port: the server must take the next free one
        sock.bind(("127.0.0.1", 0))
        sock.listen()
        busy = sock.getsockname()[1]
        rec = tmp_path / "serve.viser"
        out = subprocess.run([sys.executable, "-m", "app.cli", "--scene", "patch", "--port", str(busy),
                              "--duration-s", "3", "--record", str(rec)], cwd=Path(__file__).resolve().parents[1],
                             capture_output=True, text=True, timeout=120)  # fmt: skip
    assert out.returncode == 0, out.stdout + out.stderr
    assert "device cpu" in out.stdout
    url = [line for line in out.stdout.splitlines() if "open http://localhost:" in line]
    assert url and not url[0].endswith(f":{busy}")
    meta = decode_recording(rec.read_bytes())
    assert meta["durationSeconds"] > 1.0 and any(m.get("name") == "/tissue" for _, m in meta["messages"])


def test_display_interpolates_between_plant_states(app):
    import dataclasses

    s = app.session
    a = s.step_once()
    b = dataclasses.replace(a, version=a.version + 1, surface=a.surface + 0.01)
    app._to = app._from = None
    app._last_version = -1
    app._interpolated(a, now=0.0)
    app._interpolated(b, now=1.0)
    app._interval = 0.8  # s between plant states (measured); the display takes 1.25 x that to follow
    half = app._current(1.5)  # 0.5 s of 1.0 s
    np.testing.assert_allclose(half.surface, a.surface + 0.005, atol=1e-9)
    np.testing.assert_allclose(app._current(3.0).surface, b.surface)  # never beyond the newest state


def test_dashed_triangle_and_heat_colours():
    from app.scene_view import dashed_segments, strain_colours

    tri = np.array([[0.0, 0, 0], [0.1, 0, 0], [0.0, 0.1, 0]])
    seg = dashed_segments(tri, dash=0.01)
    lengths = np.linalg.norm(seg[:, 1] - seg[:, 0], axis=1)
    assert seg.shape[1:] == (2, 3) and np.all(lengths <= 0.011) and lengths.sum() < 0.6 * (0.2 + 0.1 * np.sqrt(2))
    c = strain_colours(np.array([0.0, 0.1, 0.2, 5.0, np.nan]), limit=0.2)
    assert c.shape == (5, 4) and c.dtype == np.uint8
    np.testing.assert_array_equal(c[2], c[3])  # saturates at the limit
    assert not np.array_equal(c[0], c[2])


def test_targets_numbered_from_1_in_the_scene_the_panel_and_the_plots(app):
    s = app.session
    s.clear_targets()
    snap = s.step_once()
    for xy in ([0.02, 0.01], [-0.02, 0.01]):
        v = int(np.argmin(np.linalg.norm(snap.surface[:, :2] - xy, axis=1) - snap.surface[:, 2]))
        assert s.add_target_vertex(v)[0]
    s.step_once()
    app._last_panel = 0.0
    app.frame()
    labels = [app.server.scene._handle_from_node_name[f"/targets/{k}/label"] for k in range(2)]
    assert [h.text for h in labels] == ["target 1", "target 2"]
    assert [series["label"] for series in app.panel.err_plot.series[1:]] == ["target 1 (mm)", "target 2 (mm)"]
    assert "target 2 at vertex" in app.panel.status.content


def test_idle_status_has_no_rate_and_nothing_is_pushed_at_rest(app):
    s = app.session
    app._last_panel = 0.0
    s.step_once()
    app.frame()
    assert not s.stepping and "**idle**" in app.panel.status.content and "Hz" not in app.panel.status.content
    pushed = app.frames_pushed
    for _ in range(3):
        s.step_once()
        app.frame()
    assert app.frames_pushed == pushed  # at rest: no scene updates go out
    app.view.heatmap = True
    app.frame()
    assert app.frames_pushed == pushed + 1  # a change of view still does
    app.view.heatmap = False
    app.frame()


def test_default_app_opens_on_the_paper_scale_demo_and_a_named_scene_bare():
    """No scene and no scenario: the device's default liver with liver_1's target and goal, and a status line and a
    notification that say what to do; ``--scene liver`` is the bare scene."""
    from app.serve import demo_scenario, make_app
    from control.scenario import load_scenario

    assert (demo_scenario("cpu").scene, demo_scenario("cpu").device) == ("liver", "cpu")
    assert (demo_scenario("cuda").scene, demo_scenario("cuda").device) == ("liver-fine", "cuda")
    demo = make_app(device="cpu", port=8160, realtime=False)
    try:
        snap = demo.session.step_once()
        assert demo.session.scene.name == "liver" and len(snap.targets) == 1 and snap.target_vertices == (2161,)
        offset_mm = load_scenario("liver_1").targets[0].goal_offset * 1e3  # from the target at rest
        assert abs(snap.errors_mm[0] - np.linalg.norm(offset_mm)) < 1.5
        assert snap.goals[0][2] > snap.targets[0][2] + 0.005  # up
        assert snap.goals[0][1] > snap.targets[0][1] + 0.005  # and back
        assert "Press Start autonomy, or drag the red goal" in snap.message
        assert demo.welcome[0] == "Paper-scale liver demo" and demo.welcome[1] == snap.message
        demo.frame()
        assert "Press Start autonomy" in demo.panel.status.content
    finally:
        demo.server.stop()
    bare = make_app("liver", device="cpu", port=8160, realtime=False)
    try:
        assert bare.session.targets == [] and bare.welcome is None
    finally:
        bare.server.stop()


def test_heatmap_colour_scale_shows_with_the_heatmap(app):
    assert not app.panel.strain_scale.visible
    app.panel.heatmap.value = True  # as a click on the checkbox does
    assert app.panel.strain_scale.visible and "0.2 (limit)" in app.panel.strain_scale.content
    app.panel.heatmap.value = False
    assert not app.panel.strain_scale.visible


def test_a_host_beyond_loopback_gets_a_warning(capsys):
    from app.serve import exposure_warning, serve

    assert exposure_warning("127.0.0.1") is None and exposure_warning("localhost") is None
    assert exposure_warning("::1") is None
    assert "there is no login" in exposure_warning("192.168.1.5")
    assert exposure_warning("192.168.1.5", token="a-token-123") is None  # a token is asked: nothing to warn of
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    assert serve(scene="patch", device="cpu", host="0.0.0.0", port=port, duration_s=0.2, no_token=True) == 0
    out = capsys.readouterr()
    assert "warning: --host 0.0.0.0 serves beyond this machine with no token" in out.err
    assert "NO TOKEN" in out.out and "?token=" not in out.out


def test_panel_widgets_come_from_the_settings_descriptions(app):
    rollouts = app.panel.settings[("mppi", "rollouts")]
    assert (rollouts.min, rollouts.max, rollouts.value) == (2, 100000, app.session.settings.mppi.rollouts)
    noise = app.panel.settings[("mppi", "noise_std")]
    assert noise.label == "Noise (mm)" and noise.max == pytest.approx(50.0) and noise.value == pytest.approx(0.4)
    noise.value = 0.8  # as typing 0.8 in the panel does: 0.8 mm reaches the controller as 0.0008 m
    assert app.session.settings.mppi.noise_std == pytest.approx(0.0008)
    temperature, adaptive = (
        app.panel.settings[("mppi", "temperature")],
        app.panel.settings[("mppi", "adaptive_temperature")],
    )
    assert temperature.disabled and adaptive.value
    adaptive.value = False
    assert not temperature.disabled and not app.session.settings.mppi.adaptive_temperature
    adaptive.value = True
    noise.value = 1.2


def test_status_line_shows_the_rate_and_the_real_time_factor_and_the_switch_sets_the_pacing(app):
    import dataclasses

    s = app.session
    snap = dataclasses.replace(s.step_once(), mode="autonomy", stepping=True, iteration=12, ms_per_iteration=95.0,
                               control_hz=3.2, realtime_factor=0.32, realtime=True)  # fmt: skip
    text = app.panel.status_text(snap)
    assert "iteration 12 · 95 ms/iteration · 3.2 Hz · 0.32× real time" in text and "as fast as possible" not in text
    fast = dataclasses.replace(snap, control_hz=240.0, realtime_factor=24.0, realtime=False)
    assert "240.0 Hz · 24× real time (as fast as possible)" in app.panel.status_text(fast)
    assert app.panel.fast.value and not s.realtime  # the app fixture is made with realtime=False
    app.panel.fast.value = False  # as a click on the switch does
    assert s.realtime
    app.panel.fast.value = True
    assert not s.realtime


def test_heatmap_greys_where_the_strain_limit_does_not_apply(app):
    """The tissue a jaw holds (within ``Scene.jaw_radius`` of the grasp point) has a limit of its own, the jaw strain,
    and the peak strain on the status line leaves it out, so the heatmap greys it instead of showing it over the
    limit; the rest of the tissue is coloured; the scale says so."""
    from app.scene_view import strain_colours

    s = app.session
    snap = s.step_once()
    d = np.linalg.norm(s.scene.surface_vertices - s.scene.gripper_points[0], axis=1)
    r = s.scene.jaw_radius
    assert snap.vertex_monitored.shape == (len(snap.surface),)
    assert snap.vertex_monitored[d < 0.5 * r].max() == 0.0
    assert np.median(snap.vertex_monitored[d > 2 * r]) == 1.0
    hot = np.full(3, 0.3)
    full, none = strain_colours(hot, 0.2, np.ones(3)), strain_colours(hot, 0.2, np.zeros(3))
    np.testing.assert_array_equal(full, strain_colours(hot, 0.2))
    assert np.ptp(none[0, :3].astype(int)) < np.ptp(full[0, :3].astype(int))  # greyer: the channels closer together
    assert f"within {r * 1e3:g} mm of its grasp point" in app.panel.strain_scale.content
