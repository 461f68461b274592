"""``GET /api/health``: loop timing, devices, clients, safety (the container's health check)."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter
from fastapi.responses import JSONResponse

from server.deps import ContextDep, jsonable

router = APIRouter(
    tags=["health"],
    responses={503: {"description": "the control loop is not running (status 'stopped')"}},
)


@router.get("/api/health", summary="Loop, device and client health")
def health(ctx: ContextDep) -> JSONResponse:
    """``{"status": "ok", "loop": {...}, "hand": {...}, "emg": {...}, "clients": N, ...}``.

    ``status`` is ``"ok"`` while the control loop runs (HTTP 200), else ``"stopped"`` (503).
    A latched safety trip does not make the server unhealthy; it shows under ``safety``.
    """
    console = ctx.console
    loop = console.loop.stats()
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
    hub = ctx.services.get("telemetry")
    if hub is not None:
        body["clients"] = hub.client_count
    return JSONResponse(jsonable(body), status_code=200 if loop["running"] else 503)
