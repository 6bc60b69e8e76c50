"""End to end in a real headless Chromium: pick a target the default grasp can only shear, drag its goal sideways,
press "Suggest grasp", click the best suggested grasp's sphere on the tissue, start autonomy and see the error
fall."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
from test_app_browser import (
    HAS_NODE,
    PROJECT,
    VERTICES,
    _errors,
    _wait_view_settled,
    drag_goal_arrow,
    wait_error_above,
)

pytestmark = pytest.mark.slow
# where the screenshot of the suggested grasps goes: $TISSUE_MPPI_GRASP_SCREENSHOT (docs/grasp_suggest.png), else tmp
SCREENSHOT_ENV = "TISSUE_MPPI_GRASP_SCREENSHOT"


def _start_autonomy(page, waits) -> None:
    """Press Start autonomy and wait for the run to show (running, or already ended). In one (b142cda's)
    clean-clone CI run the run never showed within a minute, and what the page said was not kept; it did not happen
    in nine runs of this test here (cold cache, warm, two busy cores beside it). So the page is printed, and the
    button pressed once more, before the test fails."""
    from playwright.sync_api import TimeoutError as PlaywrightTimeout

    shown = "() => /autonomy · iteration|last run:/.test(document.body.innerText)"
    page.get_by_role("button", name="Start autonomy").click()
    try:
        page.wait_for_function(shown, timeout=waits.page)
        return
    except PlaywrightTimeout:
        status = page.inner_text("body")[-1500:]
        print(f"\nno autonomy run shown {waits.page / 1e3:.0f} s after Start autonomy; the page then:\n{status}\n"
              "pressing it again")  # fmt: skip
    page.get_by_role("button", name="Start autonomy").click()
    page.wait_for_function(shown, timeout=waits.work)


def test_suggest_a_grasp_accept_it_and_the_error_falls(page, waits, tmp_path):
    from sim.scenes import make_scene

    page.wait_for_function(HAS_NODE, arg="/tissue", timeout=waits.work)
    V = make_scene("patch").surface_vertices
    top = np.where(V[:, 2] > V[:, 2].max() - 1e-9)[0]
    v = int(top[np.argmin(np.linalg.norm(V[top, :2] - [0.0, 0.025], axis=1))])
    _wait_view_settled(page, v, waits.page)
    ((x, y),) = page.evaluate(PROJECT, ["/tissue", page.evaluate(VERTICES, [v])])
    page.mouse.click(x, y)
    page.wait_for_function(HAS_NODE, arg="/goals/0", timeout=waits.page)

    # drag the goal's +y arrow about 5 mm (the gizmo's scale is 0.1 x the tissue's size): out of the preselected
    # grasp's reach (the tissue next to its jaw reaches the strain limit 3 mm short), in reach of a grasp on the +y side
    drag_goal_arrow(page, "/goals/0", 1, 0.005, 0.1 * float(np.ptp(V, axis=0).max()))
    wait_error_above(page, 3.5, waits.page)
    start_error = _errors(page)[0]

    # suggest: the candidates appear on the tissue; one click on the best one's sphere takes it
    page.get_by_role("button", name="Suggest grasp").click()
    page.wait_for_function(HAS_NODE, arg="/grasp_candidates/0/0", timeout=waits.work)
    page.wait_for_function("() => /grasps scored in/.test(document.body.innerText)", timeout=waits.page)
    shot = Path(os.environ.get(SCREENSHOT_ENV) or tmp_path / "grasp_suggest.png")
    shot.parent.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(shot))
    ((cx, cy),) = page.evaluate(PROJECT, ["/grasp_candidates/0/0", [[0.0, 0.0, 0.0]]])
    page.mouse.click(cx, cy)
    page.wait_for_function("() => /grasp #1 taken/.test(document.body.innerText)", timeout=waits.page)
    page.wait_for_function("(n) => !(window.__viserMutable.nodeRefFromName[n])", arg="/grasp_candidates/0/0",
                           timeout=waits.work)  # fmt: skip
    page.wait_for_function(HAS_NODE, arg="/goals/0", timeout=waits.work)  # the target and its goal are kept

    _start_autonomy(page, waits)
    best, t0 = start_error, page.evaluate("() => performance.now()")
    while page.evaluate("() => performance.now()") - t0 < 1e3 * waits.run_s and best > 0.5 * start_error:
        page.wait_for_timeout(1000)
        errs = _errors(page)
        if errs:
            best = min(best, errs[0])
        if "converged" in page.inner_text("body"):
            break
    print(f"\nerror {start_error:.1f} mm -> {best:.1f} mm with the suggested grasp")
    assert best <= 0.5 * start_error, f"error did not fall: {start_error:.1f} mm -> best {best:.1f} mm"
