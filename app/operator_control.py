"""One operator at a time: the tab that takes control drives the app, every other tab watches.

Every tab sees the one shared session live (viser broadcasts the scene and the panel to all of them). A tab takes
control with its "Take control" button, or by its first click, drag or edit while nobody has control; the operator
hands over with "Release control". A closed operator tab keeps control for ``RELEASE_AFTER_S`` seconds, for a tab
of the same browser (its seat cookie, ``app/access.py``) that reopens or reconnects in that time; then control is
free.

Enforcement is on the server, before any callback: every interaction message viser's server receives (a GUI edit
or button press on the shared panel, a click in the scene, a gizmo drag) from a tab that is not the operator is
dropped, so neither viser's shared widget state nor the session changes, nor does any callback run (the app's
callbacks need no check of their own, and later ones are covered too). The observer's own page is then put back: the
edited widget gets the server's value again and a dragged gizmo snaps back to where it is. The panel is drawn
greyed (disabled) in observers' tabs by per-tab updates, sent again every ``OBSERVER_REFRESH_S`` seconds (a
shared widget the app enables for everyone, or a tab still loading the panel, is corrected within that time).

Each tab has its own line at the top of the panel saying who has control, and its own button (viser's per-client
GUI: ``client.gui``).
"""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import viser
from viser import _messages as msgs

from app.access import seat_of_client

RELEASE_AFTER_S = 5.0  # s: a closed operator tab's control waits this long for its browser to come back
OBSERVER_REFRESH_S = 2.0  # s: how often observers' tabs get their greyed panel again
NOTICE_EVERY_S = 5.0  # s: an observer who keeps trying is told at most this often that it only watches

# client -> server messages that change something (the camera and renders are each tab's own)
INTERACTIONS = (
    msgs.GuiUpdateMessage, msgs.GuiButtonHoldMessage, msgs.GuiFormSubmitMessage, msgs.SceneNodeClickMessage,
    msgs.SceneNodeDragMessage, msgs.ScenePointerMessage, msgs.TransformControlsUpdateMessage,
    msgs.TransformControlsDragStartMessage, msgs.TransformControlsDragEndMessage, msgs.FileTransferStartUpload,
    msgs.FileTransferPart, msgs.ShareUrlRequest, msgs.ShareUrlDisconnect,
)  # fmt: skip


@dataclass
class _Tab:
    """One connected tab: its viser client, its own line and button, its browser's seat, what it was last shown."""

    client: viser.ClientHandle
    line: object  # GuiMarkdownHandle (client-scoped)
    button: object  # GuiButtonHandle (client-scoped)
    seat: str | None
    shown: tuple = ()
    observer: bool = False
    notice_at: float = -float("inf")


class Control:
    """Who drives a viser server's shared GUI and scene (one operator; everybody else observes).

    Args:
        server: the app's viser server (its incoming messages are gated from now on).
        order: where each tab's control line goes in the panel (viser's ``order``; None: at the end).
        seat_of: client id -> its browser's seat (default: the seat cookie its websocket carried).
        release_after_s: how long a closed operator tab keeps control.
    """

    def __init__(self, server: viser.ViserServer, *, order: float | None = None,
                 seat_of: Callable[[int], str | None] | None = None,
                 release_after_s: float = RELEASE_AFTER_S) -> None:  # fmt: skip
        self.server = server
        self.order = order
        self.release_after_s = float(release_after_s)
        self._seat_of = seat_of or (lambda cid: seat_of_client(server, cid))
        self._lock = threading.RLock()
        self.operator: int | None = None
        self._operator_seat: str | None = None
        self._gone_at: float | None = None  # monotonic time the operator's tab closed (None: it is open)
        self._tabs: dict[int, _Tab] = {}
        self._refreshed = time.monotonic()
        self.dropped = 0  # interactions from observers dropped so far
        ws = server._websock_server  # viser 1.1.1: the dispatch of every incoming message to the server's handlers
        inner = ws._handle_incoming_message

        async def gated(client_id, message) -> None:
            if self._is_interaction(message) and not self._admit(client_id):
                self._refuse(client_id, message)
                return
            await inner(client_id, message)

        ws._handle_incoming_message = gated
        server.on_client_connect(self._connect)
        server.on_client_disconnect(self._disconnect)

    # ------------------------------------------------------------------ state
    @property
    def free(self) -> bool:
        """Nobody has control (the first tab to act takes it)."""
        return self.operator is None

    def holder(self, client_id: int) -> bool:
        """Whether tab ``client_id`` drives the app now."""
        return self.operator == client_id and self._gone_at is None

    def take(self, client_id: int) -> tuple[bool, str]:
        """Tab ``client_id`` takes control if nobody has it. Returns (taken, what to tell it)."""
        with self._lock:
            if self.operator not in (None, client_id):
                return False, f"client {self.operator} has control: it must release it (or close its tab) first"
            changed = self.operator != client_id
            self.operator, self._gone_at = client_id, None
            tab = self._tabs.get(client_id)
            self._operator_seat = tab.seat if tab is not None else self._seat_of(client_id)
        if changed:
            self.refresh()
        return True, "you have control"

    def release(self, client_id: int) -> bool:
        """The operator hands over: nobody has control until a tab takes it."""
        with self._lock:
            if self.operator != client_id:
                return False
            self.operator, self._operator_seat, self._gone_at = None, None, None
        self.refresh()
        return True

    def tick(self, now: float | None = None) -> None:
        """Called often (the render loop): frees the control of a tab closed ``release_after_s`` ago, and sends
        observers their greyed panel again every ``OBSERVER_REFRESH_S``."""
        now = time.monotonic() if now is None else now
        with self._lock:
            expired = self._gone_at is not None and now - self._gone_at >= self.release_after_s
            if expired:
                self.operator, self._operator_seat, self._gone_at = None, None, None
            again = now - self._refreshed >= OBSERVER_REFRESH_S
            if again:
                self._refreshed = now
        if expired:
            self.refresh()
        elif again:
            self.refresh(observers_again=True)

    def describe(self, client_id: int) -> str:
        """The control line tab ``client_id`` shows (Markdown)."""
        op = self.operator
        if op is None:
            return "**Nobody has control**: press Take control, or just click or drag (the first tab to act drives)"
        if op == client_id:
            return f"**You have control** (client {client_id}): other tabs watch. Release control to hand over"
        if self._gone_at is not None:
            return (f"**Client {op} has control**; its tab closed: free in {self.release_after_s:g} s unless it comes "
                    "back. You are watching")  # fmt: skip
        return f"**Client {op} has control**: you are watching (your clicks and drags change nothing)"

    # ------------------------------------------------------------------ tabs
    async def _connect(self, client: viser.ClientHandle) -> None:
        cid = client.client_id
        seat = self._seat_of(cid)
        gui = client.gui
        line = gui.add_markdown(self.describe(cid), order=self.order)
        button = gui.add_button("Take control", order=None if self.order is None else self.order + 0.01)
        button.on_click(lambda event: self._pressed(event.client_id))
        with self._lock:
            self._tabs[cid] = _Tab(client, line, button, seat)
            back = self._gone_at is not None and seat is not None and seat == self._operator_seat
            if back:  # the operator's browser is back within the grace time: it drives again
                self.operator, self._gone_at = cid, None
        self.refresh()

    async def _disconnect(self, client: viser.ClientHandle) -> None:
        cid = client.client_id
        with self._lock:
            self._tabs.pop(cid, None)
            if self.operator == cid:
                self._gone_at = time.monotonic()
        self.refresh()

    def _pressed(self, client_id: int) -> None:
        if self.holder(client_id):
            self.release(client_id)
            return
        ok, msg = self.take(client_id)
        if not ok:
            self._tell(client_id, "Watching", msg)

    def refresh(self, observers_again: bool = False) -> None:
        """Every tab's line, button and panel as the control now stands (``observers_again``: observers get their
        greyed panel again even if nothing changed)."""
        with self._lock:
            tabs = list(self._tabs.items())
            op, gone = self.operator, self._gone_at is not None
        for cid, tab in tabs:
            observer = op is not None and op != cid
            shown = (op, gone, observer)
            if shown != tab.shown:
                with contextlib.suppress(Exception):  # the tab may be closing
                    tab.line.content = self.describe(cid)
                    tab.button.label = "Release control" if op == cid else "Take control"
                    tab.button.disabled = observer
                tab.shown = shown
            if observer != tab.observer or (observer and observers_again):
                self._grey(tab.client, observer)
                tab.observer = observer

    def _grey(self, client: viser.ClientHandle, observer: bool) -> None:
        """Disable every input of the shared panel in one tab (``observer``), or show them as the app has them."""
        conn = client._websock_connection
        for uuid, handle in list(self.server.gui._gui_input_handle_from_uuid.items()):
            disabled = True if observer else bool(getattr(handle, "disabled", False))
            with contextlib.suppress(Exception):
                conn.queue_message(msgs.GuiUpdateMessage(uuid, {"disabled": disabled}))

    # ------------------------------------------------------------------ the gate
    def _is_interaction(self, message) -> bool:
        if not isinstance(message, INTERACTIONS):
            return False
        if isinstance(message, msgs.GuiUpdateMessage):  # the shared panel's inputs (a tab's own button is its own)
            return message.uuid in self.server.gui._gui_input_handle_from_uuid
        return getattr(message, "owner", "") == ""  # the shared scene's nodes (not a tab's own)

    def _admit(self, client_id: int) -> bool:
        """Whether an interaction of tab ``client_id`` goes through (the operator's; or the first, which takes
        control)."""
        with self._lock:
            if self.holder(client_id):
                return True
            if self.operator is not None:
                return False
        return self.take(client_id)[0]

    def _refuse(self, client_id: int, message) -> None:
        """An observer's interaction was dropped: put its page back as the server has it, and say why."""
        self.dropped += 1
        tab = self._tabs.get(client_id)
        if tab is None:
            return
        conn = tab.client._websock_connection
        with contextlib.suppress(Exception):
            if isinstance(message, msgs.GuiUpdateMessage):
                handle = self.server.gui._gui_input_handle_from_uuid.get(message.uuid)
                if handle is not None and "value" in message.updates and not handle._impl.is_button:
                    conn.queue_message(msgs.GuiUpdateMessage(message.uuid, {"value": handle.value}))
                conn.queue_message(msgs.GuiUpdateMessage(message.uuid, {"disabled": True}))
            elif isinstance(message, (msgs.TransformControlsUpdateMessage, msgs.TransformControlsDragEndMessage)):
                node = self.server.scene._handle_from_node_name.get(message.name)
                if node is not None:  # the gizmo snaps back
                    conn.queue_message(msgs.SetPositionMessage(message.name, tuple(map(float, node.position))))
                    conn.queue_message(msgs.SetOrientationMessage(message.name, tuple(map(float, node.wxyz))))
        now = time.monotonic()
        if now - tab.notice_at >= NOTICE_EVERY_S:
            tab.notice_at = now
            self._tell(client_id, "Watching", self.describe(client_id).replace("**", ""))

    def _tell(self, client_id: int, title: str, body: str) -> None:
        tab = self._tabs.get(client_id)
        if tab is not None:
            with contextlib.suppress(Exception):
                tab.client.add_notification(title, body, color="yellow", auto_close_seconds=5.0)
