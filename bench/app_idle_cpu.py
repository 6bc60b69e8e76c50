"""CPU time of the web app's server process while idle (no target, nothing moving): the loop must not step
the plant when nothing moves.

Starts ``tissue-mppi serve`` (from ``--src``, default this checkout) in a subprocess, optionally opens one headless
Chromium tab on it, waits ``--warmup`` seconds (scene build, plant settling, first frames), then reads the
process's user + system CPU time from /proc over ``--seconds`` (and the tab's: the headless Chromium renders in
software, SwiftShader). Prints one row per scene (Linux only).

    python -m bench.app_idle_cpu --scenes patch liver --browser
"""

from __future__ import annotations

import argparse
import os
import re
import socket
import subprocess
import sys
import time
from pathlib import Path


def cpu_seconds(pid: int) -> float:
    """User + system CPU seconds of process ``pid`` (its threads included)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def browser_cpu(server_pid: int) -> float:
    """CPU seconds of this process's living descendants outside the server's process (the Playwright driver and its
    headless Chromium)."""
    from bench.app_iteration import descendants_cpu

    return descendants_cpu() - cpu_seconds(server_pid)


def idle_cpu(src: Path, scene: str, browser: bool, warmup: float, seconds: float) -> tuple[float, float]:
    """CPU seconds per second of wall time of an idle server of ``scene``, and of its browser tab (0 without)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    cmd = [sys.executable, "-m", "app.cli", "serve", "--scene", scene, "--port", str(port), "--duration-s",
           str(warmup + seconds + 60)]  # fmt: skip
    proc = subprocess.Popen(cmd, cwd=src, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    pw = None
    try:
        url = None
        while url is None:
            line = proc.stdout.readline()
            if not line:
                raise SystemExit(f"the server ended before printing its URL ({' '.join(cmd)})")
            m = re.search(r"open (http://\S+)", line)
            url = m.group(1) if m else None
        if browser:
            from playwright.sync_api import sync_playwright

            pw = sync_playwright().start()
            b = pw.chromium.launch(executable_path="/usr/bin/chromium", args=["--headless", "--no-sandbox",
                                   "--disable-gpu"])  # fmt: skip
            b.new_page().goto(url)
        time.sleep(warmup)
        c0, b0, t0 = cpu_seconds(proc.pid), browser_cpu(proc.pid), time.perf_counter()
        time.sleep(seconds)
        wall = time.perf_counter() - t0
        return (cpu_seconds(proc.pid) - c0) / wall, (browser_cpu(proc.pid) - b0) / wall
    finally:
        if pw is not None:
            pw.stop()
        proc.terminate()
        proc.wait(timeout=30)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", nargs="+", default=["patch", "liver"])
    ap.add_argument("--browser", action="store_true", help="one headless Chromium tab on the app while measuring")
    ap.add_argument("--warmup", type=float, default=20.0)
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--src", type=Path, default=Path.cwd(), help="the checkout to serve (e.g. an older commit's)")
    args = ap.parse_args()
    print(f"{'scene':<14} {'browser':>8} {'CPU s per idle minute':>22} {'% of a core':>12} "
          f"{'tab CPU s per idle minute':>26}")  # fmt: skip
    for scene in args.scenes:
        rate, tab = idle_cpu(args.src, scene, args.browser, args.warmup, args.seconds)
        shown = f"{60 * tab:26.2f}" if args.browser else f"{'-':>26}"
        print(f"{scene:<14} {'yes' if args.browser else 'no':>8} {60 * rate:22.2f} {100 * rate:12.1f} {shown}")


if __name__ == "__main__":
    main()
