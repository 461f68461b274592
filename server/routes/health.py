"""``GET /api/health``: loop timing, devices, clients, safety, services and access (the
container's health check)."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Request
from fastapi.responses import JSONResponse

from server.deps import AppContext, ContextDep, jsonable
from server.security.token import presented_token

router = APIRouter(
    tags=["health"],
    responses={503: {"description": "the control loop is not running (status 'stopped')"}},
)

ABSENT: dict[str, dict[str, Any]] = {
    "scene": {"running": False, "port": None},
    "trials": {"running": False},
}
"""Sections of services an app may leave out (``--viser-port 0``, no trial store): present
anyway, so a reader needs no special case (the page shows no 3D view without a port)."""


def security_section(ctx: AppContext) -> dict[str, Any]:
    """Who operates and what the gate requires: ``token_required``, ``lease_mode``,
    ``lease_holder`` (the holder's ``client_id`` or ``None``), ``lease_expires_s``, refusals
    by reason."""
    security = ctx.security
    if security is None:
        return {"gate": False, "token_required": bool(ctx.settings.token), "lease_holder": None}
    lease = security.leases.state()
    return {
        "gate": True,
        **security.stats(),
        "lease_holder": lease["client_id"],
        "lease_expires_s": lease["expires_s"],
        "lease_ttl_s": lease["ttl_s"],
    }


@router.get("/api/health", summary="Loop, device, service and access health")
def health(ctx: ContextDep, request: Request) -> JSONResponse:
    """``{"status": "ok", "loop", "hand", "emg", "clients", "safety", "security", "trials",
    "scene", "latency", ...}`` (one section per running service, by name).

    ``latency`` is the latency budget (``server.latency``): ``stages`` in pipeline order
    (``command``, ``source``, ``processing``, ``tick``, ``publish``, ``network``, ``draw``),
    each with ``n``, ``p50_ms``, ``p95_ms``, ``max_ms``; ``total_p50_ms``, ``total_p95_ms``;
    ``clock`` (the newest page clock offset and round trip).

    ``status`` is ``"ok"`` while the control loop runs (HTTP 200), else ``"stopped"`` (503).
    A latched safety trip does not make the server unhealthy; it shows under ``safety``.
    ``scene`` has the viser ``port`` (``None`` when the 3D view is off).

    On a console with a token, a caller without it gets ``{"status"}`` only: the sections
    show the live hand (torque, angle, EMG level), which is the operator's data.
    """
    console = ctx.console
    loop = console.loop_stats()
    code = 200 if loop["running"] else 503
    security = ctx.security
    if security is not None and not security.token_ok(presented_token(request.headers)):
        return JSONResponse({"status": "ok" if loop["running"] else "stopped"}, status_code=code)
    body: dict[str, Any] = {
        "status": "ok" if loop["running"] else "stopped",
        "loop": loop,
        "hand": console.hand_info(),
        "emg": console.emg_info(),
        "clients": 0,
        "safety": console.safety(),
    }
    for name, service in ctx.services.items():
        stats = getattr(service, "stats", None)
        if callable(stats):
            body[name] = stats()
    for name, absent in ABSENT.items():
        body.setdefault(name, dict(absent))
    body["security"] = security_section(ctx)
    hub = ctx.services.get("telemetry")
    if hub is not None:
        body["clients"] = hub.client_count
        body["latency"] = hub.latency()
    return JSONResponse(jsonable(body), status_code=code)
