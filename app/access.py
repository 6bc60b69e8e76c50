"""Who may open the app: a token (as Jupyter's), a limit on connected tabs, and a per-browser seat cookie.

The checks run in the HTTP handshake of viser's server (the websockets library's ``process_request``, which serves
the page, its assets and the websocket upgrade on one port), before viser's own handler:

- **Token.** With a token set, every request must carry it: ``?token=...`` in the URL (the URL ``serve`` prints),
  the cookie a page load with the right token sets (``tissue-mppi-token-PORT``, HttpOnly, SameSite=Strict: the
  page's assets and its websocket carry it, since viser's client opens the websocket on the page's own URL without
  its query), or an ``Authorization: token ...`` header (a script). Anything else gets HTTP 403 and nothing of the
  app. A websocket whose ``Origin`` is not the page's own host is refused too (another site's page in the same
  browser cannot drive the app with the cookie).
- **Client limit.** Past ``max_clients`` open websockets a new page load gets HTTP 503 with a page that says so, and
  a new websocket gets 503.
- **Seat.** Every page load without one gets a random ``tissue-mppi-seat-PORT`` cookie, which the websocket then
  carries: it names the browser, so a tab that reopens (or reconnects) in the browser of a closed operator tab can
  get control back (``app/operator.py``).

viser (1.1.1) does not expose its handshake, so ``guarded_server`` wraps the ``process_request`` it passes to
``websockets.asyncio.server.serve`` while a ``viser.ViserServer`` is being built (its server thread binds the port
before the constructor returns).
"""

from __future__ import annotations

import contextlib
import hmac
import http
import re
import secrets
import threading
from http.cookies import SimpleCookie
from urllib.parse import parse_qs, urlsplit

DEFAULT_MAX_CLIENTS = 8
TOKEN_PARAM = "token"
TOKEN_CHARS = re.compile(r"[A-Za-z0-9._~-]{8,}")  # what goes into a URL unescaped; 8 characters at least
PAGES = ("/", "/index.html")
_PATCH_LOCK = threading.Lock()


def make_token() -> str:
    """A new random token (32 URL-safe characters, 192 bits)."""
    return secrets.token_urlsafe(24)


def check_token(token: str) -> str:
    """``token`` if it can be a token, else ValueError naming what is allowed."""
    if not TOKEN_CHARS.fullmatch(token):
        raise ValueError(f"--token {token!r} is not a token: use 8 or more of A-Z a-z 0-9 . _ ~ - (it goes into the "
                         "URL as it is)")  # fmt: skip
    return token


def token_cookie(port: int) -> str:
    return f"tissue-mppi-token-{port}"


def seat_cookie(port: int) -> str:
    return f"tissue-mppi-seat-{port}"


def cookies_of(headers) -> dict[str, str]:
    """The cookies of a request's headers (name -> value); malformed ones are left out."""
    jar = SimpleCookie()
    for value in headers.get_all("Cookie") if hasattr(headers, "get_all") else [headers.get("Cookie", "")]:
        with contextlib.suppress(Exception):
            jar.load(value)
    return {k: m.value for k, m in jar.items()}


class Gate:
    """The checks of every HTTP request and websocket upgrade of one server.

    Args:
        token: the token every request must carry (None: none asked, as on 127.0.0.1 by default).
        max_clients: open websockets at most (a page load or a websocket past that gets HTTP 503).
    """

    def __init__(self, token: str | None = None, max_clients: int = DEFAULT_MAX_CLIENTS) -> None:
        if token is not None:
            check_token(token)
        if max_clients < 1:
            raise ValueError(f"--max-clients {max_clients} admits nobody: use 1 or more")
        self.token = token
        self.max_clients = int(max_clients)
        self.refused = {403: 0, 503: 0}  # requests refused so far, by status

    # ------------------------------------------------------------------ the request
    def _given_token(self, request, port: int) -> tuple[str | None, bool]:
        """The token a request carries and whether it came in its URL (then the page sets the cookie)."""
        query = parse_qs(urlsplit(request.path).query)
        if query.get(TOKEN_PARAM):
            return query[TOKEN_PARAM][0], True
        auth = request.headers.get("Authorization", "")
        if auth.lower().startswith(("token ", "bearer ")):
            return auth.split(None, 1)[1].strip(), False
        return cookies_of(request.headers).get(token_cookie(port)), False

    def authorised(self, request, port: int) -> bool:
        if self.token is None:
            return True
        given, _ = self._given_token(request, port)
        return given is not None and hmac.compare_digest(given.encode(), self.token.encode())

    @staticmethod
    def same_origin(request) -> bool:
        """A websocket from a page of this server (or from no page: a script sends no Origin)."""
        origin = request.headers.get("Origin")
        if not origin:
            return True
        return urlsplit(origin).netloc.lower() == request.headers.get("Host", "").lower()

    def process_request(self, connection, request, inner=None):
        """websockets' ``process_request``: a Response refuses (or serves) the request, None lets the upgrade on.
        ``inner``: viser's own handler (it serves the files)."""
        from websockets.datastructures import Headers
        from websockets.http11 import Response

        port = connection.local_address[1]
        upgrade = request.headers.get("Upgrade", "").lower() == "websocket"
        path = urlsplit(request.path).path
        if not self.authorised(request, port):
            self.refused[403] += 1
            return _text(403, "403 Forbidden: this tissue-mppi server asks for its token. Open the URL it printed "
                         "(it ends in ?token=...), or ask whoever started it.\n")  # fmt: skip
        if upgrade and self.token is not None and not self.same_origin(request):
            self.refused[403] += 1
            return _text(403, "403 Forbidden: a websocket from another site's page.\n")
        full = len(connection.server.connections) >= self.max_clients
        if full and (upgrade or path in PAGES):
            self.refused[503] += 1
            return _full_page(self.max_clients) if not upgrade else _text(503, "503: too many clients.\n")
        response = inner(connection, request) if inner is not None and not upgrade else None
        if response is not None and path in PAGES and response.status_code == 200:
            given, in_url = self._given_token(request, port)
            cookies = cookies_of(request.headers)
            headers = Headers(response.headers)
            headers["Cache-Control"] = "no-store"  # the page's answer depends on the token and the limit
            if self.token is not None and in_url:
                headers["Set-Cookie"] = f"{token_cookie(port)}={given}; Path=/; HttpOnly; SameSite=Strict"
            if seat_cookie(port) not in cookies:
                headers["Set-Cookie"] = f"{seat_cookie(port)}={secrets.token_urlsafe(12)}; Path=/; SameSite=Strict"
            response = Response(response.status_code, response.reason_phrase, headers, response.body)
        return response


def _text(status: int, body: str):
    from websockets.datastructures import Headers
    from websockets.http11 import Response

    data = body.encode()
    headers = Headers([("Content-Type", "text/plain; charset=utf-8"), ("Content-Length", str(len(data))),
                       ("Cache-Control", "no-store")])  # fmt: skip
    return Response(status, http.HTTPStatus(status).phrase, headers, data)


def _full_page(max_clients: int):
    from websockets.datastructures import Headers
    from websockets.http11 import Response

    data = (
        "<!doctype html><html><head><meta charset='utf-8'><title>tissue-mppi: full</title></head>"
        "<body style='font-family: sans-serif; margin: 3em'><h2>tissue-mppi is full</h2>"
        f"<p>{max_clients} tab{'s are' if max_clients > 1 else ' is'} connected already, the most this server admits "
        "(<code>--max-clients</code>). Close a tab, or try again later.</p></body></html>"
    ).encode()
    headers = Headers([("Content-Type", "text/html; charset=utf-8"), ("Content-Length", str(len(data))),
                       ("Cache-Control", "no-store"), ("Retry-After", "10")])  # fmt: skip
    return Response(503, "Service Unavailable", headers, data)


@contextlib.contextmanager
def guarded_server(gate: Gate):
    """While held, every websockets server started gets ``gate`` in front of its ``process_request``: build the
    ``viser.ViserServer`` inside it. Only one such block runs at a time (it patches a module attribute)."""
    import websockets.asyncio.server as ws_server

    original = ws_server.serve

    def serve(*args, process_request=None, **kwargs):
        def guarded(connection, request):
            return gate.process_request(connection, request, process_request)

        return original(*args, process_request=guarded, **kwargs)

    with _PATCH_LOCK:
        ws_server.serve = serve
        try:
            yield
        finally:
            ws_server.serve = original


def seat_of_client(server, client_id: int) -> str | None:
    """The seat cookie that viser client ``client_id``'s websocket carried (None: none, or it has gone)."""
    connection = getattr(server._websock_server, "_live_connections", {}).get(client_id)  # viser 1.1.1
    if connection is None or getattr(connection, "request", None) is None:
        return None
    return cookies_of(connection.request.headers).get(seat_cookie(connection.local_address[1]))


def is_loopback(host: str) -> bool:
    """Whether ``host`` is this machine only (127.x, localhost, ::1)."""
    return host in ("localhost", "::1") or host.startswith("127.")


def choose_token(host: str, token: str | None, no_token: bool) -> str | None:
    """The token a server on ``host`` asks for: ``token`` if given; else a new random one beyond loopback, unless
    ``no_token``; None on loopback (nothing asked, as before). ValueError for a bad or contradictory choice."""
    if token is not None and no_token:
        raise ValueError("--token and --no-token contradict each other: give one of them")
    if token is not None:
        return check_token(token)
    if no_token or is_loopback(host):
        return None
    return make_token()


def open_urls(host: str, port: int, token: str | None) -> list[str]:
    """The URLs to open the app at (with ``?token=`` when one is asked): the first for another machine where
    ``host`` is every interface (0.0.0.0, ::), then this machine's."""
    import socket

    query = f"/?{TOKEN_PARAM}={token}" if token else ""
    if host in ("127.0.0.1", "localhost"):
        return [f"http://localhost:{port}{query}"]
    if host in ("0.0.0.0", "::", ""):
        return [f"http://{socket.gethostname()}:{port}{query}", f"http://localhost:{port}{query}"]
    return [f"http://{f'[{host}]' if ':' in host else host}:{port}{query}"]
