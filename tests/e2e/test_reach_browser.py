"""End to end on the liver in a real headless Chromium: click a point away from the scene's grasp, drag its goal up,
see the goal marker turn red (out of reach of that grasp), press Start autonomy and see it refused with the reason
and grasps suggested, take the offered grasp, see the marker turn green, start autonomy and see the goal reached.

The point (display vertex 2217) lies 57 mm from the preselected grasp, on the liver's upper surface; lifted 8 mm, the
tissue next to the preselected jaw reaches the strain limit first, while a grasp near the point lifts it within
the limits (``tissue-mppi run`` with ``point = "auto"``: 6 iterations on the 2-core CPU).
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
from conftest import Waits, start_server, stop_server
from test_app_browser import (
    HAS_NODE,
    PROJECT,
    VERTICES,
    _errors,
    _wait_view_settled,
    drag_goal_arrow,
    open_app,
    wait_error_above,
)

pytestmark = pytest.mark.slow
TARGET = 2217  # display vertex of the liver, 57 mm from the scene's grasp
LIFT = 0.008  # m, by the goal gizmo's z arrow
# the goal marker's colour (three.js, linear RGB) of node ``name``: the first material under it
MARKER_COLOUR = """(name) => { const o = window.__viserMutable.nodeRefFromName[name]; if (!o) return null;
  let c = null; o.traverse(x => { if (!c && x.material && x.material.color) c = x.material.color; });
  return c ? [c.r, c.g, c.b] : null; }"""
SCREENSHOT_ENV = "TISSUE_MPPI_REACH_SCREENSHOT"


@pytest.fixture(scope="module")
def liver_server(warm_kernels):
    proc, url, startup = start_server(["--scene", "liver"])
    print(f"\nkernel warm-up {warm_kernels:.1f} s, liver server startup {startup:.1f} s (wall)")
    yield url, Waits(startup)
    stop_server(proc)


def _wait_marker(page, hue: str, timeout_ms: float) -> None:
    """Until goal 0's marker is mostly red (``hue`` "red") or green ("green")."""
    test = "c && c[0] > 2 * c[1]" if hue == "red" else "c && c[1] > 2 * c[0]"
    page.wait_for_function(f"() => {{ const c = ({MARKER_COLOUR})('/goals/0/marker'); return {test}; }}",
                           timeout=timeout_ms)  # fmt: skip


def test_an_out_of_reach_goal_is_refused_the_offered_grasp_reaches_it(browser, liver_server, tmp_path):
    from sim.scenes import make_scene

    url, waits = liver_server
    page = browser.new_page(viewport={"width": 1280, "height": 800})
    try:
        open_app(page, url, waits)
        V = make_scene("liver").surface_vertices
        _wait_view_settled(page, TARGET, waits.page)
        ((x, y),) = page.evaluate(PROJECT, ["/tissue", page.evaluate(VERTICES, [TARGET])])
        page.mouse.click(x, y)
        page.wait_for_function(HAS_NODE, arg="/goals/0", timeout=waits.page)

        # drag the goal up; the marker turns red once the target's reachable region is computed
        drag_goal_arrow(page, "/goals/0", 2, LIFT, 0.1 * float(np.ptp(V, axis=0).max()))
        wait_error_above(page, 5.0, waits.page)
        start_error = _errors(page)[0]
        _wait_marker(page, "red", waits.work)

        # Start autonomy is refused, with the limit named, and grasps are suggested for the goal
        page.get_by_role("button", name="Start autonomy").click()
        page.wait_for_function("() => /Goal out of reach/.test(document.body.innerText)", timeout=waits.work)
        assert "tissue strain limit" in page.inner_text("body")
        page.wait_for_function(HAS_NODE, arg="/grasp_candidates/0/0", timeout=waits.work)
        page.wait_for_function("() => /grasps scored in/.test(document.body.innerText)", timeout=waits.work)
        assert _errors(page)[0] == pytest.approx(start_error, abs=0.5)  # nothing moved
        shot = Path(os.environ.get(SCREENSHOT_ENV) or tmp_path / "reach_refused.png")
        shot.parent.mkdir(parents=True, exist_ok=True)
        page.screenshot(path=str(shot))

        # take the offered grasp: the scene resets with the target and goal kept; the marker turns green
        page.get_by_role("button", name="Use best grasp").click()
        page.wait_for_function("() => /grasp #1 taken/.test(document.body.innerText)", timeout=waits.page)
        page.wait_for_function(HAS_NODE, arg="/goals/0", timeout=waits.work)
        _wait_marker(page, "green", waits.work)

        # autonomy reaches the goal
        page.get_by_role("button", name="Start autonomy").click()
        page.wait_for_function("() => /converged|Goal out of reach|stopped/.test(document.body.innerText)",
                               timeout=1e3 * max(waits.run_s, 300.0))  # fmt: skip
        body = page.inner_text("body")
        assert "converged" in body, body[-1500:]
        assert _errors(page)[0] < 2.5
    finally:
        page.close()
