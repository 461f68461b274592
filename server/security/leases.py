"""The operator lease: one operator at a time, many observers, and a lease that cannot be
taken from a live holder.

A lease moves only when

- its holder gives it up (``release``) or stops renewing it (it expires ``ttl_s`` after the
  last request that carried it: activity is the heartbeat);
- its holder accepts a **hand-over request** (:meth:`LeaseManager.request_handover`): the
  request is published as a ``lease`` event (``change: "handover_request"``, who asks and
  from where), the holder's page asks its operator, and an answer (or none) within
  ``handover_timeout_s`` decides; no answer is a refusal;
- an administrator overrides it (:meth:`LeaseManager.override`; the route allows it only
  with the token, and it is logged and published as an event).

Knowing the holder's ``client_id`` (it is public: ``GET /api/operator``) gives nothing: only
the secret ``lease_id`` renews or releases. Thread safe; the clock is injected.
"""

from __future__ import annotations

import logging
import secrets
import threading
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

from fastapi import status

from server.security.token import same_secret

logger = logging.getLogger(__name__)

HandoverOutcome = Literal["pending", "accepted", "refused", "expired", "free"]


@dataclass(frozen=True)
class Refusal:
    """Why a request is refused: HTTP ``status``, a short ``code`` and a readable ``reason``."""

    status: int
    code: str
    reason: str
    retry_after_s: float | None = None


@dataclass(frozen=True)
class Lease:
    """The operator lease: a secret id, the holder's label and its expiry (monotonic s)."""

    lease_id: str
    client_id: str
    acquired_s: float
    expires_s: float

    def remaining_s(self, now_s: float) -> float:
        return max(0.0, self.expires_s - now_s)


@dataclass
class HandoverRequest:
    """A pending request by ``client_id`` (from ``peer``) to be handed the lease."""

    request_id: str
    client_id: str
    peer: str
    deadline_s: float
    outcome: HandoverOutcome = "pending"
    lease: Lease | None = None
    done: threading.Event = field(default_factory=threading.Event)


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
    handover_timeout_s : float
        How long a hand-over request waits for the holder's answer, s.
    clock : callable
        Monotonic seconds.
    publish : callable, optional
        Receives a ``lease`` event dict on every change (``EventBus.publish``, so the
        websocket clients see them); settable later as :attr:`publish`.
    """

    def __init__(
        self,
        ttl_s: float = 15.0,
        *,
        handover_timeout_s: float = 5.0,
        clock: Callable[[], float] = time.monotonic,
        publish: Callable[[dict[str, Any]], None] | None = None,
    ) -> None:
        self.ttl_s = float(ttl_s)
        self.handover_timeout_s = float(handover_timeout_s)
        self._clock = clock
        self.publish = publish
        self._lock = threading.Lock()
        self._lease: Lease | None = None
        self._pending: HandoverRequest | None = None
        # Peers whose last request was refused or not answered wait before asking again, so
        # one requester cannot keep the holder's page asking (and the one slot taken).
        self._cooldown_until: dict[str, float] = {}
        # Why recent leases ended, so a stale id gets a precise 409 (bounded).
        self._ended: OrderedDict[str, str] = OrderedDict()
        self.overrides = 0
        self.handovers = 0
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
        """JSON-ready: whether a lease is held, by whom, for how long; ``you`` for
        ``lease_id``; a pending hand-over request."""
        now = self._clock()
        with self._lock:
            lease = self._live(now)
            pending = self._pending_request(now)
        return {
            "held": lease is not None,
            "client_id": lease.client_id if lease else None,
            "expires_s": round(lease.remaining_s(now), 3) if lease else None,
            "ttl_s": self.ttl_s,
            "you": "operator" if lease and same_secret(lease_id, lease.lease_id) else "observer",
            "handover": None
            if pending is None
            else {
                "request_id": pending.request_id,
                "client_id": pending.client_id,
                "peer": pending.peer,
                "expires_s": round(max(0.0, pending.deadline_s - now), 3),
            },
        }

    # -------------------------------------------------------------- changes
    def acquire(self, client_id: str, lease_id: str | None = None) -> Lease:
        """A new lease for ``client_id`` while nobody holds one; the holder presenting its
        ``lease_id`` renews it. ``LeaseError`` (409) while another lease is live — whatever
        ``client_id`` is claimed."""
        now = self._clock()
        with self._lock:
            lease = self._live(now)
            if lease is not None:
                if not same_secret(lease_id, lease.lease_id):
                    raise LeaseError(_held_by(lease, now))
                lease = self._lease = _extend(lease, now, self.ttl_s)
                return lease
            lease = self._lease = self._new(client_id, now)
        self._emit("acquired", lease, None)
        return lease

    def override(self, client_id: str) -> tuple[Lease, Lease | None]:
        """The administrator's override: the lease to ``client_id`` now; ``(new, previous)``."""
        now = self._clock()
        with self._lock:
            previous = self._live(now)
            lease = self._lease = self._new(client_id, now)
            if previous is not None:
                self._end(previous.lease_id, f"overridden by the administrator for {client_id!r}")
                self.overrides += 1
            self._resolve_pending("free", None)
        logger.warning(
            "operator lease overridden by the administrator: %r now holds it (was %r)",
            client_id,
            previous.client_id if previous else None,
        )
        self._emit("override" if previous else "acquired", lease, previous)
        return lease, previous

    def renew(self, lease_id: str | None) -> Lease:
        """Extend the lease ``lease_id`` (heartbeat); ``LeaseError`` (409) if it is not live."""
        now = self._clock()
        with self._lock:
            lease = self._live(now)
            if lease is None or not same_secret(lease_id, lease.lease_id):
                raise LeaseError(self._lost(lease_id, lease, now))
            lease = self._lease = _extend(lease, now, self.ttl_s)
            return lease

    def release(self, lease_id: str | None) -> Lease:
        """End the lease ``lease_id``; ``LeaseError`` (409) if it is not the live one."""
        now = self._clock()
        with self._lock:
            lease = self._live(now)
            if lease is None or not same_secret(lease_id, lease.lease_id):
                raise LeaseError(self._lost(lease_id, lease, now))
            self._lease = None
            self._end(lease.lease_id, "released")
            self._resolve_pending("free", None)
        self._emit("released", lease, None)
        return lease

    def authorize(self, lease_id: str | None, *, implicit: bool) -> Refusal | None:
        """May a request with ``lease_id`` change state? Renews the lease when it may.

        ``implicit``: whether this client may act as the operator while nobody holds the
        lease (the policy's ``lease_mode``, the client's address and whether it is a browser
        decide; see :class:`server.security.gate.Security`).
        """
        now = self._clock()
        with self._lock:
            lease = self._live(now)
            if lease is not None:
                if same_secret(lease_id, lease.lease_id):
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

    # -------------------------------------------------------------- hand-over
    def request_handover(self, client_id: str, peer: str) -> HandoverRequest:
        """Ask the live holder to hand the lease to ``client_id``; publishes the request.

        Raises ``LeaseError``: 409 ``lease_free`` when nobody holds it (take it instead),
        409 ``handover_pending`` while another request waits for its answer, 409
        ``handover_name`` when ``client_id`` is the holder's own, 429 ``handover_cooldown``
        for ``handover_timeout_s`` after this peer's last request was refused or unanswered.
        """
        now = self._clock()
        with self._lock:
            lease = self._live(now)
            if lease is not None and lease.client_id == client_id:
                raise LeaseError(
                    Refusal(
                        status.HTTP_409_CONFLICT,
                        "handover_name",
                        f"{client_id!r} is the holder's own name: ask under yours",
                    )
                )
            wait_s = self._cooldown_until.get(peer, -1.0) - now
            if lease is not None and wait_s > 0.0:
                raise LeaseError(
                    Refusal(
                        status.HTTP_429_TOO_MANY_REQUESTS,
                        "handover_cooldown",
                        f"your last request was refused or not answered: ask again in "
                        f"{wait_s:.1f} s",
                        retry_after_s=wait_s,
                    )
                )
            if lease is None:
                raise LeaseError(
                    Refusal(
                        status.HTTP_409_CONFLICT,
                        "lease_free",
                        "nobody holds the operator lease: take it (POST /api/operator/lease)",
                    )
                )
            pending = self._pending_request(now)
            if pending is not None:
                raise LeaseError(
                    Refusal(
                        status.HTTP_409_CONFLICT,
                        "handover_pending",
                        f"{pending.client_id!r} already asked for the operator lease; "
                        f"try again in {max(0.0, pending.deadline_s - now):.1f} s",
                    )
                )
            request = HandoverRequest(
                secrets.token_urlsafe(12), client_id, peer, now + self.handover_timeout_s
            )
            self._pending = request
            holder = lease.client_id
        self._publish(
            {
                "change": "handover_request",
                "request_id": request.request_id,
                "client_id": holder,
                "requester": client_id,
                "peer": peer,
                "timeout_s": self.handover_timeout_s,
                "message": f"{client_id} ({peer}) asks to take over the operator lease "
                f"from {holder}",
            }
        )
        return request

    def answer_handover(self, lease_id: str | None, request_id: str, accept: bool) -> None:
        """The holder's answer to the pending request ``request_id``.

        Raises ``LeaseError``: 409 if ``lease_id`` is not the live lease (only its holder
        answers), 404 if no such request is pending.
        """
        now = self._clock()
        with self._lock:
            lease = self._live(now)
            if lease is None or not same_secret(lease_id, lease.lease_id):
                raise LeaseError(self._lost(lease_id, lease, now))
            pending = self._pending_request(now)
            if pending is None or not same_secret(request_id, pending.request_id):
                raise LeaseError(
                    Refusal(
                        status.HTTP_404_NOT_FOUND,
                        "no_handover",
                        "no such hand-over request is pending (it was answered or expired)",
                    )
                )
            if not accept:
                self._cooldown(pending.peer, now)
                self._resolve_pending("refused", None)
                new = None
            else:
                new = self._lease = self._new(pending.client_id, now)
                self._end(lease.lease_id, f"handed over to {pending.client_id!r}")
                self.handovers += 1
                self._resolve_pending("accepted", new)
        if new is None:
            self._publish(
                {
                    "change": "handover_refused",
                    "client_id": lease.client_id,
                    "requester": pending.client_id,
                    "message": f"{lease.client_id} refused to hand the operator lease to "
                    f"{pending.client_id}",
                }
            )
        else:
            self._emit("handover", new, lease)

    def wait_handover(self, request: HandoverRequest) -> HandoverOutcome:
        """Block until ``request`` is answered or its deadline passes (then it is refused).

        Runs on a request thread (at most one request is pending at a time).
        """
        timeout = max(0.0, request.deadline_s - self._clock())
        request.done.wait(timeout)
        with self._lock:
            if request.outcome == "pending" and self._pending is request:
                self._pending = None
                self._cooldown(request.peer, self._clock())
                request.outcome = "expired"
                request.done.set()
                expired = True
            else:
                expired = False
        if expired:
            self._publish(
                {
                    "change": "handover_expired",
                    "requester": request.client_id,
                    "message": f"the hand-over request of {request.client_id} was not "
                    f"answered within {self.handover_timeout_s:g} s",
                }
            )
        return request.outcome

    # -------------------------------------------------------------- internals (locked)
    def _cooldown(self, peer: str, now: float) -> None:
        self._cooldown_until[peer] = now + self.handover_timeout_s
        if len(self._cooldown_until) > 256:  # bounded: forget the ones that are over
            for key in [k for k, t in self._cooldown_until.items() if t <= now]:
                del self._cooldown_until[key]

    def _pending_request(self, now: float) -> HandoverRequest | None:
        pending = self._pending
        if pending is not None and now >= pending.deadline_s:
            return None  # wait_handover ends it and publishes
        return pending

    def _resolve_pending(self, outcome: HandoverOutcome, lease: Lease | None) -> None:
        pending, self._pending = self._pending, None
        if pending is not None:
            pending.outcome = outcome
            pending.lease = lease
            pending.done.set()

    def _new(self, client_id: str, now: float) -> Lease:
        self.grants += 1
        return Lease(secrets.token_urlsafe(18), client_id, now, now + self.ttl_s)

    def _live(self, now: float) -> Lease | None:
        lease = self._lease
        if lease is not None and now >= lease.expires_s:
            self._lease = None
            self._end(lease.lease_id, "expired")
            self._resolve_pending("free", None)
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
                if same_secret(lease_id, old):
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
            f"{text}{held}: take it again (POST /api/operator/lease, or ask its holder: "
            "POST /api/operator/handover)",
        )

    def _emit(self, change: str, lease: Lease, previous: Lease | None) -> None:
        """Publish a ``lease`` event: ``client_id`` holds it after the change (or None),
        ``previous_client_id`` held it before (or None)."""
        if change == "acquired":
            holder, before = lease.client_id, None
            message = f"{lease.client_id} is now the operator"
        elif change in ("handover", "override"):
            holder, before = lease.client_id, previous.client_id if previous else None
            how = "was handed" if change == "handover" else "was given by the administrator"
            message = f"{holder} {how} the operator lease (from {before})"
        else:
            holder, before = None, lease.client_id
            message = f"the operator lease of {before} was {change}"
        self._publish(
            {
                "change": change,
                "client_id": holder,
                "previous_client_id": before,
                "message": message,
            }
        )

    def _publish(self, fields: dict[str, Any]) -> None:
        publish = self.publish
        if publish is None:
            return
        event = {"type": "event", "kind": "info", "cause": "lease", "t_s": None, **fields}
        try:
            publish(event)
        except Exception:
            logger.exception("publishing the lease event failed")


def _extend(lease: Lease, now: float, ttl_s: float) -> Lease:
    return Lease(lease.lease_id, lease.client_id, lease.acquired_s, now + ttl_s)


def _held_by(lease: Lease, now: float) -> Refusal:
    return Refusal(
        status.HTTP_409_CONFLICT,
        "lease_held",
        f"the operator lease is held by {lease.client_id!r} (expires in "
        f"{lease.remaining_s(now):.1f} s unless renewed); observers cannot change state: "
        "ask its holder to hand it over (POST /api/operator/handover)",
    )
