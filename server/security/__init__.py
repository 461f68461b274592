"""Who may reach the console and who may move the hand: the trust boundary.

One room per concern, behind this small public face:

- :mod:`~server.security.hosts` — the ``Host`` allow-list and the allowed browser origins
  (DNS rebinding, cross-site pages);
- :mod:`~server.security.token` — the bearer token, where it may be presented, and the rule
  that listening beyond loopback needs one;
- :mod:`~server.security.leases` — the operator lease and its hand-over;
- :mod:`~server.security.limits` and :mod:`~server.security.ratelimit` — bounds on headers,
  JSON, connections and command rates;
- :mod:`~server.security.gate` — the policy and the decisions, in order;
- :mod:`~server.security.middleware` — the ASGI middleware that applies them and adds the
  security headers;
- :mod:`~server.security.redact` — secrets kept out of log lines.

The lease routes are :mod:`server.routes.operator`. ``docs/SECURITY.md`` is the threat model:
assets, adversaries, and each defence with the test that shows it.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from fastapi import FastAPI

from server.security.gate import (
    LEASE_HEADER,
    SAFE_METHODS,
    Security,
    SecurityPolicy,
    needs_token,
)
from server.security.hosts import HostPolicy, is_loopback_host
from server.security.leases import Lease, LeaseError, LeaseManager, Refusal
from server.security.limits import ConnectionCaps
from server.security.middleware import SecurityMiddleware
from server.security.ratelimit import RateLimit, RateLimiter
from server.security.token import (
    WS_SUBPROTOCOL,
    BindRefused,
    bearer_token,
    check_bind_allowed,
    token_subprotocol,
)

__all__ = [
    "LEASE_HEADER",
    "SECURITY_RESPONSES",
    "WS_SUBPROTOCOL",
    "BindRefused",
    "ConnectionCaps",
    "HostPolicy",
    "Lease",
    "LeaseError",
    "LeaseManager",
    "RateLimit",
    "RateLimiter",
    "Refusal",
    "Security",
    "SecurityMiddleware",
    "SecurityPolicy",
    "bearer_token",
    "check_bind_allowed",
    "document_security_responses",
    "install_security",
    "is_loopback_host",
    "needs_token",
    "token_subprotocol",
]

ANY_REQUEST_RESPONSES: dict[str, dict[str, str]] = {
    "401": {"description": "a token is configured and the request did not send it"},
    "403": {"description": "a browser Origin that is not allowed"},
    "421": {"description": "the Host header does not name this console"},
    "431": {"description": "request headers too large or too many"},
}
"""Answers :class:`SecurityMiddleware` may give to any request (reads included)."""

SECURITY_RESPONSES: dict[str, dict[str, str]] = {
    "400": {"description": "the body could not be parsed, or its JSON is nested too deep"},
    "401": {"description": "a token is configured and the request did not send it"},
    "403": {"description": "observer without the lease, or a browser Origin not allowed"},
    "409": {"description": "the operator lease is held by another client, or was lost"},
    "413": {"description": "request body too large"},
    "421": {"description": "the Host header does not name this console"},
    "429": {"description": "too many commands from this client"},
    "431": {"description": "request headers too large or too many"},
}
"""Answers :class:`SecurityMiddleware` may give to any state-changing request."""


def document_security_responses(app: FastAPI) -> None:
    """Add :data:`SECURITY_RESPONSES` to every state-changing operation of ``app.openapi()``,
    :data:`ANY_REQUEST_RESPONSES` to every other."""
    original = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is not None:
            return app.openapi_schema
        schema = original()
        for item in schema.get("paths", {}).values():
            for method, operation in item.items():
                if not isinstance(operation, dict):
                    continue
                responses = operation.setdefault("responses", {})
                gate = (
                    ANY_REQUEST_RESPONSES if method.upper() in SAFE_METHODS else SECURITY_RESPONSES
                )
                for code, spec in gate.items():
                    responses.setdefault(code, dict(spec))
        app.openapi_schema = schema
        return schema

    app.openapi = openapi  # type: ignore[method-assign]


def install_security(
    app: FastAPI, settings: Any, *, clock: Callable[[], float] | None = None
) -> Security:
    """Add the gate to ``app``: ``app.state.security``, the middleware, the lease routes and
    the documented refusals. Call once in ``create_app`` (before the app starts)."""
    from server.routes import operator

    policy = SecurityPolicy.from_settings(settings)
    security = Security(policy) if clock is None else Security(policy, clock=clock)
    app.state.security = security
    app.include_router(operator.router)
    frames = policy.hosts.origins_for_port(settings.viser_port) if settings.viser_port else ()
    app.add_middleware(SecurityMiddleware, frame_origins=frames)
    document_security_responses(app)
    return security
