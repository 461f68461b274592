"""The bearer token: where a client may present it, and the rule that listening beyond
this machine needs one.

A script sends ``Authorization: Bearer TOKEN``. A browser's websocket cannot set headers,
and a URL ends up in logs and history, so the page offers the token as a websocket
subprotocol, ``myohand.token.<base64url(TOKEN)>``, beside ``myohand``; the server selects
``myohand`` (:data:`WS_SUBPROTOCOL`). ``?token=`` in a websocket URL is still read for
older clients (and blanked in every log line, :mod:`server.security.redact`).
"""

from __future__ import annotations

import base64
import binascii
import hmac
from collections.abc import Iterable, Mapping

from server.security.hosts import is_loopback_host

WS_SUBPROTOCOL = "myohand"
"""The subprotocol the server selects when a client offers it."""
TOKEN_SUBPROTOCOL_PREFIX = "myohand.token."
"""A subprotocol ``myohand.token.<base64url, no padding>`` carries the token."""


MIN_TOKEN_CHARS = 16
"""Shortest token accepted for listening beyond loopback (a peer may guess at ~1000/s)."""


class BindRefused(ValueError):
    """The server was asked to listen beyond this machine without a token."""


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
    if len(token.strip()) < MIN_TOKEN_CHARS:
        raise BindRefused(
            f"refusing to listen on {host!r} with a token of {len(token.strip())} characters: "
            f"use at least {MIN_TOKEN_CHARS} random ones, e.g. "
            "python -c 'import secrets; print(secrets.token_urlsafe(18))'"
        )


def bearer_token(value: str | None) -> str | None:
    """The token of an ``Authorization: Bearer TOKEN`` header value, else ``None``."""
    if not value:
        return None
    scheme, _, token = value.partition(" ")
    token = token.strip()
    return token if scheme.lower() == "bearer" and token else None


def token_subprotocol(token: str) -> str:
    """The subprotocol that carries ``token`` (what the page offers)."""
    encoded = base64.urlsafe_b64encode(token.encode()).decode().rstrip("=")
    return TOKEN_SUBPROTOCOL_PREFIX + encoded


def offered_subprotocols(headers: Mapping[str, str]) -> list[str]:
    """The ``Sec-WebSocket-Protocol`` values a handshake offers, in order."""
    raw = headers.get("sec-websocket-protocol", "")
    return [p.strip() for p in raw.split(",") if p.strip()]


def subprotocol_token(protocols: Iterable[str]) -> str | None:
    """The token carried by a ``myohand.token.*`` subprotocol, if one is offered and valid."""
    for protocol in protocols:
        if not protocol.startswith(TOKEN_SUBPROTOCOL_PREFIX):
            continue
        encoded = protocol[len(TOKEN_SUBPROTOCOL_PREFIX) :]
        try:
            padded = encoded + "=" * (-len(encoded) % 4)
            return base64.b64decode(padded, altchars=b"-_", validate=True).decode() or None
        except (binascii.Error, UnicodeDecodeError, ValueError):
            return None
    return None


def presented_token(headers: Mapping[str, str], query_token: str | None = None) -> str | None:
    """The token a request presents: ``Authorization``, else a token subprotocol, else the
    (legacy, websocket) ``?token=`` value."""
    return (
        bearer_token(headers.get("authorization"))
        or subprotocol_token(offered_subprotocols(headers))
        or query_token
        or None
    )


def same_secret(presented: str | None, actual: str) -> bool:
    """Constant-time comparison of a presented secret with the real one."""
    return presented is not None and hmac.compare_digest(presented.encode(), actual.encode())
