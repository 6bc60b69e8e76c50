"""Make the README screenshots of the web app (not a test): ``python -m tests.e2e.screenshots [--scene patch]``.

Starts ``tissue-mppi serve`` (by default with no scene: the paper-scale liver demo, liver_1's target and goal already
set; with ``--scene``, that scene, whose targets are picked by clicking the tissue and whose goals are dragged),
opens it in headless Chromium (as the e2e tests do), starts autonomy and waits until it ends, and saves
``docs/screenshot_<scene>.png`` (and ``..._heatmap.png`` with the strain heatmap on).
"""

from __future__ import annotations

import argparse
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from tests.e2e.conftest import CHROMIUM, CHROMIUM_ARGS, _free_port
from tests.e2e.test_app_browser import (
    HAS_NODE,
    PROJECT,
    VERTICES,
    _close_notifications,
    _wait_notifications_gone,
    drag_goal_arrow,
)

REPO = Path(__file__).resolve().parents[2]


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scene", default=None, help="a scene to pick targets on (default: the liver demo)")
    ap.add_argument("--points", default="-0.05,-0.03;0.0,0.04", help="x,y (m) of targets to click, ';'-separated")
    ap.add_argument("--goal-dx-mm", type=float, default=25.0)
    ap.add_argument("--autonomy-s", type=float, default=120.0, help="at most this long (s)")
    ap.add_argument("--out", type=Path, default=REPO / "docs")
    args = ap.parse_args()

    from playwright.sync_api import sync_playwright

    from sim import configure_warp
    from sim.scenes import make_scene

    configure_warp()  # the project's kernel cache and log level, as every entry point

    sc = make_scene(args.scene or "liver")
    V = sc.surface_vertices
    port = _free_port()
    scene = ["--scene", args.scene] if args.scene else []
    proc = subprocess.Popen([sys.executable, "-m", "app.cli", "serve", *scene, "--port", str(port)],
                            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)  # fmt: skip
    try:
        url = None
        while url is None:
            line = proc.stdout.readline()
            if not line:
                raise SystemExit("server ended")
            m = re.search(r"open (http://\S+)", line)
            url = m.group(1) if m else None
        with sync_playwright() as pw:
            b = pw.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
            page = b.new_page(viewport={"width": 1400, "height": 1000})
            page.goto(url)
            page.wait_for_function(HAS_NODE, arg="/tissue", timeout=60_000)
            page.wait_for_timeout(2000)
            for k, xy in enumerate(args.points.split(";") if args.scene else []):
                xy = np.array([float(v) for v in xy.split(",")])
                # the highest surface vertex near (x, y): visible from the camera above
                near = np.where(np.linalg.norm(V[:, :2] - xy, axis=1) < 0.01)[0]
                v = int(near[np.argmax(V[near, 2])])
                ((x, y),) = page.evaluate(PROJECT, ["/tissue", page.evaluate(VERTICES, [v])])
                page.mouse.click(x, y)
                try:
                    page.wait_for_function(HAS_NODE, arg=f"/goals/{k}", timeout=20_000)
                except Exception:
                    page.screenshot(path=str(args.out / "failed.png"))
                    raise
                drag_goal_arrow(page, f"/goals/{k}", 0, args.goal_dx_mm * 1e-3, 0.1 * float(np.ptp(V, axis=0).max()))
                page.wait_for_timeout(800)
            if args.autonomy_s > 0:
                page.get_by_role("button", name="Start autonomy").click()
                t0 = time.time()
                page.wait_for_function("() => /autonomy · iteration/.test(document.body.innerText)", timeout=120_000)
                done = re.compile(r"converged|stopped")
                while time.time() - t0 < args.autonomy_s and not done.search(page.inner_text("body")):
                    page.wait_for_timeout(1000)
            _close_notifications(page)
            _wait_notifications_gone(page, 10_000)
            args.out.mkdir(exist_ok=True)
            name = args.scene or "liver"
            page.screenshot(path=str(args.out / f"screenshot_{name}.png"))
            page.get_by_text("Strain heatmap").click()
            page.wait_for_timeout(3000)
            _close_notifications(page)
            _wait_notifications_gone(page, 10_000)
            page.screenshot(path=str(args.out / f"screenshot_{name}_heatmap.png"))
            b.close()
    finally:
        proc.terminate()
        proc.wait(timeout=20)
    print("wrote", args.out / f"screenshot_{args.scene or 'liver'}.png")


if __name__ == "__main__":
    main()
