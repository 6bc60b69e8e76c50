"""Session logic without a browser: teleop, hand-over, pause, reset, retarget, bad input, blow-ups, the idle
loop that does not step.

The controller here is a stand-in (a proportional law recorded by the test, injected into the
``ClosedLoop``), so these tests check the session's bookkeeping, not MPPI; MPPI itself is tested in the
controller's tests, in ``test_app_matches_run`` below and in the browser end-to-end test. The plant is
``control.Plant`` without settling (a test double: faster, and its tissue still moves when the test starts).
"""

import time

import numpy as np
import pytest

from app.session import Session
from control.loop import LoopSettings
from control.plant import Plant


class FakeController:
    """Moves each gripper by the mean target error, at most the rate limit per step."""

    last_iteration_s = 0.0

    def __init__(self, plant, task, config, log):
        self.plant, self.task, self.rate = plant, task, config.rate_limit
        self.log = log
        log.append(("built", plant.gripper_positions().copy(), plant.positions().copy()))

    def set_goals(self, goals):
        self.log.append(("goals", np.array(goals)))

    def reset(self):
        self.log.append(("reset",))

    def command(self, state):
        y = self.task.points_from_positions(state.positions.numpy()[0], self.plant.model)
        d = (self.task.goals - y).mean(axis=0)
        d *= min(1.0, self.rate / max(np.linalg.norm(d), 1e-12))
        self.log.append(("command", self.plant.gripper_positions().copy()))
        return self.plant.gripper_positions() + d


def unsettled_plant(scene, settings):
    return settings.make_plant(scene, settle=False)


def _settings(rate_limit_mm=2.5, tolerance_mm=2.5, max_iterations=200) -> LoopSettings:
    s = LoopSettings.for_device("cpu")
    s = s.with_value("mppi", "rate_limit", rate_limit_mm * 1e-3).with_value("task", "tolerance", tolerance_mm * 1e-3)
    return s.with_value("run", "max_iterations", max_iterations)


def _make(log=None, plant_factory=unsettled_plant, check_reach=False, **settings):
    log = [] if log is None else log
    factory = lambda plant, task, config: FakeController(plant, task, config, log)
    s = Session("patch", settings=_settings(**settings), controller_factory=factory, plant_factory=plant_factory,
                realtime=False, check_reach=check_reach)  # fmt: skip
    return s, log


def _free_top_vertex(s, xy):
    V = s.scene.surface_vertices
    top = np.where((V[:, 2] > V[:, 2].max() - 1e-9) & ~s._vertex_clamped)[0]
    return int(top[np.argmin(np.linalg.norm(V[top, :2] - xy, axis=1))])


def test_teleop_moves_gripper_at_rate_limit_and_in_plane():
    s, _ = _make(rate_limit_mm=1.0)
    g0 = s.step_once().grippers[0].copy()
    s.request_gripper(0, g0 + [0.005, 0.0, 0.003])  # z ignored on the planar patch
    assert s.mode == "teleop"
    g1 = s.step_once().grippers[0]
    np.testing.assert_allclose(g1 - g0, [0.001, 0.0, 0.0], atol=1e-6)
    for _ in range(6):
        snap = s.step_once()
    np.testing.assert_allclose(snap.grippers[0], g0 + [0.005, 0.0, 0.0], atol=1e-6)
    assert np.abs(snap.surface - s.scene.surface_vertices).max() > 1e-3  # the tissue followed
    # strained where it is pulled: just outside the jaw (which holds the tissue within ~11 mm rigidly) more
    # than far from it
    d = np.linalg.norm(s.scene.surface_vertices - g0, axis=1)
    near, far = (d > 0.012) & (d < 0.03), d > 0.06
    assert snap.vertex_strain.shape == (len(snap.surface),) and np.all(np.isfinite(snap.vertex_strain))
    assert snap.vertex_strain[near].mean() > snap.vertex_strain[far].mean()
    s.release_gripper(0)
    assert s.mode == "idle"


def test_clamped_vertex_refused_and_goal_clamped_to_workspace():
    s, _ = _make()
    clamped = int(np.where(s._vertex_clamped)[0][0])
    ok, msg = s.add_target_vertex(clamped)
    assert not ok and "clamped" in msg
    assert s.targets == []
    ok, msg = s.add_target_vertex(10**6)
    assert not ok and "not on the surface" in msg
    v = _free_top_vertex(s, [0.02, 0.0])
    assert s.add_target_vertex(v)[0]
    assert not s.add_target_vertex(v)[0]  # already a target
    lo, hi = s.scene.workspace
    q, clamped_flag = s.set_goal(0, [1.0, -1.0, 0.3])
    assert clamped_flag
    np.testing.assert_allclose(q, [hi[0], lo[1], s.scene.surface_vertices[v][2]])
    assert any("clamped" in n[2] for n in s.notifications_since(0))
    q, clamped_flag = s.set_goal(0, [0.03, 0.01, 0.2])  # in the box: only z is pinned (in-plane)
    assert not clamped_flag and q[2] == pytest.approx(s.scene.surface_vertices[v][2])


def test_handover_without_reset_then_pause_retarget_and_reset():
    s, log = _make(rate_limit_mm=1.0)
    s.step_once()
    assert not s.start_autonomy()[0]  # no target yet
    v = _free_top_vertex(s, [0.03, 0.0])
    assert s.add_target_vertex(v)[0]
    rest_v = s.scene.surface_vertices[v]
    s.set_goal(0, rest_v + [0.008, 0.004, 0.0])
    # teleop first: the hand moves the gripper 3 mm
    g0 = s.snapshot.grippers[0].copy()
    s.request_gripper(0, g0 + [0.003, 0.0, 0.0])
    for _ in range(4):
        s.step_once()
    s.release_gripper(0)
    before = s.plant.positions().copy()
    grip_before = s.plant.gripper_positions().copy()
    ok, _ = s.start_autonomy()
    assert ok and s.mode == "autonomy"
    s.step_once()
    built = [e for e in log if e[0] == "built"][-1]
    np.testing.assert_allclose(built[1], grip_before)  # hand-over from the current state
    np.testing.assert_allclose(built[2], before)  # no reset
    assert not np.allclose(before, s.plant.model.rest_positions_np, atol=1e-4)  # the hand really moved it
    for _ in range(3):
        snap = s.step_once()
    assert snap.iteration == 4 and snap.mode == "autonomy"
    err_before = snap.errors_mm[0]
    # retarget on the fly: the controller sees the new goal at its next iteration
    new_goal, _ = s.set_goal(0, rest_v + [0.006, -0.004, 0.0])
    s.step_once()
    np.testing.assert_allclose([e for e in log if e[0] == "goals"][-1][1][0], new_goal)
    # pause: iterations stop
    s.pause()
    it = s.snapshot.iteration
    s.step_once()
    s.step_once()
    assert s.mode == "idle" and s.snapshot.iteration == it
    assert err_before > 0
    # reset: back to the rest state, targets and goals kept
    s.reset_scene()
    snap = s.step_once()
    assert len(snap.targets) == 1 and snap.mode == "idle" and snap.iteration == 0
    np.testing.assert_allclose(snap.goals[0], new_goal)
    np.testing.assert_allclose(snap.grippers[0], g0, atol=1e-6)


def test_autonomy_converges_and_stops_by_itself():
    s, _ = _make(rate_limit_mm=2.0, tolerance_mm=1.0)
    s.step_once()
    v = _free_top_vertex(s, [0.04, 0.0])
    s.add_target_vertex(v)
    s.set_goal(0, s.snapshot.surface[v] + [0.004, 0.0, 0.0])
    s.start_autonomy()
    for _ in range(60):
        snap = s.step_once()
        if snap.mode != "autonomy":
            break
    assert snap.success is True and "converged" in snap.message
    assert snap.errors_mm[0] < 1.0
    assert any(n[1] == "Autonomy finished" for n in s.notifications_since(0))


def test_unreachable_goal_stops_at_iteration_limit():
    s, _ = _make(max_iterations=3, rate_limit_mm=0.5)
    s.step_once()
    v = _free_top_vertex(s, [0.0, 0.02])
    s.add_target_vertex(v)
    s.set_goal(0, s.scene.surface_vertices[v] + [0.03, 0.03, 0.0])  # too far for 3 steps of 0.5 mm
    s.start_autonomy()
    for _ in range(5):
        snap = s.step_once()
    assert snap.mode == "idle" and snap.success is False and snap.iteration == 3
    assert "iteration limit" in snap.message


def test_taking_a_gripper_pauses_autonomy():
    s, _ = _make()
    s.step_once()
    v = _free_top_vertex(s, [0.03, 0.0])
    s.add_target_vertex(v)
    s.set_goal(0, s.snapshot.surface[v] + [0.01, 0.0, 0.0])
    s.start_autonomy()
    s.step_once()
    s.request_gripper(0, s.snapshot.grippers[0] + [0.0, 0.002, 0.0])
    assert s.mode == "teleop"
    it = s.snapshot.iteration
    s.step_once()
    assert s.snapshot.iteration == it
    assert any("paused" in n[1].lower() for n in s.notifications_since(0))


class ExplodingPlant(Plant):
    """A plant that produces NaN once, on its third step (a numerical blow-up)."""

    steps = 0

    def step(self, targets, dt=None):
        super().step(targets, dt)
        ExplodingPlant.steps += 1
        if ExplodingPlant.steps == 3:
            x = self.state.positions.numpy()
            x[0, 0] = np.nan
            self.state.positions.assign(x)


def test_blow_up_resets_with_a_notification_and_keeps_running():
    ExplodingPlant.steps = 0
    s = Session("patch", plant_factory=lambda sc, st: ExplodingPlant(sc, settle=False), realtime=False)
    g0 = s.step_once().grippers[0].copy()
    s.request_gripper(0, g0 + [0.002, 0.0, 0.0])
    for _ in range(5):
        snap = s.step_once()
    assert np.all(np.isfinite(snap.surface))
    notes = s.notifications_since(0)
    assert any("blow-up" in n[1] for n in notes)
    assert snap.mode == "idle"


def test_bad_settings_name_the_setting_in_the_units_shown():
    s, _ = _make()
    with pytest.raises(ValueError, match=r"Rollouts M = 0 is not allowed: must be an integer in \[2, 100000\]"):
        s.update_setting("mppi", "rollouts", 0)
    with pytest.raises(ValueError, match=r"Rate limit = 60.0 mm is not allowed: must be a number in \(0, 50\] \(mm\)"):
        s.update_setting("mppi", "rate_limit", 0.06)
    with pytest.raises(ValueError, match="unknown setting mppi.bogus"):
        s.update_setting("mppi", "bogus", 1)
    assert s.update_setting("mppi", "horizon", 4).mppi.horizon == 4


def test_stiffness_change_keeps_the_deformation():
    s, _ = _make()
    g0 = s.step_once().grippers[0].copy()
    s.request_gripper(0, g0 + [0.004, 0.0, 0.0])
    for _ in range(5):
        s.step_once()
    before = s.plant.positions().copy()
    s.update_setting("plant", "youngs_modulus", 40e3)
    s.step_once()
    assert s.plant.scene.material.youngs_modulus == pytest.approx(40e3)
    assert np.abs(s.plant.positions() - before).max() < 1e-3  # one step on, not back at rest
    assert np.abs(s.plant.positions() - s.plant.model.rest_positions_np).max() > 1e-3


def test_thread_runs_and_closes():
    s, _ = _make()
    s.start()
    import time

    t0 = time.time()
    while (s.snapshot is None or s.snapshot.version < 3) and time.time() - t0 < 10:
        time.sleep(0.05)
    s.close()
    assert s.snapshot.version >= 3


def test_pick_grasp_point_and_scene_change_rebuild():
    s, _ = _make()
    s.step_once()
    version = s.snapshot.scene_version
    v = _free_top_vertex(s, [0.0, 0.03])
    ok, msg = s.pick_grasp_vertex(v)
    assert ok and "gripper 1" in msg
    snap = s.step_once()
    assert snap.scene_version == version + 1
    np.testing.assert_allclose(s.scene.gripper_points[0], s.scene.surface_vertices[v])
    clamped = int(np.where(s._vertex_clamped)[0][0])
    assert not s.pick_grasp_vertex(clamped)[0]
    s.add_target_vertex(_free_top_vertex(s, [0.02, 0.0]))
    s.set_scene("triangulation")
    snap = s.step_once()
    assert s.scene.name == "triangulation" and snap.grippers.shape == (2, 3) and len(snap.targets) == 0
    with pytest.raises(ValueError, match="nor a mesh path"):
        s.set_scene("no-such-scene")


def test_controller_error_stops_autonomy_without_reset():
    def broken(*_):
        raise RuntimeError("boom")

    s = Session("patch", controller_factory=broken, plant_factory=unsettled_plant, realtime=False)
    s.step_once()
    s.add_target_vertex(_free_top_vertex(s, [0.02, 0.0]))
    s.start_autonomy()
    snap = s.step_once()
    assert snap.mode == "idle" and snap.success is False and "boom" in snap.message
    assert not any("blow-up" in n[1] for n in s.notifications_since(0))


def test_idle_loop_does_not_step_the_plant_when_nothing_moves():
    """A settled plant with nothing to do is not stepped; a request that moves nothing (a new target) is
    published without a step; teleop steps until the tissue rests again; the thread then sleeps."""
    import time

    s = Session("patch", controller_factory=lambda p, t, c: FakeController(p, t, c, []), realtime=False)
    assert s.plant.settled
    first = s.step_once()
    for _ in range(5):
        snap = s.step_once()
    assert s.plant_steps == 0 and not s.stepping and not snap.stepping and snap.version == first.version
    assert snap.control_hz == 0.0
    assert s.add_target_vertex(_free_top_vertex(s, [0.03, 0.0]))[0]
    snap = s.step_once()
    assert s.plant_steps == 0 and snap.version == first.version + 1 and len(snap.targets) == 1
    # the hand moves a gripper 2 mm: the plant steps, then settles and the loop stops stepping by itself
    s.request_gripper(0, snap.grippers[0] + [0.002, 0.0, 0.0])
    s.step_once()
    s.release_gripper(0)
    for _ in range(300):
        s.step_once()
        if not s.stepping:
            break
    assert not s.stepping, "the tissue never came to rest"
    moved = s.plant_steps
    assert moved > 1 and s.snapshot.grippers[0][0] == pytest.approx(snap.grippers[0][0] + 0.002, abs=1e-6)
    s.step_once()
    assert s.plant_steps == moved
    # the thread: asleep while nothing moves, awake for a request
    s.start()
    try:
        time.sleep(1.0)
        assert s.plant_steps == moved
        s.request_gripper(0, s.snapshot.grippers[0] + [0.001, 0.0, 0.0])
        t0 = time.time()
        while s.plant_steps == moved and time.time() - t0 < 30:
            time.sleep(0.02)
        assert s.plant_steps > moved
    finally:
        s.close()


def test_autonomy_refused_while_every_target_is_on_its_goal():
    s, _ = _make()
    s.step_once()
    ok, msg = s.add_target_vertex(_free_top_vertex(s, [0.03, 0.0]))
    assert ok and "starts there" in msg
    s.step_once()
    ok, msg = s.start_autonomy()
    assert not ok and "already within 2.5 mm" in msg and s.mode == "idle"
    # a goal moved just before the press counts, though no snapshot has been published since (the loop thread may be
    # busy for seconds): the check is against the goals as they are now
    s.set_goal(0, s.snapshot.goals[0] + [0.01, 0.0, 0.0])
    assert s.snapshot.errors_mm[0] < 2.5
    assert s.start_autonomy()[0]
    s.pause()
    s.set_goal(0, s.snapshot.targets[0])  # and a goal moved back onto its target is refused before any snapshot
    ok, msg = s.start_autonomy()
    assert not ok and "already within 2.5 mm" in msg


def test_plot_clock_starts_at_autonomy_start():
    s, _ = _make(rate_limit_mm=1.0)
    g0 = s.step_once().grippers[0].copy()
    s.request_gripper(0, g0 + [0.003, 0.0, 0.0])
    for _ in range(4):
        s.step_once()
    s.release_gripper(0)
    assert s.snapshot.time_s == pytest.approx(0.5)  # 5 steps of 0.1 s: the unsettled test plant steps from the first
    v = _free_top_vertex(s, [0.03, 0.0])
    s.add_target_vertex(v)
    s.step_once()
    s.set_goal(0, s.snapshot.goals[0] + [0.01, 0.0, 0.0])
    s.step_once()
    s.start_autonomy()
    snap = s.step_once()
    assert snap.mode == "autonomy" and snap.time_s == pytest.approx(s.plant.dt)
    assert snap.history_t[0] == pytest.approx(s.plant.dt) and len(snap.history_t) == 1


def test_goal_marks_and_the_reach_check_before_autonomy():
    """While the tissue rests the session computes the target's reachable region (app/reach_view.py): the goal's mark
    is "in" near the target and "out" beyond the strain limit. Start autonomy on a goal out of reach is refused with
    the limit named, and grasps are suggested for it; a goal in reach starts as before."""
    s, _ = _make(rate_limit_mm=2.0, tolerance_mm=1.0, check_reach=True)
    s.update_setting("task", "strain_limit", 0.1)
    s.step_once()
    v = _free_top_vertex(s, [0.03, 0.0])
    s.add_target_vertex(v)
    s.set_goal(0, s.snapshot.surface[v] + [0.0025, 0.0, 0.0])  # near: in reach
    for _ in range(50):  # the tissue settles, then the region is computed
        if s.step_once().goal_marks != ("",):
            break
    assert s.snapshot.goal_marks == ("in",)
    assert s.start_autonomy()[0]
    for _ in range(30):
        if s.step_once().mode != "autonomy":
            break
    assert s.snapshot.success and not any(n[1] == "Goal out of reach" for n in s.notifications_since(0))
    s.set_goal(0, s.snapshot.surface[v] + [0.0, 0.04, 0.0])  # 40 mm: the strain limit 0.1 stops it
    for _ in range(50):  # the run moved the tissue: its region is computed again once it rests
        if s.step_once().goal_marks == ("out",):
            break
    assert s.snapshot.goal_marks == ("out",)
    seen, suggest = [], s._assist.suggest

    def scoring(*args, **kw):  # what the tabs show while the grasps are scored (seconds on a CPU)
        seen.append((s.snapshot.mode, s.snapshot.success, s.snapshot.message))
        return suggest(*args, **kw)

    s._assist.suggest = scoring
    assert s.start_autonomy()[0]
    snap = s.step_once()
    assert snap.mode == "idle" and snap.success is False and snap.iteration == 0
    # the refusal is published before the scoring starts, not the "autonomy" of the hand-over
    assert len(seen) == 1 and seen[0][:2] == ("idle", False) and "did not start" in seen[0][2]
    refused = [n for n in s.notifications_since(0) if n[1] == "Goal out of reach"]
    assert len(refused) == 1 and "tissue strain limit" in refused[0][2] and "did not start" in refused[0][2]
    assert snap.grasps is not None and len(snap.grasps.points) > 1  # the suggestions for this goal
    assert any(n[1] in ("Grasps suggested", "Cannot suggest a grasp") for n in s.notifications_since(0))


def _running(s, goal_offset=(0.04, 0.0, 0.0)):
    """A target with a far goal and autonomy started (the fake controller walks toward it at the rate limit)."""
    s.step_once()
    v = _free_top_vertex(s, [0.0, 0.0])
    s.add_target_vertex(v)
    s.set_goal(0, s.snapshot.surface[v] + np.asarray(goal_offset))
    s.step_once()
    assert s.start_autonomy()[0]


def _wait_iteration(s, n, limit_s=120.0):
    import time

    t0 = time.perf_counter()
    while s.snapshot.iteration < n:
        assert time.perf_counter() - t0 < limit_s, f"iteration {n} not reached in {limit_s:.0f} s"
        time.sleep(0.005)
    return time.perf_counter()


def test_pacing_real_time_by_default_and_as_fast_as_possible_on_request():
    """Real time: autonomy takes no more than one control step of plant time per dt of wall time (never ahead of
    the clock). As fast as possible: the thread does not wait (here the fake controller and the patch take much
    less than dt per step, so the plant runs ahead of real time)."""
    s, _ = _make(rate_limit_mm=0.5, tolerance_mm=0.1, max_iterations=100000)
    s.set_realtime(True)
    _running(s)
    s.start()
    try:
        _wait_iteration(s, 3)
        it0 = s.snapshot.iteration
        t0 = _wait_iteration(s, it0 + 1)
        t1 = _wait_iteration(s, it0 + 11)
        assert t1 - t0 >= 10 * s.plant.dt - 0.05, f"10 steps in {t1 - t0:.2f} s: faster than real time"
        assert s.snapshot.realtime and 0.0 < s.snapshot.realtime_factor <= 1.1
        s.set_realtime(False)
        fast = []
        t_end = t1 + 120.0
        while not fast or max(fast) <= 2.0:  # some window of 10 steps at twice real time or more (generous limit)
            assert s.snapshot.mode == "autonomy" and time.perf_counter() < t_end, f"never ahead of real time: {fast}"
            it = s.snapshot.iteration
            a = _wait_iteration(s, it + 1)
            b = _wait_iteration(s, it + 11)
            fast.append(10 * s.plant.dt / (b - a))
        assert not s.snapshot.realtime
    finally:
        s.close()


def test_every_plant_step_reaches_the_plots_while_snapshots_are_throttled(monkeypatch):
    """Flat out, the thread builds a snapshot at most every SNAPSHOT_MIN_S, but every autonomy iteration is one sample
    of the plots' history and a request still publishes at once."""
    import app.session as session_module

    monkeypatch.setattr(session_module, "SNAPSHOT_MIN_S", 3600.0)
    s, _ = _make(rate_limit_mm=0.5, tolerance_mm=0.1, max_iterations=100000)
    _running(s)
    first = s.step_once(throttle=True)  # the hand-over is a change: published
    for _ in range(5):
        snap = s.step_once(throttle=True)
    assert snap is first  # throttled
    s.set_goal(0, s.snapshot.goals[0] + [0.001, 0.0, 0.0])  # a request: published at once
    snap = s.step_once(throttle=True)
    assert snap.version == first.version + 1 and snap.iteration == 7
    assert len(snap.history_t) == 7 and np.allclose(np.diff(snap.history_t), s.plant.dt)


@pytest.mark.slow
@pytest.mark.parametrize("device", ["cpu", "cuda"])
def test_session_logic_on_the_device_with_the_real_controller(device):
    """The app's Session on the device's default liver (liver-fine on CUDA) with the real MPPI and plant: teleop at
    the rate limit, hand-over from the current state, retarget on the fly, reset, and pacing (real time / as fast as
    possible) in the thread. On the CPU this is the dry run of the CUDA test (the same steps on the coarse liver)."""
    import warp as wp

    from sim.scenes import default_scene

    if device == "cuda" and not wp.is_cuda_available():
        pytest.skip("needs a CUDA device")
    s = Session(default_scene(device), device=device, realtime=False)
    assert s.plant.device.startswith(device) and s.settings.run.device == device
    rate = s.settings.mppi.rate_limit
    snap = s.step_once()
    g0 = snap.grippers[0].copy()
    # teleop: the gripper follows the hand at the rate limit, the tissue with it
    s.request_gripper(0, g0 + [0.0, 0.0, 2.2 * rate])
    assert s.mode == "teleop"
    np.testing.assert_allclose(s.step_once().grippers[0] - g0, [0.0, 0.0, rate], atol=1e-6)
    for _ in range(3):
        snap = s.step_once()
    np.testing.assert_allclose(snap.grippers[0], g0 + [0.0, 0.0, 2.2 * rate], atol=1e-6)
    s.release_gripper(0)
    # a target near the grasp with its goal 5.7 mm up and back (in reach: the reach check lets it start); hand-over
    # from the lifted state (no reset)
    V = s.scene.surface_vertices
    v = int(np.argmin(np.linalg.norm(V - (s.scene.gripper_points[0] + [-0.012, 0.0, 0.0]), axis=1)))
    assert s.add_target_vertex(v)[0]
    s.step_once()
    s.set_goal(0, s.snapshot.targets[0] + [0.0, 0.004, 0.004])
    start = s.step_once().errors_mm[0]
    lifted = s.plant.gripper_positions()
    assert s.start_autonomy()[0]
    snap = s.step_once()
    assert snap.mode == "autonomy" and snap.iteration == 1
    assert np.linalg.norm(snap.grippers[0] - lifted[0]) <= rate + 1e-6  # one rate-limited step from where it was
    for _ in range(40):
        snap = s.step_once()
        if snap.errors_mm[0] < 0.5 * start or snap.mode != "autonomy":
            break
    assert snap.errors_mm[0] < 0.5 * start, f"{start:.1f} -> {snap.errors_mm[0]:.1f} mm"
    # retarget on the fly: the loop's goal is the new one at the next iteration, and the error is measured to it
    s.set_goal(0, snap.goals[0] + [0.0, -0.004, -0.004])  # back where the target rested: in reach
    if s.mode != "autonomy":
        ok, msg = s.start_autonomy()
        assert ok, msg
    snap = s.step_once()
    assert snap.mode == "autonomy", snap.message
    np.testing.assert_allclose(s._auto.loop.task.goals[0], snap.goals[0])
    np.testing.assert_allclose(snap.errors_mm[0], np.linalg.norm(snap.targets[0] - snap.goals[0]) * 1e3)
    # pause, reset: back to the settled state with the grippers at their grasp; the target and its goal are kept
    s.pause()
    assert s.mode == "idle"
    s.reset_scene()
    snap = s.step_once()
    np.testing.assert_allclose(snap.grippers[0], g0, atol=1e-6)
    # (at most one settling step on: the teleop had moved the tissue by millimetres)
    assert np.abs(s.plant.positions() - s.plant._initial.positions.numpy()[0]).max() < 1e-4
    assert len(snap.targets) == 1 and snap.iteration == 0
    # the thread: as fast as possible, then real time (never ahead of the clock); a run that does not end
    s.update_setting("task", "tolerance", 1e-4)
    s.start()
    try:
        assert s.start_autonomy()[0]
        _wait_iteration(s, 3)
        s.set_realtime(True)
        it0 = s.snapshot.iteration
        t0 = _wait_iteration(s, it0 + 1)
        t1 = _wait_iteration(s, it0 + 13)
        # the shown factor is a moving average (0.3 of each new period): 12 real-time periods after fast ones of a
        # few ms (CUDA) leave it within 2 % (after 5 it read 1.17 on an H100)
        assert t1 - t0 >= 12 * s.plant.dt - 0.05 and s.snapshot.realtime_factor <= 1.1
    finally:
        s.close()
    assert np.all(np.isfinite(s.snapshot.surface)) and s.snapshot.peak_strain < s.settings.get("task", "strain_limit")
