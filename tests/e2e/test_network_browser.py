"""Two browsers on a server that asks a token (``serve --token``), in real headless Chromium: without the token the
page is refused (HTTP 403); with it, the operator takes control and the observer's panel is greyed and says who has
control; the operator's pick reaches the observer live, the observer's click on the tissue is dropped (it is told
it watches); the operator hands over and the observer takes control."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import Waits, start_server, stop_server
from test_app_browser import HAS_NODE, PROJECT, VERTICES, _wait_view_settled, open_app

pytestmark = pytest.mark.slow

TOKEN = "e2e-token-0123456789"
BUTTON_DISABLED = """(name) => {
  const b = [...document.querySelectorAll('button')].find(x => x.innerText.trim() === name);
  return b ? b.disabled : null;
}"""


@pytest.fixture(scope="module")
def token_server(warm_kernels):
    """``tissue-mppi serve --scene patch --token TOKEN``; yields (URL with the token, Waits from its startup)."""
    proc, url, startup = start_server(["--scene", "patch", "--host", "127.0.0.1", "--token", TOKEN])
    yield url, Waits(startup)
    stop_server(proc)


def _says(page, text: str, timeout_ms: float) -> None:
    page.wait_for_function("(t) => document.body.innerText.includes(t)", arg=text, timeout=timeout_ms)


def _press(page, name: str) -> None:
    """Click a panel button (a DOM click: Playwright's pointer click waits for animation frames, which a software-
    rendered page on a loaded machine makes slow for no reason of the test)."""
    page.get_by_role("button", name=name).dispatch_event("click")


def _open(context, url: str, waits: Waits):
    page = context.new_page()
    open_app(page, url, waits)
    return page


def test_token_operator_observer_and_hand_over(browser, token_server):
    from sim.scenes import make_scene

    url, waits = token_server
    assert url.endswith(f"/?token={TOKEN}")
    # two browsers (their own cookies): the operator's and the observer's
    op_context = browser.new_context(viewport={"width": 1280, "height": 800})
    ob_context = browser.new_context(viewport={"width": 1280, "height": 800})
    try:
        refused = op_context.new_page()
        response = refused.goto(url.split("?")[0], timeout=waits.work)
        assert response.status == 403 and "asks for its token" in refused.inner_text("body")
        refused.close()

        op = _open(op_context, url, waits)
        _says(op, "Nobody has control", waits.work)
        ob = _open(ob_context, url, waits)
        _press(op, "Take control")
        _says(op, "You have control", waits.work)
        _says(ob, "has control: you are watching", waits.work)
        ob.wait_for_function(f"() => ({BUTTON_DISABLED})('Start autonomy') === true", timeout=waits.work)
        assert op.evaluate(BUTTON_DISABLED, "Start autonomy") is False

        # the operator picks a target: the observer sees it live
        V = make_scene("patch").surface_vertices
        top = np.where(V[:, 2] > V[:, 2].max() - 1e-9)[0]
        v, w = (int(top[np.argmin(np.linalg.norm(V[top, :2] - xy, axis=1))]) for xy in ([0.035, 0.0], [-0.035, 0.0]))
        _wait_view_settled(op, v, waits.work)
        ((x, y),) = op.evaluate(PROJECT, ["/tissue", op.evaluate(VERTICES, [v])])
        op.mouse.click(x, y)
        ob.wait_for_function(HAS_NODE, arg="/goals/0", timeout=waits.work)

        # the observer clicks the tissue elsewhere: dropped, and it is told it only watches
        _wait_view_settled(ob, w, waits.work)
        ((x, y),) = ob.evaluate(PROJECT, ["/tissue", ob.evaluate(VERTICES, [w])])
        ob.mouse.click(x, y)
        _says(ob, "Watching", waits.work)
        assert not op.evaluate(HAS_NODE, "/goals/1") and not ob.evaluate(HAS_NODE, "/goals/1")

        # hand-over
        _press(op, "Release control")
        _says(ob, "Nobody has control", waits.work)
        ob.wait_for_function(f"() => ({BUTTON_DISABLED})('Start autonomy') === false", timeout=waits.work)
        _press(ob, "Take control")
        _says(ob, "You have control", waits.work)
        _says(op, "has control: you are watching", waits.work)
        op.wait_for_function(f"() => ({BUTTON_DISABLED})('Start autonomy') === true", timeout=waits.work)
    finally:
        op_context.close()
        ob_context.close()
