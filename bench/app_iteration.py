"""Time per MPPI iteration in the web app against the same iterations headless (target: at most 0.4 s at
the CPU defaults, as the status line shows it, with one headless browser tab attached).

Runs the real server in this process (``app.serve.make_app`` on a scenario: the session's loop thread, the render
loop at its frame rate in another thread, viser's websocket thread), optionally with one headless Chromium tab
(``--browser``) and/or a plain websocket client (``--ws``) attached, and autonomy running for ``--iterations``
iterations (the tolerance is set to 0.1 mm so that the run does not end; the controller's work per iteration does not
depend on the error). Beside it, the same scenario's closed loop headless (``ClosedLoop.step`` and nothing else, in
this process, before and after the app). The machine is shared: every row gives wall and CPU time, and the table
ends with the machine's load (load average; busy share of all cores from /proc/stat, split into this process, the
browser and everything else).

    python -m bench.app_iteration --scenario liver_1 --browser --iterations 40

With ``--browser`` the tab runs in this process's session, or with ``--tab-session own`` (``both``: one run each) in a
session of its own, as a desktop browser is beside the terminal that runs the server. It matters on Linux:
the CPU is shared between sessions first, and Chromium runs its GPU process, where SwiftShader draws, at nice -8.

Columns: ``status ms`` the median ms per iteration the status line shows (``Snapshot.ms_per_iteration``: wall
time of one ``ClosedLoop.step`` in the loop thread, the plant step included); ``period ms`` wall time from one
iteration to the next (what a user waits; the loop's own bookkeeping included); ``loop CPU ms`` CPU time of the
loop thread per iteration; ``queued ms`` the time it was runnable but waiting for a core (the machine's load),
``blocked ms`` the rest of the period, asleep (on the GIL, a lock or a sleep); ``process CPU ms`` CPU time of
the whole server process per iteration (render and websocket threads included); ``browser CPU ms`` the headless
Chromium's processes per iteration.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from bench.app_fps import MeshCounter
from sim.warp_setup import configure_warp

TICK = os.sysconf("SC_CLK_TCK")


def _stat_cpu(path: Path) -> float:
    """utime + stime (s) of a /proc/.../stat file."""
    fields = path.read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / TICK


def thread_cpu(tid: int) -> float:
    return _stat_cpu(Path(f"/proc/self/task/{tid}/stat"))


def schedstat(tid: int) -> tuple[float, float]:
    """(s on a CPU, s runnable but waiting for a CPU) of thread ``tid`` since it started (/proc schedstat)."""
    run, wait, _ = Path(f"/proc/self/task/{tid}/schedstat").read_text().split()
    return int(run) * 1e-9, int(wait) * 1e-9


def process_cpu() -> float:
    return _stat_cpu(Path("/proc/self/stat"))


def descendants() -> list[int]:
    """The pids of this process's living descendants (the Playwright driver and its Chromium)."""
    parent: dict[int, int] = {}
    for d in Path("/proc").iterdir():
        if d.name.isdigit():
            try:
                parent[int(d.name)] = int((d / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, ValueError, IndexError):
                pass
    me, out = os.getpid(), []
    for pid in parent:
        p, seen = pid, 0
        while p in parent and p != me and seen < 64:
            p, seen = parent[p], seen + 1
        if p == me and pid != me:
            out.append(pid)
    return out


def descendants_cpu() -> float:
    """CPU seconds of this process's living descendants (the Playwright driver and its Chromium)."""
    total = 0.0
    for pid in descendants():
        try:
            total += _stat_cpu(Path(f"/proc/{pid}/stat"))
        except OSError:
            pass
    return total


def machine_busy() -> tuple[float, float]:
    """(busy, total) CPU seconds of all cores since boot (/proc/stat)."""
    v = [int(x) for x in Path("/proc/stat").read_text().splitlines()[0].split()[1:]]
    idle = v[3] + v[4]
    return (sum(v[:8]) - idle) / TICK, sum(v[:8]) / TICK


class Meter:
    """Wall, CPU (a thread, this process, the browser) and machine load over a window."""

    def __init__(self, tid: int | None = None) -> None:
        self.tid = tid or threading.get_native_id()
        self.t0 = time.perf_counter()
        self.thread0 = thread_cpu(self.tid)
        self.sched0 = schedstat(self.tid)
        self.proc0, self.kids0 = process_cpu(), descendants_cpu()
        self.busy0, self.total0 = machine_busy()
        self.load0 = os.getloadavg()[0]

    def stop(self) -> dict:
        busy, total = machine_busy()
        wall = time.perf_counter() - self.t0
        out = {
            "wall": wall,
            "thread": thread_cpu(self.tid) - self.thread0,
            "queued": schedstat(self.tid)[1] - self.sched0[1],
            "process": process_cpu() - self.proc0,
            "browser": descendants_cpu() - self.kids0,
            "machine_busy": busy - self.busy0,
            "machine_total": total - self.total0,
            "load": (self.load0 + os.getloadavg()[0]) / 2,
        }
        out["others"] = max(0.0, out["machine_busy"] - out["process"] - out["browser"])
        out["blocked"] = max(0.0, wall - out["thread"] - out["queued"])  # asleep: the GIL, a lock, a sleep
        return out


def headless(scenario: str, iterations: int) -> dict:
    """The scenario's closed loop alone: ``iterations`` steps after one warm-up step."""
    from control.loop import ClosedLoop
    from control.runner import scenario_setup, scenario_targets
    from control.scenario import load_scenario

    setup = scenario_setup(load_scenario(scenario).with_overrides(device="cpu", tolerance_mm=0.1))
    plant = setup.settings.make_plant(setup.scene)
    loop = ClosedLoop.from_settings(plant, setup.settings.make_task(*scenario_targets(setup, plant)), setup.settings)
    loop.max_iterations = 10**6
    loop.step()
    steps = []
    m = Meter()
    for _ in range(iterations):
        t0 = time.perf_counter()
        loop.step()
        steps.append(time.perf_counter() - t0)
    r = m.stop()
    r["status_ms"] = 1e3 * float(np.median(steps))
    r["n"] = iterations
    return r


def attach_browser(url: str):
    from playwright.sync_api import sync_playwright

    pw = sync_playwright().start()
    b = pw.chromium.launch(executable_path="/usr/bin/chromium", args=["--headless", "--no-sandbox", "--disable-gpu",
                           "--disable-background-networking", "--no-first-run"])  # fmt: skip
    page = b.new_page(viewport={"width": 1280, "height": 800})
    page.goto(url, timeout=300_000)
    page.wait_for_function("() => !document.body.innerText.includes('Connecting...')", timeout=300_000)
    page.wait_for_function("() => !!(window.__viserMutable && window.__viserMutable.nodeRefFromName['/tissue'])",
                           timeout=300_000)  # fmt: skip
    return pw, b


def tab_in_own_session(url: str) -> subprocess.Popen:
    """The headless tab in a process of its own session (as a desktop browser is, apart from the terminal that
    runs the server): Linux shares the CPU between sessions before it looks at threads, and Chromium runs its GPU
    process (SwiftShader draws there) at nice -8, which within one session outweighs the loop thread 6 to 1."""
    p = subprocess.Popen([sys.executable, "-m", "bench.app_iteration", "--tab", url], stdin=subprocess.PIPE,
                         stdout=subprocess.PIPE, text=True, start_new_session=True)  # fmt: skip
    line = p.stdout.readline()
    if "ready" not in line:
        raise SystemExit(f"the tab's process did not open the page: {line!r}")
    return p


def in_app(scenario: str, iterations: int, browser: str, ws: bool, fps: float | None) -> dict:
    """``iterations`` autonomy iterations in the served app (after two warm-up iterations). ``browser``: "" (no
    tab), "same" (a tab in this process's session) or "own" (in a session of its own)."""
    from app.serve import make_app
    from control.scenario import load_scenario

    path = load_scenario(scenario).path
    app = make_app(scenario=Path(path), device="cpu", port=8190)
    if fps is not None:
        app.fps = fps
    s = app.session
    s.update_setting("task", "tolerance", 1e-4)
    s.update_setting("run", "max_iterations", 100000)
    s.start()
    done = threading.Event()
    render = threading.Thread(target=app.run, kwargs={"stop": done}, daemon=True)
    render.start()
    pw = b = tab = None
    client = MeshCounter(app.server.get_port(), count_mesh=False) if ws else None  # a sink for the frames
    try:
        if browser == "same":
            pw, b = attach_browser(f"http://127.0.0.1:{app.server.get_port()}")
        elif browser == "own":
            tab = tab_in_own_session(f"http://127.0.0.1:{app.server.get_port()}")
        if client is not None:
            client.start()
        ok, msg = s.start_autonomy()
        assert ok, msg
        while s.snapshot is None or s.snapshot.iteration < 2:  # the loop may not have published yet
            time.sleep(0.05)
        tid = s._thread.native_id
        status, it0 = [], s.snapshot.iteration
        m = Meter(tid)
        last = it0
        while (it := s.snapshot.iteration) < it0 + iterations:
            if it != last:
                status.append(s.snapshot.ms_per_iteration)
                last = it
            time.sleep(0.01)
        r = m.stop()
        r["n"] = s.snapshot.iteration - it0
        r["status_ms"] = float(np.median(status)) if status else float("nan")
        r["frames_pushed"] = app.frames_pushed
    finally:
        done.set()
        if client is not None:
            client.stop.set()
        s.close()
        if tab is not None:
            tab.stdin.close()
            tab.wait(timeout=60)
        if b is not None:
            b.close()
            pw.stop()
        app.stop()
    return r


def main() -> None:
    configure_warp()
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="liver_1")
    ap.add_argument("--iterations", type=int, default=30)
    ap.add_argument("--browser", action="store_true", help="one headless Chromium tab on the app")
    ap.add_argument(
        "--tab-session",
        choices=("same", "own", "both"),
        default="both",
        help="the tab in this process's session, in one of its own (as a desktop browser), or both runs",
    )
    ap.add_argument("--tab", default=None, help=argparse.SUPPRESS)  # the tab's own process: open URL, wait for EOF
    ap.add_argument("--ws", action="store_true", help="one plain websocket client on the app")
    ap.add_argument("--fps", type=float, default=None, help="the render loop's frame rate (default: the app's)")
    args = ap.parse_args()
    if args.tab:  # the tab's own process (tab_in_own_session)
        pw, b = attach_browser(args.tab)
        print("ready", flush=True)
        sys.stdin.read()
        b.close()
        pw.stop()
        return

    rows = [("headless", headless(args.scenario, args.iterations))]
    sessions = (["same", "own"] if args.tab_session == "both" else [args.tab_session]) if args.browser else [""]
    for where in sessions:
        label = "app" + {"": "", "same": " + tab", "own": " + tab (own session)"}[where]
        label += " + ws client" if args.ws else ""
        rows.append((label, in_app(args.scenario, args.iterations, where, args.ws, args.fps)))
    rows.append(("headless again", headless(args.scenario, args.iterations)))
    ncpu = os.cpu_count()
    print(f"\n{args.scenario}, CPU defaults, {ncpu} cores; ms per iteration")
    print(f"{'':<22} {'status ms':>9} {'period ms':>9} {'loop CPU ms':>11} {'queued ms':>9} {'blocked ms':>10} "
          f"{'process CPU ms':>14} {'browser CPU ms':>14} {'load avg':>8} {'machine busy':>12} "
          f"{'others busy':>11}")  # fmt: skip
    for name, r in rows:
        per = {k: 1e3 * r[k] / max(r["n"], 1) for k in ("wall", "thread", "queued", "blocked", "process", "browser")}
        print(f"{name:<22} {r['status_ms']:9.0f} {per['wall']:9.0f} {per['thread']:11.0f} {per['queued']:9.0f} "
              f"{per['blocked']:10.0f} "
              f"{per['process']:14.0f} {per['browser']:14.0f} {r['load']:8.1f} "
              f"{100 * r['machine_busy'] / r['machine_total']:11.0f}% "
              f"{100 * r['others'] / r['machine_total']:10.0f}%")  # fmt: skip
    print(
        "machine busy: share of all cores' time busy over the window; others: busy time not this process's "
        "nor the browser's (other jobs on the machine)"
    )


if __name__ == "__main__":
    main()
