"""Studies (grids and Monte Carlo sweeps of fast trials): ``/api/studies``.

Wiring (``server.app``): one line in ``COMPONENTS``::

    Component("studies", studies.router, service=studies.make_service)

:class:`StudyService` opens the trial store in ``settings.data_dir`` and runs the studies one
at a time, in order, on its own thread, in ``settings.study_jobs`` worker processes (never in
the server's process: the simulator holds the GIL while it runs) or on the Dask cluster at
``settings.study_scheduler``. Progress goes out on the console's event bus as
``{"type": "study", "id", "status", "done", "total", "runs_per_s", "eta_s", "elapsed_s"}``
(about twice a second, and at the start and end), so every websocket client receives it as a
``study`` frame; such messages are left out of the bus's history (``GET /api/state``).

Endpoints:

- ``POST /api/studies``: a :class:`~controller.trials.study.StudySpec` (``base`` may be left out
  for ``preset``, default ``paper-grasp``; ``duration_s`` sets the base's); 201 with
  ``Location``; 422 naming the field (a study larger than ``settings.max_study_runs`` is
  refused on ``n`` or ``grid``); 429 when ``MAX_PENDING`` studies are already queued or running.
- ``GET /api/studies``: ``{"studies": [...]}`` newest first (without ``spec``).
- ``GET /api/studies/{id}``: the study with its ``spec`` and ``summary`` (percentiles,
  fractions, ``worst`` runs with the trial ``document`` each: ``POST /api/trials`` replays one).
- ``GET /api/studies/{id}/runs?format=json|csv|parquet``: the runs (JSON: column arrays).
- ``POST /api/studies/{id}/cancel``: stops a queued or running study (finished runs kept); 409
  once it has ended. ``DELETE /api/studies/{id}``: 204; 409 while queued or running.

State changes pass the app's gate (``server.security``) like every other route.
"""

from __future__ import annotations

import logging
import queue
import threading
from pathlib import Path
from typing import Annotated, Any

from fastapi import APIRouter, Body, Depends, HTTPException, Query, Request, Response, status
from fastapi.responses import JSONResponse, StreamingResponse
from pydantic import ValidationError

from controller.sim.presets import PRESETS
from controller.sim.scenario import Scenario
from controller.trials.store import TrialStore
from controller.trials.studies import RUN_COLUMNS, StudyNotFound, StudyRecord, StudyStore, run_study
from controller.trials.study import StudySpec
from server.deps import problem_responses

logger = logging.getLogger(__name__)

MAX_PENDING = 4
"""Studies queued or running at once; a fifth ``POST`` is 429."""
ACTIVE = ("queued", "running")


class StudyService:
    """Runs stored studies one at a time on a thread (``start``/``stop``/``stats``)."""

    def __init__(
        self,
        data_dir: Path,
        events: Any = None,
        *,
        jobs: int = 1,
        scheduler: str | None = None,
        max_runs: int = 100_000,
    ) -> None:
        self.data_dir = Path(data_dir)
        self.events = events
        self.jobs = jobs
        self.scheduler = scheduler
        self.max_runs = max_runs
        self.store: TrialStore | None = None
        self.studies: StudyStore | None = None
        self._queue: queue.Queue[str | None] = queue.Queue()
        self._cancels: dict[str, threading.Event] = {}
        self._user_cancelled: set[str] = set()
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self.last_progress: dict[str, Any] | None = None

    def start(self) -> None:
        if self._thread is not None:
            return
        self.store = TrialStore(self.data_dir, recover=False)
        self.studies = StudyStore(self.store)
        interrupted = self.studies.recover()
        if interrupted:
            logger.warning("studies interrupted by the last shutdown: %s", interrupted)
        self._thread = threading.Thread(target=self._run, name="studies", daemon=True)
        self._thread.start()

    def stop(self) -> None:
        thread, self._thread = self._thread, None
        if thread is None:
            return
        with self._lock:
            cut_short = set(self._cancels) - self._user_cancelled
            for cancel in self._cancels.values():
                cancel.set()
        self._queue.put(None)
        thread.join(60.0)
        if self.studies is not None:
            # A study the stop cut short is "interrupted", not "cancelled" (nobody asked).
            for sid in cut_short:
                if self.studies.get(sid).status in ("queued", "running", "cancelled"):
                    self.studies.update(sid, status="interrupted")
            self.studies.recover()
        if self.store is not None:
            self.store.close()
        self.store = self.studies = None

    def stats(self) -> dict[str, Any]:
        with self._lock:
            pending = len(self._cancels)
        return {"running": self._thread is not None, "pending": pending}

    # -- requests --------------------------------------------------------------------------

    def submit(self, spec: StudySpec) -> StudyRecord:
        studies = self._require()
        with self._lock:
            if len(self._cancels) >= MAX_PENDING:
                raise TooMany(f"{MAX_PENDING} studies are already queued or running")
            sid = studies.create(spec)
            self._cancels[sid] = threading.Event()
        self._queue.put(sid)
        return studies.get(sid)

    def cancel(self, study_id: str) -> StudyRecord:
        studies = self._require()
        record = studies.get(study_id)
        with self._lock:
            cancel = self._cancels.get(study_id)
            if cancel is not None:
                self._user_cancelled.add(study_id)
        if cancel is None or record.status not in ACTIVE:
            raise Conflict(f"study {study_id} has ended ({record.status})")
        cancel.set()
        if record.status == "queued":
            studies.update(study_id, status="cancelled")
        return studies.get(study_id)

    def _require(self) -> StudyStore:
        if self.studies is None:
            raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE, "studies are not running")
        return self.studies

    # -- thread ------------------------------------------------------------------------------

    def _publish(self, frame: dict[str, Any]) -> None:
        self.last_progress = frame
        publish = getattr(self.events, "publish", None)
        if callable(publish):
            publish(frame, keep=False)

    def _run(self) -> None:
        while True:
            sid = self._queue.get()
            if sid is None:
                return
            with self._lock:
                cancel = self._cancels.get(sid)
            try:
                studies = self._require()
                if cancel is None or cancel.is_set():
                    continue
                run_study(
                    studies,
                    sid,
                    jobs=self.jobs,
                    scheduler=self.scheduler,
                    on_progress=self._publish,
                    cancel=cancel,
                    inline=False,
                )
            except Exception:
                logger.exception("study %s failed", sid)
            finally:
                with self._lock:
                    self._cancels.pop(sid, None)
                    self._user_cancelled.discard(sid)


class TooMany(Exception):
    """Too many studies pending (429)."""


class Conflict(Exception):
    """The study is not in a state for that (409)."""


def make_service(ctx: Any) -> StudyService:
    """The ``server.app`` service factory (store in ``ctx.settings.data_dir``; progress on
    ``ctx.console.events``)."""
    settings = ctx.settings
    return StudyService(
        Path(settings.data_dir),
        ctx.console.events,
        jobs=settings.study_jobs,
        scheduler=settings.study_scheduler,
        max_runs=settings.max_study_runs,
    )


def get_studies(request: Request) -> StudyService:
    """The service from ``app.state.ctx.services["studies"]`` or ``app.state.studies``."""
    service: Any = getattr(request.app.state, "studies", None)
    if service is None:
        ctx = getattr(request.app.state, "ctx", None)
        service = getattr(ctx, "services", {}).get("studies") if ctx is not None else None
    if not isinstance(service, StudyService) or service.studies is None:
        raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE, "studies are not running")
    return service


Studies = Annotated[StudyService, Depends(get_studies)]
router = APIRouter(prefix="/api/studies", tags=["studies"], responses=problem_responses(503))


def _unprocessable(errors: list[dict[str, Any]]) -> JSONResponse:
    message = "; ".join(f"{'.'.join(str(x) for x in e['loc'][1:]) or 'body'}: {e['msg']}"
                        for e in errors)  # fmt: skip
    return JSONResponse(status_code=422, content={"detail": errors, "message": message})


def _validation(exc: ValidationError, prefix: tuple[str, ...] = ()) -> JSONResponse:
    return _unprocessable(
        [
            {"loc": ["body", *prefix, *err["loc"]], "msg": err["msg"], "type": err["type"]}
            for err in exc.errors(include_url=False)
        ]
    )


def _not_found(study_id: str) -> HTTPException:
    return HTTPException(status.HTTP_404_NOT_FOUND, f"no study with id {study_id!r}")


@router.post(
    "",
    status_code=status.HTTP_201_CREATED,
    responses={201: {"description": "created and queued"}, **problem_responses(422)},
)
def create_study(
    service: Studies,
    response: Response,
    body: Annotated[
        dict[str, Any],
        Body(
            description="A study: kind grid (grid: values per parameter) or montecarlo "
            "(n, seed, distributions), around base (a trial document) or preset",
            examples=[
                {
                    "name": "mismatch",
                    "kind": "grid",
                    "preset": "paper-grasp",
                    "grid": {"epsilon": [0.002, 0.004, 0.008], "k_scale": [0.8, 1.0, 1.2]},
                }
            ],
        ),
    ],
) -> Any:
    """Queue a study; it runs when the ones before it have ended."""
    body = dict(body)
    preset = body.pop("preset", None)
    duration = body.pop("duration_s", None)
    if "base" not in body:
        name = preset if preset is not None else "paper-grasp"
        if not isinstance(name, str) or name not in PRESETS:
            msg = f"unknown preset {name!r} (known: {', '.join(PRESETS)})"
            return _unprocessable([{"loc": ["body", "preset"], "msg": msg, "type": "value_error"}])
        body["base"] = dict(PRESETS[name])
    if duration is not None and isinstance(body["base"], dict):
        body["base"] = {**body["base"], "duration_s": duration}  # validated with the base
    try:
        spec = StudySpec.model_validate(body)
    except ValidationError as exc:
        return _validation(exc)
    try:
        Scenario.model_validate({**spec.base, "pace": "fast"})
    except ValidationError as exc:
        return _validation(exc, ("base",))
    if spec.n_runs > service.max_runs:
        field = "n" if spec.kind == "montecarlo" else "grid"
        msg = f"{spec.n_runs} runs: at most {service.max_runs} per study (settings.max_study_runs)"
        return _unprocessable([{"loc": ["body", field], "msg": msg, "type": "value_error"}])
    try:
        record = service.submit(spec)
    except TooMany as exc:
        raise HTTPException(status.HTTP_429_TOO_MANY_REQUESTS, str(exc)) from None
    response.headers["Location"] = f"/api/studies/{record.id}"
    return record.as_dict()


@router.get("")
def list_studies(
    service: Studies,
    limit: Annotated[int, Query(ge=1, le=1000)] = 100,
    offset: Annotated[int, Query(ge=0, le=2**31 - 1)] = 0,
) -> dict[str, Any]:
    """The studies, newest first (without their spec)."""
    studies = service._require()
    return {
        "studies": [s.as_dict(spec=False) for s in studies.list_studies(limit=limit, offset=offset)]
    }


@router.get("/{study_id}", responses=problem_responses(404))
def get_study(service: Studies, study_id: str) -> dict[str, Any]:
    """A study with its spec, progress (``n_done`` of ``n_runs``) and summary."""
    try:
        return service._require().get(study_id).as_dict()
    except StudyNotFound:
        raise _not_found(study_id) from None


@router.get(
    "/{study_id}/runs",
    responses={
        200: {"content": {"text/csv": {}, "application/vnd.apache.parquet": {}}},
        **problem_responses(404),
    },
)
def get_runs(
    service: Studies,
    study_id: str,
    format: Annotated[str, Query(pattern="^(json|csv|parquet)$")] = "json",
) -> Any:
    """The runs: JSON column arrays (``{"id", "n", "columns": {name: [...]}}``), CSV or Parquet."""
    studies = service._require()
    try:
        if format == "csv":
            studies.get(study_id)
            return StreamingResponse(
                studies.csv_chunks(study_id),
                media_type="text/csv",
                headers={"Content-Disposition": f'attachment; filename="study-{study_id}.csv"'},
            )
        if format == "parquet":
            return Response(
                studies.parquet_bytes(study_id),
                media_type="application/vnd.apache.parquet",
                headers={"Content-Disposition": f'attachment; filename="study-{study_id}.parquet"'},
            )
        runs = studies.runs(study_id)
    except StudyNotFound:
        raise _not_found(study_id) from None
    return {
        "id": study_id,
        "n": len(runs),
        "columns": {c: [r[c] for r in runs] for c in RUN_COLUMNS},
    }


@router.post("/{study_id}/cancel", responses=problem_responses(404, 409))
def cancel_study(service: Studies, study_id: str) -> dict[str, Any]:
    """Stop a queued or running study (the finished runs are kept)."""
    try:
        return service.cancel(study_id).as_dict(spec=False)
    except StudyNotFound:
        raise _not_found(study_id) from None
    except Conflict as exc:
        raise HTTPException(status.HTTP_409_CONFLICT, str(exc)) from None


@router.delete(
    "/{study_id}", status_code=status.HTTP_204_NO_CONTENT, responses=problem_responses(404, 409)
)
def delete_study(service: Studies, study_id: str) -> Response:
    """Delete a study and its runs (409 while it is queued or running)."""
    studies = service._require()
    try:
        record = studies.get(study_id)
        if record.status in ACTIVE:
            raise HTTPException(status.HTTP_409_CONFLICT, f"study {study_id} is {record.status}")
        studies.delete(study_id)
    except StudyNotFound:
        raise _not_found(study_id) from None
    return Response(status_code=status.HTTP_204_NO_CONTENT)
