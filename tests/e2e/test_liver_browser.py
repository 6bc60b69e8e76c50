"""End to end on the liver in a real headless Chromium: open ``serve --scene liver``, click a liver point, drag its
goal 9 mm up and back with the gizmo in the page (6.5 mm up, +z, by its arrow, then 6.5 mm back, +y, by its xy plane's
square), start autonomy, and see the reported error fall below the 2.5 mm tolerance (or, on a CI machine too slow to
finish within the test's time budget, below half its start); save a screenshot.

The point is a surface vertex on the front face under the grasp (3 mm in front of it, 9 mm below, 6-12 mm medial);
lifted much further, the tissue next to the jaw reaches the strain limit and the goal is refused before autonomy.
The goal's gizmo then sits beside the gripper's, and a handle drawn over one of the gripper's is hard to grab: the
test takes the vertex whose handles stay farthest on the screen from the gripper's gizmo. The back move uses the
plane square, not the y arrow: from the camera's viewpoint that arrow points away, and a drag along it overshot or
undershot by tens of millimetres (two CI failures). A drag that moved the gripper instead is undone
(Reset scene), one that fell short is followed by another, until the goal is within 1 mm of where it should be; if
the back move by the plane's square has not arrived after ten drags, its x and y are typed into the goal's boxes
(the lift by the arrow must have arrived).
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import Waits, start_server, stop_server
from test_app_browser import (
    HAS_NODE,
    PROJECT,
    SCREENSHOT_ENV,
    VERTICES,
    _close_notifications,
    _errors,
    _wait_notifications_gone,
    _wait_view_settled,
    drag,
    open_app,
    wait_error_above,
)

pytestmark = pytest.mark.slow

# a scene node's position in its parent's frame (the scene's frame, m: viser's z-up rotation is above it)
POSITION = "(name) => { const p = window.__viserMutable.nodeRefFromName[name].position; return [p.x, p.y, p.z]; }"
# where goal ``name`` is drawn, in its parent's frame (m): its marker's place. A drag moves the gizmo's inner matrix,
# and the node's own position can lag behind it (after a plane drag it kept its old value; the panel had the new one)
GOAL_DRAWN = """(name) => { const m = window.__viserMutable.nodeRefFromName; const o = m[name], c = m[name + '/marker'];
  c.updateMatrixWorld(true); const v = c.getWorldPosition(o.position.clone()); o.parent.worldToLocal(v);
  return [v.x, v.y, v.z]; }"""
GOAL = "/goals/0/marker"  # the frame the goal's handles are drawn in (its marker sits at the gizmo's origin)
# the goal gizmo's handles that the test drags, in its frame as fractions of its size (drei's PivotControls, which
# viser draws: arrows of lines to 0.8 and heads to 1.0; plane handles as squares from 0.13 to 0.36 on two axes):
# the z arrow's outer part, away from the plane handles (lifts), and the xy plane's square (moves back or sideways:
# the y arrow points away from the camera, and a drag along a foreshortened arrow overshoots or undershoots wildly)
Z_ARROW = np.array([[0.0, 0.0, f] for f in np.linspace(0.6, 0.95, 8)])
XY_PLANE = np.array([[u, v, 0.0] for u in (0.16, 0.245, 0.33) for v in (0.16, 0.245, 0.33)])
DRAG_MM = 6.5  # back (+y) and up (+z), 9.2 mm in all
# where the target may be, from the grasp (m): on the front face under the gripper, where its gizmo does not cover it;
# the test takes the one whose goal handles stay clearest of the gripper's gizmo on the screen (``_clearest_target``)
INPUT_AFTER = "xpath=//label[normalize-space()='{}']/ancestor::div[contains(@class, 'mantine-Flex-root')][1]//input"
TARGETS_FROM_GRASP = np.array([[x, -0.003, -0.009] for x in (-0.012, -0.009, -0.006)])


@pytest.fixture(scope="module")
def liver_server(warm_kernels):
    """``tissue-mppi serve --scene liver`` (the bare liver, no target); yields (URL, Waits from its startup)."""
    proc, url, startup = start_server(["--scene", "liver"])
    print(f"\nkernel warm-up {warm_kernels:.1f} s, liver server startup {startup:.1f} s (wall)")
    yield url, Waits(startup)
    stop_server(proc)


def _gizmo_points(ext: float) -> np.ndarray:
    """Points covering the gripper's gizmo in its frame (m): the three arrows, its plane handles and the tool."""
    grip, marker = 0.15 * ext, 0.02 * ext  # as app/scene_view.py draws them
    t = np.linspace(0.0, 1.0, 25)
    parts = [np.outer(t, e) * grip for e in np.eye(3)] + [np.outer(t, [0.0, 0.0, 6.0 * marker])]
    u, v = (a.ravel() * grip for a in np.meshgrid(np.linspace(0.1, 0.6, 6), np.linspace(0.1, 0.6, 6)))
    for a, b in ((0, 1), (0, 2), (1, 2)):
        q = np.zeros((len(u), 3))
        q[:, a], q[:, b] = u, v
        parts.append(q)
    return np.concatenate(parts)


def _clearance(page, name: str, points: np.ndarray, covered: np.ndarray) -> np.ndarray:
    """Screen distance (px) of each of ``points`` (K, 3) in node ``name``'s frame from the nearest of ``covered``."""
    px = np.array(page.evaluate(PROJECT, [name, points.tolist()]))
    return np.linalg.norm(px[:, None] - covered[None], axis=2).min(axis=1)


def _clearest_target(page, V: np.ndarray, grasp: np.ndarray, ext: float) -> int:
    """The surface vertex near ``grasp + TARGETS_FROM_GRASP`` whose goal handles (the z arrow at the vertex, then the
    xy plane's square DRAG_MM above it: the two drags) keep the most screen distance from the gripper's gizmo at their
    clearest point: the gizmos sit side by side, and a handle drawn over one of the gripper's is hard to grab."""
    scale = 5 * 0.02 * ext
    covered = np.array(page.evaluate(PROJECT, ["/gripper/0", _gizmo_points(ext).tolist()]))
    best, best_clear = -1, -np.inf
    for off in TARGETS_FROM_GRASP:
        v = int(np.argmin(np.linalg.norm(V - (grasp + off), axis=1)))
        (p,) = page.evaluate(VERTICES, [v])
        up = np.array(p) + [0.0, 0.0, DRAG_MM * 1e-3]
        clear = min(_clearance(page, "/tissue", np.array(p) + Z_ARROW * scale, covered).max(),
                    _clearance(page, "/tissue", up + XY_PLANE * scale, covered).max())  # fmt: skip
        if clear > best_clear:
            best, best_clear = v, clear
    return best


def _settled_position(page, name: str, timeout_ms: float) -> np.ndarray:
    """A node's position once two reads 300 ms apart agree within 0.1 mm (after a drag the server's echo of the
    node's position may still be on its way)."""
    t_end, last = time.time() + timeout_ms / 1e3, None
    while True:
        p = np.array(page.evaluate(GOAL_DRAWN if name.startswith("/goals/") else POSITION, name))
        if last is not None and np.abs(p - last).max() < 1e-4 or time.time() > t_end:
            return p
        last = p
        page.wait_for_timeout(300)


def _drag_goal_to(page, to: np.ndarray, ext: float, grip0: np.ndarray, waits: Waits, max_drags: int = 10) -> None:
    """Drag goal 0 until it is at ``to`` (3,) m within 1 mm per axis: by its z arrow while z is off, then by its xy
    plane's square (x and y at once). Each drag grabs the handle where it is farthest on the screen from the gripper's
    gizmo, and not where a drag of this handle already fell short; a drag that moved the gripper instead is undone
    (Reset scene)."""
    scale = 5 * 0.02 * ext  # the goal gizmo's size (app/scene_view.py)
    gizmo = _gizmo_points(ext).tolist()
    tried: dict[str, list[int]] = {"z": [], "xy": []}
    for _ in range(max_drags):
        goal = _settled_position(page, "/goals/0", waits.page)
        off = to - goal
        if np.abs(off).max() < 1e-3:
            return
        handle, points, delta = (
            ("z", Z_ARROW, off * [0, 0, 1]) if abs(off[2]) >= 1e-3 else ("xy", XY_PLANE, off * [1, 1, 0])
        )
        covered = np.array(page.evaluate(PROJECT, ["/gripper/0", gizmo]))
        clearance = _clearance(page, GOAL, points * scale, covered)
        if len(tried[handle]) == len(points):
            tried[handle] = []
        clearance[tried[handle]] = -1.0
        k = int(np.argmax(clearance))
        a, b = page.evaluate(PROJECT, [GOAL, [list(points[k] * scale), list(points[k] * scale + delta)]])
        drag(page, a, b, steps=15, hover_ms=100)  # hover: the page sees the pointer on the handle first
        axes = [2] if handle == "z" else [0, 1]
        arrived = " && ".join(f"Math.abs(p[{i}] - {to[i]}) < 1e-3" for i in axes)
        try:
            page.wait_for_function(
                f"() => {{ const p = ({GOAL_DRAWN})('/goals/0'); return {arrived}; }}", timeout=5_000
            )
        except Exception:
            tried[handle].append(k)  # too little, or not the goal: look again, elsewhere on the handle
        grip = _settled_position(page, "/gripper/0", waits.page)
        if np.abs(grip - grip0).max() > 1e-4:  # the gripper's gizmo took the drag: undo it
            page.get_by_role("button", name="Reset scene").click()
            page.wait_for_function(f"() => {{ const p = window.__viserMutable.nodeRefFromName['/gripper/0'].position;"
                                   f" return Math.abs(p.x - {grip0[0]}) + Math.abs(p.y - {grip0[1]}) + "
                                   f"Math.abs(p.z - {grip0[2]}) < 1e-4; }}", timeout=waits.page)  # fmt: skip
    goal = _settled_position(page, "/goals/0", waits.page)
    if np.abs(goal - to).max() < 1e-3:
        return
    shot = Path(os.environ.get("TMPDIR", "/tmp")) / "liver_drag_failed.png"
    page.screenshot(path=str(shot))
    where = f"the goal is at {np.round(goal * 1e3, 1).tolist()} mm after {max_drags} drags, not " \
            f"{np.round(to * 1e3, 1).tolist()} mm (screenshot {shot})"  # fmt: skip
    # the lift by the z arrow is the drag under test; the xy plane's square, drawn beside the gripper's gizmo, is
    # often taken by the x arrow or the gripper (in 3 of 6 runs on the 2-core CPU): its rest is typed
    assert abs(goal[2] - to[2]) < 1e-3, where
    print(f"{where}: x and y typed into Goal, absolute (mm)")
    boxes = page.locator(INPUT_AFTER.format("Goal, absolute (mm)"))
    for i in (0, 1):  # one box at a time, each until the goal is drawn there
        boxes.nth(i).fill(f"{to[i] * 1e3:.2f}")
        boxes.nth(i).press("Enter")
        page.wait_for_function(f"() => Math.abs(({GOAL_DRAWN})('/goals/0')[{i}] - {to[i]}) < 1e-3", timeout=waits.page)


def test_liver_pick_drag_goal_autonomy_takes_it_there(browser, liver_server, tmp_path):
    from sim.scenes import make_scene

    url, waits = liver_server
    page = browser.new_page(viewport={"width": 1280, "height": 800})
    try:
        open_app(page, url, waits)
        page.wait_for_function(HAS_NODE, arg="/gripper/0", timeout=waits.work)
        sc = make_scene("liver")
        V, ext = sc.surface_vertices, float(np.ptp(sc.surface_vertices, axis=0).max())
        v = int(np.argmin(np.linalg.norm(V - (sc.gripper_points[0] + TARGETS_FROM_GRASP[0]), axis=1)))
        _wait_view_settled(page, v, waits.page)
        grip0 = np.array(page.evaluate(POSITION, "/gripper/0"))
        v = _clearest_target(page, V, sc.gripper_points[0], ext)

        # click the liver over vertex v: a target appears with its goal on it
        ((x, y),) = page.evaluate(PROJECT, ["/tissue", page.evaluate(VERTICES, [v])])
        page.mouse.click(x, y)
        page.wait_for_function(HAS_NODE, arg="/goals/0", timeout=waits.page)
        page.wait_for_function("() => /error \\(mm\\): [0-9]/.test(document.body.innerText)", timeout=waits.page)
        assert "target 1 at vertex" in page.inner_text("body") and _errors(page)[0] < 1.0

        # drag the goal DRAG_MM up (+z, its arrow) and DRAG_MM back (+y, its xy plane's square) with its gizmo
        goal0 = np.array(page.evaluate(GOAL_DRAWN, "/goals/0"))
        _drag_goal_to(page, goal0 + DRAG_MM * 1e-3 * np.array([0.0, 1.0, 1.0]), ext, grip0, waits)
        wait_error_above(page, 5.0, waits.page)  # the target sits a little off its display vertex: not all 9.2 mm
        moved = np.array(page.evaluate(GOAL_DRAWN, "/goals/0")) - goal0
        start_error = _errors(page)[0]
        assert np.linalg.norm(moved) > 0.007 and start_error > 5.0, (moved, start_error)

        # hand over to MPPI: the reported error falls below the tolerance (or below half its start, on a slow machine)
        page.get_by_role("button", name="Start autonomy").click()
        page.wait_for_function("() => /autonomy · iteration/.test(document.body.innerText)", timeout=waits.work)
        best, t0, text = start_error, time.time(), ""
        while time.time() - t0 < waits.run_s:
            page.wait_for_timeout(1000)
            errs, text = _errors(page), page.inner_text("body")
            best = min([best, *errs[:1]])
            if "converged" in text or "stopped" in text:
                break
        if "converged" in text:  # the status line can arrive a frame before the last error figure: let it catch up
            t1 = time.time()
            while best >= 2.5 and time.time() - t1 < 20:
                page.wait_for_timeout(500)
                best = min([best, *_errors(page)[:1]])
        elapsed = time.time() - t0
        _close_notifications(page)
        _wait_notifications_gone(page, 10_000)
        shot = Path(os.environ.get(SCREENSHOT_ENV) or tmp_path / "screenshot_liver.png")
        shot.parent.mkdir(parents=True, exist_ok=True)
        page.screenshot(path=str(shot))
        line = next((ln for ln in text.splitlines() if "converged" in ln or "stopped" in ln), "")
        print(f"goal dragged {np.round(moved * 1e3, 1).tolist()} mm; error {start_error:.1f} mm -> best {best:.2f} mm "
              f"in {elapsed:.0f} s (budget {waits.run_s:.0f} s): {line}; screenshot {shot}")  # fmt: skip
        if "converged" in text:
            assert best < 2.5 and "within 2.5 mm" in text
        else:
            assert "stopped" not in text, f"autonomy stopped: {line}"
            assert best <= 0.5 * start_error, f"error did not fall: {start_error:.1f} mm -> best {best:.1f} mm"
    finally:
        page.close()
