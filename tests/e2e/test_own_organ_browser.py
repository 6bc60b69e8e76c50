"""End to end with a user's organ in a real headless Chromium: ``serve --mesh assets/kidney_cm_yup.obj --unit cm
--up y`` (a y-up mesh in centimetres), then in the page: click mode "mark fixed region" and a click on the top of
the kidney's upper pole clamps the tissue there; "pick target" and a click on its lower pole, its goal typed 15 mm
higher; "pick grasp point" and a click on the same point moves the grasp there; "Save scenario" to a file; and
``tissue-mppi run`` on that file reaches the goal.

The clicked places are found on the screen by projecting display-surface vertices (as the other browser tests do);
the server ray-casts the click, so the test checks that the saved fixed region and grasp are where it clicked.
"""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from conftest import ENV, REPO, Waits, start_server, stop_server
from test_app_browser import HAS_NODE, PROJECT, VERTICES, _close_notifications, _wait_view_settled, open_app

pytestmark = pytest.mark.slow

FLAGS = ["--mesh", "assets/kidney_cm_yup.obj", "--unit", "cm", "--up", "y", "--resolution-mm", "10"]
FIXED_AT = np.array([-0.035, -0.010, 0.035])  # m: the top of its upper pole (-x), facing the camera
GRASP_AT = np.array([0.041, -0.010, 0.032])  # m: the top of its lower pole (+x), facing the camera
LIFT_MM = 15.0
INPUT_AFTER = "xpath=//label[normalize-space()='{}']/ancestor::div[contains(@class, 'mantine-Flex-root')][1]//input"


@pytest.fixture(scope="module")
def organ_server(warm_kernels):
    proc, url, startup = start_server(FLAGS)
    print(f"\nkernel warm-up {warm_kernels:.1f} s, kidney server startup {startup:.1f} s (wall)")
    yield url, Waits(startup)
    stop_server(proc)


def _choose(page, label: str, option: str) -> None:
    page.get_by_label(label).first.click()
    page.get_by_role("option", name=option).click()
    page.wait_for_function(f"() => [...document.querySelectorAll('input')].some(e => e.value === '{option}')")


def _click_vertex(page, v: int) -> None:
    ((x, y),) = page.evaluate(PROJECT, ["/tissue", page.evaluate(VERTICES, [v])])
    page.mouse.click(x, y)


def _wait_text(page, pattern: str, timeout_ms: float) -> None:
    page.wait_for_function("(p) => new RegExp(p).test(document.body.innerText)", arg=pattern, timeout=timeout_ms)


def test_mark_fixed_grasp_save_and_run(browser, organ_server, tmp_path):
    from app.mesh_flags import MeshFlags, mesh_scene_from_flags
    from control.scenario import tomllib
    from sim.geometry import ASSET_DIR

    url, waits = organ_server
    V = mesh_scene_from_flags(MeshFlags(mesh=ASSET_DIR / "kidney_cm_yup.obj", unit="cm", up="y",
                                        resolution_mm=10.0)).surface_vertices  # fmt: skip
    fixed_v = int(np.argmin(np.linalg.norm(V - FIXED_AT, axis=1)))
    grasp_v = int(np.argmin(np.linalg.norm(V - GRASP_AT, axis=1)))
    page = browser.new_page(viewport={"width": 1280, "height": 800})
    page.set_default_timeout(waits.work)  # a click waits for the page to be still: slow on a loaded machine
    try:
        open_app(page, url, waits)
        _wait_view_settled(page, fixed_v, waits.page)
        _close_notifications(page)

        # mark a fixed region: a click on the top of the kidney
        _choose(page, "Click mode", "mark fixed region")
        _click_vertex(page, fixed_v)
        _wait_text(page, "1 fixed region", waits.work)
        _wait_view_settled(page, grasp_v, waits.page)

        # a target on the lower pole and its goal 15 mm higher (typed: the goal's gizmo moves off the pole), then the
        # grasp at the same point (a click on a gizmo's handle would take the gizmo, not the tissue)
        _choose(page, "Click mode", "pick target")
        _click_vertex(page, grasp_v)
        page.wait_for_function(HAS_NODE, arg="/goals/0", timeout=waits.page)
        _wait_text(page, "error \\(mm\\): [0-9]", waits.page)
        z = page.locator(INPUT_AFTER.format("Goal, absolute (mm)")).nth(2)
        z.fill(f"{float(z.input_value()) + LIFT_MM:.2f}")
        z.press("Enter")
        _wait_text(page, "error \\(mm\\): 1[45]\\.", waits.page)
        _choose(page, "Click mode", "pick grasp point")
        _click_vertex(page, grasp_v)
        _wait_text(page, "gripper 1 grasps at vertex", waits.page)
        _wait_view_settled(page, grasp_v, waits.work)

        # save the scenario
        out = tmp_path / "my_kidney.toml"
        page.locator(INPUT_AFTER.format("Scenario file")).fill(str(out))
        page.get_by_role("button", name="Save scenario").click()
        _wait_text(page, "wrote .*my_kidney.toml", waits.page)
    finally:
        page.close()

    doc = tomllib.loads(out.read_text())
    (fixed,) = doc["mesh"]["fixed"]
    assert np.linalg.norm(np.array(fixed["sphere_mm"][:3]) * 1e-3 - V[fixed_v]) < 0.005, fixed  # where it was clicked
    (grip,) = doc["grippers"]
    assert np.linalg.norm(np.array(grip["point_mm"]) * 1e-3 - V[grasp_v]) < 0.005, grip
    assert len(doc["targets"]) == 1
    result = tmp_path / "result.json"
    p = subprocess.run([sys.executable, "-m", "app.cli", "run", str(out), "--out", str(result), "--quiet"],
                       cwd=REPO, env=ENV, capture_output=True, text=True, timeout=900)  # fmt: skip
    print(p.stdout.strip())
    assert p.returncode == 0 and p.stdout.startswith("converged"), p.stdout + p.stderr
