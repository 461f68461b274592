"""The trial service behind ``/api/trials`` and ``myohand trial``: create, list, read, export,
abort, stop, markers, delete.

Lifecycle: ``TrialService(store, console)`` then :meth:`start` (the writer thread; the fast
worker process starts with the first fast trial, or at once with ``warm_fast_worker``) and
:meth:`stop` (ends live trials as ``interrupted``, writes what is queued, stops the worker if
one started); both idempotent. ``console`` is the running
:class:`~controller.runtime.port.ConsolePort`, or ``None`` (no live session: realtime trials
and recordings are refused).

Errors: :class:`TrialNotFound` (HTTP 404), :class:`TrialConflict` (409: a second live trial,
no live session, deleting a running trial), ``pydantic.ValidationError`` /
:class:`TrialRequestError` (422, naming the field), :class:`TrialQueueFull` (429).

Bounds (:class:`TrialLimits`, from the server's settings): the document model bounds what is
intrinsic (``duration_s`` <= 3600 s, ``rate_hz`` <= 10 kHz, names <= 200 characters, at most
10 000 EMG steps); the service bounds what a deployment can afford: samples per trial
(``duration_s`` x rate: the document's ``rate_hz`` for a fast trial, the loop's for a live
one), the longest live trial or recording (a recording without ``max_duration_s`` gets the
longest and stops by itself there), and the fast trials waiting to run.
"""

from __future__ import annotations

import json
import logging
import math
import threading
import time
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from controller.runtime.port import ConsolePort
from controller.sim.samples import samples_to_csv_text
from controller.trials.fast_runner import FastRunner, FastRunnerStopped
from controller.trials.fast_worker import execute_fast_trial
from controller.trials.live import LiveLink, LiveRun
from controller.trials.replay import ReplayError, ReplayPlan, ReplayRequest, plan_replay
from controller.trials.snapshot import scenario_snapshot
from controller.trials.store import (
    FINAL_STATUSES,
    STATUSES,
    STORED_COLUMNS,
    TrialNotFound,
    TrialRecord,
    TrialStateError,
    TrialStore,
)
from controller.trials.writer import SampleWriter

log = logging.getLogger(__name__)

EXPORT_CHUNK_ROWS = 2_000
"""Rows per chunk of a samples export. Formatting a chunk as CSV takes ~0.9 kB per row at
its peak, and a server runs each chunk on whichever pool thread is free: small chunks keep
that transient (and what the allocator keeps of it, per thread) near 2 MiB."""

__all__ = [
    "RecordingRequest",
    "ReplayRequest",
    "TrialConflict",
    "TrialLimits",
    "TrialNotFound",
    "TrialQueueFull",
    "TrialRequestError",
    "TrialService",
    "run_replay_inline",
]


class TrialConflict(TrialStateError):
    """The request conflicts with the current state (HTTP 409)."""


class TrialRequestError(ValueError):
    """A request value that is wrong (HTTP 422); ``field`` names it."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}")
        self.field = field
        self.message = message


class TrialQueueFull(RuntimeError):
    """Too many fast trials are waiting to run (HTTP 429)."""


@dataclass(frozen=True, slots=True)
class TrialLimits:
    """What one deployment lets a request make the service hold or do (``None``: no bound).

    The defaults are ``server.settings.Settings``' (``max_trial_samples``,
    ``max_recording_s``, ``max_queued_trials``).
    """

    max_samples: int | None = 20_000_000
    """Most samples in one trial (``duration_s`` x rate)."""
    max_recording_s: float | None = 3600.0
    """Longest live trial or recording, s; a recording without ``max_duration_s`` gets it."""
    max_queued: int | None = 8
    """Most fast trials waiting to run (the running one not counted)."""

    @classmethod
    def from_settings(cls, settings: Any) -> TrialLimits:
        return cls(
            max_samples=int(settings.max_trial_samples),
            max_recording_s=float(settings.max_recording_s),
            max_queued=int(settings.max_queued_trials),
        )


class RecordingRequest(BaseModel):
    """``POST /api/trials`` body that starts a recording of the live session."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    kind: Literal["recording"]
    name: str = Field("", max_length=200)
    max_duration_s: float | None = Field(None, gt=0, le=24 * 3600, allow_inf_nan=False)


class TrialService:
    """Trials over a :class:`TrialStore`, a sample writer, a fast runner and the live loop.

    Parameters
    ----------
    store : TrialStore
        The open store (the service does not close it).
    console : ConsolePort or None
        The live session, or ``None``.
    fast_mode : {"process", "thread"}
        How fast trials run (see :class:`~controller.trials.fast_runner.FastRunner`).
    flush_interval_s : float
        The writer's longest wait before a commit, s.
    warm_fast_worker : bool
        Start the fast worker in the background at :meth:`start` (compiling the simulator),
        so the first fast trial does not wait for it. Off by default: the worker then
        starts with the first fast trial, and a console that runs none never pays for it.
    limits : TrialLimits
        Samples per trial, the longest live trial, the fast queue (see the module docstring).
    """

    def __init__(
        self,
        store: TrialStore,
        console: ConsolePort | None = None,
        *,
        fast_mode: str = "process",
        flush_interval_s: float = 0.25,
        warm_fast_worker: bool = False,
        limits: TrialLimits | None = None,
    ) -> None:
        self.store = store
        self.limits = limits if limits is not None else TrialLimits()
        self.console = console
        self.writer = SampleWriter(store, flush_interval_s=flush_interval_s)
        self.fast = FastRunner(store, mode=fast_mode)
        self.warm_fast_worker = warm_fast_worker
        self._live: dict[str, LiveRun] = {}
        self._lock = threading.Lock()
        self._queue_lock = threading.Lock()
        self._started = False

    # -- lifecycle ---------------------------------------------------------------------------

    def start(self) -> None:
        if self._started:
            return
        self.writer.start()
        self.fast.start()
        if self.warm_fast_worker:
            try:
                self.fast.warm()
            except Exception:  # optional: the first fast trial starts the worker instead
                log.exception("could not start the fast-trial worker ahead of time")
        self._started = True

    def stop(self, timeout_s: float = 10.0) -> None:
        """End live trials as ``interrupted``, write what is queued, stop the worker."""
        if not self._started:
            return
        with self._lock:
            runs = list(self._live.values())
        for run in runs:
            run.stop("interrupted", "the server stopped during the trial")
        for run in runs:
            run.join(timeout_s)
        self.fast.stop(timeout_s)
        self.writer.stop(timeout_s)
        self._started = False

    def __enter__(self) -> TrialService:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # -- create ------------------------------------------------------------------------------

    def create(self, document: Mapping[str, Any]) -> TrialRecord:
        """Create and start a trial from a trial document or a recording request.

        A body with ``"kind": "recording"`` starts a recording of the live session; any
        other body is a trial document (docs/design.md §7, plus ``pace``).

        Raises
        ------
        pydantic.ValidationError
            An invalid document (the errors name the field).
        TrialRequestError
            The trial exceeds a bound of :attr:`limits` (samples, live duration).
        TrialConflict
            A live trial is already running, or there is no live session for one.
        TrialQueueFull
            ``limits.max_queued`` fast trials are already waiting.
        """
        from controller.sim import Scenario

        if not self._started:
            raise TrialConflict("the trial service is not running")
        if not isinstance(document, Mapping):
            raise TrialRequestError("body", "must be a JSON object")
        if document.get("kind") == "recording":
            return self._create_recording(RecordingRequest.model_validate(dict(document)))
        scenario = Scenario.model_validate(dict(document))
        protocol = scenario.model_dump(mode="json")
        name = scenario.name or None
        if scenario.pace == "fast":
            self._check_samples("duration_s", scenario.duration_s, scenario.rate_hz, "rate_hz")
            snapshot = scenario_snapshot(scenario)
            with self._queue_lock:
                self._check_queue()
                tid = self.store.create_trial(protocol, pace="fast", name=name, snapshot=snapshot)
                self._submit_fast(tid, protocol)
            return self.store.get_trial(tid)
        self._check_live_duration("duration_s", scenario.duration_s)
        if scenario.emg.kind != "steps":
            raise TrialRequestError(
                "emg.kind", "a realtime trial drives the slider from steps; a trace runs fast"
            )
        return self._start_live(
            protocol,
            name=name,
            kind="scripted",
            steps=[(float(t), float(e)) for t, e in getattr(scenario.emg, "steps", [])],
            duration_s=scenario.duration_s,
        )

    def replay(self, trial_id: str, request: Mapping[str, Any] | ReplayRequest) -> TrialRecord:
        """Replay a stored trial's recorded EMG through the fast simulator with ``request``'s
        changes (:mod:`controller.trials.replay`): a new fast trial linked to its source.

        Raises
        ------
        TrialNotFound
            No trial ``trial_id`` (404).
        pydantic.ValidationError
            A bad request field, or a combination that is no valid trial document (422).
        TrialConflict
            The source is still running or has no samples, or the service is not running (409).
        TrialRequestError, TrialQueueFull
            Beyond ``max_trial_samples`` (422) or a full fast queue (429).
        """
        if not self._started:
            raise TrialConflict("the trial service is not running")
        if not isinstance(request, ReplayRequest):
            if not isinstance(request, Mapping):
                raise TrialRequestError("body", "must be a JSON object")
            request = ReplayRequest.model_validate(dict(request))
        plan = _plan(self.store, trial_id, request)
        scenario = plan.scenario
        self._check_samples("duration_s", scenario.duration_s, scenario.rate_hz, "rate_hz")
        snapshot = {**scenario_snapshot(scenario), "replay": plan.info}
        with self._queue_lock:
            self._check_queue()
            tid = self.store.create_trial(
                plan.protocol, pace="fast", name=plan.name, snapshot=snapshot, source_id=trial_id
            )
            self._submit_fast(tid, plan.protocol)
        return self.store.get_trial(tid)

    # -- bounds ------------------------------------------------------------------------------

    def _check_samples(self, field: str, duration_s: float, rate_hz: float, rate: str) -> None:
        cap = self.limits.max_samples
        n = max(1, round(duration_s * rate_hz))
        if cap is not None and n > cap:
            raise TrialRequestError(
                field,
                f"{duration_s:g} s at {rate_hz:g} Hz ({rate}) is {n} samples; a trial may have "
                f"at most {cap} (max_trial_samples)",
            )

    def _loop_rate_hz(self) -> float | None:
        """The live loop's rate (as :class:`LiveLink` finds it), ``None`` without a loop."""
        return None if self.console is None else float(self.console.config.rate_hz)

    def _check_live_duration(self, field: str, duration_s: float) -> None:
        longest = self.limits.max_recording_s
        if longest is not None and duration_s > longest:
            raise TrialRequestError(
                field, f"a live trial may last at most {longest:g} s (max_recording_s)"
            )
        rate = self._loop_rate_hz()
        if rate is not None:
            self._check_samples(field, duration_s, rate, "the loop's rate")

    def _check_queue(self) -> None:
        """Refuse a fast trial when ``limits.max_queued`` are already waiting (holds
        ``_queue_lock``, so that concurrent requests cannot all pass)."""
        cap = self.limits.max_queued
        if cap is None:
            return
        waiting = 0
        for tid in self.fast.pending():
            try:
                waiting += self.store.get_trial(tid).status == "queued"
            except TrialNotFound:
                continue
        if waiting >= cap:
            raise TrialQueueFull(
                f"{waiting} fast trials are already waiting to run (max_queued_trials = {cap}); "
                "wait for some to finish, or abort them, and try again"
            )

    def _submit_fast(self, trial_id: str, protocol: dict[str, Any]) -> None:
        """Hand a created trial to the fast runner; a trial it cannot take does not stay
        ``queued``: it ends ``interrupted`` (the service stopped meanwhile, 409) or ``failed``
        (the worker could not be started; the reason is on the trial)."""
        try:
            self.fast.submit(trial_id, protocol)
        except FastRunnerStopped as exc:
            self.store.finish_trial(trial_id, "interrupted", error="the trial service stopped")
            raise TrialConflict("the trial service is not running") from exc
        except Exception as exc:
            log.exception("could not start fast trial %s", trial_id)
            reason = f"could not start the fast-trial worker: {type(exc).__name__}: {exc}"
            self.store.finish_trial(trial_id, "failed", error=reason)

    def _create_recording(self, request: RecordingRequest) -> TrialRecord:
        if request.max_duration_s is None:
            if self.limits.max_recording_s is not None:
                request = request.model_copy(update={"max_duration_s": self.limits.max_recording_s})
        else:
            self._check_live_duration("max_duration_s", request.max_duration_s)
        protocol = request.model_dump(mode="json")
        return self._start_live(
            protocol,
            name=request.name or None,
            kind="recording",
            steps=None,
            duration_s=request.max_duration_s,
        )

    def _start_live(
        self,
        protocol: dict[str, Any],
        *,
        name: str | None,
        kind: str,
        steps: list[tuple[float, float]] | None,
        duration_s: float | None,
    ) -> TrialRecord:
        if self.console is None:
            raise TrialConflict("no live control loop: realtime trials need `myohand serve`")
        link = LiveLink(self.console)
        if steps is not None and not link.emg_settable:
            raise TrialConflict(
                "a realtime trial sets the EMG level, but the active EMG source is not the "
                "slider; switch to the slider or record the session instead"
            )
        with self._lock:
            busy = [tid for tid, run in self._live.items() if run.alive]
            if busy:
                raise TrialConflict(f"live trial {busy[0]} is running; abort or stop it first")
            snapshot = link.snapshot()
            if kind == "scripted":
                snapshot["protocol_fields_applied"] = ["duration_s", "emg"]
                snapshot["note"] = (
                    "a realtime trial drives the live session's EMG level; the hand, object, "
                    "controller and maps are the live session's (recorded here), and samples "
                    "come at the loop's rate"
                )
            tid = self.store.create_trial(
                protocol, pace="realtime", name=name, kind=kind, snapshot=snapshot
            )
            run = LiveRun(
                self.store,
                self.writer,
                link,
                tid,
                steps=steps,
                duration_s=duration_s,
                protocol=protocol,
                on_exit=self._live_exited,
            )
            self._live[tid] = run
        run.start()
        return self.store.get_trial(tid)

    def _live_exited(self, trial_id: str) -> None:
        with self._lock:
            self._live.pop(trial_id, None)

    # -- read --------------------------------------------------------------------------------

    def list_trials(
        self,
        *,
        name: str | None = None,
        status: str | None = None,
        limit: int = 100,
        offset: int = 0,
        source_id: str | None = None,
    ) -> list[TrialRecord]:
        if status is not None and status not in STATUSES:
            raise TrialRequestError("status", f"must be one of {', '.join(STATUSES)}")
        if not 1 <= limit <= 1000:
            raise TrialRequestError("limit", "must be between 1 and 1000")
        if offset < 0:
            raise TrialRequestError("offset", "must be >= 0")
        return self.store.list_trials(
            name=name, status=status, limit=limit, offset=offset, source_id=source_id
        )

    def get(self, trial_id: str) -> TrialRecord:
        return self.store.get_trial(trial_id)

    def detail(self, trial_id: str) -> dict[str, Any]:
        """The ``GET /api/trials/{id}`` body: the record plus markers and events."""
        out = self.store.get_trial(trial_id).as_dict()
        out["markers"] = self.store.markers(trial_id)
        out["events"] = self.store.events(trial_id)
        return out

    def samples_csv(self, trial_id: str, *, chunk: int = EXPORT_CHUNK_ROWS) -> Iterator[str]:
        """The trial's samples as CSV text chunks (header first), exactly like
        ``myohand simulate --out`` writes them. Raises ``TrialNotFound`` before yielding."""
        self.store.get_trial(trial_id)
        return self._csv_chunks(trial_id, chunk)

    def _csv_chunks(self, trial_id: str, chunk: int) -> Iterator[str]:
        yield ",".join(STORED_COLUMNS) + "\n"
        for _, cols in self.store.iter_samples(trial_id, chunk=chunk):
            text = samples_to_csv_text(cols, names=STORED_COLUMNS)
            yield text[text.index("\n") + 1 :]

    def samples_json(self, trial_id: str, *, chunk: int = EXPORT_CHUNK_ROWS) -> Iterator[str]:
        """The samples as one JSON object streamed in chunks:
        ``{"id", "n", "columns": [...], "seq": [...], "<column>": [...], ...}``, column
        arrays like the telemetry frames (NaN -> null)."""
        record = self.store.get_trial(trial_id)
        return self._json_chunks(record, chunk)

    def _json_chunks(self, record: TrialRecord, chunk: int) -> Iterator[str]:
        head = {"id": record.id, "n": record.n_samples, "columns": list(STORED_COLUMNS)}
        yield json.dumps(head)[:-1]
        for name in ("seq", *STORED_COLUMNS):
            yield f', "{name}": ['
            first = True
            for seq, cols in self.store.iter_samples(record.id, chunk=chunk):
                values = seq if name == "seq" else cols[name]
                text = _json_numbers(values)
                if text:
                    yield text if first else "," + text
                    first = False
            yield "]"
        yield "}"

    # -- change ------------------------------------------------------------------------------

    def abort(self, trial_id: str) -> TrialRecord:
        """Abort a queued or running trial (live or fast); a finished one is a conflict."""
        record = self.store.get_trial(trial_id)
        if record.status in FINAL_STATUSES:
            raise TrialConflict(f"trial {trial_id} is already {record.status}")
        with self._lock:
            run = self._live.get(trial_id)
        if run is not None:
            run.stop("aborted", "aborted by the operator")
            run.join(10.0)
        else:
            self.store.finish_trial(trial_id, "aborted", error="aborted by the operator")
        return self.store.get_trial(trial_id)

    def stop_recording(self, trial_id: str) -> TrialRecord:
        """End a recording (status ``done``, with metrics over its segments)."""
        record = self.store.get_trial(trial_id)
        with self._lock:
            run = self._live.get(trial_id)
        if record.kind != "recording":
            raise TrialConflict(f"trial {trial_id} is not a recording; use abort")
        if run is None or record.status in FINAL_STATUSES:
            raise TrialConflict(f"recording {trial_id} is {record.status}")
        run.stop("done")
        run.join(10.0)
        return self.store.get_trial(trial_id)

    def add_marker(self, trial_id: str, label: str, t_s: float | None = None) -> dict[str, Any]:
        """Mark the current time of a running live trial, or ``t_s`` of any trial."""
        if not isinstance(label, str) or not label.strip() or len(label) > 200:
            raise TrialRequestError("label", "must be a non-empty string of at most 200 characters")
        self.store.get_trial(trial_id)
        with self._lock:
            run = self._live.get(trial_id)
        seq: int | None = None
        if t_s is None:
            if run is None or run.seq_start is None:
                raise TrialConflict(
                    f"trial {trial_id} is not running live; give t_s to mark a time"
                )
            seq, t_s = run.now()
        elif not math.isfinite(t_s) or t_s < 0:
            raise TrialRequestError("t_s", "must be a finite number >= 0")
        self.store.add_marker(trial_id, t_s, label, seq=seq)
        return {"t_s": t_s, "seq": seq, "label": label}

    def delete(self, trial_id: str) -> None:
        try:
            self.store.delete_trial(trial_id)
        except TrialStateError as exc:
            if isinstance(exc, TrialConflict):
                raise
            raise TrialConflict(str(exc)) from exc

    def live_trial(self) -> str | None:
        """The id of the running live trial, if any."""
        with self._lock:
            for tid, run in self._live.items():
                if run.alive:
                    return tid
        return None

    def wait(self, trial_id: str, timeout_s: float = 60.0, poll_s: float = 0.05) -> TrialRecord:
        """Block until the trial has a final status (CLI and tests); returns its record."""
        deadline = time.monotonic() + timeout_s
        while True:
            record = self.store.get_trial(trial_id)
            if record.status in FINAL_STATUSES or time.monotonic() > deadline:
                return record
            time.sleep(poll_s)


def run_fast_inline(store: TrialStore, document: Mapping[str, Any]) -> TrialRecord:
    """Create a fast trial and run it on the calling thread (``myohand trial run`` without
    ``--server``). Raises ``pydantic.ValidationError`` for a bad document."""
    from controller.sim import Scenario

    scenario = Scenario.model_validate(dict(document))
    if scenario.pace != "fast":
        raise TrialRequestError("pace", "a realtime trial needs a server (--server URL)")
    protocol = scenario.model_dump(mode="json")
    tid = store.create_trial(
        protocol, pace="fast", name=scenario.name or None, snapshot=scenario_snapshot(scenario)
    )
    try:
        execute_fast_trial(str(store.data_dir), tid, protocol)
    except BaseException as exc:
        store.finish_trial(tid, "failed", error=f"{type(exc).__name__}: {exc}")
        raise
    return store.get_trial(tid)


def _plan(store: TrialStore, trial_id: str, request: ReplayRequest) -> ReplayPlan:
    """The replay plan of a stored trial (``TrialNotFound``; ``TrialConflict`` for a source
    that is running or has no samples)."""
    source = store.get_trial(trial_id)
    count, ticks = store.seq_extent(trial_id)
    try:
        return plan_replay(
            source, request, n_ticks=ticks, gaps=ticks - count, events=store.events(trial_id)
        )
    except ReplayError as exc:
        raise TrialConflict(exc.message) from exc


def run_replay_inline(
    store: TrialStore, trial_id: str, request: Mapping[str, Any] | ReplayRequest
) -> TrialRecord:
    """Replay a stored trial on the calling thread (``myohand replay`` without ``--server``);
    the errors of :meth:`TrialService.replay`."""
    if not isinstance(request, ReplayRequest):
        request = ReplayRequest.model_validate(dict(request))
    plan = _plan(store, trial_id, request)
    snapshot = {**scenario_snapshot(plan.scenario), "replay": plan.info}
    tid = store.create_trial(
        plan.protocol, pace="fast", name=plan.name, snapshot=snapshot, source_id=trial_id
    )
    try:
        execute_fast_trial(str(store.data_dir), tid, plan.protocol)
    except BaseException as exc:
        store.finish_trial(tid, "failed", error=f"{type(exc).__name__}: {exc}")
        raise
    return store.get_trial(tid)


def _json_numbers(values: np.ndarray) -> str:
    """Comma-separated JSON numbers (``repr`` precision; NaN -> null)."""
    items = values.tolist()
    return ",".join(
        "null" if isinstance(v, float) and not math.isfinite(v) else repr(v) for v in items
    )
