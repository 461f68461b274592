"""Tickets and sessions of the 3D view: how the embedded viser page authenticates without
the token in a URL.

The console page holds the token; the 3D view is an ``<iframe>`` on another port, which can
send neither a header nor the token. So (``MYOHAND_TOKEN`` set):

1. the page asks ``GET /api/scene/ticket`` (with its ``Authorization: Bearer`` header) and
   gets a **ticket**: random, single use, valid :attr:`ViewTickets.ticket_ttl_s` (30 s);
2. it points the iframe at ``http://HOST:VIEW_PORT/?ticket=T``; the view's gate
   (:mod:`server.view.gate`) redeems it (:meth:`ViewTickets.redeem`) for a **view session**
   id, sets it as an ``HttpOnly; SameSite=Strict`` cookie and redirects to ``/``;
3. every later request of that frame (the page, its websocket handshake) carries the cookie,
   which :meth:`ViewTickets.session_ok` checks (and extends: sessions slide).

A ticket leaks nothing once used: it is worth one session, for 30 s, to whoever redeems it
first. The session id is not the token and grants only the 3D view (read-only). Both live in
memory only: a restarted server forgets every session (the page asks a new ticket).

Thread-safe (the console's event loop issues tickets, the view gate's loop redeems them);
bounded (the oldest entries are dropped beyond ``max_tickets`` / ``max_sessions``); the
clock is injected for tests.
"""

from __future__ import annotations

import hmac
import secrets
import threading
import time
from collections import OrderedDict
from collections.abc import Callable

__all__ = ["SESSION_COOKIE", "ViewTickets"]

SESSION_COOKIE = "myohand_view"
"""Name of the view-session cookie (cookies ignore ports: the console sends none of its own)."""

_MAX_ID_CHARS = 128


class ViewTickets:
    """Single-use tickets and the view sessions they are redeemed for.

    Parameters
    ----------
    ticket_ttl_s : float
        How long an issued ticket may be redeemed, s.
    session_ttl_s : float
        How long a session lives after its last use, s.
    max_tickets, max_sessions : int
        Bounds of the two tables; the oldest entry goes first.
    clock : callable
        Monotonic time in s.
    """

    def __init__(
        self,
        *,
        ticket_ttl_s: float = 30.0,
        session_ttl_s: float = 12 * 3600.0,
        max_tickets: int = 64,
        max_sessions: int = 64,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if not (ticket_ttl_s > 0 and session_ttl_s > 0 and max_tickets > 0 and max_sessions > 0):
            raise ValueError("ticket/session lifetimes and bounds must be > 0")
        self.ticket_ttl_s = float(ticket_ttl_s)
        self.session_ttl_s = float(session_ttl_s)
        self._max_tickets = int(max_tickets)
        self._max_sessions = int(max_sessions)
        self._clock = clock
        self._lock = threading.Lock()
        self._tickets: OrderedDict[str, float] = OrderedDict()  # ticket -> expiry
        self._sessions: OrderedDict[str, float] = OrderedDict()  # session id -> expiry

    def issue(self) -> str:
        """A new ticket (URL-safe, 32 random bytes), valid :attr:`ticket_ttl_s`."""
        ticket = secrets.token_urlsafe(32)
        with self._lock:
            now = self._clock()
            _expire(self._tickets, now)
            self._tickets[ticket] = now + self.ticket_ttl_s
            while len(self._tickets) > self._max_tickets:
                self._tickets.popitem(last=False)
        return ticket

    def redeem(self, ticket: str | None) -> str | None:
        """A new session id for a live, unused ``ticket`` (which is then spent), else ``None``."""
        if not ticket or len(ticket) > _MAX_ID_CHARS:
            return None
        with self._lock:
            now = self._clock()
            _expire(self._tickets, now)
            if _pop_matching(self._tickets, ticket) is None:
                return None
            session = secrets.token_urlsafe(32)
            self._sessions[session] = now + self.session_ttl_s
            while len(self._sessions) > self._max_sessions:
                self._sessions.popitem(last=False)
        return session

    def session_ok(self, session: str | None) -> bool:
        """Whether ``session`` is live; a live one is extended by :attr:`session_ttl_s`."""
        if not session or len(session) > _MAX_ID_CHARS:
            return False
        with self._lock:
            now = self._clock()
            _expire(self._sessions, now)
            key = _find(self._sessions, session)
            if key is None:
                return False
            self._sessions[key] = now + self.session_ttl_s
            self._sessions.move_to_end(key)
        return True

    def end_all(self) -> None:
        """Forget every ticket and session (e.g. when the token changes)."""
        with self._lock:
            self._tickets.clear()
            self._sessions.clear()

    def stats(self) -> dict[str, int]:
        """``{"tickets", "sessions"}``: live entries now."""
        with self._lock:
            now = self._clock()
            _expire(self._tickets, now)
            _expire(self._sessions, now)
            return {"tickets": len(self._tickets), "sessions": len(self._sessions)}


def _expire(table: OrderedDict[str, float], now: float) -> None:
    for key in [k for k, expiry in table.items() if expiry <= now]:
        del table[key]


def _find(table: OrderedDict[str, float], presented: str) -> str | None:
    """The key equal to ``presented``, compared in constant time per entry (tables are small)."""
    found = None
    for key in table:
        if hmac.compare_digest(key.encode(), presented.encode()):
            found = key
    return found


def _pop_matching(table: OrderedDict[str, float], presented: str) -> float | None:
    key = _find(table, presented)
    return table.pop(key) if key is not None else None
