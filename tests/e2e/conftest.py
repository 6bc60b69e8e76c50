"""Fixtures for the browser end-to-end test: the real ``tissue-mppi serve`` in a subprocess and a
headless Debian Chromium page driven by Playwright (SwiftShader WebGL)."""

from __future__ import annotations

import os
import re
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run"]  # fmt: skip
REPO = Path(__file__).resolve().parents[2]


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="module")
def server_url():
    """``tissue-mppi serve --scene patch`` on a free port; yields its URL (read from what it prints)."""
    cmd = [sys.executable, "-m", "app.cli", "serve", "--scene", "patch", "--port", str(_free_port()),
           "--duration-s", "300"]  # fmt: skip
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})  # fmt: skip
    url, lines, t0 = None, [], time.time()
    while time.time() - t0 < 90:
        line = proc.stdout.readline()
        if not line and proc.poll() is not None:
            break
        lines.append(line)
        m = re.search(r"open (http://\S+)", line)
        if m:
            url = m.group(1)
            break
    if url is None:
        proc.kill()
        pytest.fail("the server did not print its URL:\n" + "".join(lines))
    yield url
    proc.terminate()
    try:
        proc.wait(timeout=15)
    except subprocess.TimeoutExpired:
        proc.kill()


@pytest.fixture(scope="module")
def browser():
    if not Path(CHROMIUM).exists() and shutil.which("chromium") is None:
        pytest.skip(f"Debian chromium is not installed ({CHROMIUM} missing); .ci/run installs it")
    sync_api = pytest.importorskip("playwright.sync_api", reason="playwright is not installed")
    pw = sync_api.sync_playwright().start()
    b = pw.chromium.launch(executable_path=CHROMIUM if Path(CHROMIUM).exists() else shutil.which("chromium"),
                           args=CHROMIUM_ARGS)  # fmt: skip
    yield b
    b.close()
    pw.stop()


@pytest.fixture()
def ws_frames() -> list[float]:
    """Arrival times (s) of every websocket frame the page receives from the server."""
    return []


@pytest.fixture()
def page(browser, server_url, ws_frames):
    p = browser.new_page(viewport={"width": 1280, "height": 800})
    p.on("websocket", lambda ws: ws.on("framereceived", lambda _payload: ws_frames.append(time.time())))
    p.goto(server_url)
    p.wait_for_function("() => !document.body.innerText.includes('Connecting...')", timeout=30_000)
    yield p
    p.close()
