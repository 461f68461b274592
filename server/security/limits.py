"""Bounds on what one request or one client may make the server hold: header sizes, JSON
nesting, websocket connections. (Body sizes are the middleware's; trial and recording sizes
are the trial routes'; command rates are :mod:`server.security.ratelimit`.)

Each bound answers with a clear refusal before any handler runs: 431 for headers, 400 for
JSON nested deeper than :data:`MAX_JSON_DEPTH` (Python's parser would raise
``RecursionError`` at ~1000 levels, a 500), websocket close 1013 beyond the connection caps.
"""

from __future__ import annotations

import re
import threading
from dataclasses import dataclass

MAX_HEADERS = 64
"""Most header lines a request may carry."""
MAX_HEADER_BYTES = 16 * 1024
"""Most bytes of all header names and values together."""
MAX_SECRET_HEADER_CHARS = 256
"""Longest ``Authorization`` / ``X-Myohand-Lease`` value (tokens and lease ids are short)."""
MAX_JSON_DEPTH = 32
"""Deepest nesting of arrays and objects a JSON document may have (ours need 4)."""

_STRING = re.compile(rb'"(?:[^"\\]|\\.)*"', re.DOTALL)
_BRACKET = re.compile(rb"[\[\]{}]")


def json_depth(document: bytes | str) -> int:
    """The deepest nesting of ``[`` and ``{`` in a JSON text (strings skipped).

    Malformed text gets a number too (the parser reports it afterwards); the scan is linear
    and allocates one copy without the strings.
    """
    data = document.encode("utf-8", "surrogatepass") if isinstance(document, str) else document
    depth = deepest = 0
    for match in _BRACKET.finditer(_STRING.sub(b"", data)):
        if match.group() in (b"[", b"{"):
            depth += 1
            if depth > deepest:
                deepest = depth
        else:
            depth = max(0, depth - 1)
    return deepest


def headers_problem(headers: list[tuple[bytes, bytes]]) -> str | None:
    """Why a request's headers are refused (431), or ``None``."""
    if len(headers) > MAX_HEADERS:
        return f"too many header lines ({len(headers)} > {MAX_HEADERS})"
    size = sum(len(k) + len(v) for k, v in headers)
    if size > MAX_HEADER_BYTES:
        return f"headers too large ({size} > {MAX_HEADER_BYTES} bytes)"
    for key, value in headers:
        if key.lower() in (b"authorization", b"x-myohand-lease") and (
            len(value) > MAX_SECRET_HEADER_CHARS
        ):
            return f"{key.decode('latin-1')} longer than {MAX_SECRET_HEADER_CHARS} characters"
    return None


@dataclass(frozen=True)
class ConnectionCaps:
    """Websocket connections allowed at once: per peer address and in total."""

    per_peer: int = 16
    total: int = 64

    def __post_init__(self) -> None:
        for name in ("per_peer", "total"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be an integer >= 1, got {value!r}")


class ConnectionLimiter:
    """Counts open websockets by peer; :meth:`acquire` refuses beyond the caps (thread safe)."""

    def __init__(self, caps: ConnectionCaps) -> None:
        self.caps = caps
        self._lock = threading.Lock()
        self._by_peer: dict[str, int] = {}
        self._total = 0

    def acquire(self, peer: str) -> str | None:
        """Take a slot for ``peer``; returns why not (the close reason) or ``None``."""
        with self._lock:
            if self._total >= self.caps.total:
                return f"too many telemetry connections ({self.caps.total} open)"
            if self._by_peer.get(peer, 0) >= self.caps.per_peer:
                who = "this machine" if peer == "loopback" else peer.removeprefix("addr:")
                return f"too many connections from {who} ({self.caps.per_peer} open)"
            self._by_peer[peer] = self._by_peer.get(peer, 0) + 1
            self._total += 1
            return None

    def release(self, peer: str) -> None:
        """Give back a slot taken by :meth:`acquire`."""
        with self._lock:
            count = self._by_peer.get(peer, 0)
            if count <= 1:
                self._by_peer.pop(peer, None)
            else:
                self._by_peer[peer] = count - 1
            self._total = max(0, self._total - 1)

    @property
    def open(self) -> int:
        """Connections open now."""
        return self._total
