"""What the viser 3D view shows: the live hand, or a stored trial at a time cursor (``/api/scene``).

Wiring (``server.app``): one line in ``COMPONENTS``, before the ``scene`` service that feeds
viser::

    Component("scene_source", scene.router, service=scene.make_source)

:class:`SceneSource` is the one switch between live and replay: the ``SceneFeeder`` of
``server.view.feeder`` reads :meth:`SceneSource.latest` and :meth:`SceneSource.object_info`, and
these routes set it. It imports nothing of viser, so replay state exists (and is tested)
even when the 3D view is off (``viser_port`` 0).

Endpoints (JSON):

- ``PUT /api/scene/replay`` ``{"trial_id", "t_s"}``: the 3D view shows the trial's stored
  sample nearest ``t_s`` (s, clamped to the trial's span). The trial's columns are read from
  the store on the first PUT and cached, so moving the cursor costs one binary search. 404
  unknown trial, 409 a trial without samples, 422 a bad body.
- ``DELETE /api/scene/replay``: back to the live hand (idempotent).
- ``GET /api/scene``: ``{"mode": "live" | "replay", "trial_id", "t_s", "port"}`` (``t_s``
  the shown sample's time stamp; ``port`` the viser port, ``null`` without a 3D view).
- ``GET /api/scene/ticket``: ``{"ticket", "expires_s"}``, a single-use ticket the page puts
  in the 3D view's URL (``http://HOST:PORT/?ticket=T``) for the view's gate to trade for a
  session cookie (``server.security.tickets``); needs the token when one is configured
  (401 otherwise), 404 without a 3D view. Never cached.

State changes pass the app's one gate (``server.security``), as every PUT/DELETE does.
"""

from __future__ import annotations

import logging
import math
import threading
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Annotated, Any, Literal

import numpy as np
from fastapi import APIRouter, Depends, HTTPException, Request, Response, status
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field

from controller.plant.contact import CONTACT_KINDS
from controller.trials.service import TrialService
from controller.trials.store import FINAL_STATUSES, STORED_COLUMNS, TrialNotFound, TrialRecord
from server.deps import AppContext, ContextDep, Problem, get_service, problem_responses
from server.routes.trials import get_trials
from server.security.token import bearer_token

__all__ = [
    "ReplayRequest",
    "ReplayTrial",
    "SceneSource",
    "ViewTicket",
    "console_object_info",
    "load_replay_trial",
    "make_source",
    "router",
]

logger = logging.getLogger(__name__)


Sample = Mapping[str, float]
LatestFn = Callable[[], Sample | tuple[int, Sample] | None]
ObjectInfoFn = Callable[[], tuple[str, float]]


def console_object_info(console: Any) -> ObjectInfoFn:
    """``() -> (object_kind, contact_rad)`` of the live console's object.

    A hardware hand grasps a real object the console cannot see: ``"none"`` (hidden), with
    the configured contact angle, rad.
    """

    def object_info() -> tuple[str, float]:
        contact = console.plant.contact
        if not console.simulated:
            return "none", float(contact.contact_rad)
        return str(contact.kind), float(contact.contact_rad)

    return object_info


@dataclass(frozen=True, eq=False)
class ReplayTrial:
    """A stored trial's samples, cached for the replay cursor.

    Parameters
    ----------
    trial_id : str
        The trial's id.
    columns : mapping of str to ndarray
        Every column of ``controller.trials.store.STORED_COLUMNS``, float64, shape ``(n,)``
        with ``n >= 1``, ordered by ``seq``; ``t_s`` non-decreasing, s.
    object_kind : str or None
        Object of the trial (its snapshot's or protocol's ``object.kind``), ``None`` when the
        trial does not say (the live object is shown).
    contact_rad : float or None
        Its first-contact angle, rad, ``None`` when the trial does not say.
    final : bool
        Whether the trial had ended when it was read (a running one is re-read).
    """

    trial_id: str
    columns: Mapping[str, NDArray[np.float64]]
    object_kind: str | None = None
    contact_rad: float | None = None
    final: bool = True

    def __post_init__(self) -> None:
        missing = [c for c in STORED_COLUMNS if c not in self.columns]
        if missing:
            raise ValueError(f"columns: missing {missing}")
        n = len(self.columns["t_s"])
        if n == 0:
            raise ValueError("columns: the trial has no samples")
        if any(len(self.columns[c]) != n for c in STORED_COLUMNS):
            raise ValueError("columns: columns have different lengths")
        if self.object_kind is not None and self.object_kind not in CONTACT_KINDS:
            raise ValueError(
                f"object_kind must be one of {CONTACT_KINDS} or None, got {self.object_kind!r}"
            )
        if self.contact_rad is not None and not math.isfinite(self.contact_rad):
            raise ValueError(f"contact_rad must be finite or None, got {self.contact_rad!r}")

    @property
    def n_samples(self) -> int:
        """Number of cached samples."""
        return len(self.columns["t_s"])

    def index_at(self, t_s: float) -> int:
        """Index of the sample whose ``t_s`` is nearest ``t_s`` (s); ties go to the earlier.

        One binary search: cheap enough for every cursor move.
        """
        t = self.columns["t_s"]
        i = int(np.searchsorted(t, t_s, side="left"))
        if i <= 0:
            return 0
        if i >= len(t):
            return len(t) - 1
        return i - 1 if t_s - t[i - 1] <= t[i] - t_s else i

    def sample(self, index: int) -> dict[str, float]:
        """Sample ``index`` as ``{column: value}`` (Python floats, NaN where stored NULL)."""
        return {c: float(self.columns[c][index]) for c in STORED_COLUMNS}


@dataclass(frozen=True)
class _Replay:
    """What the view shows in replay: replaced whole, so the feeder reads it in one step."""

    trial: ReplayTrial
    index: int
    sample: dict[str, float]


class SceneSource:
    """The 3D view's source: the live telemetry ring, or one stored trial at a cursor.

    Parameters
    ----------
    live_latest : callable
        The live sample (``TelemetryRing.latest``: ``(seq, sample)`` or ``None``).
    live_object_info : callable
        ``(object_kind, contact_rad)`` of the live object.

    :meth:`latest` and :meth:`object_info` are what ``server.view.feeder.SceneFeeder`` calls (its
    thread, 40 Hz): they only read one attribute and allocate nothing in live mode.
    :meth:`replay` and :meth:`live` are called by the routes (FastAPI's thread pool).
    """

    def __init__(self, live_latest: LatestFn, live_object_info: ObjectInfoFn) -> None:
        self._live_latest = live_latest
        self._live_object_info = live_object_info
        self._view: _Replay | None = None
        self._cache: ReplayTrial | None = None
        # Serialises the routes' changes; the feeder reads ``_view`` without it (one load).
        self._lock = threading.Lock()

    @classmethod
    def for_console(cls, console: Any) -> SceneSource:
        """A source on a console's telemetry ring and object."""
        return cls(console.ring.latest, console_object_info(console))

    # -- the feeder's side ------------------------------------------------------------

    def latest(self) -> Sample | tuple[int, Sample] | None:
        """The replayed sample while replay is on, else the live ring's latest."""
        view = self._view
        if view is not None:
            return view.sample
        return self._live_latest()

    def object_info(self) -> tuple[str, float]:
        """``(object_kind, contact_rad)``: the replayed trial's where it says, else live."""
        view = self._view
        if view is not None:
            kind, contact = view.trial.object_kind, view.trial.contact_rad
            if kind is not None and contact is not None:
                return kind, contact
        live_kind, live_contact_rad = self._live_object_info()
        if view is None:
            return live_kind, live_contact_rad
        return (
            kind if kind is not None else live_kind,
            contact if contact is not None else live_contact_rad,
        )

    # -- the routes' side -------------------------------------------------------------

    def cached(self, trial_id: str) -> ReplayTrial | None:
        """The cached trial if it is ``trial_id`` and had ended when read, else ``None``."""
        cache = self._cache
        if cache is not None and cache.trial_id == trial_id and cache.final:
            return cache
        return None

    def replay(self, trial: ReplayTrial, t_s: float) -> dict[str, float]:
        """Show ``trial``'s sample nearest ``t_s`` (s); caches ``trial``. Returns the sample."""
        if not math.isfinite(t_s):
            raise ValueError(f"t_s must be finite, got {t_s!r}")
        index = trial.index_at(t_s)
        view = _Replay(trial=trial, index=index, sample=trial.sample(index))
        with self._lock:
            self._cache = trial
            self._view = view
        return view.sample

    def live(self) -> None:
        """Back to the live hand (the cache is kept for the next replay)."""
        with self._lock:
            self._view = None

    def clear(self) -> None:
        """Live, and drop the cached trial."""
        with self._lock:
            self._view = None
            self._cache = None

    @property
    def mode(self) -> Literal["live", "replay"]:
        """``"replay"`` while a trial is shown, else ``"live"``."""
        return "live" if self._view is None else "replay"

    def state(self) -> dict[str, Any]:
        """``{"mode", "trial_id", "t_s"}`` (``None`` ids and times when live)."""
        view = self._view
        if view is None:
            return {"mode": "live", "trial_id": None, "t_s": None}
        return {"mode": "replay", "trial_id": view.trial.trial_id, "t_s": view.sample["t_s"]}

    # -- service lifecycle (server.app) ------------------------------------------------

    def start(self) -> None:
        """Nothing to start (a service for ``server.app``)."""

    def stop(self) -> None:
        """Back to live and drop the cache."""
        self.clear()

    def stats(self) -> dict[str, Any]:
        """``state()`` plus the cached trial's size, for ``/api/health``."""
        cache = self._cache
        return {**self.state(), "cached_samples": 0 if cache is None else cache.n_samples}


def make_source(ctx: AppContext) -> SceneSource:
    """The ``server.app`` service factory: a source on ``ctx.console``."""
    return SceneSource.for_console(ctx.console)


def _object_of(record: TrialRecord) -> tuple[str | None, float | None]:
    """``object.kind`` / ``object.contact_rad`` of the trial's snapshot, else its protocol."""
    kind: str | None = None
    contact: float | None = None
    for doc in (record.snapshot, record.protocol):
        obj = doc.get("object") if isinstance(doc, Mapping) else None
        if not isinstance(obj, Mapping):
            continue
        k = obj.get("kind")
        if kind is None and isinstance(k, str) and k in CONTACT_KINDS:
            kind = k
        c = obj.get("contact_rad")
        if contact is None and isinstance(c, int | float) and math.isfinite(c):
            contact = float(c)
    return kind, contact


def load_replay_trial(service: TrialService, trial_id: str) -> ReplayTrial | None:
    """The trial's samples from the store (in bounded chunks), or ``None`` without samples.

    Raises
    ------
    controller.trials.store.TrialNotFound
        No trial ``trial_id``.
    """
    record = service.get(trial_id)
    chunks: dict[str, list[NDArray[np.float64]]] = {c: [] for c in STORED_COLUMNS}
    for _, cols in service.store.iter_samples(trial_id):
        for c in STORED_COLUMNS:
            chunks[c].append(cols[c])
    if not chunks["t_s"]:
        return None
    kind, contact = _object_of(record)
    return ReplayTrial(
        trial_id=trial_id,
        columns={c: np.concatenate(chunks[c]) for c in STORED_COLUMNS},
        object_kind=kind,
        contact_rad=contact,
        final=record.status in FINAL_STATUSES,
    )


def get_source(ctx: ContextDep) -> SceneSource:
    """The app's :class:`SceneSource` (503 when the app has none)."""
    source = get_service(ctx, "scene_source")
    if not isinstance(source, SceneSource):
        raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE, "the scene source is not running")
    return source


Source = Annotated[SceneSource, Depends(get_source)]
router = APIRouter(prefix="/api/scene", tags=["scene"], responses=problem_responses(503))


class ReplayRequest(BaseModel):
    """Body of ``PUT /api/scene/replay``."""

    model_config = ConfigDict(extra="forbid")
    trial_id: Annotated[str, Field(min_length=1, max_length=200, examples=["3f2a9c1e"])]
    t_s: Annotated[float, Field(allow_inf_nan=False, examples=[1.25])]


class SceneState(BaseModel):
    """What the 3D view shows."""

    mode: Literal["live", "replay"]
    trial_id: str | None
    t_s: float | None
    port: int | None


def _port(ctx: AppContext) -> int | None:
    """The 3D view's (public) port while it runs, else ``None``."""
    service = ctx.services.get("scene")
    if service is None or not getattr(service, "running", False):
        return None
    port = getattr(service, "port", None)
    return int(port) if isinstance(port, int) else None


def _answer(ctx: AppContext, source: SceneSource) -> SceneState:
    return SceneState(**source.state(), port=_port(ctx))


@router.get("", response_model=SceneState)
def get_scene(ctx: ContextDep, source: Source) -> SceneState:
    """What the 3D view shows: ``live`` or ``replay`` (trial and sample time), and its port."""
    return _answer(ctx, source)


class ViewTicket(BaseModel):
    """A single-use ticket for the 3D view (``GET /api/scene/ticket``)."""

    ticket: str
    expires_s: float


@router.get(
    "/ticket",
    response_model=ViewTicket,
    responses={
        401: {"model": Problem, "description": "the token is missing or wrong"},
        404: {"model": Problem, "description": "the console runs without a 3D view"},
    },
)
def get_ticket(request: Request, response: Response, ctx: ContextDep) -> ViewTicket:
    """A ticket the page trades, in the 3D view's URL, for the view's session cookie.

    Checked here too (not only by the app's gate, which may let reads pass): a ticket is a
    session of the live view, so it needs the token when one is configured.
    """
    security = ctx.security
    token_required = bool(ctx.settings.token) or bool(
        getattr(getattr(security, "policy", None), "token_required", False)
    )
    if token_required:
        presented = bearer_token(request.headers.get("authorization"))
        ok = security.token_ok(presented) if security is not None else False
        if not ok:
            raise HTTPException(
                status.HTTP_401_UNAUTHORIZED,
                "a 3D-view ticket needs 'Authorization: Bearer <token>'",
                headers={"WWW-Authenticate": "Bearer"},
            )
    tickets = getattr(ctx.services.get("scene"), "tickets", None)
    if tickets is None:
        raise HTTPException(status.HTTP_404_NOT_FOUND, "this console has no 3D view")
    response.headers["Cache-Control"] = "no-store"
    return ViewTicket(ticket=tickets.issue(), expires_s=tickets.ticket_ttl_s)


@router.put("/replay", response_model=SceneState, responses=problem_responses(404, 409, 422))
def put_replay(
    body: ReplayRequest, request: Request, ctx: ContextDep, source: Source
) -> SceneState:
    """Show the trial's stored sample nearest ``t_s`` in the 3D view.

    Plain ``def``: the first PUT of a trial reads its samples from SQLite in the thread pool.
    """
    trial = source.cached(body.trial_id)
    if trial is None:
        service = get_trials(request)
        try:
            trial = load_replay_trial(service, body.trial_id)
        except TrialNotFound:
            raise HTTPException(
                status.HTTP_404_NOT_FOUND, f"no trial with id {body.trial_id!r}"
            ) from None
        if trial is None:
            raise HTTPException(
                status.HTTP_409_CONFLICT, f"trial {body.trial_id!r} has no samples yet"
            )
    source.replay(trial, body.t_s)
    return _answer(ctx, source)


@router.delete("/replay", response_model=SceneState)
def delete_replay(ctx: ContextDep, source: Source) -> SceneState:
    """Back to the live hand (idempotent)."""
    source.live()
    return _answer(ctx, source)
