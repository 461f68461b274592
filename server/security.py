"""Who may change what: bearer token, operator lease, Origin checks, body and rate limits.

Policy (``docs/RELIABILITY.md`` restates it for operators):

- **Token.** With a token configured (``MYOHAND_TOKEN``), every state-changing request
  (``POST``/``PUT``/``PATCH``/``DELETE``) needs ``Authorization: Bearer <token>``
  (constant-time compare), else 401. Reads (``GET``, ``/ws/telemetry`` without commands,
  ``/metrics``) stay open so that observers, health checks and scrapers need no secret.
  :func:`check_bind_allowed` refuses a non-loopback address without a token.
- **Operator lease.** One operator at a time holds a lease (``POST /api/operator/lease``
  ``{"client_id"}`` -> ``{"lease_id", "expires_s"}``), presented as the ``X-Myohand-Lease``
  header (websocket: ``?lease=`` or a ``{"type": "lease", "lease_id"}`` message). Any
  authorised request that carries it renews it (activity is the heartbeat; ``PUT
  /api/operator/lease`` renews explicitly); it expires ``lease_ttl_s`` after the last one.
  ``POST /api/operator/takeover`` moves it to a new client at once and publishes a
  ``lease`` event (the previous holder's page sees it on ``/ws/telemetry``; its next request
  gets 409 naming the new holder). Everyone else is an observer: while a lease is held,
  their state changes get **409** with the holder's name. When nobody holds the lease,
  ``lease_mode`` decides: ``"remote"`` (default) lets a loopback client act as the operator
  implicitly (scripts and the shared contract checks on localhost need no lease) and
  refuses other clients with **403** until they take the lease; ``"always"`` requires the
  lease from everyone; ``"never"`` lets any authorised client act while the lease is free.
- **E-stop is never gated by the lease**: an observer who sees danger may stop the hand
  (it still needs the token when one is set). Releasing a stop (``/api/reset``) needs the lease.
- **Origin.** A browser request that changes state, or opens a websocket, must come from the
  same host:port or a configured origin (``allowed_origins``), else 403 (websocket: refused
  before the handshake). Clients that send no ``Origin`` (scripts) are not browsers and pass.
  CORS stays closed unless origins are configured (``server.app`` adds ``CORSMiddleware``
  only then).
- **Limits.** Request bodies above ``max_body_bytes`` (64 KiB; ``POST /api/trials`` up to
  ``max_trial_body_bytes``, 1 MiB) get 413. State-changing requests are rate limited per
  client (lease, else address): ``commands_per_s`` sustained (100/s), ``commands_burst``
  (200) at once, else 429 with ``Retry-After``.

Everything runs on the event loop or FastAPI's thread pool; nothing here touches the control
thread. Refusals are counted by reason (``/metrics``) and logged at most once a second each.
"""

from __future__ import annotations

import hmac
import ipaddress
import logging
import math
import secrets
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from typing import Annotated, Any, Literal
from urllib.parse import parse_qs, urlsplit

from fastapi import APIRouter, FastAPI, Header, HTTPException, Request, Response, status
from pydantic import BaseModel, ConfigDict, Field
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from server.ratelimit import RateLimit, RateLimiter

logger = logging.getLogger(__name__)

LEASE_HEADER = "x-myohand-lease"
"""Request header that carries the operator lease id."""
SAFE_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})
OPERATOR_PREFIX = "/api/operator"
UNGATED_PATHS = frozenset({"/api/estop"})
"""State changes any authorised client may make, lease or not (stopping is always allowed)."""
TRIAL_PATHS = frozenset({"/api/trials"})
"""Paths whose POST bodies may be as large as ``max_trial_body_bytes``."""

LeaseMode = Literal["remote", "always", "never"]


# ---------------------------------------------------------------------------- bind check
class BindRefused(ValueError):
    """The server was asked to listen beyond this machine without a token."""


def is_loopback_host(host: str) -> bool:
    """Whether ``host`` (a bind address or a client address) is this machine only."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def check_bind_allowed(host: str, token: str | None) -> None:
    """Refuse to listen on a non-loopback ``host`` without a non-empty ``token``.

    Raises
    ------
    BindRefused
        With a message saying how to set the token.
    """
    if is_loopback_host(host):
        return
    if token is None or not token.strip():
        raise BindRefused(
            f"refusing to listen on {host!r} (beyond this machine) without a token: set "
            "MYOHAND_TOKEN (or --token) so that only token holders can move the hand"
        )


# ---------------------------------------------------------------------------- policy
@dataclass(frozen=True)
class SecurityPolicy:
    """What :class:`Security` enforces; validated at construction (errors name the field).

    Parameters
    ----------
    token : str or None
        Bearer token for state changes; ``None`` or empty: no token check.
    allowed_origins : tuple of str
        Origins (``scheme://host:port``) allowed besides the same host:port; ``"*"`` any.
    lease_mode : {"remote", "always", "never"}
        Who needs the lease while nobody holds it (see the module docstring).
    lease_ttl_s : float
        Lease lifetime after the last request that carried it, s (> 0).
    max_body_bytes, max_trial_body_bytes : int
        Largest request body, bytes (trial documents: the second).
    commands : RateLimit
        Per-client rate of state-changing requests.
    """

    token: str | None = None
    allowed_origins: tuple[str, ...] = ()
    lease_mode: LeaseMode = "remote"
    lease_ttl_s: float = 15.0
    max_body_bytes: int = 64 * 1024
    max_trial_body_bytes: int = 1 << 20
    commands: RateLimit = field(default_factory=RateLimit)

    def __post_init__(self) -> None:
        if self.lease_mode not in ("remote", "always", "never"):
            raise ValueError(
                f"lease_mode must be 'remote', 'always' or 'never', got {self.lease_mode!r}"
            )
        ttl = self.lease_ttl_s
        if isinstance(ttl, bool) or not isinstance(ttl, int | float) or not math.isfinite(ttl):
            raise ValueError(f"lease_ttl_s must be a finite number > 0, got {ttl!r}")
        if ttl <= 0:
            raise ValueError(f"lease_ttl_s must be > 0, got {ttl!r}")
        for name in ("max_body_bytes", "max_trial_body_bytes"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {value!r}")

    @property
    def token_required(self) -> bool:
        return bool(self.token)

    @classmethod
    def from_settings(cls, settings: Any) -> SecurityPolicy:
        """The policy from ``server.settings.Settings`` (fields it lacks keep the defaults)."""
        defaults = cls()
        rate = getattr(settings, "commands_per_s", defaults.commands.rate_per_s)
        burst = getattr(settings, "commands_burst", defaults.commands.burst)
        return cls(
            token=getattr(settings, "token", None) or None,
            allowed_origins=tuple(getattr(settings, "allowed_origins", ()) or ()),
            lease_mode=getattr(settings, "lease_mode", defaults.lease_mode),
            lease_ttl_s=getattr(settings, "lease_ttl_s", defaults.lease_ttl_s),
            max_body_bytes=getattr(settings, "max_body_bytes", defaults.max_body_bytes),
            max_trial_body_bytes=getattr(
                settings, "max_trial_body_bytes", defaults.max_trial_body_bytes
            ),
            commands=RateLimit(rate_per_s=rate, burst=burst),
        )


@dataclass(frozen=True)
class Refusal:
    """Why a request is refused: HTTP ``status``, a short ``code`` and a readable ``reason``."""

    status: int
    code: str
    reason: str
    retry_after_s: float | None = None


# ---------------------------------------------------------------------------- leases
@dataclass(frozen=True)
class Lease:
    """The operator lease: a secret id, the holder's label and its expiry (monotonic s)."""

    lease_id: str
    client_id: str
    acquired_s: float
    expires_s: float

    def remaining_s(self, now_s: float) -> float:
        return max(0.0, self.expires_s - now_s)


class LeaseError(Exception):
    """A lease request that cannot be granted; ``refusal`` has the status and the reason."""

    def __init__(self, refusal: Refusal) -> None:
        super().__init__(refusal.reason)
        self.refusal = refusal


class LeaseManager:
    """The single operator lease (thread safe; the clock is injected).

    Parameters
    ----------
    ttl_s : float
        Lifetime after the last renewal, s.
    clock : callable
        Monotonic seconds.
    publish : callable, optional
        Receives a ``lease`` event dict on every change (e.g. ``EventBus.publish``, so the
        websocket clients see take-overs); settable later as :attr:`publish`.
    """

    def __init__(
        self,
        ttl_s: float = 15.0,
        *,
        clock: Callable[[], float] = time.monotonic,
        publish: Callable[[dict[str, Any]], None] | None = None,
    ) -> None:
        self.ttl_s = float(ttl_s)
        self._clock = clock
        self.publish = publish
        self._lock = threading.Lock()
        self._lease: Lease | None = None
        # Why recent leases ended, so a stale id gets a precise 409 (bounded).
        self._ended: OrderedDict[str, str] = OrderedDict()
        self.takeovers = 0
        self.grants = 0

    # -------------------------------------------------------------- queries
    def now(self) -> float:
        """The lease clock, s."""
        return self._clock()

    def holder(self) -> Lease | None:
        """The live lease, or ``None`` (an expired one is ended here)."""
        with self._lock:
            return self._live(self._clock())

    def state(self, lease_id: str | None = None) -> dict[str, Any]:
        """JSON-ready: whether a lease is held, by whom, for how long; ``you`` for ``lease_id``."""
        now = self._clock()
        with self._lock:
            lease = self._live(now)
        return {
            "held": lease is not None,
            "client_id": lease.client_id if lease else None,
            "expires_s": round(lease.remaining_s(now), 3) if lease else None,
            "ttl_s": self.ttl_s,
            "you": "operator" if lease and _same(lease_id, lease.lease_id) else "observer",
        }

    # -------------------------------------------------------------- changes
    def acquire(self, client_id: str) -> Lease:
        """A new lease for ``client_id`` (renewed if it already holds one).

        Raises ``LeaseError`` (409) while another client holds it.
        """
        now = self._clock()
        with self._lock:
            lease = self._live(now)
            if lease is not None and lease.client_id != client_id:
                raise LeaseError(_held_by(lease, now))
            if lease is not None:
                lease = self._lease = _extend(lease, now, self.ttl_s)
                return lease
            lease = self._lease = self._new(client_id, now)
        self._emit("acquired", lease, None)
        return lease

    def takeover(self, client_id: str) -> tuple[Lease, Lease | None]:
        """Give the lease to ``client_id`` now; returns ``(new, previous or None)``."""
        now = self._clock()
        with self._lock:
            previous = self._live(now)
            if previous is not None and previous.client_id == client_id:
                lease = self._lease = _extend(previous, now, self.ttl_s)
                return lease, None
            lease = self._lease = self._new(client_id, now)
            if previous is not None:
                self._end(previous.lease_id, f"taken over by {client_id!r}")
                self.takeovers += 1
        self._emit("takeover" if previous else "acquired", lease, previous)
        return lease, previous

    def renew(self, lease_id: str | None) -> Lease:
        """Extend the lease ``lease_id`` (heartbeat); ``LeaseError`` (409) if it is not live."""
        now = self._clock()
        with self._lock:
            lease = self._live(now)
            if lease is None or not _same(lease_id, lease.lease_id):
                raise LeaseError(self._lost(lease_id, lease, now))
            lease = self._lease = _extend(lease, now, self.ttl_s)
            return lease

    def release(self, lease_id: str | None) -> Lease:
        """End the lease ``lease_id``; ``LeaseError`` (409) if it is not the live one."""
        now = self._clock()
        with self._lock:
            lease = self._live(now)
            if lease is None or not _same(lease_id, lease.lease_id):
                raise LeaseError(self._lost(lease_id, lease, now))
            self._lease = None
            self._end(lease.lease_id, "released")
        self._emit("released", lease, None)
        return lease

    def authorize(self, lease_id: str | None, *, implicit: bool) -> Refusal | None:
        """May a request with ``lease_id`` change state? Renews the lease when it may.

        ``implicit``: whether this client may act as the operator while nobody holds the
        lease (the policy's ``lease_mode`` and the client's address decide).
        """
        now = self._clock()
        with self._lock:
            lease = self._live(now)
            if lease is not None:
                if _same(lease_id, lease.lease_id):
                    self._lease = _extend(lease, now, self.ttl_s)
                    return None
                if lease_id:
                    return self._lost(lease_id, lease, now)
                return _held_by(lease, now)
            if lease_id:
                return self._lost(lease_id, None, now)
            if implicit:
                return None
            return Refusal(
                status.HTTP_403_FORBIDDEN,
                "observer",
                "observers cannot change state: take the operator lease first "
                '(POST /api/operator/lease {"client_id": ...}, then send X-Myohand-Lease)',
            )

    # -------------------------------------------------------------- internals (locked)
    def _new(self, client_id: str, now: float) -> Lease:
        self.grants += 1
        return Lease(secrets.token_urlsafe(18), client_id, now, now + self.ttl_s)

    def _live(self, now: float) -> Lease | None:
        lease = self._lease
        if lease is not None and now >= lease.expires_s:
            self._lease = None
            self._end(lease.lease_id, "expired")
            # Publishing takes no lock of ours; the bus only appends (never blocks).
            self._emit("expired", lease, None)
            return None
        return lease

    def _end(self, lease_id: str, why: str) -> None:
        self._ended[lease_id] = why
        while len(self._ended) > 64:
            self._ended.popitem(last=False)

    def _lost(self, lease_id: str | None, live: Lease | None, now: float) -> Refusal:
        why = None
        if lease_id:
            for old, reason in self._ended.items():
                if _same(lease_id, old):
                    why = reason
                    break
        held = f"; the lease is held by {live.client_id!r}" if live is not None else ""
        if why is None:
            text = "this is not the operator lease" if lease_id else "no lease was sent"
        else:
            text = f"your operator lease was {why}"
        return Refusal(
            status.HTTP_409_CONFLICT,
            "lease_lost",
            f"{text}{held}: take it again (POST /api/operator/lease or /api/operator/takeover)",
        )

    def _emit(self, change: str, lease: Lease, previous: Lease | None) -> None:
        """Publish a ``lease`` event: ``client_id`` holds it after the change (or None),
        ``previous_client_id`` held it before (or None)."""
        publish = self.publish
        if publish is None:
            return
        if change == "acquired":
            holder, before = lease.client_id, None
            message = f"{lease.client_id} is now the operator"
        elif change == "takeover":
            holder, before = lease.client_id, previous.client_id if previous else None
            message = f"{holder} took over the operator lease from {before}"
        else:
            holder, before = None, lease.client_id
            message = f"the operator lease of {before} was {change}"
        event = {
            "type": "event",
            "kind": "info",
            "cause": "lease",
            "change": change,
            "client_id": holder,
            "previous_client_id": before,
            "t_s": None,
            "message": message,
        }
        try:
            publish(event)
        except Exception:
            logger.exception("publishing the lease event failed")


def _same(presented: str | None, actual: str) -> bool:
    return presented is not None and hmac.compare_digest(presented.encode(), actual.encode())


def _extend(lease: Lease, now: float, ttl_s: float) -> Lease:
    return Lease(lease.lease_id, lease.client_id, lease.acquired_s, now + ttl_s)


def _held_by(lease: Lease, now: float) -> Refusal:
    return Refusal(
        status.HTTP_409_CONFLICT,
        "lease_held",
        f"the operator lease is held by {lease.client_id!r} (expires in "
        f"{lease.remaining_s(now):.1f} s unless renewed); observers cannot change state: "
        "POST /api/operator/takeover to take over",
    )


# ---------------------------------------------------------------------------- the gate
def bearer_token(value: str | None) -> str | None:
    """The token of an ``Authorization: Bearer TOKEN`` header value, else ``None``."""
    if not value:
        return None
    scheme, _, token = value.partition(" ")
    token = token.strip()
    return token if scheme.lower() == "bearer" and token else None


def origin_allowed(origin: str | None, host: str | None, allowed: Iterable[str]) -> bool:
    """No ``Origin`` (not a browser), the same host:port, or a configured origin."""
    if origin is None:
        return True
    allowed = tuple(allowed)
    if origin in allowed or "*" in allowed:
        return True
    if not host:
        return False
    return urlsplit(origin).netloc.lower() == host.lower()


class Security:
    """The gate every request passes: token, Origin, rate limit, lease; refusal counters.

    Parameters
    ----------
    policy : SecurityPolicy
        What to enforce.
    clock : callable
        Monotonic seconds (leases and rate limits).
    """

    def __init__(
        self, policy: SecurityPolicy, *, clock: Callable[[], float] = time.monotonic
    ) -> None:
        self.policy = policy
        self.leases = LeaseManager(policy.lease_ttl_s, clock=clock)
        self.limiter = RateLimiter(policy.commands, clock=clock)
        self.refusals: dict[str, int] = {}
        self._clock = clock
        self._logged_s: dict[str, float] = {}
        self._lock = threading.Lock()

    def bind_events(self, publish: Callable[[dict[str, Any]], None] | None) -> None:
        """Send lease changes to ``publish`` (``console.events.publish``); ``None`` detaches."""
        self.leases.publish = publish

    def token_ok(self, presented: str | None) -> bool:
        """Constant-time check of a presented token (always true without a token)."""
        token = self.policy.token
        if not token:
            return True
        return presented is not None and hmac.compare_digest(presented.encode(), token.encode())

    def implicit_operator(self, client_host: str | None) -> bool:
        """May this client act as the operator while nobody holds the lease?"""
        mode = self.policy.lease_mode
        if mode == "never":
            return True
        if mode == "always":
            return False
        return client_host is not None and is_loopback_host(client_host)

    def check_command(
        self,
        *,
        path: str,
        client_host: str | None,
        token: str | None,
        lease_id: str | None,
        origin: str | None = None,
        host: str | None = None,
    ) -> Refusal | None:
        """The refusal for a state change (REST or websocket command), or ``None``.

        ``path`` is the REST path (``/api/estop`` and ``/api/operator/...`` skip the lease
        check); websocket commands pass ``"ws:<type>"`` (``ws:estop`` skips it too).
        """
        if not origin_allowed(origin, host, self.policy.allowed_origins):
            return self._refuse(
                Refusal(status.HTTP_403_FORBIDDEN, "origin", f"origin {origin!r} is not allowed")
            )
        if not self.token_ok(token):
            return self._refuse(
                Refusal(
                    status.HTTP_401_UNAUTHORIZED,
                    "unauthorized",
                    "this request changes state: send 'Authorization: Bearer <token>'",
                )
            )
        key = f"lease:{lease_id}" if lease_id else f"addr:{client_host}"
        wait_s = self.limiter.check(key)
        if wait_s > 0.0:
            limit = self.policy.commands
            return self._refuse(
                Refusal(
                    status.HTTP_429_TOO_MANY_REQUESTS,
                    "rate_limited",
                    f"too many commands: at most {limit.rate_per_s:g}/s "
                    f"(bursts of {limit.burst}); retry in {wait_s:.3f} s",
                    retry_after_s=wait_s,
                )
            )
        if path.startswith(OPERATOR_PREFIX) or path in UNGATED_PATHS or path == "ws:estop":
            return None
        refusal = self.leases.authorize(lease_id, implicit=self.implicit_operator(client_host))
        return self._refuse(refusal) if refusal is not None else None

    def ws_command_error(self, websocket: Any, kind: str, lease_id: str | None) -> str | None:
        """For ``ws.py``: the reason a websocket command ``kind`` is refused, or ``None``.

        ``websocket`` is the Starlette ``WebSocket`` (its headers, query and client are read);
        ``lease_id`` what the client presented (``?lease=`` or a ``lease`` message).
        """
        headers = websocket.headers
        token = websocket.query_params.get("token") or bearer_token(headers.get("authorization"))
        client = websocket.client
        refusal = self.check_command(
            path=f"ws:{kind}",
            client_host=client.host if client is not None else None,
            token=token,
            lease_id=lease_id,
        )
        return None if refusal is None else f"{kind}: {refusal.reason}"

    def body_limit(self, method: str, path: str) -> int:
        """Largest body accepted for this request, bytes."""
        if method == "POST" and path.rstrip("/") in TRIAL_PATHS:
            return self.policy.max_trial_body_bytes
        return self.policy.max_body_bytes

    def count(self, code: str) -> None:
        """Count a refusal made elsewhere (e.g. an oversized body)."""
        with self._lock:
            self.refusals[code] = self.refusals.get(code, 0) + 1

    def stats(self) -> dict[str, Any]:
        lease = self.leases.state()
        return {
            "refusals": dict(self.refusals),
            "lease_held": lease["held"],
            "lease_client_id": lease["client_id"],
            "lease_takeovers": self.leases.takeovers,
            "lease_grants": self.leases.grants,
            "token_required": self.policy.token_required,
            "lease_mode": self.policy.lease_mode,
        }

    def _refuse(self, refusal: Refusal) -> Refusal:
        self.count(refusal.code)
        now = self._clock()
        if now - self._logged_s.get(refusal.code, -math.inf) >= 1.0:
            self._logged_s[refusal.code] = now
            logger.info("refused (%d %s): %s", refusal.status, refusal.code, refusal.reason)
        return refusal


# ---------------------------------------------------------------------------- ASGI middleware
def _headers(scope: Scope) -> dict[str, str]:
    return {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope.get("headers", ())}


def _error_body(refusal: Refusal) -> bytes:
    import json

    return json.dumps({"detail": refusal.reason, "code": refusal.code}).encode()


async def _send_refusal(send: Send, refusal: Refusal) -> None:
    body = _error_body(refusal)
    headers = [(b"content-type", b"application/json"), (b"content-length", b"%d" % len(body))]
    if refusal.status == status.HTTP_401_UNAUTHORIZED:
        headers.append((b"www-authenticate", b"Bearer"))
    if refusal.retry_after_s is not None:
        headers.append((b"retry-after", str(max(1, math.ceil(refusal.retry_after_s))).encode()))
    await send({"type": "http.response.start", "status": refusal.status, "headers": headers})
    await send({"type": "http.response.body", "body": body})


class SecurityMiddleware:
    """Pure ASGI middleware applying :class:`Security` to every HTTP request and websocket.

    HTTP: state-changing methods go through :meth:`Security.check_command`; every body is
    read (up to its limit) before the app sees it, 413 beyond. Websocket: the Origin check
    before the handshake (refused with 403). The security object is found on
    ``scope["app"].state.security`` when not given (so tests may swap it).
    """

    def __init__(self, app: ASGIApp, security: Security | None = None) -> None:
        self.app = app
        self.security = security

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
        headers = _headers(scope)
        if scope["type"] == "websocket":
            if not origin_allowed(
                headers.get("origin"), headers.get("host"), security.policy.allowed_origins
            ):
                security.count("origin")
                await send({"type": "websocket.close", "code": 1008, "reason": "origin"})
                return
            await self.app(scope, receive, send)
            return

        method = scope["method"].upper()
        path: str = scope["path"]
        if method not in SAFE_METHODS:
            client = scope.get("client")
            refusal = security.check_command(
                path=path,
                client_host=client[0] if client else None,
                token=bearer_token(headers.get("authorization")),
                lease_id=headers.get(LEASE_HEADER) or None,
                origin=headers.get("origin"),
                host=headers.get("host"),
            )
            if refusal is not None:
                await _send_refusal(send, refusal)
                return

        limit = security.body_limit(method, path)
        too_large = Refusal(
            413,
            "too_large",
            f"request body larger than {limit} bytes",
        )
        declared = headers.get("content-length")
        if declared is not None and declared.isdigit() and int(declared) > limit:
            security.count(too_large.code)
            await _send_refusal(send, too_large)
            return
        # Read the whole (bounded) body first so a streamed oversize body is refused before
        # any handler runs, then replay it.
        chunks: list[bytes] = []
        size = 0
        while True:
            message = await receive()
            if message["type"] != "http.request":
                await self.app(scope, _replay([message], receive), send)
                return
            body = message.get("body", b"")
            size += len(body)
            if size > limit:
                security.count(too_large.code)
                await _send_refusal(send, too_large)
                return
            chunks.append(body)
            if not message.get("more_body", False):
                break
        replay: Message = {"type": "http.request", "body": b"".join(chunks), "more_body": False}
        await self.app(scope, _replay([replay], receive), send)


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


# ---------------------------------------------------------------------------- routes
class LeaseRequest(BaseModel):
    """Body of ``POST /api/operator/lease`` and ``/api/operator/takeover``."""

    model_config = ConfigDict(extra="forbid")
    client_id: Annotated[
        str,
        Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.:@-]+$", examples=["page-1"]),
    ]


class LeaseReply(BaseModel):
    """A granted lease: send ``lease_id`` as ``X-Myohand-Lease``; renew within ``expires_s``."""

    lease_id: str
    client_id: str
    expires_s: float
    ttl_s: float
    previous_client_id: str | None = None


class OperatorState(BaseModel):
    """Who operates: ``held``, the holder's ``client_id``, ``expires_s``; ``you`` for the caller."""

    held: bool
    client_id: str | None
    expires_s: float | None
    ttl_s: float
    you: Literal["operator", "observer"]
    lease_mode: LeaseMode
    token_required: bool


_LEASE_RESPONSES: dict[int | str, dict[str, Any]] = {
    409: {"description": "the lease is held by another client, or yours was lost"},
}

router = APIRouter(prefix=OPERATOR_PREFIX, tags=["operator"])


def get_security(request: Request) -> Security:
    """The app's :class:`Security` (``app.state.security``); 503 if the app has none."""
    security = getattr(request.app.state, "security", None)
    if not isinstance(security, Security):
        raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE, "security is not configured")
    return security


LeaseHeader = Annotated[str | None, Header(alias="X-Myohand-Lease", max_length=128)]


def _reply(security: Security, lease: Lease, previous: Lease | None = None) -> LeaseReply:
    now = security.leases.now()
    return LeaseReply(
        lease_id=lease.lease_id,
        client_id=lease.client_id,
        expires_s=round(lease.remaining_s(now), 3),
        ttl_s=security.leases.ttl_s,
        previous_client_id=previous.client_id if previous else None,
    )


def _lease_call(fn: Callable[[], Any]) -> Any:
    try:
        return fn()
    except LeaseError as exc:
        raise HTTPException(exc.refusal.status, exc.refusal.reason) from exc


@router.get("", summary="Who holds the operator lease")
def operator_state(request: Request, x_myohand_lease: LeaseHeader = None) -> OperatorState:
    """The lease holder and, for the caller's ``X-Myohand-Lease``, ``operator`` or ``observer``."""
    security = get_security(request)
    return OperatorState(
        **security.leases.state(x_myohand_lease),
        lease_mode=security.policy.lease_mode,
        token_required=security.policy.token_required,
    )


@router.post("/lease", summary="Take the operator lease", responses=_LEASE_RESPONSES)
def acquire_lease(request: Request, body: LeaseRequest) -> LeaseReply:
    """Grant the lease to ``client_id`` (renew it if it already holds it); 409 if another does."""
    security = get_security(request)
    lease = _lease_call(lambda: security.leases.acquire(body.client_id))
    return _reply(security, lease)


@router.put("/lease", summary="Renew the operator lease (heartbeat)", responses=_LEASE_RESPONSES)
def renew_lease(request: Request, x_myohand_lease: LeaseHeader = None) -> LeaseReply:
    """Extend the lease named by ``X-Myohand-Lease``; 409 if it is no longer held."""
    security = get_security(request)
    lease = _lease_call(lambda: security.leases.renew(x_myohand_lease))
    return _reply(security, lease)


@router.delete(
    "/lease", status_code=204, summary="Give the operator lease up", responses=_LEASE_RESPONSES
)
def release_lease(request: Request, x_myohand_lease: LeaseHeader = None) -> Response:
    """End the lease named by ``X-Myohand-Lease``; 409 if it is not the live one."""
    security = get_security(request)
    _lease_call(lambda: security.leases.release(x_myohand_lease))
    return Response(status_code=204)


@router.post("/takeover", summary="Take the operator lease over")
def takeover_lease(request: Request, body: LeaseRequest) -> LeaseReply:
    """Move the lease to ``client_id`` now; the previous holder gets a ``lease`` event."""
    security = get_security(request)
    lease, previous = security.leases.takeover(body.client_id)
    return _reply(security, lease, previous)


# ---------------------------------------------------------------------------- wiring
SECURITY_RESPONSES: dict[str, dict[str, str]] = {
    "401": {"description": "a token is configured and the request did not send it"},
    "403": {"description": "observer without the lease, or a browser Origin not allowed"},
    "409": {"description": "the operator lease is held by another client, or was lost"},
    "413": {"description": "request body too large"},
    "429": {"description": "too many commands from this client"},
}
"""Answers :class:`SecurityMiddleware` may give to any state-changing request."""


def document_security_responses(app: FastAPI) -> None:
    """Add :data:`SECURITY_RESPONSES` to every state-changing operation of ``app.openapi()``."""
    original = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is not None:
            return app.openapi_schema
        schema = original()
        for item in schema.get("paths", {}).values():
            for method, operation in item.items():
                if method.upper() in SAFE_METHODS or not isinstance(operation, dict):
                    continue
                responses = operation.setdefault("responses", {})
                for code, spec in SECURITY_RESPONSES.items():
                    responses.setdefault(code, dict(spec))
                if "requestBody" in operation:
                    # FastAPI answers 400 to a body it cannot parse at all (not JSON text).
                    responses.setdefault("400", {"description": "the body could not be parsed"})
        app.openapi_schema = schema
        return schema

    app.openapi = openapi  # type: ignore[method-assign]


def install_security(
    app: FastAPI, settings: Any, *, clock: Callable[[], float] | None = None
) -> Security:
    """Add the gate to ``app``: ``app.state.security``, the middleware, the lease routes and
    the documented refusals. Call once in ``create_app`` (before the app starts).
    """
    policy = SecurityPolicy.from_settings(settings)
    security = Security(policy) if clock is None else Security(policy, clock=clock)
    app.state.security = security
    app.include_router(router)
    app.add_middleware(SecurityMiddleware)
    document_security_responses(app)
    return security


def lease_from_query(query_string: bytes | str) -> str | None:
    """The ``lease`` query parameter of a websocket URL (``?lease=...``), if any."""
    text = query_string.decode("latin-1") if isinstance(query_string, bytes) else query_string
    values = parse_qs(text).get("lease")
    return values[0] if values else None


def headers_lease(headers: Mapping[str, str]) -> str | None:
    """The lease id of ``X-Myohand-Lease`` in a (case-insensitive) header mapping."""
    return headers.get(LEASE_HEADER) or None
