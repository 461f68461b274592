"""The gate of the 3D view: the public 3D-view port, in front of the internal viser server.

viser has no hook to check ``Host``/``Origin`` on its own listener, so it listens where no
browser can reach it (127.0.0.1, a Fetch-standard blocked port:
``server.view.viser_server``) and this small ASGI app, under its own ``uvicorn.Server``
on its own thread and event loop, serves the 3D-view port (``viser_port``, 8080 by default) instead:

- **Host** and **Origin** are checked with the console's :class:`HostPolicy` (the same list
  as the API's): a wrong ``Host`` is refused with 421 over HTTP, and a wrong ``Host`` or
  ``Origin`` on a websocket handshake is closed with 1008 before it is accepted (uvicorn
  answers the handshake with 403). An HTTP request with a foreign ``Origin`` gets 403.
- **Token** (when ``MYOHAND_TOKEN`` is set): the frame must hold a view session, obtained by
  redeeming a single-use ticket (``/?ticket=T``, :mod:`server.security.tickets`) for an
  ``HttpOnly; SameSite=Strict`` cookie; without it: 401 over HTTP, 1008 on the websocket.
- **The page** is viser's own client build, served from the installed package
  (``viser/client/build``) by this app: the very files viser would serve, without a hop to
  viser's HTTP handler; only ``GET``/``HEAD``.
- **The websocket** is bridged to the internal viser, forwarding the ``viser-v<version>``
  subprotocol. Server→client messages pass unchanged. Client→server messages are capped at
  :data:`MAX_CLIENT_MESSAGE_BYTES` (beyond: close 1009), decoded (viser's wire format from
  the browser is one msgpack map per message with its class name in ``"type"``) and only
  what a read-only view needs is forwarded: ``ViewerCameraMessage`` (each viewer's own
  camera), strictly typed, at most :data:`MAX_CLIENT_MESSAGES_PER_S` a second. Everything
  else is dropped and counted: GUI updates (the panel is display-only; viewers cannot change
  what other viewers see), share-URL requests, uploads, clicks, render responses.
- **Headers**: ``Content-Security-Policy: frame-ancestors`` the console page's origins,
  ``X-Content-Type-Options: nosniff``, ``Referrer-Policy: no-referrer`` on every answer.
- At most :data:`MAX_VIEWERS` websockets at once (beyond: close 1013).
"""

from __future__ import annotations

import asyncio
import contextlib
import errno
import http
import logging
import socket
import threading
import time
from collections.abc import Callable, Sequence
from http.cookies import SimpleCookie
from pathlib import Path
from typing import Any, Literal
from urllib.parse import parse_qs

import msgspec
import uvicorn
import viser
import websockets
import websockets.asyncio.client
from starlette.exceptions import HTTPException
from starlette.staticfiles import StaticFiles
from starlette.types import ASGIApp, Message, Receive, Scope, Send
from starlette.websockets import WebSocket, WebSocketDisconnect

from server.security.hosts import HostPolicy
from server.security.tickets import SESSION_COOKIE, ViewTickets
from server.view.viser_server import ScenePortInUseError

__all__ = [
    "ALLOWED_CLIENT_MESSAGES",
    "MAX_CLIENT_MESSAGES_PER_S",
    "MAX_CLIENT_MESSAGE_BYTES",
    "MAX_VIEWERS",
    "VIEWER_BUILD_DIR",
    "ViewGate",
    "ViewGateApp",
    "client_message_allowed",
]

logger = logging.getLogger(__name__)

VIEWER_BUILD_DIR = Path(viser.__file__).resolve().parent / "client" / "build"
"""viser's client build in the installed package (what viser itself serves)."""

MAX_CLIENT_MESSAGE_BYTES = 64 * 1024
"""Largest client→server websocket message (viser accepts 50 MB); a camera pose is ~200 B."""

MAX_CLIENT_MESSAGES_PER_S = 120.0
"""Forwarded client messages per second and viewer (a dragged camera sends ~60); the rest
are dropped (a burst of twice that passes)."""

MAX_VIEWERS = 16
"""Websockets bridged at once."""

ALLOWED_CLIENT_MESSAGES = frozenset({"ViewerCameraMessage"})
"""Client→server viser messages forwarded; every other type is dropped."""

_UPSTREAM_MAX_BYTES = 64 * 1024 * 1024
_START_TIMEOUT_S = 10.0
_STOP_TIMEOUT_S = 5.0


class _Kind(msgspec.Struct):
    type: str


class _Camera(msgspec.Struct, forbid_unknown_fields=True):
    """``viser._messages.ViewerCameraMessage`` on the wire (every field, strictly typed)."""

    type: Literal["ViewerCameraMessage"]
    wxyz: tuple[float, float, float, float]
    position: tuple[float, float, float]
    fov: float
    near: float
    far: float
    image_height: int
    image_width: int
    look_at: tuple[float, float, float]
    up_direction: tuple[float, float, float]


_KIND_DECODER = msgspec.msgpack.Decoder(_Kind)
_CAMERA_DECODER = msgspec.msgpack.Decoder(_Camera)


def client_message_allowed(raw: bytes) -> str | None:
    """``None`` if the client message ``raw`` may reach viser, else why it may not
    (its type name, or ``"malformed"``)."""
    try:
        kind = _KIND_DECODER.decode(raw).type
    except (msgspec.DecodeError, msgspec.ValidationError):
        return "malformed"
    if kind not in ALLOWED_CLIENT_MESSAGES:
        return kind[:64]
    try:
        _CAMERA_DECODER.decode(raw)
    except (msgspec.DecodeError, msgspec.ValidationError):
        return f"malformed {kind}"
    return None


class _Bucket:
    """Token bucket: ``rate`` per second, bursts of ``2 * rate``."""

    def __init__(self, rate: float, clock: Callable[[], float] = time.monotonic) -> None:
        self._rate = rate
        self._capacity = 2.0 * rate
        self._level = self._capacity
        self._clock = clock
        self._last = clock()

    def take(self) -> bool:
        now = self._clock()
        self._level = min(self._capacity, self._level + (now - self._last) * self._rate)
        self._last = now
        if self._level < 1.0:
            return False
        self._level -= 1.0
        return True


def _header(scope: Scope, name: bytes) -> str | None:
    values = [bytes(v).decode("latin-1") for k, v in scope.get("headers", ()) if k == name]
    if name == b"host" and len(values) != 1:
        return None  # two Host headers name no console (the API's gate reads them alike)
    return values[0] if values else None


def _session_cookie(scope: Scope) -> str | None:
    raw = _header(scope, b"cookie")
    if not raw or len(raw) > 8192:
        return None
    cookie: SimpleCookie = SimpleCookie()
    try:
        cookie.load(raw)
    except Exception:  # http.cookies raises CookieError on garbage
        return None
    morsel = cookie.get(SESSION_COOKIE)
    return morsel.value if morsel is not None else None


class ViewGateApp:
    """The ASGI app of the gate (see the module docstring).

    Parameters
    ----------
    upstream_port : int
        The internal viser port on 127.0.0.1.
    hosts : HostPolicy
        The console's allowed hosts and origins.
    frame_ancestors : sequence of str
        Origins allowed to embed the view (the console page's).
    token_required : callable
        Whether a view session is needed now (a token is configured).
    tickets : ViewTickets
        Where tickets are redeemed and sessions checked.
    """

    def __init__(
        self,
        *,
        upstream_port: int,
        hosts: HostPolicy,
        frame_ancestors: Sequence[str],
        token_required: Callable[[], bool],
        tickets: ViewTickets,
        max_message_bytes: int = MAX_CLIENT_MESSAGE_BYTES,
        max_viewers: int = MAX_VIEWERS,
        client_rate_hz: float = MAX_CLIENT_MESSAGES_PER_S,
    ) -> None:
        self.upstream_port = upstream_port
        self._hosts = hosts
        self._token_required = token_required
        self._tickets = tickets
        self._max_message_bytes = max_message_bytes
        self._max_viewers = max_viewers
        self._client_rate_hz = client_rate_hz
        ancestors = " ".join(frame_ancestors) or "'self'"
        self._headers: list[tuple[bytes, bytes]] = [
            (b"content-security-policy", f"frame-ancestors {ancestors}".encode("latin-1")),
            (b"x-content-type-options", b"nosniff"),
            (b"referrer-policy", b"no-referrer"),
        ]
        # Not gzipped: viser's page is one 0.8 MB file that is compressed inside already
        # (gzip saves 18 %) and compressing it would hold the gate's loop ~40 ms per load.
        self._static: ASGIApp = StaticFiles(directory=VIEWER_BUILD_DIR, html=True)
        self._logged_s: dict[str, float] = {}
        self.viewers = 0
        self.counts: dict[str, int] = {
            "refused_host": 0,
            "refused_origin": 0,
            "refused_session": 0,
            "refused_full": 0,
            "tickets_redeemed": 0,
            "oversize_closed": 0,
            "forwarded": 0,
            "dropped": 0,
        }
        self.dropped_types: dict[str, int] = {}

    # -- ASGI ------------------------------------------------------------------------------

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "http":
            await self._http(scope, receive, self._with_headers(send))
        elif scope["type"] == "websocket":
            await self._websocket(scope, receive, self._with_headers(send))

    def _with_headers(self, send: Send) -> Send:
        async def wrapped(message: Message) -> None:
            if message["type"] in ("http.response.start", "websocket.accept"):
                headers = [(k, v) for k, v in message.get("headers", ()) if k.lower() != b"server"]
                message = {**message, "headers": headers + self._headers}
            await send(message)

        return wrapped

    def _refusal(self, scope: Scope) -> tuple[int, str] | None:
        """``(status, reason)`` if the request may not pass (before any session check)."""
        if not self._hosts.host_allowed(_header(scope, b"host")):
            self.counts["refused_host"] += 1
            return 421, "this host name is not one of the console's (MYOHAND_ALLOWED_HOSTS)"
        if not self._hosts.origin_allowed(_header(scope, b"origin")):
            self.counts["refused_origin"] += 1
            return 403, "this Origin may not use the 3D view (MYOHAND_ALLOWED_ORIGINS)"
        return None

    def _session_ok(self, scope: Scope) -> bool:
        if not self._token_required():
            return True
        if self._tickets.session_ok(_session_cookie(scope)):
            return True
        self.counts["refused_session"] += 1
        return False

    async def _http(self, scope: Scope, receive: Receive, send: Send) -> None:
        refusal = self._refusal(scope)
        if refusal is not None:
            self._log_refusal(refusal[1])
            await _plain(send, *refusal)
            return
        if scope["method"] not in ("GET", "HEAD"):
            await _plain(send, 405, "the 3D view is read-only", [(b"allow", b"GET, HEAD")])
            return
        query = parse_qs(bytes(scope.get("query_string", b"")).decode("latin-1"))
        if "ticket" in query:
            await self._redeem(query["ticket"][0], send)
            return
        if not self._session_ok(scope):
            await _plain(
                send, 401, "the 3D view needs a session: open it from the console page (ticket)"
            )
            return
        try:
            await self._static(scope, receive, send)
        except HTTPException as exc:  # no such file: a plain answer, not a traceback
            await _plain(send, exc.status_code, str(exc.detail))

    def _log_refusal(self, reason: str) -> None:
        """One warning a second at most per reason (a page can make thousands of requests)."""
        now = time.monotonic()
        if now - self._logged_s.get(reason, -1e9) >= 1.0:
            self._logged_s[reason] = now
            logger.warning("3D view: refused: %s", reason)

    async def _redeem(self, ticket: str, send: Send) -> None:
        session = self._tickets.redeem(ticket)
        if session is None:
            if self._token_required():
                self.counts["refused_session"] += 1
                await _plain(send, 401, "this ticket is unknown, expired or already used")
                return
            await _redirect(send, [])  # no token: a stale ticket is harmless
            return
        self.counts["tickets_redeemed"] += 1
        cookie = f"{SESSION_COOKIE}={session}; Path=/; HttpOnly; SameSite=Strict"
        await _redirect(send, [(b"set-cookie", cookie.encode("latin-1"))])

    async def _websocket(self, scope: Scope, receive: Receive, send: Send) -> None:
        ws = WebSocket(scope, receive, send)
        refusal = self._refusal(scope)
        if refusal is None and not self._session_ok(scope):
            refusal = (401, "no view session")
        if refusal is not None:
            self._log_refusal(refusal[1])
            await ws.close(1008)  # before accept: the handshake is answered 403
            return
        offered = [p for p in scope.get("subprotocols", ()) if p.startswith("viser-v")]
        if not offered:
            await ws.close(1008)
            return
        if self.viewers >= self._max_viewers:
            self.counts["refused_full"] += 1
            await ws.accept(subprotocol=offered[0])
            await ws.close(1013, "too many viewers")
            return
        self.viewers += 1
        try:
            await self._bridge(ws, offered[0])
        finally:
            self.viewers -= 1

    async def _bridge(self, ws: WebSocket, subprotocol: str) -> None:
        try:
            upstream = await websockets.asyncio.client.connect(
                f"ws://127.0.0.1:{self.upstream_port}/",
                subprotocols=[websockets.Subprotocol(subprotocol)],
                compression=None,
                max_size=_UPSTREAM_MAX_BYTES,
                open_timeout=5.0,
                ping_interval=None,
                user_agent_header=None,
            )
        except (OSError, websockets.WebSocketException, TimeoutError) as exc:
            logger.warning("3D view: the internal viser did not answer: %s", exc)
            await ws.close(1011)
            return
        try:
            await ws.accept(subprotocol=upstream.subprotocol)
            down = asyncio.create_task(self._down(upstream, ws))
            up = asyncio.create_task(self._up(ws, upstream))
            done, pending = await asyncio.wait({down, up}, return_when=asyncio.FIRST_COMPLETED)
            for task in pending:
                task.cancel()
            await asyncio.gather(*pending, return_exceptions=True)
            code, reason = 1000, ""
            for task in done:
                if not task.cancelled() and task.exception() is None and task.result():
                    code, reason = task.result()
            with contextlib.suppress(Exception):
                await ws.close(code, reason)
        finally:
            await upstream.close()

    async def _down(
        self, upstream: websockets.asyncio.client.ClientConnection, ws: WebSocket
    ) -> tuple[int, str]:
        """viser → browser, unchanged; the close code to give the browser when viser closes."""
        try:
            async for message in upstream:
                if isinstance(message, bytes):
                    await ws.send_bytes(message)
                else:
                    await ws.send_text(message)
        except websockets.ConnectionClosed:
            pass
        code = upstream.close_code
        if code is not None and code not in (1005, 1006, 1015):
            return code, upstream.close_reason or ""
        return 1011, "the 3D view's server closed"

    async def _up(
        self, ws: WebSocket, upstream: websockets.asyncio.client.ClientConnection
    ) -> tuple[int, str]:
        """browser → viser, filtered; the close code to give the browser."""
        bucket = _Bucket(self._client_rate_hz)
        while True:
            try:
                message = await ws.receive()
            except WebSocketDisconnect:
                return 1000, ""
            if message["type"] == "websocket.disconnect":
                return 1000, ""
            raw = message.get("bytes")
            if raw is None:
                text = message.get("text") or ""
                raw_len = len(text.encode())
                why: str | None = "text"
            else:
                raw_len = len(raw)
                why = None
            if raw_len > self._max_message_bytes:
                self.counts["oversize_closed"] += 1
                logger.warning("3D view: closed a viewer that sent %d bytes", raw_len)
                return 1009, "message too big"
            if raw is not None and why is None:
                why = client_message_allowed(raw)
            if why is None and not bucket.take():
                why = "rate"
            if why is not None:
                self.counts["dropped"] += 1
                self.dropped_types[why] = self.dropped_types.get(why, 0) + 1
                if self.counts["dropped"] in (1, 10, 100) or self.counts["dropped"] % 1000 == 0:
                    logger.info(
                        "3D view: dropped client messages (%d so far; this one: %s)",
                        self.counts["dropped"],
                        why,
                    )
                continue
            self.counts["forwarded"] += 1
            assert raw is not None
            try:
                await upstream.send(raw)
            except websockets.ConnectionClosed:
                return 1011, "the 3D view's server closed"


async def _plain(
    send: Send, status: int, text: str, headers: list[tuple[bytes, bytes]] | None = None
) -> None:
    body = f"{status} {http.HTTPStatus(status).phrase}: {text}\n".encode()
    await send(
        {
            "type": "http.response.start",
            "status": status,
            "headers": [
                (b"content-type", b"text/plain; charset=utf-8"),
                (b"content-length", str(len(body)).encode()),
                (b"cache-control", b"no-store"),
                *(headers or []),
            ],
        }
    )
    await send({"type": "http.response.body", "body": body})


async def _redirect(send: Send, headers: list[tuple[bytes, bytes]]) -> None:
    await send(
        {
            "type": "http.response.start",
            "status": 303,
            "headers": [
                (b"location", b"/"),
                (b"content-length", b"0"),
                (b"cache-control", b"no-store"),
                *headers,
            ],
        }
    )
    await send({"type": "http.response.body", "body": b""})


class ViewGate:
    """:class:`ViewGateApp` served on ``host:port`` by uvicorn on its own thread and loop.

    ``start()`` binds the port (raising ``server.view.viser_server.ScenePortInUseError`` if
    taken) and returns once uvicorn serves; ``stop()`` closes the websockets and frees the
    port. Both are idempotent.
    """

    def __init__(self, app: ViewGateApp, host: str, port: int) -> None:
        self.app = app
        self._host = host
        self._requested_port = port
        self._port = port
        self._server: uvicorn.Server | None = None
        self._thread: threading.Thread | None = None
        self._sock: socket.socket | None = None

    @property
    def port(self) -> int:
        """The bound port while running, else the requested one."""
        return self._port

    @property
    def running(self) -> bool:
        thread = self._thread
        return thread is not None and thread.is_alive()

    def start(self) -> None:
        if self._server is not None:
            return
        sock = _bind(self._host, self._requested_port)
        self._port = int(sock.getsockname()[1])
        config = uvicorn.Config(
            self.app,
            # The console's logging as it is: uvicorn would empty the shared "uvicorn.access"
            # logger for access_log=False (the API's access log with it); the ticket in a
            # first request's query is blanked by the handlers' filter (server.security.redact).
            log_config=None,
            access_log=True,
            lifespan="off",
            ws="websockets-sansio",
            ws_max_size=self.app._max_message_bytes,
            ws_per_message_deflate=False,
            ws_ping_interval=20.0,
            ws_ping_timeout=20.0,
            timeout_graceful_shutdown=2,
            server_header=False,
        )
        server = uvicorn.Server(config)
        thread = threading.Thread(
            target=lambda: asyncio.run(server.serve(sockets=[sock])),
            name="myohand-view-gate",
            daemon=True,
        )
        self._server, self._thread, self._sock = server, thread, sock
        thread.start()
        deadline = time.monotonic() + _START_TIMEOUT_S
        while not server.started:
            if not thread.is_alive() or time.monotonic() > deadline:
                self.stop()
                raise RuntimeError("the 3D view's gate did not start")
            time.sleep(0.01)
        logger.info("3D view gate on http://%s:%d/", self._host, self._port)

    def stop(self) -> None:
        server, thread = self._server, self._thread
        self._server, self._thread = None, None
        if server is None or thread is None:
            return
        server.should_exit = True
        thread.join(_STOP_TIMEOUT_S)
        if thread.is_alive():
            server.force_exit = True
            thread.join(_STOP_TIMEOUT_S)
        sock = self._sock
        if sock is not None:
            sock.close()
            self._sock = None
        if thread.is_alive():
            logger.warning("3D view gate did not stop within %.0f s", 2 * _STOP_TIMEOUT_S)
        else:
            logger.info("3D view gate stopped")

    def stats(self) -> dict[str, Any]:
        return {
            "viewers": self.app.viewers,
            **self.app.counts,
            "dropped_types": dict(self.app.dropped_types),
        }


def _bind(host: str, port: int) -> socket.socket:
    """A listening socket on ``host:port`` (SO_REUSEADDR, as uvicorn binds)."""
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
    except socket.gaierror as exc:
        raise OSError(f"3D view host {host!r} does not resolve: {exc}") from exc
    family, socktype, proto, _, address = infos[0]
    sock = socket.socket(family, socktype, proto)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    if family == socket.AF_INET6 and host in ("::", ""):
        sock.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_V6ONLY, 0)
    try:
        sock.bind(address)
        sock.listen(128)
    except OSError as exc:
        sock.close()
        if exc.errno == errno.EADDRINUSE:
            raise ScenePortInUseError(
                errno.EADDRINUSE, f"3D view port {host}:{port} is already in use"
            ) from exc
        raise
    sock.set_inheritable(True)
    return sock
