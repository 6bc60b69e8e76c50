"""The app on a network, without a browser: the token (page and websocket refused without it, HTTP 403), the client
limit (503), one operator (an observer's edits, clicks and drags change nothing and are put back on its page;
hand-over; a closed operator tab's control freed after a timeout or taken back by its browser) and a reconnect that
finds the app as it was. Tabs are raw websocket clients speaking viser's protocol (``Tab``)."""

from __future__ import annotations

import threading
import time
import urllib.error
import urllib.request

import numpy as np
import pytest

TOKEN = "test-token-0123456789"
WAIT_S = 120.0  # generous: a loaded 2-core machine, perhaps a cold kernel cache


def wait_until(predicate, timeout: float = WAIT_S, what: str = "condition") -> None:
    t_end = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > t_end:
            raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}")
        time.sleep(0.02)


def decode_frame(frame: bytes) -> list[dict]:
    """The messages of one viser websocket frame (8 B raw size, 8 B zstd size, zstd msgpack, binary buffers)."""
    import msgspec
    import zstandard

    raw_size, n = int.from_bytes(frame[:8], "little"), int.from_bytes(frame[8:16], "little")
    inner = msgspec.msgpack.decode(zstandard.ZstdDecompressor().decompress(frame[16 : 16 + n], raw_size))
    return list(inner["messages"])


class Tab:
    """A viser client without a browser: opens the websocket (with ``query`` and ``headers``), reports a camera (then
    viser counts it as a client), sends messages as viser's page does, and keeps every message it receives."""

    def __init__(self, port: int, query: str = "", headers: dict | None = None) -> None:
        import viser
        import websockets.sync.client as ws_client

        self.ws = ws_client.connect(f"ws://127.0.0.1:{port}/{query}", subprotocols=[f"viser-v{viser.__version__}"],
                                    additional_headers=headers or {}, max_size=None, open_timeout=WAIT_S)  # fmt: skip
        self.received: list[dict] = []
        self._lock = threading.Lock()
        threading.Thread(target=self._read, daemon=True).start()
        self.send("ViewerCameraMessage", wxyz=(1.0, 0.0, 0.0, 0.0), position=(0.0, -0.2, 0.2), fov=1.0, near=0.01,
                  far=10.0, image_height=600, image_width=800, look_at=(0.0, 0.0, 0.0),
                  up_direction=(0.0, 0.0, 1.0))  # fmt: skip

    def _read(self) -> None:
        try:
            for frame in self.ws:
                if isinstance(frame, bytes):
                    with self._lock:
                        self.received += decode_frame(frame)
        except Exception:  # closed
            pass

    def send(self, kind: str, **fields) -> None:
        import msgspec

        self.ws.send(msgspec.msgpack.encode({"type": kind, **fields}))

    def edit(self, handle, value) -> None:
        """As typing ``value`` into (or clicking, for a button) a widget of the panel does."""
        self.send("GuiUpdateMessage", uuid=handle._impl.uuid, updates={"value": value})

    def drag(self, name: str, position, phase: str = "update") -> None:
        """As dragging gizmo ``name`` to ``position`` (m) does (``phase``: start, update or end)."""
        if phase == "start":
            self.send("TransformControlsDragStartMessage", name=name, owner="")
        self.send("TransformControlsUpdateMessage", name=name, wxyz=(1.0, 0.0, 0.0, 0.0),
                  position=tuple(map(float, position)), owner="")  # fmt: skip
        if phase == "end":
            self.send("TransformControlsDragEndMessage", name=name, owner="")

    def messages(self, kind: str) -> list[dict]:
        with self._lock:
            return [m for m in self.received if m.get("type") == kind]

    def close(self) -> None:
        self.ws.close()


def http_get(port: int, path: str, headers: dict | None = None) -> tuple[int, dict, bytes]:
    req = urllib.request.Request(f"http://127.0.0.1:{port}{path}", headers=headers or {})
    try:
        with urllib.request.urlopen(req, timeout=WAIT_S) as r:
            return r.status, r.headers, r.read()
    except urllib.error.HTTPError as e:
        return e.code, e.headers, e.read()


@pytest.fixture(scope="module")
def app():
    """The app on the patch, asking a token, with its render loop running (the session steps only when told)."""
    from app.serve import make_app

    a = make_app("patch", device="cpu", port=8190, realtime=False, token=TOKEN, sets={"mppi": {"rollouts": 16}})
    a.session.step_once()
    stop = threading.Event()
    loop = threading.Thread(target=a.run, kwargs={"stop": stop}, daemon=True)
    loop.start()
    yield a
    stop.set()
    loop.join(timeout=30)
    a.session.close()
    a.stop()


@pytest.fixture()
def tabs(app):
    """Opens tabs on the app (``tabs(seat=None)``), each registered as a viser client; all closed afterwards, and
    nobody has control between tests."""
    opened: list[Tab] = []

    def open_tab(seat: str | None = None) -> tuple[Tab, int]:
        from app.access import seat_cookie

        before = set(app.server.get_clients())
        cookie = {"Cookie": f"{seat_cookie(app.server.get_port())}={seat}"} if seat else {}
        tab = Tab(app.server.get_port(), f"?token={TOKEN}", cookie)
        opened.append(tab)
        wait_until(lambda: set(app.server.get_clients()) - before, what="the tab to be a client")
        (cid,) = set(app.server.get_clients()) - before
        wait_until(lambda: cid in app.control._tabs, what="its control line")
        return tab, cid

    yield open_tab
    for t in opened:
        t.close()
    wait_until(lambda: not app.server.get_clients(), what="the tabs to close")
    with app.control._lock:
        app.control.operator, app.control._gone_at = None, None


def control_button(app, cid: int):
    return app.control._tabs[cid].button


# ---------------------------------------------------------------------------------------------------- the token
def test_without_the_token_the_page_its_files_and_the_websocket_are_refused(app):
    import viser
    import websockets.exceptions
    import websockets.sync.client as ws_client

    port = app.server.get_port()
    for path in ("/", "/index.html", "/?token=wrong-token-123", "/assets/index.js"):
        status, _, body = http_get(port, path)
        assert status == 403 and b"<html" not in body.lower() and b"token" in body, path
    protocol = [f"viser-v{viser.__version__}"]
    for query, headers in (("", {}), ("?token=wrong-token-123", {}), ("", {"Cookie": "tissue-mppi-token-1=x"})):
        with pytest.raises(websockets.exceptions.InvalidStatus) as refused:
            ws_client.connect(f"ws://127.0.0.1:{port}/{query}", subprotocols=protocol, additional_headers=headers)
        assert refused.value.response.status_code == 403
    assert app.server.get_clients() == {}


def test_with_the_token_the_page_sets_its_cookie_and_the_websocket_opens(app):
    import viser
    import websockets.exceptions
    import websockets.sync.client as ws_client

    from app.access import seat_cookie, token_cookie

    port = app.server.get_port()
    status, headers, body = http_get(port, f"/?token={TOKEN}")
    assert status == 200 and b"<html" in body.lower()
    cookies = dict(c.split(";")[0].split("=", 1) for c in headers.get_all("Set-Cookie"))
    assert cookies[token_cookie(port)] == TOKEN and seat_cookie(port) in cookies
    assert "HttpOnly" in [c for c in headers.get_all("Set-Cookie") if c.startswith(token_cookie(port))][0]
    jar = {"Cookie": "; ".join(f"{k}={v}" for k, v in cookies.items())}
    assert http_get(port, "/index.html", jar)[0] == 200  # the page's own requests carry the cookie
    protocol = [f"viser-v{viser.__version__}"]
    for query, extra in ((f"?token={TOKEN}", {}), ("", jar), ("", {"Authorization": f"token {TOKEN}"})):
        with ws_client.connect(f"ws://127.0.0.1:{port}/{query}", subprotocols=protocol, additional_headers=extra,
                               max_size=None) as ws:  # fmt: skip
            assert any(m["type"] == "GuiButtonMessage" for m in decode_frame(ws.recv(timeout=WAIT_S)))
    # the cookie from another site's page (its Origin is not this server) opens nothing
    with pytest.raises(websockets.exceptions.InvalidStatus) as refused:
        ws_client.connect(f"ws://127.0.0.1:{port}/", subprotocols=protocol,
                          additional_headers={**jar, "Origin": "http://evil.example"})  # fmt: skip
    assert refused.value.response.status_code == 403


def test_a_token_beyond_loopback_by_default_and_none_on_loopback(capsys):
    from app.access import choose_token, open_urls
    from app.serve import serve

    assert choose_token("127.0.0.1", None, False) is None and choose_token("localhost", None, False) is None
    made = {choose_token("0.0.0.0", None, False) for _ in range(3)}
    assert len(made) == 3 and all(len(t) >= 32 for t in made)
    assert choose_token("127.0.0.1", "my-token-123", False) == "my-token-123"
    assert choose_token("10.0.0.5", None, True) is None
    for token, no_token in (("short", False), ("has space in it", False), ("my-token-123", True)):
        with pytest.raises(ValueError, match="--token"):
            choose_token("0.0.0.0", token, no_token)
    assert open_urls("127.0.0.1", 8080, None) == ["http://localhost:8080"]
    assert open_urls("10.0.0.5", 8081, "abcdefgh") == ["http://10.0.0.5:8081/?token=abcdefgh"]
    assert open_urls("0.0.0.0", 8080, "abcdefgh")[1] == "http://localhost:8080/?token=abcdefgh"
    assert serve(scene="patch", device="cpu", host="0.0.0.0", port=8195, duration_s=0.2) == 0
    out = capsys.readouterr()
    assert "/?token=" in out.out and "warning" not in out.err


def test_past_max_clients_a_page_and_a_websocket_get_503():
    import viser
    import websockets.exceptions
    import websockets.sync.client as ws_client

    from app.access import Gate, guarded_server

    with guarded_server(Gate(None, max_clients=2)):
        server = viser.ViserServer(host="127.0.0.1", port=8196, verbose=False)
    try:
        port = server.get_port()
        protocol = [f"viser-v{viser.__version__}"]
        open_ = [ws_client.connect(f"ws://127.0.0.1:{port}", subprotocols=protocol, max_size=None) for _ in range(2)]
        wait_until(lambda: len(server._websock_server._live_connections) == 2, what="two connections")
        with pytest.raises(websockets.exceptions.InvalidStatus) as refused:
            ws_client.connect(f"ws://127.0.0.1:{port}", subprotocols=protocol)
        assert refused.value.response.status_code == 503
        status, _, body = http_get(port, "/")
        assert status == 503 and b"--max-clients" in body and b"2 tabs are connected" in body
        open_.pop().close()
        wait_until(lambda: http_get(port, "/")[0] == 200, what="the page once a tab closed")
        for ws in open_:
            ws.close()
    finally:
        server.stop()
    with pytest.raises(ValueError, match="--max-clients 0"):
        Gate(None, max_clients=0)


# ---------------------------------------------------------------------------------------------------- one operator
def _noise(app):
    return app.panel.settings[("mppi", "noise_std")]


def _one_target(app) -> None:
    s = app.session
    if not s.targets:
        snap = s.step_once()
        v = int(np.argmin(np.linalg.norm(snap.surface[:, :2] - [0.02, 0.0], axis=1) - snap.surface[:, 2]))
        assert s.add_target_vertex(v)[0]
        s.step_once()
    wait_until(lambda: "/goals/0" in app.server.scene._handle_from_node_name, what="the goal's gizmo")


def test_an_observers_edits_clicks_and_drags_change_nothing_and_are_put_back(app, tabs):
    s = app.session
    _one_target(app)
    a, ca = tabs()
    b, cb = tabs()
    assert app.control.free
    a.edit(control_button(app, ca), True)  # A presses Take control
    wait_until(lambda: app.control.holder(ca), what="A to have control")
    wait_until(lambda: "Client" in app.control._tabs[cb].line.content, what="B's line")
    assert f"Client {ca} has control" in app.control._tabs[cb].line.content and control_button(app, cb).disabled
    start_uuid = app.panel.start._impl.uuid

    def greyed(tab: Tab) -> bool:
        return any(
            m["uuid"] == start_uuid and m["updates"] == {"disabled": True} for m in tab.messages("GuiUpdateMessage")
        )

    wait_until(lambda: greyed(b), what="B's panel greyed")
    assert not greyed(a)

    noise, goal, dropped = s.settings.mppi.noise_std, s.targets[0].goal.copy(), app.control.dropped
    b.edit(_noise(app), 0.3)  # B types a noise
    b.drag("/goals/0", goal + [0.01, 0.0, 0.0], "start")
    b.drag("/goals/0", goal + [0.02, 0.0, 0.0], "end")
    b.edit(app.panel.start, True)  # B presses Start autonomy
    b.send("ScenePointerMessage", event_type="click", ray_origin=(0.0, -0.1, 0.1), ray_direction=(0.2, 0.1, -1.0),
           screen_pos=((0.5, 0.5),), modifier=None)  # fmt: skip
    b.send("ShareUrlRequest")  # B asks for a public share link (none is made: the operator's alone)
    wait_until(lambda: app.control.dropped >= dropped + 8, what="B's eight interactions dropped")
    wait_until(lambda: b.messages("SetPositionMessage"), what="B's gizmo snapped back")
    snapped = [m for m in b.messages("SetPositionMessage") if m["name"] == "/goals/0"][-1]["position"]
    gizmo = app.server.scene._handle_from_node_name["/goals/0"].position  # where the server has it
    np.testing.assert_allclose(snapped, gizmo, atol=1e-9)
    np.testing.assert_allclose(gizmo, goal, atol=1e-5)  # the goal's gizmo (the display's copy of the goal)
    wait_until(lambda: any(m["uuid"] == _noise(app)._impl.uuid and "value" in m["updates"]
                           for m in b.messages("GuiUpdateMessage")), what="B's noise put back")  # fmt: skip
    s.step_once()
    assert s.settings.mppi.noise_std == noise and _noise(app).value == pytest.approx(noise * 1e3)
    np.testing.assert_allclose(s.targets[0].goal, goal)
    assert s.mode == "idle" and len(s.targets) == 1
    assert b.messages("NotificationShowMessage")  # B is told it only watches

    # the operator's same drag moves the goal
    a.drag("/goals/0", goal + [0.005, 0.0, 0.0], "start")
    a.drag("/goals/0", goal + [0.005, 0.0, 0.0], "end")
    wait_until(lambda: abs(s.targets[0].goal[0] - goal[0] - 0.005) < 1e-6, what="A's drag to move the goal")
    s.set_goal(0, goal)


def test_hand_over_and_the_first_interaction_takes_control(app, tabs):
    s = app.session
    a, ca = tabs()
    b, cb = tabs()
    b.edit(_noise(app), 1.0)  # nobody has control: B's first edit takes it, and counts
    wait_until(lambda: app.control.holder(cb), what="B to have control")
    wait_until(lambda: s.settings.mppi.noise_std == pytest.approx(1e-3), what="B's edit")
    a.edit(control_button(app, ca), True)  # A asks for control: refused, B keeps it
    wait_until(lambda: a.messages("NotificationShowMessage"), what="A told who has control")
    assert app.control.holder(cb)
    b.edit(control_button(app, cb), True)  # B: Release control
    wait_until(lambda: app.control.free, what="control released")
    assert "Nobody has control" in app.control._tabs[ca].line.content
    a.edit(control_button(app, ca), True)  # A: Take control
    wait_until(lambda: app.control.holder(ca), what="A to have control")
    dropped = app.control.dropped
    b.edit(_noise(app), 0.5)  # B now watches
    wait_until(lambda: app.control.dropped == dropped + 1, what="B's edit dropped")
    a.edit(_noise(app), 1.2)
    wait_until(lambda: s.settings.mppi.noise_std == pytest.approx(1.2e-3), what="A's edit")
    assert _noise(app).value == pytest.approx(1.2)


def test_a_closed_operator_tab_frees_control_after_a_timeout_unless_its_browser_comes_back(app, tabs):
    from app.operator_control import RELEASE_AFTER_S

    ctl = app.control
    ctl.release_after_s = 600.0  # the render loop's own tick must not free it while this loaded machine is slow
    a, ca = tabs(seat="browser-a")
    b, cb = tabs(seat="browser-b")
    a.edit(control_button(app, ca), True)
    wait_until(lambda: ctl.holder(ca), what="A to have control")
    a.close()  # A's tab closes: control waits for its browser
    wait_until(lambda: ca not in ctl._tabs, what="A gone")
    assert ctl.operator == ca and not ctl.free and "its tab closed" in ctl._tabs[cb].line.content
    ctl.tick(time.monotonic() + 0.5 * ctl.release_after_s)
    assert ctl.operator == ca
    a2, ca2 = tabs(seat="browser-a")  # the same browser reopens the app in time: it drives again
    assert ctl.holder(ca2)
    a2.close()
    wait_until(lambda: ca2 not in ctl._tabs, what="A again gone")
    ctl.tick(time.monotonic() + ctl.release_after_s + 0.1)  # nobody came back in time
    ctl.release_after_s = RELEASE_AFTER_S
    assert ctl.free and "Nobody has control" in ctl._tabs[cb].line.content
    b.edit(control_button(app, cb), True)
    wait_until(lambda: ctl.holder(cb), what="B to take control")


def test_an_operators_reconnect_finds_the_app_as_it_was(app, tabs):
    from app.operator_control import RELEASE_AFTER_S

    s = app.session
    _one_target(app)
    app.control.release_after_s = 600.0  # the reopened tab takes control back however slow this machine is
    max_iterations = s.settings.run.max_iterations
    s.update_setting("run", "max_iterations", 100000)
    s.update_setting("run", "check_reach", False)  # a goal out of reach keeps autonomy running across the reconnect
    s.set_goal(0, s.targets[0].rest + [0.012, 0.0, 0.004])
    s.start()
    try:
        a, ca = tabs(seat="browser-r")
        a.edit(app.panel.start, True)  # A presses Start autonomy: its first interaction takes control
        wait_until(lambda: s.mode == "autonomy" and s.snapshot.iteration >= 2, what="autonomy to run")
        assert app.control.holder(ca)
        goals, steps = s.snapshot.goals.copy(), s.autonomy_steps
        t0, n0 = s.snapshot.history_t[0], len(s.snapshot.history_t)
        a.close()
        a2, ca2 = tabs(seat="browser-r")
        assert app.control.holder(ca2)  # the same browser: control is its own again
        wait_until(lambda: s.snapshot.iteration >= 4 and s.autonomy_steps > steps + 1, what="autonomy to go on")
        snap = s.snapshot
        assert s.mode == "autonomy" and len(snap.targets) == 1 and snap.history_t[0] == t0
        assert len(snap.history_t) > n0  # the plots' history went on (not restarted)
        np.testing.assert_allclose(snap.goals, goals)
        # the reopened tab is sent the whole app: the tissue, the target, its goal's gizmo, the plots, the status
        wait_until(lambda: a2.messages("GuiUplotMessage"), what="the plots")
        names = {m.get("name") for m in a2.received}
        assert {"/tissue", "/targets/0", "/goals/0"} <= names
        status = [m for m in a2.received if m.get("uuid") == app.panel.status._impl.uuid]
        assert "autonomy" in str(status[-1]), "the status line (autonomy running) reaches the reopened tab"
        a2.edit(app.panel.pause, True)
        wait_until(lambda: s.mode == "idle", what="the reopened tab to pause autonomy")
    finally:
        s.close()
        s.update_setting("run", "max_iterations", max_iterations)
        s.update_setting("run", "check_reach", True)
        app.control.release_after_s = RELEASE_AFTER_S
