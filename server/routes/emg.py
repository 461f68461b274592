"""EMG source selection and calibration: ``/api/emg/sources``, ``/api/emg/source``,
``/api/emg/calibration``.

Needs ``request.app.state.emg_manager``: an
:class:`controller.devices.emg.manager.EmgService` — the console's ``emg_manager``, the
:class:`~controller.devices.emg.manager.EmgManager` the control loop polls as its EMG source,
or, with the loop in its own process, the proxy that forwards each call to it there.
Include with ``app.include_router(server.routes.emg.router)`` (the paths carry their
``/api/emg`` prefix).

- ``GET /api/emg/sources``: the kinds with their URL syntax, and the active source;
- ``PUT /api/emg/source`` ``{"url": "lsl:MyEMG"}``: switch (422 bad URL or cannot open,
  409 while a calibration records). The URL first passes the API's rules
  (:class:`~controller.devices.emg.factory.ApiUrlPolicy` from the app's settings: script files
  only from ``emg_script_dir``, serial devices only, no BrainFlow file or network parameters),
  here in the server's process before it reaches the loop's (422 naming ``url``);
- ``POST /api/emg/calibration/start`` ``{"phase": "rest"|"max", "duration_s": 2..5}``: 202,
  records the envelope (the page says "relax" / "squeeze"); 409 if the source is not raw EMG
  or a recording runs;
- ``GET /api/emg/calibration``: state, progress, per-phase results, applied values;
- ``POST /api/emg/calibration/apply``: give rest/max to the processor (409 if incomplete or
  ``max <= rest``); ``POST /api/emg/calibration/cancel``.

Handlers are plain ``def`` (FastAPI runs them in its thread pool): opening a device may block
for its resolve timeout, and must not block the event loop. The state changes (``PUT``,
``POST``) pass the app's one gate (``server.security``: token, lease, Origin, rate) like every
other; a 422 has FastAPI's validation shape, every other error ``{"detail": "..."}``.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from fastapi import APIRouter, HTTPException, Request, status
from pydantic import BaseModel, ConfigDict, Field

from controller.devices.emg.factory import ApiUrlPolicy
from controller.devices.emg.manager import (
    MAX_DURATION_S,
    MIN_DURATION_S,
    EmgConflictError,
    EmgService,
)
from server.deps import jsonable, problem_responses, unprocessable

router = APIRouter(prefix="/api/emg", tags=["emg"], responses=problem_responses(503))
_CHANGE = problem_responses(409, 422)


class SourceRequest(BaseModel):
    """Body of ``PUT /api/emg/source``."""

    model_config = ConfigDict(extra="forbid")
    url: Annotated[str, Field(min_length=1, max_length=512, examples=["lsl:MyEMG"])]


class CalibrationStart(BaseModel):
    """Body of ``POST /api/emg/calibration/start``."""

    model_config = ConfigDict(extra="forbid")
    phase: Literal["rest", "max"]
    duration_s: Annotated[
        float, Field(ge=MIN_DURATION_S, le=MAX_DURATION_S, allow_inf_nan=False)
    ] = 3.0


def get_manager(request: Request) -> EmgService:
    """The EMG service from ``app.state.emg_manager`` (503 if the app has none)."""
    manager = getattr(request.app.state, "emg_manager", None)
    if not isinstance(manager, EmgService):
        raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE, "the EMG service is not running")
    return manager


def get_url_policy(request: Request) -> ApiUrlPolicy:
    """The rules for client URLs: ``app.state.emg_url_policy`` if an app set one, else from
    ``app.state.settings``; an app with neither gets the strictest (no scripts, devices only)."""
    policy = getattr(request.app.state, "emg_url_policy", None)
    if isinstance(policy, ApiUrlPolicy):
        return policy
    settings = getattr(request.app.state, "settings", None)
    if settings is not None:
        return ApiUrlPolicy.from_settings(settings)
    return ApiUrlPolicy(script_dir=None)


def _call(fn: Any, *args: Any, field: str | None = None) -> dict[str, Any]:
    try:
        result: dict[str, Any] = fn(*args)
    except EmgConflictError as exc:
        raise HTTPException(status.HTTP_409_CONFLICT, str(exc)) from exc
    except ValueError as exc:
        raise unprocessable(str(exc), field) from exc
    return dict(jsonable(result))


@router.get("/sources", summary="EMG source kinds and the active source")
def list_sources(request: Request) -> dict[str, Any]:
    """Available source kinds (with URL syntax) and the active source."""
    return dict(jsonable(get_manager(request).sources()))


@router.put("/source", summary="Switch the EMG source", responses=_CHANGE)
def set_source(body: SourceRequest, request: Request) -> dict[str, Any]:
    """Switch the EMG source; the loop keeps running on the old one if this fails."""
    manager = get_manager(request)
    try:
        url = get_url_policy(request).check(body.url)
    except ValueError as exc:
        raise unprocessable(str(exc), "url") from exc
    return _call(manager.set_source, url, field="url")


@router.get("/calibration", summary="State of the EMG calibration")
def calibration_status(request: Request) -> dict[str, Any]:
    """The calibration flow's state, progress and results."""
    return dict(jsonable(get_manager(request).calibration_status()))


@router.post(
    "/calibration/start",
    status_code=status.HTTP_202_ACCEPTED,
    summary="Record a calibration phase",
    responses=_CHANGE,
)
def start_calibration(body: CalibrationStart, request: Request) -> dict[str, Any]:
    """Start recording the envelope for a phase ("rest": relax; "max": squeeze)."""
    return _call(get_manager(request).start_calibration, body.phase, body.duration_s)


@router.post("/calibration/apply", summary="Apply the recorded calibration", responses=_CHANGE)
def apply_calibration(request: Request) -> dict[str, Any]:
    """Use the recorded rest and maximum levels for ``E``."""
    return _call(get_manager(request).apply_calibration)


@router.post("/calibration/cancel", summary="Cancel a calibration recording", responses=_CHANGE)
def cancel_calibration(request: Request) -> dict[str, Any]:
    """Stop a running recording."""
    return _call(get_manager(request).cancel_calibration)
