"""The EMG service: the active source (switchable at run time) and the calibration flow.

:class:`EmgManager` is itself an ``EmgSource``: give it to the control loop, and
:meth:`EmgManager.set_source` swaps the source behind it without stopping the loop (the new
source is opened first; the loop's next ``poll`` reads it; the old one is closed after).
The operator's slider is one persistent :class:`SliderEmg` (``manager.slider``) so
``PUT /api/emg`` can set it whichever source is active.

Calibration (for raw-EMG sources, which have an :class:`~controller.core.emg.EmgProcessor`):

1. ``start_calibration("rest", duration_s)`` while the operator relaxes: the source's reader
   thread records the envelope for ``duration_s`` of stream time;
2. ``start_calibration("max", duration_s)`` while they squeeze as hard as they comfortably can;
3. ``calibration_status()`` shows the phase, progress and each phase's result: the mean of
   the envelope over the recording after the first :data:`SETTLE_FRACTION` of it (the
   operator's reaction time and the envelope's settling);
4. ``apply_calibration()`` gives ``rest`` and ``max`` to the processor (``E = 0`` at rest,
   ``E = 1`` at the maximum). Switching the source discards the results.

Errors: ``ValueError`` for bad arguments (HTTP 422), :class:`EmgConflictError` when the
request does not fit the current state (HTTP 409). Methods other than ``poll`` take a lock
and may block (opening a device); ``poll`` does not take it.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal, Protocol, runtime_checkable

import numpy as np

from controller.core.emg import Calibration, EmgConfigError, EmgProcessor
from controller.devices.base import EmgReading, EmgSource
from controller.devices.emg._stream import EmgSourceError, EnvelopeRecording, StreamEmgSource
from controller.devices.emg.factory import KINDS, make_emg_source
from controller.devices.emg.slider import SliderEmg

logger = logging.getLogger(__name__)

Phase = Literal["rest", "max"]

MIN_DURATION_S = 2.0
MAX_DURATION_S = 5.0
SETTLE_FRACTION = 0.2
"""Leading fraction of a recording left out of its result."""

STALL_MARGIN_S = 2.0
"""A recording that has not finished this long after its duration has failed (stale stream)."""


class EmgConflictError(RuntimeError):
    """A request that does not fit the EMG service's current state (HTTP 409)."""


@runtime_checkable
class EmgService(Protocol):
    """What the ``/api/emg`` routes need: :class:`EmgManager` in the server's process, or the
    process console's proxy to the manager in the control process
    (``controller.runtime.process``). Errors as :class:`EmgManager`'s."""

    def sources(self) -> dict[str, Any]: ...

    def set_source(self, url: str) -> dict[str, Any]: ...

    def calibration_status(self) -> dict[str, Any]: ...

    def start_calibration(self, phase: str, duration_s: float) -> dict[str, Any]: ...

    def apply_calibration(self) -> dict[str, Any]: ...

    def cancel_calibration(self) -> dict[str, Any]: ...


@dataclass(frozen=True, slots=True)
class PhaseResult:
    """The envelope recorded in one calibration phase, in the source's units."""

    phase: Phase
    level: float
    std: float
    n_samples: int
    duration_s: float

    def as_dict(self) -> dict[str, Any]:
        return {
            "phase": self.phase,
            "level": self.level,
            "std": self.std,
            "n_samples": self.n_samples,
            "duration_s": self.duration_s,
        }


class EmgManager:
    """The active EMG source and its calibration (see the module docstring).

    Parameters
    ----------
    url : str
        The first source (``"slider"`` by default).
    factory : callable
        Builds a source from a URL (:func:`make_emg_source`).
    clock : callable
        Wall time for calibration stall detection, s.
    """

    def __init__(
        self,
        url: str = "slider",
        *,
        factory: Callable[[str], EmgSource] = make_emg_source,
        clock: Callable[[], float] = time.perf_counter,
    ) -> None:
        self.slider = SliderEmg()
        self._factory = factory
        self._clock = clock
        self._lock = threading.RLock()
        self._opened = False
        self._source: EmgSource = self.slider
        self._url = "slider"
        self._recording: EnvelopeRecording | None = None
        self._rec_phase: Phase | None = None
        self._rec_duration_s = 0.0
        self._rec_started_s = 0.0
        self._failure = ""
        self._results: dict[str, PhaseResult] = {}
        self._applied: Calibration | None = None
        if url != "slider":
            self._source, self._url = self._build(url), url.strip()

    # -- EmgSource protocol ---------------------------------------------------------------
    @property
    def kind(self) -> str:
        """The active source's kind (``slider``, ``lsl``, ...)."""
        return str(getattr(self._source, "kind", type(self._source).__name__))

    @property
    def set_level(self) -> Callable[[float], None] | None:
        """The slider's ``set_level`` while the slider is active, else ``None``.

        A property so that ``callable(getattr(emg, "set_level", None))`` tells a caller
        whether the operator can set the level now.
        """
        return self.slider.set_level if self._source is self.slider else None

    @property
    def active(self) -> EmgSource:
        """The source the loop reads now."""
        return self._source

    @property
    def url(self) -> str:
        return self._url

    def open(self) -> None:
        """Open the active source (idempotent)."""
        with self._lock:
            if not self._opened:
                self._source.open()
                self._opened = True

    def close(self) -> None:
        """Close the active source (idempotent)."""
        with self._lock:
            if self._opened:
                self._opened = False
                self._cancel_recording()
                self._source.close()

    def poll(self, now_s: float) -> EmgReading:
        """The active source's reading (hot path; no lock: the reference swap is atomic)."""
        return self._source.poll(now_s)

    def stats(self) -> dict[str, Any]:
        return {"url": self._url, **self._source.stats()}

    # -- sources ----------------------------------------------------------------------
    def _build(self, url: str) -> EmgSource:
        if not isinstance(url, str):
            raise ValueError("url must be a string")
        if url.strip() == "slider":
            return self.slider
        return self._factory(url)

    def sources(self) -> dict[str, Any]:
        """Available kinds (with URL syntax) and the active source."""
        return {
            "kinds": [{"kind": k, "url": syntax} for k, syntax in KINDS.items()],
            "active": self.active_info(),
        }

    def active_info(self) -> dict[str, Any]:
        src = self._source
        processor = self._processor(src)
        return {
            "url": self._url,
            "kind": self.kind,
            "calibratable": processor is not None,
            "processing": processor.describe() if processor is not None else None,
            "stats": src.stats(),
        }

    def set_source(self, url: str) -> dict[str, Any]:
        """Switch to the source named by ``url`` (opened first if the manager is open).

        Raises
        ------
        ValueError
            Bad URL, or the source cannot be opened (no such stream, port or board).
        EmgConflictError
            A calibration recording is running.
        """
        with self._lock:
            if self._recording_running():
                raise EmgConflictError("a calibration recording is running; wait or cancel it")
            new = self._build(url)
            if self._opened and new is not self._source:
                try:
                    new.open()
                except (EmgSourceError, EmgConfigError, OSError) as exc:
                    new.close()
                    raise ValueError(f"cannot open EMG source {url!r}: {exc}") from exc
            old, self._source, self._url = self._source, new, url.strip()
            self._results.clear()
            self._applied = None
            self._failure = ""
            if self._opened and old is not new:
                old.close()
            logger.info("EMG source is now %s", self._url)
            return self.active_info()

    # -- calibration --------------------------------------------------------------------
    @staticmethod
    def _processor(src: EmgSource) -> EmgProcessor | None:
        if isinstance(src, StreamEmgSource):
            return src.processor
        return None

    def _recording_running(self) -> bool:
        rec = self._recording
        return rec is not None and not rec.done and not rec.cancelled and not self._stalled()

    def _stalled(self) -> bool:
        return (
            self._recording is not None
            and not self._recording.done
            and self._clock() - self._rec_started_s > self._rec_duration_s + STALL_MARGIN_S
        )

    def _cancel_recording(self) -> None:
        if self._recording is not None:
            self._recording.cancel()
        self._recording = None
        self._rec_phase = None

    def start_calibration(self, phase: str, duration_s: float) -> dict[str, Any]:
        """Start recording the envelope for ``phase`` ("rest" or "max") for ``duration_s``.

        Raises
        ------
        ValueError
            Unknown phase, or a duration outside 2-5 s.
        EmgConflictError
            The active source has no raw-EMG processing, is not open, or a recording runs.
        """
        if phase not in ("rest", "max"):
            raise ValueError(f"phase must be 'rest' or 'max', got {phase!r}")
        if (
            isinstance(duration_s, bool)
            or not isinstance(duration_s, int | float)
            or not math.isfinite(duration_s)
            or not MIN_DURATION_S <= duration_s <= MAX_DURATION_S
        ):
            raise ValueError(
                f"duration_s must be between {MIN_DURATION_S:g} and {MAX_DURATION_S:g} s, "
                f"got {duration_s!r}"
            )
        with self._lock:
            self._finish_if_done()
            if self._recording_running():
                raise EmgConflictError(f"the {self._rec_phase} recording is still running")
            src = self._source
            if not isinstance(src, StreamEmgSource) or src.processor is None:
                raise EmgConflictError(
                    f"the active source ({self._url}) does not deliver raw EMG; "
                    "only raw-EMG sources (LSL raw, BrainFlow, serial raw) are calibrated"
                )
            try:
                rec = src.record_envelope(float(duration_s))
            except EmgConfigError as exc:
                raise EmgConflictError(str(exc)) from exc
            self._recording = rec
            self._rec_phase = phase  # type: ignore[assignment]
            self._rec_duration_s = float(duration_s)
            self._rec_started_s = self._clock()
            self._failure = ""
            self._results.pop(phase, None)
            logger.info("EMG calibration: recording %s for %.1f s", phase, duration_s)
            return self._status()

    def _finish_if_done(self) -> None:
        rec, phase = self._recording, self._rec_phase
        if rec is None or phase is None:
            return
        if rec.done:
            values = rec.values()
            skip = int(SETTLE_FRACTION * values.size)
            kept = values[skip:]
            self._results[phase] = PhaseResult(
                phase,
                float(np.mean(kept)),
                float(np.std(kept)),
                int(kept.size),
                self._rec_duration_s,
            )
            self._recording, self._rec_phase = None, None
        elif self._stalled():
            self._failure = (
                f"the {phase} recording got {rec.count} of {rec.n_samples} samples in "
                f"{self._rec_duration_s + STALL_MARGIN_S:g} s: the stream is stale"
            )
            self._cancel_recording()

    def _status(self) -> dict[str, Any]:
        rec = self._recording
        return {
            "state": "recording" if rec is not None else ("failed" if self._failure else "idle"),
            "phase": self._rec_phase,
            "progress": rec.progress if rec is not None else None,
            "duration_s": self._rec_duration_s if rec is not None else None,
            "error": self._failure or None,
            "results": {k: v.as_dict() for k, v in self._results.items()},
            "ready": {"rest", "max"} <= self._results.keys(),
            "applied": (
                {"rest": self._applied.rest, "max": self._applied.max}
                if self._applied is not None
                else None
            ),
            "source": self._url,
        }

    def calibration_status(self) -> dict[str, Any]:
        """The flow's state: ``idle``/``recording``/``failed``, progress, results, applied."""
        with self._lock:
            self._finish_if_done()
            return self._status()

    def cancel_calibration(self) -> dict[str, Any]:
        """Stop a running recording (its phase keeps no result)."""
        with self._lock:
            self._cancel_recording()
            return self._status()

    def apply_calibration(self) -> dict[str, Any]:
        """Give the recorded rest and max levels to the active source's processor.

        Raises
        ------
        EmgConflictError
            A phase has not been recorded, the source changed, or max does not exceed rest.
        """
        with self._lock:
            self._finish_if_done()
            missing = [p for p in ("rest", "max") if p not in self._results]
            if missing:
                raise EmgConflictError(f"record the {' and '.join(missing)} phase first")
            processor = self._processor(self._source)
            if processor is None:
                raise EmgConflictError("the active source has no EMG processing")
            rest, top = self._results["rest"].level, self._results["max"].level
            try:
                calibration = Calibration(rest=rest, max=top)
            except EmgConfigError as exc:
                raise EmgConflictError(str(exc)) from exc
            processor.set_calibration(calibration)
            self._applied = calibration
            logger.info("EMG calibration applied: rest %.4g, max %.4g", rest, top)
            return self._status()
