"""The gate every request passes: its policy (:class:`SecurityPolicy`) and the decisions
(:class:`Security`). ``docs/SECURITY.md`` is the threat model and the reasons.

In the order the middleware applies them:

1. **Host** on the allow-list (:mod:`server.security.hosts`), else 421 / websocket 1008.
2. **Origin**: a browser request (it carries ``Origin``) must come from an allowed origin,
   else 403 / websocket 1008. Never compared with the request's own ``Host``.
3. **Token** (when ``MYOHAND_TOKEN`` is set): every ``/api`` and ``/ws`` request but
   ``GET /api/health`` and ``POST /api/estop`` needs it (``Authorization: Bearer``, or the
   websocket token subprotocol), else 401. Without a token, and only then, the console must
   listen on loopback (:func:`server.security.token.check_bind_allowed`).
4. **Lease** for state changes (:mod:`server.security.leases`): the holder's
   ``X-Myohand-Lease``; while nobody holds it, ``lease_mode`` ``remote`` lets a *script* on
   loopback (no ``Origin``) act implicitly — a browser page never does, it takes the lease.
   E-stop needs no lease (anyone who sees danger may stop the hand); reset does.
5. **Rate** of the state changes that passed, and of wrong token guesses, per peer address
   (all of loopback is one peer; lease ids are no key, so minting identities does not help),
   else 429 with ``Retry-After``. E-stop is never rate limited.

Everything runs on the event loop or FastAPI's thread pool; nothing here touches the control
thread. Refusals are counted by reason (``/metrics``) and logged at most once a second each.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

from fastapi import status

from server.security.hosts import HostPolicy, is_loopback_host
from server.security.leases import LeaseManager, Refusal
from server.security.limits import ConnectionCaps, ConnectionLimiter
from server.security.ratelimit import RateLimit, RateLimiter
from server.security.tickets import ViewTickets
from server.security.token import same_secret

logger = logging.getLogger(__name__)

LEASE_HEADER = "x-myohand-lease"
"""Request header that carries the operator lease id."""
SAFE_METHODS = frozenset({"GET", "HEAD", "OPTIONS"})
OPERATOR_PREFIX = "/api/operator"
ESTOP_PATHS = frozenset({"/api/estop", "ws:estop"})
"""State changes anyone past the Host and Origin checks may make: stopping is always allowed."""
OPEN_PATHS = frozenset({"/api/health"})
"""Reads that need no token (liveness for monitors)."""
TRIAL_PATHS = frozenset({"/api/trials"})
"""Paths whose POST bodies may be as large as ``max_trial_body_bytes``."""

LeaseMode = Literal["remote", "always", "never"]


def _loopback_policy() -> HostPolicy:
    return HostPolicy.build(bind_host="127.0.0.1", ports=(8000, 8080))


@dataclass(frozen=True)
class SecurityPolicy:
    """What :class:`Security` enforces; validated at construction (errors name the field).

    Parameters
    ----------
    token : str or None
        Bearer token; ``None`` or empty: no token check (loopback only).
    hosts : HostPolicy
        Allowed ``Host`` values and browser origins.
    lease_mode : {"remote", "always", "never"}
        Who needs the lease while nobody holds it (see the module docstring).
    lease_ttl_s : float
        Lease lifetime after the last request that carried it, s (> 0).
    handover_timeout_s : float
        How long a hand-over request waits for the holder's answer, s (> 0).
    max_body_bytes, max_trial_body_bytes : int
        Largest request body, bytes (trial documents: the second).
    commands : RateLimit
        Rate of state-changing requests per peer address.
    connections : ConnectionCaps
        Websocket connections per peer and in total.
    """

    token: str | None = None
    hosts: HostPolicy = field(default_factory=_loopback_policy)
    lease_mode: LeaseMode = "remote"
    lease_ttl_s: float = 15.0
    handover_timeout_s: float = 5.0
    max_body_bytes: int = 64 * 1024
    max_trial_body_bytes: int = 1 << 20
    commands: RateLimit = field(default_factory=RateLimit)
    connections: ConnectionCaps = field(default_factory=ConnectionCaps)

    def __post_init__(self) -> None:
        if self.lease_mode not in ("remote", "always", "never"):
            raise ValueError(
                f"lease_mode must be 'remote', 'always' or 'never', got {self.lease_mode!r}"
            )
        for name in ("lease_ttl_s", "handover_timeout_s"):
            value = getattr(self, name)
            if (
                isinstance(value, bool)
                or not isinstance(value, int | float)
                or not math.isfinite(value)
                or value <= 0
            ):
                raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
        for name in ("max_body_bytes", "max_trial_body_bytes"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {value!r}")

    @property
    def token_required(self) -> bool:
        return bool(self.token)

    @classmethod
    def from_settings(cls, settings: Any) -> SecurityPolicy:
        """The policy from ``server.settings.Settings``."""
        hosts = HostPolicy.build(
            bind_host=settings.host,
            ports=(settings.port, settings.viser_port),
            allowed_hosts=settings.allowed_hosts,
            allowed_origins=settings.allowed_origins,
        )
        return cls(
            token=settings.token or None,
            hosts=hosts,
            lease_mode=settings.lease_mode,
            lease_ttl_s=settings.lease_ttl_s,
            handover_timeout_s=settings.handover_timeout_s,
            max_body_bytes=settings.max_body_bytes,
            max_trial_body_bytes=settings.max_trial_body_bytes,
            commands=RateLimit(rate_per_s=settings.commands_per_s, burst=settings.commands_burst),
            connections=ConnectionCaps(
                per_peer=settings.ws_connections_per_peer, total=settings.ws_connections_total
            ),
        )


def peer_key(client_host: str | None) -> str:
    """The key of a peer for rate and connection limits: its address, and one key for all of
    loopback (127.0.0.0/8 and ::1 are one machine; a local program picks any of them)."""
    if client_host is None:
        return "unknown"
    return "loopback" if is_loopback_host(client_host) else f"addr:{client_host}"


def needs_token(path: str) -> bool:
    """Whether a request to ``path`` must present the token (when one is configured).

    The page's own files (``/``, ``/assets/...``) and the OpenAPI description hold no data;
    ``/api/health`` and ``/metrics`` are for monitors; e-stop is open to everyone.
    """
    if path in OPEN_PATHS or path in ESTOP_PATHS:
        return False
    return path.startswith("/api/") or path == "/api" or path.startswith("/ws")


class Security:
    """The gate's decisions and its counters (see the module docstring).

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
        self.hosts = policy.hosts
        self.leases = LeaseManager(
            policy.lease_ttl_s, handover_timeout_s=policy.handover_timeout_s, clock=clock
        )
        self.limiter = RateLimiter(policy.commands, clock=clock)
        self.connections = ConnectionLimiter(policy.connections)
        self.view_tickets = ViewTickets()
        """The 3D view's one-time tickets and sessions (``server.view.gate``)."""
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
        return same_secret(presented, token)

    def implicit_operator(self, client_host: str | None, origin: str | None = None) -> bool:
        """May this client act as the operator while nobody holds the lease?

        Never a browser page (it sends ``Origin``): a page takes the lease explicitly.
        """
        if origin is not None:
            return False
        mode = self.policy.lease_mode
        if mode == "never":
            return True
        if mode == "always":
            return False
        return client_host is not None and is_loopback_host(client_host)

    # -------------------------------------------------------------- checks
    def check_host(self, host: str | None, origin: str | None) -> Refusal | None:
        """The refusal for a ``Host`` not on the list or a browser ``Origin`` not allowed."""
        if not self.hosts.host_allowed(host):
            return self._refuse(
                Refusal(
                    status.HTTP_421_MISDIRECTED_REQUEST,
                    "host",
                    f"host {host!r} is not this console's: add it to MYOHAND_ALLOWED_HOSTS "
                    "if it is a name of this machine",
                )
            )
        if not self.hosts.origin_allowed(origin):
            return self._refuse(
                Refusal(
                    status.HTTP_403_FORBIDDEN,
                    "origin",
                    f"origin {origin!r} is not allowed: add it to MYOHAND_ALLOWED_ORIGINS if it "
                    "is a page of yours",
                )
            )
        return None

    def check_token(
        self, path: str, token: str | None, client_host: str | None = None
    ) -> Refusal | None:
        """The refusal for a request to ``path`` without the configured token.

        Wrong guesses count against the peer's command rate: a flood of them meets 429.
        """
        if not self.policy.token_required or not needs_token(path) or self.token_ok(token):
            return None
        if self.limiter.check(peer_key(client_host)) > 0.0:
            return self._rate_refusal(1.0)
        return self._refuse(
            Refusal(
                status.HTTP_401_UNAUTHORIZED,
                "unauthorized",
                "this console needs its token: send 'Authorization: Bearer <token>'",
            )
        )

    def check_command(
        self,
        *,
        path: str,
        client_host: str | None,
        lease_id: str | None,
        origin: str | None = None,
    ) -> Refusal | None:
        """The refusal for a state change (REST or websocket command) past the Host, Origin
        and token checks, or ``None``.

        E-stop (``/api/estop``, ``ws:estop``) is never refused here: neither the lease nor
        the rate limit stands between anyone and stopping the hand. The lease is checked
        before the rate, so requests refused for want of it do not use up the operator's
        bucket (every local program shares the loopback one). ``/api/operator/...`` skips
        the lease check (the lease routes check it themselves); websocket commands pass
        ``"ws:<type>"``.
        """
        if path in ESTOP_PATHS:
            return None
        if not path.startswith(OPERATOR_PREFIX):
            refusal = self.leases.authorize(
                lease_id, implicit=self.implicit_operator(client_host, origin)
            )
            if refusal is not None:
                return self._refuse(refusal)
        wait_s = self.limiter.check(peer_key(client_host))
        if wait_s > 0.0:
            return self._rate_refusal(wait_s)
        return None

    def _rate_refusal(self, wait_s: float) -> Refusal:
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

    def ws_command_error(
        self, kind: str, *, client_host: str | None, origin: str | None, lease_id: str | None
    ) -> str | None:
        """For ``ws.py``: the reason a websocket command ``kind`` is refused, or ``None``.

        The token was checked at the handshake; ``origin`` is the handshake's, ``lease_id``
        what the client presented (a ``lease`` message, or ``?lease=`` from older clients).
        """
        refusal = self.check_command(
            path=f"ws:{kind}", client_host=client_host, lease_id=lease_id, origin=origin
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
            "lease_takeovers": self.leases.overrides + self.leases.handovers,
            "lease_overrides": self.leases.overrides,
            "lease_handovers": self.leases.handovers,
            "lease_grants": self.leases.grants,
            "token_required": self.policy.token_required,
            "lease_mode": self.policy.lease_mode,
            "ws_connections": self.connections.open,
        }

    def _refuse(self, refusal: Refusal) -> Refusal:
        self.count(refusal.code)
        now = self._clock()
        if now - self._logged_s.get(refusal.code, -math.inf) >= 1.0:
            self._logged_s[refusal.code] = now
            logger.info("refused (%d %s): %s", refusal.status, refusal.code, refusal.reason)
        return refusal
