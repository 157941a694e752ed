"""Who may drive the viewer: only its own page (by ``Origin``) holding this launch's token.

A browser lets any web site open a websocket to ``127.0.0.1``, and any local user can open one too;
whoever holds the viewer's websocket can press its buttons and set where model calls (with the key
from the environment) go. So the websocket handshake is refused (HTTP 403, nothing of the GUI sent)
unless

- its ``Origin`` is the page's own: ``http://localhost:PORT``, ``http://127.0.0.1:PORT``,
  ``http://[::1]:PORT``, or ``http://HOST:PORT`` for a non-loopback ``--host HOST`` (for
  ``--host 0.0.0.0`` with a token: the address the page was opened at); a request without
  ``Origin`` (a non-browser client) passes only with the token; and
- it carries this launch's token (:func:`new_token`, Jupyter-style): as ``?token=`` on the
  websocket URL (non-browser clients), or as the cookie the page request ``/?token=...`` sets
  (viser's page opens its websocket at ``/`` without the page's query string; a same-origin cookie
  rides along on the handshake). ``--no-token`` turns the token off; the ``Origin`` rule stays.

The page itself holds no secret; opening it without the token shows a short page saying where the
link with the token is, instead of a viewer that never connects.

Why a patch: viser 1.1.1 offers no hook for the handshake (no ``origins=``, no auth callback;
``WebsockServer`` builds its ``process_request`` inside ``_background_worker`` and passes it to
``websockets.asyncio.server.serve``). :func:`guarded_viser_server` wraps that one call: while it
builds a ``viser.ViserServer``, ``websockets.asyncio.server.serve`` (replaced once by
:func:`_install`, a pass-through for everyone else) puts :meth:`Guard.process_request` in front of
viser's. What viser's upstream could offer instead: an ``origins=`` / ``process_request=`` (or
``on_handshake``) argument to ``ViserServer``, and a client that forwards the page's query string
(or a ``token``) to its websocket URL.
"""

from __future__ import annotations

import hmac
import http
import http.cookies
import secrets
import sys
import threading
from typing import Any, Callable
from urllib.parse import parse_qs, urlsplit

LOOPBACK_HOSTS = ("127.0.0.1", "localhost", "::1")
WILDCARD_HOSTS = ("0.0.0.0", "::", "")


def new_token() -> str:
    """A fresh per-launch token (URL-safe, 256 bits)."""
    return secrets.token_urlsafe(32)


def url_host(host: str) -> str:
    """``host`` as it appears in a URL (IPv6 in brackets; a wildcard bind opened as 127.0.0.1)."""
    host = "127.0.0.1" if host in WILDCARD_HOSTS else host
    return f"[{host}]" if ":" in host else host


class Guard:
    """The handshake check of one viewer: bound host, port (known once bound) and token (None: off)."""

    def __init__(self, host: str, token: str | None) -> None:
        self.host = host
        self.token = token
        self.port: int | None = None
        self._told: set[str] = set()  # refusal reasons already printed (one line each, not one per try)

    @property
    def cookie_name(self) -> str:
        """Cookies are not kept apart by port: each viewer's has its port in its name."""
        return f"vlmpose-viewer-{self.port}"

    def allowed_origins(self) -> set[str]:
        origins = {f"http://{h}:{self.port}" for h in ("localhost", "127.0.0.1", "[::1]")}
        if self.host not in LOOPBACK_HOSTS and self.host not in WILDCARD_HOSTS:
            origins.add(f"http://{url_host(self.host)}:{self.port}")
        return origins

    def _own_page_on_wildcard(self, origin: str, request: Any) -> bool:
        """Bound to every address (``--host 0.0.0.0``): the page is its own at whatever address it was
        opened, so ``Origin`` must be the ``Host`` asked for; only with a token (a DNS-rebound page of
        another site passes this check, and the token is what it lacks)."""
        return (
            self.host in WILDCARD_HOSTS
            and self.token is not None
            and origin == f"http://{request.headers.get('Host', '')}"
        )

    def _token_of(self, request: Any) -> tuple[str | None, str | None]:
        """(token in the URL's query, token in this viewer's cookie) of a request."""
        query = parse_qs(urlsplit(request.path).query).get("token", [None])[0]
        jar = http.cookies.SimpleCookie()
        for header in request.headers.get_all("Cookie"):
            try:
                jar.load(header)
            except http.cookies.CookieError:
                continue
        cookie = jar[self.cookie_name].value if self.cookie_name in jar else None
        return query, cookie

    def _matches(self, given: str | None) -> bool:
        return given is not None and self.token is not None and hmac.compare_digest(given.encode(), self.token.encode())

    def refusal(self, request: Any) -> str | None:
        """Why a websocket handshake is refused, or None when it may go on."""
        origins = request.headers.get_all("Origin")
        if len(origins) > 1:
            return "more than one Origin header"
        origin = origins[0] if origins else None
        if (
            origin is not None
            and origin not in self.allowed_origins()
            and not self._own_page_on_wildcard(origin, request)
        ):
            return f"Origin {origin[:80]!r} is not this viewer's page"
        if self.token is None:
            return None
        if not any(self._matches(t) for t in self._token_of(request)):
            return "no valid token (open the link vlmpose-viewer printed, with its ?token=)"
        return None

    def process_request(self, inner: Callable | None) -> Callable:
        """websockets' ``process_request`` hook: refuse bad handshakes, then hand on to viser's page server."""

        def check(connection: Any, request: Any) -> Any:
            if any(value.strip().lower() == "websocket" for value in request.headers.get_all("Upgrade")):
                reason = self.refusal(request)
                if reason is not None:
                    self._tell(reason)
                    return connection.respond(http.HTTPStatus.FORBIDDEN, f"vlmpose viewer: refused: {reason}\n")
                return inner(connection, request) if inner is not None else None
            return self._page(connection, request, inner)

        return check

    def _page(self, connection: Any, request: Any, inner: Callable | None) -> Any:
        """A page request: with the right ``?token=`` the page and its cookie; the page without any token
        a short note where the link is."""
        query, cookie = self._token_of(request)
        is_page = urlsplit(request.path).path in ("/", "/index.html")
        if self.token is not None and is_page and not (self._matches(query) or self._matches(cookie)):
            return _html(connection, http.HTTPStatus.FORBIDDEN, NO_TOKEN_PAGE)
        response = inner(connection, request) if inner is not None else None
        if response is not None and self._matches(query):
            response.headers["Set-Cookie"] = f"{self.cookie_name}={self.token}; Path=/; HttpOnly; SameSite=Strict"
        return response

    def _tell(self, reason: str) -> None:
        if reason in self._told or len(self._told) > 20:
            return
        self._told.add(reason)
        print(f"vlmpose-viewer: refused a websocket connection: {reason}", file=sys.stderr, flush=True)


NO_TOKEN_PAGE = """<!doctype html><meta charset="utf-8"><title>vlmpose viewer: link needed</title>
<body style="font-family:sans-serif;max-width:40em;margin:4em auto">
<h1>This vlmpose viewer needs its link</h1>
<p>Open the address <code>vlmpose-viewer</code> printed when it started
(<code>vlmpose-viewer: serving http://…/?token=…</code>): the token in it is what lets this page drive
the viewer. Each start makes a new token.</p></body>
"""


def _html(connection: Any, status: http.HTTPStatus, text: str) -> Any:
    response = connection.respond(status, text)
    response.headers["Content-Type"] = "text/html; charset=utf-8"
    return response


# ---- the one patch: a Guard in front of the viser server being built -----------------------
_building = threading.Lock()
_pending: Guard | None = None  # the Guard of the ViserServer being built now (under _building)


def guarded_viser_server(host: str, port: int, token: str | None, **kwargs: Any) -> tuple[Any, Guard]:
    """``viser.ViserServer(host=host, port=port, **kwargs)`` whose handshakes go through a :class:`Guard`.

    With a token, viser's own start-up panel (its URL, which lacks the token and so opens only the
    "needs its link" page) is not shown unless ``verbose``; the caller prints the URL that works.
    """
    import contextlib
    import io

    import viser

    global _pending
    _install()
    guard = Guard(host, token)
    quiet = token is not None and not kwargs.get("verbose", True)
    with _building:
        _pending = guard
        try:
            with contextlib.redirect_stdout(io.StringIO()) if quiet else contextlib.nullcontext():
                server = viser.ViserServer(host=host, port=port, **kwargs)
        finally:
            _pending = None
    guard.port = int(server.get_port())
    return server, guard


def _install() -> None:
    """Replace ``websockets.asyncio.server.serve`` (once) by a wrapper adding the pending Guard's check."""
    import websockets.asyncio.server as ws_server

    if getattr(ws_server.serve, "_vlmpose_guarded", False):
        return
    real_serve = ws_server.serve

    def serve(*args: Any, **kwargs: Any) -> Any:
        guard = _pending
        if guard is not None:
            kwargs["process_request"] = guard.process_request(kwargs.get("process_request"))
        return real_serve(*args, **kwargs)

    serve._vlmpose_guarded = True  # type: ignore[attr-defined]
    ws_server.serve = serve  # type: ignore[misc, assignment]  # a function in place of the class
