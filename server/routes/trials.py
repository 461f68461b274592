"""Scripted trials and recordings: ``/api/trials``.

Wiring (``server.app``): one line in ``COMPONENTS``, after the console's other services::

    Component("trials", trials.router, service=trials.make_service)

:func:`make_service` opens the store in ``settings.data_dir`` (crash recovery runs there),
builds a :class:`TrialService` on the running console, and is started after the console and
stopped before it (live trials end ``interrupted`` with every sample written). The routes
find the service in ``app.state.ctx.services["trials"]``, or in ``app.state.trials`` for an
app assembled by hand (tests, scripts)::

    app.state.trials = TrialService(TrialStore(data_dir), console); app.state.trials.start()
    app.include_router(server.routes.trials.router)   # paths carry their /api/trials prefix

Endpoints (JSON unless said otherwise):

- ``POST /api/trials``: a trial document (docs/design.md §7 plus ``pace`` ``fast`` | ``realtime``)
  or ``{"kind": "recording", "name": ..., "max_duration_s": ...}`` (a recording of the live
  session; without ``max_duration_s`` it stops by itself after ``max_recording_s``). 201 with
  ``Location`` and the trial; 422 naming the field (also beyond ``max_trial_samples`` or
  ``max_recording_s``); 409 when a live trial already runs or there is no live session; 429
  when ``max_queued_trials`` fast trials already wait.
- ``GET /api/trials?name=&status=&limit=&offset=``: ``{"trials": [...]}`` newest first.
- ``GET /api/trials/{id}``: status, progress, protocol, snapshot, metrics, markers, events.
- ``GET /api/trials/{id}/samples``: CSV (the columns of ``myohand simulate``), streamed;
  ``?format=json`` or ``Accept: application/json`` for column arrays.
- ``POST /api/trials/{id}/replay`` with the overrides
  (:class:`~controller.trials.replay.ReplayRequest`: ``epsilon``, ``rho``, ``gain_nmm``,
  ``offset_nmm``, ``mode``, ``object_kind``, ``contact_rad``, ``stiffness_nmm_per_rad``,
  ``object_damping_nmms_per_rad``, ``k_scale``, ``c_scale``, ``seed``, ``settle_s``, ``name``;
  all optional): the trial's recorded EMG through the fast simulator, a
  new fast trial linked to its source (``source_id``); 201 with ``Location``; 404 unknown
  trial; 409 when the source is queued, running or has no samples; 422 naming the field; 429
  when the fast queue is full. ``GET /api/trials?source_id=ID`` lists a trial's replays.
- ``POST /api/trials/{id}/abort``, ``POST /api/trials/{id}/stop`` (a recording's Stop),
  ``POST /api/trials/{id}/markers`` ``{"label", "t_s"?}``, ``DELETE /api/trials/{id}``
  (409 while running).

Handlers are plain ``def``: FastAPI runs them in its thread pool, so SQLite never blocks the
event loop. State changes pass the app's one gate (``server.security``: token, operator
lease, Origin, rate; trial documents may be up to ``max_trial_body_bytes``). Errors: 422 in
FastAPI's validation shape (plus a one-line ``message``), every other ``{"detail": "..."}``.
"""

from __future__ import annotations

import logging
import math
from pathlib import Path
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Body, Depends, HTTPException, Query, Request, Response, status
from fastapi.responses import JSONResponse, StreamingResponse
from pydantic import BaseModel, ConfigDict, Field, ValidationError

from controller.trials.replay import ReplayRequest
from controller.trials.service import (
    TrialConflict,
    TrialLimits,
    TrialNotFound,
    TrialQueueFull,
    TrialRequestError,
    TrialService,
)
from controller.trials.store import STATUSES, TrialRecord, TrialStore
from server.deps import problem_responses, unprocessable

logger = logging.getLogger(__name__)


class TrialsComponent:
    """The trial store and service as one app service (``start``/``stop``/``stats``)."""

    def __init__(
        self,
        data_dir: Path,
        console: Any,
        *,
        fast_mode: str = "process",
        limits: TrialLimits | None = None,
    ) -> None:
        self.data_dir = Path(data_dir)
        self.console = console
        self.fast_mode = fast_mode
        self.limits = limits
        self.store: TrialStore | None = None
        self.service: TrialService | None = None

    def start(self) -> None:
        if self.service is not None:
            return
        self.store = TrialStore(self.data_dir)
        if self.store.recovered:
            logger.warning("trials interrupted by the last shutdown: %s", self.store.recovered)
        self.service = TrialService(
            self.store, self.console, fast_mode=self.fast_mode, limits=self.limits
        )
        self.service.start()

    def stop(self) -> None:
        service, store = self.service, self.store
        self.service = self.store = None
        if service is not None:
            service.stop()
        if store is not None:
            store.close()

    def stats(self) -> dict[str, Any]:
        if self.service is None:
            return {"running": False}
        return {
            "running": True,
            "data_dir": str(self.data_dir),
            "live_trial": self.service.live_trial(),
            "writer": self.service.writer.stats(),
        }


def make_service(ctx: Any) -> TrialsComponent:
    """The ``server.app`` service factory: store in ``ctx.settings.data_dir``, live trials on
    ``ctx.console``, the bounds of ``ctx.settings`` (``max_trial_samples``,
    ``max_recording_s``, ``max_queued_trials``)."""
    return TrialsComponent(
        Path(ctx.settings.data_dir), ctx.console, limits=TrialLimits.from_settings(ctx.settings)
    )


def get_trials(request: Request) -> TrialService:
    """The service from ``app.state.ctx.services["trials"]`` or ``app.state.trials`` (503
    when the app has none)."""
    service: Any = getattr(request.app.state, "trials", None)
    if service is None:
        ctx = getattr(request.app.state, "ctx", None)
        component = getattr(ctx, "services", {}).get("trials") if ctx is not None else None
        service = getattr(component, "service", component)
    if not isinstance(service, TrialService):
        raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE, "the trial service is not running")
    return service


Trials = Annotated[TrialService, Depends(get_trials)]
router = APIRouter(prefix="/api/trials", tags=["trials"], responses=problem_responses(503))
_ONE = problem_responses(404)
"""Answers of a route that names a trial."""
_CHANGE = problem_responses(404, 409, 422)


class MarkerRequest(BaseModel):
    """Body of ``POST /api/trials/{id}/markers``."""

    model_config = ConfigDict(extra="forbid")
    label: Annotated[str, Field(min_length=1, max_length=200, examples=["touch"])]
    t_s: Annotated[float | None, Field(ge=0, allow_inf_nan=False)] = None


def _summary(record: TrialRecord) -> dict[str, Any]:
    out = record.as_dict()
    metrics = out.pop("metrics") or {}
    out.pop("snapshot")
    out["summary"] = metrics.get("summary")
    return out


def _not_found(trial_id: str) -> HTTPException:
    return HTTPException(status.HTTP_404_NOT_FOUND, f"no trial with id {trial_id!r}")


def _validation_response(exc: ValidationError) -> JSONResponse:
    errors = [
        {"loc": ["body", *err["loc"]], "msg": err["msg"], "type": err["type"]}
        for err in exc.errors(include_url=False)
    ]
    message = "; ".join(
        f"{'.'.join(str(x) for x in e['loc'][1:]) or 'body'}: {e['msg']}" for e in errors
    )
    return JSONResponse(
        status_code=422,
        content={"detail": errors, "message": message},
    )


def _request_error(exc: TrialRequestError) -> JSONResponse:
    return JSONResponse(
        status_code=422,
        content={
            "detail": [{"loc": ["body", exc.field], "msg": exc.message, "type": "value_error"}],
            "message": str(exc),
        },
    )


@router.post(
    "",
    status_code=status.HTTP_201_CREATED,
    responses={
        201: {"description": "created; Location names the trial"},
        **problem_responses(409, 422),
    },
)
def create_trial(
    service: Trials,
    response: Response,
    body: Annotated[
        dict[str, Any],
        Body(
            description="A trial document (docs/design.md §7 plus pace) or "
            '{"kind": "recording", "name": "..."}',
            examples=[
                {
                    "duration_s": 5.0,
                    "pace": "fast",
                    "emg": {"kind": "steps", "steps": [[0, 0.0], [1.0, 0.6]]},
                }
            ],
        ),
    ],
) -> Any:
    """Create and start a trial (fast or realtime) or a recording of the live session."""
    return _created(response, service.create, body)


def _created(response: Response, create: Any, *args: Any) -> Any:
    """``create(*args)`` as a 201 answer with ``Location`` (a new trial), its errors as
    422 (naming the field), 409 and 429."""
    try:
        record = create(*args)
    except ValidationError as exc:
        return _validation_response(exc)
    except TrialRequestError as exc:
        return _request_error(exc)
    except TrialConflict as exc:
        raise HTTPException(status.HTTP_409_CONFLICT, str(exc)) from exc
    except TrialQueueFull as exc:
        raise HTTPException(
            status.HTTP_429_TOO_MANY_REQUESTS, str(exc), headers={"Retry-After": "1"}
        ) from exc
    response.headers["Location"] = f"/api/trials/{record.id}"
    return record.as_dict()


@router.get("", responses=problem_responses(422))
def list_trials(
    service: Trials,
    name: Annotated[str | None, Query(max_length=200, description="substring of the name")] = None,
    status_: Annotated[
        str | None, Query(alias="status", description=f"exact status: {', '.join(STATUSES)}")
    ] = None,
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
    offset: Annotated[int, Query(ge=0, le=2**31 - 1)] = 0,
    source_id: Annotated[
        str | None, Query(max_length=12, description="only the replays of this trial")
    ] = None,
) -> Any:
    """Trials, newest first: ids, status, progress, ``source_id`` and the metrics summary."""
    try:
        records = service.list_trials(
            name=name, status=status_, limit=limit, offset=offset, source_id=source_id
        )
    except TrialRequestError as exc:
        return _request_error(exc)
    return {"trials": [_summary(r) for r in records]}


@router.get("/{trial_id}", responses=_ONE)
def get_trial(trial_id: str, service: Trials) -> dict[str, Any]:
    """Status, progress, protocol, snapshot of every parameter, metrics, markers, events."""
    try:
        return service.detail(trial_id)
    except TrialNotFound:
        raise _not_found(trial_id) from None


@router.get(
    "/{trial_id}/samples",
    responses={200: {"content": {"text/csv": {}, "application/json": {}}}, **_ONE},
)
def get_samples(
    trial_id: str,
    service: Trials,
    request: Request,
    format: Annotated[Literal["csv", "json"] | None, Query()] = None,
) -> StreamingResponse:
    """The samples, streamed: CSV by default (``t_s, emg, alpha_nmm, ...``), JSON on request."""
    fmt = format
    if fmt is None:
        accept = request.headers.get("accept", "")
        fmt = "json" if "application/json" in accept and "text/csv" not in accept else "csv"
    try:
        if fmt == "json":
            chunks = service.samples_json(trial_id)
            media, ext = "application/json", "json"
        else:
            chunks = service.samples_csv(trial_id)
            media, ext = "text/csv; charset=utf-8", "csv"
    except TrialNotFound:
        raise _not_found(trial_id) from None
    return StreamingResponse(
        chunks,
        media_type=media,
        headers={"Content-Disposition": f'attachment; filename="trial-{trial_id}.{ext}"'},
    )


def _change(trial_id: str, fn: Any, *args: Any) -> Any:
    try:
        return fn(trial_id, *args)
    except TrialNotFound:
        raise _not_found(trial_id) from None
    except TrialConflict as exc:
        raise HTTPException(status.HTTP_409_CONFLICT, str(exc)) from exc


@router.post(
    "/{trial_id}/replay",
    status_code=status.HTTP_201_CREATED,
    responses={
        201: {"description": "the replay (a fast trial, queued); Location names it"},
        **problem_responses(404, 409, 422),
    },
    openapi_extra={
        "requestBody": {
            "required": False,
            "content": {"application/json": {"schema": ReplayRequest.model_json_schema()}},
        }
    },
)
def replay_trial(
    trial_id: str,
    service: Trials,
    response: Response,
    body: Annotated[dict[str, Any] | None, Body(examples=[{"epsilon": 0.008}])] = None,
) -> Any:
    """Run the trial's recorded EMG trace (its ``emg`` column) through the fast simulator
    with another controller, set point or plant: a new trial linked to its source, whose
    metrics end with ``replay`` (side by side, with the differences)."""
    try:
        return _created(response, service.replay, trial_id, body or {})
    except TrialNotFound:
        raise _not_found(trial_id) from None


@router.post("/{trial_id}/abort", responses=_CHANGE)
def abort_trial(trial_id: str, service: Trials) -> dict[str, Any]:
    """Abort a queued or running trial (its samples so far are kept); 409 if it has ended."""
    record: TrialRecord = _change(trial_id, service.abort)
    return record.as_dict()


@router.post("/{trial_id}/stop", responses=_CHANGE)
def stop_recording(trial_id: str, service: Trials) -> dict[str, Any]:
    """End a recording of the live session (status ``done``, with metrics)."""
    record: TrialRecord = _change(trial_id, service.stop_recording)
    return record.as_dict()


@router.post("/{trial_id}/markers", status_code=status.HTTP_201_CREATED, responses=_CHANGE)
def add_marker(trial_id: str, body: MarkerRequest, service: Trials) -> Any:
    """Mark the current time of a running live trial (or ``t_s`` of any trial)."""
    if body.t_s is not None and not math.isfinite(body.t_s):
        raise unprocessable("t_s must be finite", "t_s")
    try:
        return _change(trial_id, service.add_marker, body.label, body.t_s)
    except TrialRequestError as exc:
        return _request_error(exc)


@router.delete("/{trial_id}", status_code=status.HTTP_204_NO_CONTENT, responses=_CHANGE)
def delete_trial(trial_id: str, service: Trials) -> Response:
    """Delete a finished trial and its samples; 409 while it is queued or running."""
    _change(trial_id, service.delete)
    return Response(status_code=status.HTTP_204_NO_CONTENT)
