"""End to end in a real headless Chromium: open the app, wait for the tissue mesh, click the tissue to
pick a target, drag its goal, start autonomy and see the reported error fall; save a screenshot."""

from __future__ import annotations

import os
import re
import time
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.slow

# where the screenshot goes: $TISSUE_MPPI_SCREENSHOT (e.g. docs/screenshot.png to refresh README's), else tmp
SCREENSHOT_ENV = "TISSUE_MPPI_SCREENSHOT"

# world point(s) of a scene node -> CSS pixel positions on the page (through the node's world matrix, which
# includes viser's z-up rotation, and the live three.js camera)
PROJECT = """
([name, pts]) => {
  const m = window.__viserMutable; const obj = m.nodeRefFromName[name]; const cam = m.camera;
  obj.updateMatrixWorld(true); cam.updateMatrixWorld(true);
  const r = document.querySelector('canvas').getBoundingClientRect();
  const mul = (e, v) => [0, 1, 2, 3].map(i => e[i] * v[0] + e[4 + i] * v[1] + e[8 + i] * v[2] + e[12 + i] * v[3]);
  return pts.map(p => {
    let v = mul(obj.matrixWorld.elements, [p[0], p[1], p[2], 1]);
    v = mul(cam.projectionMatrix.elements, mul(cam.matrixWorldInverse.elements, v));
    return [r.left + (v[0] / v[3] + 1) / 2 * r.width, r.top + (1 - v[1] / v[3]) / 2 * r.height];
  });
}
"""
# current (deformed) positions of display-surface vertices, read from the tissue mesh in the page
VERTICES = """
(idx) => {
  let g = null; window.__viserMutable.nodeRefFromName['/tissue'].traverse(c => { if (c.isMesh && !g) g = c.geometry; });
  const a = g.attributes.position.array; return idx.map(i => [a[3 * i], a[3 * i + 1], a[3 * i + 2]]);
}
"""
HAS_NODE = "(name) => !!(window.__viserMutable && window.__viserMutable.nodeRefFromName[name])"
# count distinct tissue geometries / vertex uploads seen by the browser over `ms`
COUNT_MESH_UPDATES = """
(ms) => new Promise(resolve => {
  const m = window.__viserMutable; let last = null, n = 0; const t0 = performance.now();
  const tick = () => {
    const obj = m.nodeRefFromName['/tissue']; let g = null;
    if (obj) obj.traverse(c => { if (c.isMesh && !g) g = c.geometry; });
    const key = g ? g.uuid + ':' + g.attributes.position.version : null;
    if (key !== last) { n++; last = key; }
    if (performance.now() - t0 < ms) requestAnimationFrame(tick); else resolve(n / (ms / 1000));
  };
  tick();
})
"""


def open_app(page, url: str, waits) -> None:
    """Load the app at ``url`` in ``page`` and wait until it is connected and shows the tissue."""
    page.goto(url, timeout=waits.work)
    page.wait_for_function("() => !document.body.innerText.includes('Connecting...')", timeout=waits.work)
    page.wait_for_function(HAS_NODE, arg="/tissue", timeout=waits.work)


def drag(page, start, end, steps: int = 10, hover_ms: float = 0) -> None:
    """A left-button drag from pixel ``start`` to ``end`` in ``steps`` moves 40 ms apart (``hover_ms``: the pointer
    rests on ``start`` that long before the button goes down)."""
    page.mouse.move(*start)
    if hover_ms:
        page.wait_for_timeout(hover_ms)
    page.mouse.down()
    for i in range(1, steps + 1):
        page.mouse.move(start[0] + (end[0] - start[0]) * i / steps, start[1] + (end[1] - start[1]) * i / steps)
        page.wait_for_timeout(40)
    page.mouse.up()


def drag_goal_arrow(page, name: str, axis: int, delta: float, scale: float) -> None:
    """Drag goal gizmo ``name``'s ``axis`` arrow, grabbed at 0.55 of the gizmo's ``scale`` (m), by ``delta`` m."""
    e = np.eye(3)[axis]
    a, b = page.evaluate(PROJECT, [name, [list(0.55 * scale * e), list((0.55 * scale + delta) * e)]])
    drag(page, a, b)


def wait_error_above(page, mm: float, timeout_ms: float) -> None:
    """Until the status line's first target error is over ``mm``."""
    page.wait_for_function("(mm) => { const m = /error \\(mm\\): ([0-9.]+)/.exec(document.body.innerText);"
                           " return m && parseFloat(m[1]) > mm; }", arg=mm, timeout=timeout_ms)  # fmt: skip


def _errors(page) -> list[float]:
    m = re.search(r"error \(mm\): ([0-9., -]+)", page.inner_text("body"))
    return [float(x) for x in m.group(1).split(",") if x.strip() not in ("", "-")] if m else []


def _close_notifications(page) -> None:
    page.evaluate("""() => document.querySelectorAll('.mantine-Notification-root button, '
                  + '[class*="Notification"] button').forEach(b => b.click())""")


def _wait_notifications_gone(page, timeout_ms: float) -> None:
    """Until no notification is on the page (they close with an animation); a screenshot only, so a timeout is
    not a failure."""
    try:
        page.wait_for_function("() => !document.querySelector('.mantine-Notification-root')", timeout=timeout_ms)
    except Exception:
        pass


def _wait_view_settled(page, vertex: int, timeout_ms: float) -> None:
    """Until the camera and the canvas are settled: vertex ``vertex`` projects to the same pixel (within 0.5 px)
    in three polls 250 ms apart."""
    t_end, seen = time.time() + timeout_ms / 1e3, []
    while time.time() < t_end:
        ((x, y),) = page.evaluate(PROJECT, ["/tissue", page.evaluate(VERTICES, [vertex])])
        seen = [*seen[-2:], (x, y)]
        if len(seen) == 3 and np.ptp(np.array(seen), axis=0).max() < 0.5:
            return
        page.wait_for_timeout(250)
    raise AssertionError(f"the view did not settle within {timeout_ms / 1e3:.0f} s: last positions {seen}")


def test_pick_drag_autonomy_error_falls(page, ws_frames, browser, server_url, waits, tmp_path):
    from sim.scenes import make_scene

    page.wait_for_function(HAS_NODE, arg="/tissue", timeout=waits.work)
    V = make_scene("patch").surface_vertices
    top = np.where(V[:, 2] > V[:, 2].max() - 1e-9)[0]
    v = int(top[np.argmin(np.linalg.norm(V[top, :2] - [0.035, 0.0], axis=1))])
    _wait_view_settled(page, v, waits.page)

    # click the tissue over vertex v: a target appears with its goal marker
    ((x, y),) = page.evaluate(PROJECT, ["/tissue", page.evaluate(VERTICES, [v])])
    page.mouse.click(x, y)
    page.wait_for_function(HAS_NODE, arg="/goals/0", timeout=waits.page)
    page.wait_for_function("() => /error \\(mm\\): [0-9]/.test(document.body.innerText)", timeout=waits.page)
    assert _errors(page)[0] < 1.0  # the goal starts at the target

    # a second tab sees the same session: the target picked in the first one is there
    other = browser.new_page(viewport={"width": 800, "height": 600})
    other.goto(server_url, timeout=waits.work)
    other.wait_for_function(HAS_NODE, arg="/goals/0", timeout=waits.work)
    other.close()

    # drag the goal's +x arrow about 8 mm (the gizmo's scale is 0.1 x the tissue's size)
    drag_goal_arrow(page, "/goals/0", 0, 0.008, 0.1 * float(np.ptp(V, axis=0).max()))
    wait_error_above(page, 4.0, waits.page)
    start_error = _errors(page)[0]

    # hand over to MPPI; the reported error must fall
    page.get_by_role("button", name="Start autonomy").click()
    page.wait_for_function("() => /autonomy · iteration/.test(document.body.innerText)", timeout=waits.work)
    n0, t_ws = len(ws_frames), time.time()
    rendered = page.evaluate(COUNT_MESH_UPDATES, 4000)
    ws_rate = (len(ws_frames) - n0) / (time.time() - t_ws)
    print(
        f"\nwhile autonomy ran: {ws_rate:.1f} websocket frames/s reached the page; the page drew {rendered:.1f} "
        f"distinct tissue meshes/s (headless SwiftShader)"
    )
    best, t0 = start_error, time.time()
    while time.time() - t0 < waits.run_s and best > 0.5 * start_error:
        page.wait_for_timeout(1000)
        errs = _errors(page)
        if errs:
            best = min(best, errs[0])
        if "converged" in page.inner_text("body"):
            break
    _close_notifications(page)
    _wait_notifications_gone(page, 10_000)
    shot = Path(os.environ.get(SCREENSHOT_ENV) or tmp_path / "screenshot.png")
    shot.parent.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(shot))
    print(f"error {start_error:.1f} mm -> {best:.1f} mm in {time.time() - t0:.0f} s; screenshot {shot}")
    assert best <= 0.5 * start_error, f"error did not fall: {start_error:.1f} mm -> best {best:.1f} mm"
