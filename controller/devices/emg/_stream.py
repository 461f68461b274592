"""The machinery shared by every device EMG source: a reader thread, processing, health.

A device source (LSL, BrainFlow, serial) subclasses :class:`StreamEmgSource` and implements
``_connect`` (blocking: find and open the device, return its rate and channel count),
``_read`` (blocking for at most ~50 ms: the next block of samples, or ``None``) and
``_disconnect``. The base class runs ``_read`` on its own thread, processes each block into
``E`` (raw EMG through :class:`~controller.core.emg.EmgProcessor`, or a level taken as ``E``),
and publishes the newest level, the time of the newest sample, the measured rate and the
dropout count for :meth:`StreamEmgSource.poll`, which only reads them under a short lock.

Time. ``poll(now_s)`` expects ``now_s`` on the clock given as ``clock``
(``time.perf_counter`` by default, the control loop's clock). A backend reports the time of
its newest sample on that clock (LSL and BrainFlow from the sample timestamps, serial from
the arrival time), so
``age_s`` includes transport latency and grows without bound when a stream goes quiet: the
EMG watchdog acts on it.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from abc import ABC, abstractmethod
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from controller.core.emg import (
    Calibration,
    EmgConfigError,
    EmgFilterParams,
    EmgProcessor,
)
from controller.devices.base import EmgReading

logger = logging.getLogger(__name__)

FloatArray = NDArray[np.float64]
Mode = Literal["raw", "level"]

CLOSE_JOIN_S = 1.0
"""How long ``close`` waits for the reader thread before leaving it to finish alone, s."""

RATE_WINDOW_S = 1.0
"""Length of the window over which ``rate_hz`` is measured, s."""


class EmgSourceError(RuntimeError):
    """A device source that cannot be opened (no such stream, port or board)."""


@dataclass(frozen=True, slots=True)
class Block:
    """One read from a device.

    Parameters
    ----------
    samples : ndarray, shape (n, n_device_channels)
        Samples, oldest first.
    t_last_s : float
        Time of the newest sample on the source's clock, s.
    gaps : int
        Gaps (missing samples) detected in this block and since the previous one.
    """

    samples: FloatArray
    t_last_s: float
    gaps: int = 0


class EnvelopeRecording:
    """A fixed number of envelope samples recorded on the reader thread (for calibration).

    ``progress`` is 0..1; ``values()`` gives the samples recorded so far.
    """

    def __init__(self, n_samples: int) -> None:
        if n_samples < 1:
            raise ValueError(f"n_samples must be >= 1, got {n_samples}")
        self._buf = np.empty(n_samples)
        self._count = 0
        self._cancelled = False

    @property
    def n_samples(self) -> int:
        return int(self._buf.size)

    @property
    def count(self) -> int:
        return self._count

    @property
    def progress(self) -> float:
        return self._count / self._buf.size

    @property
    def done(self) -> bool:
        return self._count >= self._buf.size

    def cancel(self) -> None:
        self._cancelled = True

    @property
    def cancelled(self) -> bool:
        return self._cancelled

    def feed(self, envelope: FloatArray) -> None:
        """Append envelope values (reader thread); values beyond ``n_samples`` are ignored."""
        if self._cancelled:
            return
        take = min(envelope.size, self._buf.size - self._count)
        if take > 0:
            self._buf[self._count : self._count + take] = envelope[:take]
            self._count += take  # publish after the copy: readers see complete samples only

    def values(self) -> FloatArray:
        return self._buf[: self._count].copy()


def _channel_tuple(channels: int | Sequence[int]) -> tuple[int, ...]:
    chans = (channels,) if isinstance(channels, int) else tuple(channels)
    if not chans:
        raise ValueError("channel must name at least one channel")
    for c in chans:
        if isinstance(c, bool) or not isinstance(c, int) or c < 0:
            raise ValueError(f"channel must be a non-negative int, got {c!r}")
    if len(set(chans)) != len(chans):
        raise ValueError(f"channel lists a channel twice: {chans}")
    return chans


class StreamEmgSource(ABC):
    """Base of the threaded device sources (see the module docstring).

    Parameters
    ----------
    channel : int or sequence of int
        Device channel(s) to use, 0-based; several raw channels are averaged after the envelope.
    mode : {"raw", "level"}
        ``raw``: samples are raw EMG, processed into ``E``; ``level``: the first chosen
        channel already is ``E`` (clipped to ``0..level_cap``).
    processing : EmgFilterParams, optional
        Processing settings; ``rate_hz`` is replaced by the device's rate when it opens.
    calibration : Calibration, optional
        Rest and maximum envelope levels (raw mode).
    clock : callable
        The clock ``poll``'s ``now_s`` is read from (``time.perf_counter``, the loop's).
    """

    kind = "stream"

    def __init__(
        self,
        *,
        channel: int | Sequence[int] = 0,
        mode: Mode = "raw",
        processing: EmgFilterParams | None = None,
        calibration: Calibration | None = None,
        clock: Callable[[], float] = time.perf_counter,
    ) -> None:
        if mode not in ("raw", "level"):
            raise ValueError(f"mode must be 'raw' or 'level', got {mode!r}")
        self.channels = _channel_tuple(channel)
        self.mode: Mode = mode
        self._params = processing if processing is not None else EmgFilterParams()
        self._calibration = calibration if calibration is not None else Calibration()
        self._clock = clock
        self.processor: EmgProcessor | None = None
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._level = 0.0
        self._t_last_s = math.nan
        self._t_open_s = math.nan
        self._raw: tuple[float, ...] = ()
        self._rate_hz = math.nan
        self._dropouts = 0
        self._samples = 0
        self._errors = 0
        self._reconnects = 0
        self._connected = False
        self._device_rate_hz = math.nan
        self._recording: EnvelopeRecording | None = None
        self._last_error = ""

    # -- subclass interface -------------------------------------------------------------
    @abstractmethod
    def _connect(self) -> tuple[float, int]:
        """Open the device (blocking); return ``(nominal rate_hz, channel count)``."""

    @abstractmethod
    def _read(self) -> Block | None:
        """The next block, waiting at most ~50 ms; ``None`` when nothing arrived."""

    @abstractmethod
    def _disconnect(self) -> None:
        """Release the device (idempotent)."""

    def _describe(self) -> dict[str, object]:
        """Backend-specific entries for :meth:`stats`."""
        return {}

    # -- lifecycle ------------------------------------------------------------------------
    def open(self) -> None:
        """Connect, build the processing for the device's rate, start the reader thread.

        Raises
        ------
        EmgSourceError
            The device cannot be found or opened.
        EmgConfigError
            The processing cannot be realised at the device's rate (e.g. the band collapses).
        """
        if self._thread is not None:
            return
        rate_hz, n_channels = self._connect()
        try:
            self._configure(rate_hz, n_channels)
        except Exception:
            self._disconnect()
            raise
        self._connected = True
        self._t_open_s = self._clock()
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name=f"emg-{self.kind}", daemon=True)
        self._thread.start()

    def _configure(self, rate_hz: float, n_channels: int) -> None:
        bad = [c for c in self.channels if c >= n_channels]
        if bad:
            raise EmgSourceError(
                f"channel {bad[0]} does not exist: the device has {n_channels} channel(s)"
            )
        self._device_rate_hz = float(rate_hz)
        if self.mode == "raw":
            if not (math.isfinite(rate_hz) and rate_hz > 0):
                raise EmgConfigError(
                    f"raw EMG needs a regular sample rate, the device reports {rate_hz}; "
                    "use mode=level for an irregular stream of levels"
                )
            params = replace(self._params, rate_hz=float(rate_hz))
            self.processor = EmgProcessor(params, len(self.channels), self._calibration)

    def close(self) -> None:
        """Stop the reader thread and release the device (idempotent)."""
        thread = self._thread
        self._stop.set()
        self._thread = None
        if thread is not None:
            thread.join(timeout=CLOSE_JOIN_S)
            if thread.is_alive():
                # Stuck in device I/O (liblsl blocks a pull for seconds while it recovers a
                # lost stream): the thread releases the device itself when the call returns.
                logger.warning(
                    "EMG reader thread %s still in device I/O; left to finish", thread.name
                )
                return
        self._disconnect()
        self._connected = False
        recording = self._recording
        if recording is not None:
            recording.cancel()

    def __enter__(self) -> StreamEmgSource:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- reader thread --------------------------------------------------------------------
    def _run(self) -> None:
        window_start = self._clock()
        window_count = 0
        backoff_s = 0.2
        next_error_log = 0.0
        while not self._stop.is_set():
            try:
                block = self._read() if self._connected else self._try_reconnect()
            except Exception as exc:  # device I/O failed: reconnect with back-off
                self._errors += 1
                self._last_error = f"{type(exc).__name__}: {exc}"
                now = self._clock()
                if now >= next_error_log:  # throttled: a dead device must not flood the log
                    logger.warning("EMG %s read failed (%s); reconnecting", self.kind, exc)
                    next_error_log = now + 5.0
                self._connected = False
                self._disconnect()
                self._stop.wait(backoff_s)
                backoff_s = min(2.0 * backoff_s, 2.0)
                continue
            backoff_s = 0.2
            if block is not None and block.samples.shape[0] > 0:
                self._ingest(block)
                window_count += block.samples.shape[0]
            now = self._clock()
            if now - window_start >= RATE_WINDOW_S:
                rate = window_count / (now - window_start)
                with self._lock:
                    self._rate_hz = rate
                window_start, window_count = now, 0
        if self._thread is None:  # close() gave up waiting for us: release the device here
            self._disconnect()

    def _try_reconnect(self) -> Block | None:
        rate_hz, n_channels = self._connect()
        if not math.isclose(rate_hz, self._device_rate_hz) and not (
            math.isnan(rate_hz) and math.isnan(self._device_rate_hz)
        ):
            self._disconnect()
            raise EmgSourceError(f"device came back at {rate_hz} Hz, not {self._device_rate_hz}")
        if any(c >= n_channels for c in self.channels):
            self._disconnect()
            raise EmgSourceError(f"device came back with {n_channels} channel(s)")
        self._connected = True
        self._reconnects += 1
        logger.info("EMG %s reconnected", self.kind)
        return None

    def _ingest(self, block: Block) -> None:
        x = block.samples[:, self.channels]
        processor = self.processor
        recording = self._recording
        if processor is not None:
            env = processor.envelope(x)
            if recording is not None:
                recording.feed(env)
            level = float(processor.normalise(env[-1]))
        else:
            value = float(x[-1, 0])
            cap = self._params.level_cap
            level = min(max(value, 0.0), cap) if math.isfinite(value) else self._level
        raw = tuple(float(v) for v in x[-1])
        with self._lock:
            self._level = level
            self._t_last_s = block.t_last_s
            self._raw = raw
            self._dropouts += block.gaps
            self._samples += x.shape[0]

    # -- control thread ---------------------------------------------------------------
    def poll(self, now_s: float) -> EmgReading:
        """The newest level and the stream's health (hot path: a short lock, no I/O).

        ``age_s`` is the time since the newest sample (since ``open`` before the first one).
        """
        with self._lock:
            t_last = self._t_last_s
            level = self._level
            rate = self._rate_hz
            drops = self._dropouts
            raw = self._raw
        ref = t_last if t_last == t_last else self._t_open_s  # NaN check without a call
        age = now_s - ref if ref == ref else math.inf
        return EmgReading(
            level=level,
            age_s=max(age, 0.0),
            rate_hz=rate,
            dropouts=drops,
            raw=raw,
            sample_t_s=t_last,
        )

    # -- calibration ------------------------------------------------------------------
    def record_envelope(self, duration_s: float) -> EnvelopeRecording:
        """Record the envelope for ``duration_s`` of stream time (raw mode only)."""
        processor = self.processor
        if processor is None:
            raise EmgConfigError(
                f"the {self.kind} source is not open or delivers levels, not raw EMG; "
                "there is no envelope to calibrate"
            )
        rec = EnvelopeRecording(max(1, round(duration_s * processor.params.rate_hz)))
        previous = self._recording
        if previous is not None:
            previous.cancel()
        self._recording = rec
        return rec

    def stats(self) -> dict[str, object]:
        """Stream health and settings (any thread)."""
        with self._lock:
            out: dict[str, object] = {
                "kind": self.kind,
                "mode": self.mode,
                "channels": list(self.channels),
                "connected": self._connected,
                "device_rate_hz": self._device_rate_hz,
                "rate_hz": self._rate_hz,
                "samples": self._samples,
                "dropouts": self._dropouts,
                "errors": self._errors,
                "reconnects": self._reconnects,
                "level": self._level,
                "last_error": self._last_error,
            }
        if self.processor is not None:
            out["processing"] = self.processor.describe()
        out.update(self._describe())
        return out
