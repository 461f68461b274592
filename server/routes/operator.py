"""``/api/operator``: the operator lease — who operates, taking it, renewing it, giving it up,
asking its holder for it, and the administrator's override.

The lease rules are :mod:`server.security.leases`; the middleware has already checked Host,
Origin, token and rate by the time a route here runs (it skips the lease check for these
paths: each route checks the lease itself).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Header, HTTPException, Path, Request, Response, status
from pydantic import BaseModel, ConfigDict, Field

from server.security import Security
from server.security.gate import OPERATOR_PREFIX, LeaseMode
from server.security.leases import Lease, LeaseError
from server.security.limits import MAX_SECRET_HEADER_CHARS

router = APIRouter(prefix=OPERATOR_PREFIX, tags=["operator"])

ClientId = Annotated[
    str, Field(min_length=1, max_length=64, pattern=r"^[A-Za-z0-9_.:@-]+$", examples=["page-1"])
]


class LeaseRequest(BaseModel):
    """Body of ``POST /api/operator/lease``, ``/handover`` and ``/takeover``."""

    model_config = ConfigDict(extra="forbid")
    client_id: ClientId


class HandoverAnswer(BaseModel):
    """The holder's answer to a hand-over request."""

    model_config = ConfigDict(extra="forbid")
    accept: bool


class LeaseReply(BaseModel):
    """A granted lease: send ``lease_id`` as ``X-Myohand-Lease``; renew within ``expires_s``."""

    lease_id: str
    client_id: str
    expires_s: float
    ttl_s: float
    previous_client_id: str | None = None


class HandoverState(BaseModel):
    """A pending hand-over request: who asks, from where, and how long it still waits."""

    request_id: str
    client_id: str
    peer: str
    expires_s: float


class OperatorState(BaseModel):
    """Who operates: ``held``, the holder's ``client_id``, ``expires_s``; ``you`` for the
    caller; a pending ``handover`` request."""

    held: bool
    client_id: str | None
    expires_s: float | None
    ttl_s: float
    you: Literal["operator", "observer"]
    lease_mode: LeaseMode
    token_required: bool
    handover: HandoverState | None = None
    handover_timeout_s: float


_LEASE_RESPONSES: dict[int | str, dict[str, Any]] = {
    409: {"description": "the lease is held by another client, or yours was lost"},
}

LeaseHeader = Annotated[
    str | None, Header(alias="X-Myohand-Lease", max_length=MAX_SECRET_HEADER_CHARS)
]


def get_security(request: Request) -> Security:
    """The app's :class:`Security` (``app.state.security``); 503 if the app has none."""
    security = getattr(request.app.state, "security", None)
    if not isinstance(security, Security):
        raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE, "security is not configured")
    return security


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
    """The lease holder, a pending hand-over request and, for the caller's
    ``X-Myohand-Lease``, ``operator`` or ``observer``."""
    security = get_security(request)
    return OperatorState(
        **security.leases.state(x_myohand_lease),
        lease_mode=security.policy.lease_mode,
        token_required=security.policy.token_required,
        handover_timeout_s=security.leases.handover_timeout_s,
    )


@router.post("/lease", summary="Take the operator lease", responses=_LEASE_RESPONSES)
def acquire_lease(
    request: Request, body: LeaseRequest, x_myohand_lease: LeaseHeader = None
) -> LeaseReply:
    """Grant the lease to ``client_id`` while nobody holds it (its holder, sending its
    ``X-Myohand-Lease``, renews it); 409 while another client holds it."""
    security = get_security(request)
    lease = _lease_call(lambda: security.leases.acquire(body.client_id, x_myohand_lease))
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


@router.post(
    "/handover",
    summary="Ask the operator to hand the lease over",
    responses={
        409: {"description": "refused, not answered in time, or another request is pending"}
    },
)
def request_handover(request: Request, body: LeaseRequest) -> LeaseReply:
    """Ask the holder's page to hand the lease to ``client_id`` and wait for the answer
    (at most ``handover_timeout_s``, then it counts as refused). A free lease is granted at
    once; a lease given up or expired while waiting is granted too."""
    security = get_security(request)
    leases = security.leases
    client = request.client
    peer = client.host if client is not None else "?"
    try:
        pending = leases.request_handover(body.client_id, peer)
    except LeaseError as exc:
        if exc.refusal.code != "lease_free":
            wait = exc.refusal.retry_after_s
            headers = {"Retry-After": str(max(1, math.ceil(wait)))} if wait else None
            raise HTTPException(exc.refusal.status, exc.refusal.reason, headers=headers) from exc
        return _reply(security, _lease_call(lambda: leases.acquire(body.client_id)))
    outcome = leases.wait_handover(pending)
    if outcome == "accepted" and pending.lease is not None:
        return _reply(security, pending.lease)
    if outcome == "free":
        return _reply(security, _lease_call(lambda: leases.acquire(body.client_id)))
    reason = (
        "the operator refused to hand the lease over"
        if outcome == "refused"
        else f"the operator did not answer within {leases.handover_timeout_s:g} s"
    )
    raise HTTPException(status.HTTP_409_CONFLICT, reason)


@router.post(
    "/handover/{request_id}",
    status_code=204,
    summary="Answer a hand-over request (the holder only)",
    responses={404: {"description": "no such request is pending"}, **_LEASE_RESPONSES},
)
def answer_handover(
    request: Request,
    request_id: Annotated[str, Path(max_length=64)],
    body: HandoverAnswer,
    x_myohand_lease: LeaseHeader = None,
) -> Response:
    """Accept or refuse the pending request ``request_id``; only the holder, sending its
    ``X-Myohand-Lease``, may answer."""
    security = get_security(request)
    _lease_call(lambda: security.leases.answer_handover(x_myohand_lease, request_id, body.accept))
    return Response(status_code=204)


@router.post(
    "/takeover",
    summary="Administrator override: take the lease now (needs the token)",
    responses={403: {"description": "no token is configured: there is no administrator"}},
)
def override_lease(request: Request, body: LeaseRequest) -> LeaseReply:
    """Give the lease to ``client_id`` at once, whoever holds it. Only on a console with a
    token (the middleware has checked it); logged and published as an ``override`` event."""
    security = get_security(request)
    if not security.policy.token_required:
        raise HTTPException(
            status.HTTP_403_FORBIDDEN,
            "the administrator override needs a console started with a token (MYOHAND_TOKEN); "
            "ask the operator to hand the lease over (POST /api/operator/handover)",
        )
    lease, previous = security.leases.override(body.client_id)
    return _reply(security, lease, previous)
