"""The ASGI middleware that applies :class:`~server.security.gate.Security` to every HTTP
request and websocket handshake, before any route runs, and adds the browser-facing
security headers to every response.

HTTP, in order: header bounds (431), Host and Origin (421 / 403), token (401), for state
changes rate and lease (429 / 403 / 409), body size (413) and JSON depth (400); then the
app, its responses carrying ``Content-Security-Policy``, ``X-Frame-Options``,
``X-Content-Type-Options`` and ``Referrer-Policy``. Websocket: the same header, Host, Origin
and token checks refuse the handshake with an HTTP answer (uvicorn's websocket denial
response; without it a close, which the client sees as 403); beyond the connection caps the
socket is accepted and closed at once with 1013 ("try again later").
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable
from typing import Any

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from server.security.gate import LEASE_HEADER, SAFE_METHODS, Security, peer_key
from server.security.leases import Refusal
from server.security.limits import MAX_JSON_DEPTH, headers_problem, json_depth
from server.security.token import WS_SUBPROTOCOL, offered_subprotocols, presented_token

DOCS_PATHS = ("/docs", "/redoc")
"""FastAPI's documentation pages load their scripts from a CDN: they get only
``frame-ancestors`` (a stricter policy would blank them)."""


def _headers(scope: Scope) -> dict[str, str]:
    """The request's headers by lower-case name; ``host`` only when there is exactly one (a
    request with two is refused as naming no console: the two ports must not each pick one)."""
    raw = scope.get("headers", ())
    out = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in raw}
    if sum(1 for k, _ in raw if k.lower() == b"host") != 1:
        out.pop("host", None)
    return out


def content_security_policy(frame_origins: Iterable[str]) -> str:
    """The console page's policy: its own scripts, styles and connections; frames only
    from the 3D view's ``frame_origins``; framed only by itself."""
    frames = " ".join(frame_origins) or "'none'"
    return "; ".join(
        (
            "default-src 'self'",
            "script-src 'self'",
            "style-src 'self' 'unsafe-inline'",
            "img-src 'self' data: blob:",
            "connect-src 'self'",
            f"frame-src {frames}",
            "frame-ancestors 'self'",
            "base-uri 'none'",
            "form-action 'self'",
            "object-src 'none'",
        )
    )


def security_headers(path: str, frame_origins: Iterable[str]) -> list[tuple[bytes, bytes]]:
    """The headers every HTTP response of the console carries."""
    csp = (
        "frame-ancestors 'self'"
        if path.startswith(DOCS_PATHS)
        else content_security_policy(frame_origins)
    )
    return [
        (b"content-security-policy", csp.encode("latin-1")),
        (b"x-frame-options", b"SAMEORIGIN"),
        (b"x-content-type-options", b"nosniff"),
        (b"referrer-policy", b"no-referrer"),
    ]


def _error_body(refusal: Refusal) -> bytes:
    return json.dumps({"detail": refusal.reason, "code": refusal.code}).encode()


def _refusal_headers(refusal: Refusal, body: bytes) -> list[tuple[bytes, bytes]]:
    headers = [(b"content-type", b"application/json"), (b"content-length", b"%d" % len(body))]
    if refusal.status == 401:
        headers.append((b"www-authenticate", b"Bearer"))
    if refusal.retry_after_s is not None:
        headers.append((b"retry-after", str(max(1, math.ceil(refusal.retry_after_s))).encode()))
    return headers


async def send_refusal(send: Send, refusal: Refusal, extra: list[tuple[bytes, bytes]]) -> None:
    """An HTTP answer for ``refusal`` (JSON ``{"detail", "code"}``)."""
    body = _error_body(refusal)
    headers = _refusal_headers(refusal, body) + extra
    await send({"type": "http.response.start", "status": refusal.status, "headers": headers})
    await send({"type": "http.response.body", "body": body})


async def deny_websocket(scope: Scope, receive: Receive, send: Send, refusal: Refusal) -> None:
    """Refuse a websocket handshake: an HTTP answer where the server supports it, else a
    close before accepting (the client sees 403)."""
    message = await receive()
    if message["type"] != "websocket.connect":
        return
    if "websocket.http.response" in scope.get("extensions", {}):
        body = _error_body(refusal)
        await send(
            {
                "type": "websocket.http.response.start",
                "status": refusal.status,
                "headers": _refusal_headers(refusal, body),
            }
        )
        await send({"type": "websocket.http.response.body", "body": body})
        return
    await send({"type": "websocket.close", "code": 1008, "reason": refusal.code})


async def close_websocket(scope: Scope, receive: Receive, send: Send, code: int, why: str) -> None:
    """Accept the handshake and close at once with ``code`` (a reason the client can read)."""
    message = await receive()
    if message["type"] != "websocket.connect":
        return
    accept: dict[str, Any] = {"type": "websocket.accept"}
    if WS_SUBPROTOCOL in offered_subprotocols(_headers(scope)):
        accept["subprotocol"] = WS_SUBPROTOCOL
    await send(accept)
    await send({"type": "websocket.close", "code": code, "reason": why[:120]})


class SecurityMiddleware:
    """Pure ASGI middleware applying :class:`Security` (see the module docstring).

    The security object is found on ``scope["app"].state.security`` when not given (so tests
    may swap it); ``frame_origins`` are the 3D view's origins the page may embed.
    """

    def __init__(
        self, app: ASGIApp, security: Security | None = None, frame_origins: Iterable[str] = ()
    ) -> None:
        self.app = app
        self.security = security
        self.frame_origins = tuple(frame_origins)

    def _security(self, scope: Scope) -> Security | None:
        if self.security is not None:
            return self.security
        app = scope.get("app")
        return getattr(getattr(app, "state", None), "security", None)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        security = self._security(scope)
        if security is None or scope["type"] not in ("http", "websocket"):
            await self.app(scope, receive, send)
            return
        _bind_console_events(security, scope)
        if scope["type"] == "websocket":
            await self._websocket(security, scope, receive, send)
        else:
            await self._http(security, scope, receive, send)

    async def _websocket(
        self, security: Security, scope: Scope, receive: Receive, send: Send
    ) -> None:
        raw = list(scope.get("headers", ()))
        problem = headers_problem(raw)
        if problem is not None:
            security.count("headers")
            await deny_websocket(scope, receive, send, Refusal(431, "headers", problem))
            return
        headers = _headers(scope)
        path: str = scope["path"]
        refusal = security.check_host(headers.get("host"), headers.get("origin"))
        client = scope.get("client")
        client_host = client[0] if client else None
        if refusal is None:
            query_token = _query_value(scope, "token")
            refusal = security.check_token(path, presented_token(headers, query_token), client_host)
        if refusal is not None:
            await deny_websocket(scope, receive, send, refusal)
            return
        peer = peer_key(client_host)
        full = security.connections.acquire(peer)
        if full is not None:
            security.count("connections")
            await close_websocket(scope, receive, send, 1013, full)
            return
        try:
            await self.app(scope, receive, send)
        finally:
            security.connections.release(peer)

    async def _http(self, security: Security, scope: Scope, receive: Receive, send: Send) -> None:
        path: str = scope["path"]
        extra = security_headers(path, self.frame_origins)
        raw = list(scope.get("headers", ()))
        problem = headers_problem(raw)
        if problem is not None:
            security.count("headers")
            await send_refusal(send, Refusal(431, "headers", problem), extra)
            return
        headers = _headers(scope)
        origin = headers.get("origin")
        refusal = security.check_host(headers.get("host"), origin)
        client = scope.get("client")
        client_host = client[0] if client else None
        if refusal is None:
            refusal = security.check_token(path, presented_token(headers), client_host)
        method = scope["method"].upper()
        if refusal is None and method not in SAFE_METHODS:
            refusal = security.check_command(
                path=path,
                client_host=client_host,
                lease_id=headers.get(LEASE_HEADER) or None,
                origin=origin,
            )
        if refusal is not None:
            await send_refusal(send, refusal, extra)
            return

        limit = security.body_limit(method, path)
        too_large = Refusal(413, "too_large", f"request body larger than {limit} bytes")
        declared = headers.get("content-length")
        if declared is not None and declared.isdigit() and int(declared) > limit:
            security.count(too_large.code)
            await send_refusal(send, too_large, extra)
            return
        # Read the whole (bounded) body first so a streamed oversize or over-deep body is
        # refused before any handler runs, then replay it.
        chunks: list[bytes] = []
        size = 0
        while True:
            message = await receive()
            if message["type"] != "http.request":
                await self.app(scope, _replay([message], receive), _with_headers(send, extra))
                return
            body = message.get("body", b"")
            size += len(body)
            if size > limit:
                security.count(too_large.code)
                await send_refusal(send, too_large, extra)
                return
            chunks.append(body)
            if not message.get("more_body", False):
                break
        data = b"".join(chunks)
        if data and json_depth(data) > MAX_JSON_DEPTH:
            security.count("too_deep")
            refusal = Refusal(400, "too_deep", f"JSON nested deeper than {MAX_JSON_DEPTH} levels")
            await send_refusal(send, refusal, extra)
            return
        replay: Message = {"type": "http.request", "body": data, "more_body": False}
        await self.app(scope, _replay([replay], receive), _with_headers(send, extra))


def _query_value(scope: Scope, key: str) -> str | None:
    from urllib.parse import parse_qs

    raw = scope.get("query_string", b"")
    values = parse_qs(raw.decode("latin-1")).get(key) if raw else None
    return values[0] if values else None


def _with_headers(send: Send, extra: list[tuple[bytes, bytes]]) -> Send:
    async def sending(message: Message) -> None:
        if message["type"] == "http.response.start":
            present = {k.lower() for k, _ in message.get("headers", ())}
            added = [(k, v) for k, v in extra if k not in present]
            message = {**message, "headers": [*message.get("headers", ()), *added]}
        await send(message)

    return sending


def _bind_console_events(security: Security, scope: Scope) -> None:
    """Send lease events to the running console's bus (found on ``app.state.ctx``).

    Done per request (an identity check) so no lifespan wiring is needed and a restarted
    console is picked up.
    """
    ctx = getattr(getattr(scope.get("app"), "state", None), "ctx", None)
    events = getattr(getattr(ctx, "console", None), "events", None)
    publish = getattr(events, "publish", None)
    if publish is not None and security.leases.publish != publish:
        security.bind_events(publish)


def _replay(messages: list[Message], receive: Receive) -> Receive:
    pending = list(messages)

    async def replayed() -> Message:
        if pending:
            return pending.pop(0)
        return await receive()

    return replayed
