"""The panel's "Goal, absolute (mm)" box and the session's goal: the box shows the goal the session has, and the
panel's own writes of it never undo an edit.

Found by the network soak (bench/app_soak.py) on the loaded 2-core CPU: a goal typed into the box was sometimes
lost (Start autonomy then said "already within 2.5 mm", or "converged after 0 iterations" on the old goal). The
panel wrote the box from the last snapshot, which lags by seconds while the loop thread is busy, and viser 1.1.1
calls the box's callback on the server's own writes: the stale goal went back to the session as an edit. And a
write landing between viser taking a tab's value and the callback that applies it replaced the value the callback
then read.
"""

import socket
import time

import numpy as np
import pytest
from viser import GuiEvent


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def app():
    """The app on the patch with one target (the loop thread not running: the test steps it, or leaves it stale)."""
    from app.serve import make_app

    a = make_app("patch", device="cpu", port=_free_port(), realtime=False)
    s = a.session
    snap = s.step_once()
    v = int(np.argmin(np.linalg.norm(snap.surface[:, :2] - [0.02, 0.0], axis=1) - snap.surface[:, 2]))
    assert s.add_target_vertex(v)[0]
    s.step_once()
    yield a
    s.close()
    a.stop()


def _box_mm(panel) -> np.ndarray:
    return np.asarray(panel.goal_mm.value, float)


def _tab_edit(panel, value_mm) -> None:
    """What viser does with a tab's edit of the box: the value (and its timestamp) first, then the callback."""
    box = panel.goal_mm
    box._impl.value = tuple(float(x) for x in value_mm)
    box._impl.update_timestamp = time.time()
    return lambda: [cb(GuiEvent(client=object(), client_id=1, target=box)) for cb in box._impl.update_cb]


def test_the_box_shows_the_sessions_goal_not_a_stale_snapshots_and_leaves_it_alone(app):
    s, panel = app.session, app.panel
    panel._goal_edit = 0.0
    panel.update(s.snapshot)
    np.testing.assert_allclose(_box_mm(panel), s.targets[0].goal * 1e3, atol=0.01)
    # the goal moves in the session (a gizmo drag) while no snapshot is published (the loop thread busy)
    stale = s.snapshot
    moved = s.targets[0].goal + [0.006, 0.0, 0.0]
    s.set_goal(0, moved)
    panel.update(stale)
    np.testing.assert_allclose(_box_mm(panel), moved * 1e3, atol=0.01)  # the box shows the session's goal
    np.testing.assert_allclose(s.targets[0].goal, moved, atol=1e-9)  # and the session keeps it


def test_a_tabs_edit_is_applied_though_the_panel_syncs_the_box_before_its_callback_runs(app):
    s, panel = app.session, app.panel
    panel._goal_edit = 0.0
    stale = s.snapshot
    edit = s.targets[0].goal * 1e3 + [0.0, -6.0, 0.0]
    apply = _tab_edit(panel, edit)  # viser took the tab's value; its callback is still queued
    panel.update(stale)  # the render thread's 4 Hz sync comes first
    np.testing.assert_allclose(_box_mm(panel), edit, atol=1e-9)  # the edit is not overwritten
    apply()
    np.testing.assert_allclose(s.targets[0].goal * 1e3, edit, atol=1e-6)  # and reaches the session
    panel.update(stale)  # within 2 s of the edit the box is left alone; afterwards it shows the session's goal
    np.testing.assert_allclose(_box_mm(panel), edit, atol=1e-9)
    ok, msg = s.start_autonomy()  # Start right after the edit: against the edited goal, 6 mm away
    assert ok, msg
    s.pause()
