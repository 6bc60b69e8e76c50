"""Resident memory of the web app over a long autonomy session (target: < 5 % growth after minute 1).

Runs the real server in this process (``app.serve.make_app``: viser server, session thread, render
loop at 20 fps, plots, notifications), with one target whose goal alternates between two positions
each time autonomy finishes, so MPPI runs the whole time. Samples this process's RSS
(/proc/self/status VmRSS) every ``--sample-s`` seconds and prints a table and the growth after the
first minute. Optionally a headless Chromium tab is attached (``--browser``), which costs CPU.

    nice -n 10 python -m bench.app_memory --minutes 30 --scene liver --out bench/app_memory.csv
"""

from __future__ import annotations

import argparse
import threading
import time
from pathlib import Path

import numpy as np

from sim.warp_setup import configure_warp


def rss_mib() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def main() -> None:
    configure_warp()
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--minutes", type=float, default=30.0)
    ap.add_argument("--scene", default="liver")
    ap.add_argument("--sample-s", type=float, default=10.0)
    ap.add_argument("--port", type=int, default=8130)
    ap.add_argument("--browser", action="store_true", help="attach one headless Chromium tab")
    ap.add_argument("--out", type=Path, default=None, help="CSV of (t_s, rss_mib, iterations, runs)")
    args = ap.parse_args()

    from app.serve import make_app

    app = make_app(args.scene, device="cpu", port=args.port)
    s = app.session
    sc = s.scene
    # one target on the top of the tissue, away from the clamps, with its goal 15 mm away
    V = sc.surface_vertices
    top = np.where(V[:, 2] >= np.percentile(V[:, 2], 80))[0]
    centre = V.mean(axis=0)
    free = [v for v in top[np.argsort(np.linalg.norm(V[top, :2] - centre[:2], axis=1))] if not s._vertex_clamped[v]]
    ok, msg = s.add_target_vertex(int(free[0]))
    assert ok, msg
    rest = V[free[0]]
    goals = [rest + np.array([0.015, 0.0, 0.0]), rest + np.array([0.0, 0.015, 0.0])]
    s.set_goal(0, goals[0])
    s.start()
    stop = threading.Event()
    runs = [0]

    def driver() -> None:  # plays the user: restart autonomy with the other goal whenever a run ends
        while not stop.is_set():
            if s.mode != "autonomy":
                runs[0] += 1
                s.set_goal(0, goals[runs[0] % 2])
                s.start_autonomy()
            time.sleep(0.5)

    threading.Thread(target=driver, daemon=True).start()
    browser = None
    if args.browser:
        from playwright.sync_api import sync_playwright

        pw = sync_playwright().start()
        browser = pw.chromium.launch(executable_path="/usr/bin/chromium", args=["--headless", "--no-sandbox",
                                     "--disable-gpu", "--disable-background-networking", "--no-first-run"])  # fmt: skip
        browser.new_page().goto(f"http://localhost:{app.server.get_port()}")

    samples = []
    t0 = time.perf_counter()
    next_sample = 0.0
    iterations = 0
    last_iter = 0
    print(f"{'t (s)':>8} {'RSS (MiB)':>10} {'iterations':>11} {'runs':>5}", flush=True)
    while (t := time.perf_counter() - t0) < args.minutes * 60:
        app.frame()
        snap = s.snapshot
        if snap is not None and snap.iteration != last_iter:
            iterations += max(0, snap.iteration - last_iter) if snap.iteration > last_iter else snap.iteration
            last_iter = snap.iteration
        if t >= next_sample:
            samples.append((t, rss_mib(), iterations, runs[0]))
            print(f"{t:8.0f} {samples[-1][1]:10.1f} {iterations:11d} {runs[0]:5d}", flush=True)
            next_sample += args.sample_s
        time.sleep(max(0.0, 1.0 / app.fps - (time.perf_counter() - t0 - t)))
    stop.set()
    s.close()
    if browser is not None:
        browser.close()
    app.server.stop()
    arr = np.array(samples)
    after_1min = arr[arr[:, 0] >= 60.0]
    if len(after_1min) >= 2:
        base, end, peak = after_1min[0, 1], after_1min[-1, 1], after_1min[:, 1].max()
        print(f"\nscene {args.scene}, {args.minutes:g} min, {iterations} MPPI iterations in {runs[0]} runs")
        print(
            f"RSS at 1 min {base:.1f} MiB, at end {end:.1f} MiB, peak after 1 min {peak:.1f} MiB: "
            f"growth {100 * (end - base) / base:+.2f} % (end), {100 * (peak - base) / base:+.2f} % (peak)"
        )
    if args.out is not None:
        np.savetxt(args.out, arr, delimiter=",", header="t_s,rss_mib,iterations,runs", comments="", fmt="%.2f")


if __name__ == "__main__":
    main()
