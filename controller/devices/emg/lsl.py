"""EMG from a Lab Streaming Layer stream (pylsl, imported when a source is opened).

The stream is resolved by name (``LslEmg(name="...")``, factory ``lsl:NAME``) or by type
(``LslEmg(stream_type="...")``, factory ``lsl-type:TYPE``) within ``resolve_timeout_s``.

What the samples mean (``mode``):

- ``"raw"``: raw EMG (any units, e.g. µV) at the stream's nominal rate, processed by
  :class:`~controller.core.emg.EmgProcessor` (band-pass, notch, envelope, calibration);
- ``"level"``: the chosen channel already is the normalised level ``E`` (a stream made by
  another program's EMG pipeline), clipped to ``0..level_cap``; irregular rates are allowed;
- ``"auto"`` (default): ``"level"`` when the stream's type is one of :data:`LEVEL_TYPES`
  (``EMGLevel`` or ``Level``, any case), ``"raw"`` otherwise (e.g. ``EMG``, ``ExG``).

Clock. Each sample's LSL timestamp is mapped to this machine's clock with
``inlet.time_correction()`` (refreshed every :data:`TIME_CORRECTION_PERIOD_S`), then to the
source's ``clock``; ``age_s`` is the age of the newest sample, so it grows when the stream
disappears (the inlet keeps trying to recover it; the EMG watchdog acts meanwhile).

Dropouts. A step between consecutive timestamps longer than ``max(2.5 / rate, 20 ms)`` counts
as one dropout (LSL itself does not lose samples over its TCP link; gaps come from the sender).
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Sequence
from typing import Any, Literal

import numpy as np

from controller.core.emg import Calibration, EmgFilterParams
from controller.devices.emg._stream import Block, EmgSourceError, StreamEmgSource

logger = logging.getLogger(__name__)

LEVEL_TYPES = frozenset({"emglevel", "level"})
"""Stream types (lower case) whose samples are already the level ``E``."""

TIME_CORRECTION_PERIOD_S = 5.0
"""How often the clock offset to the sender is refreshed, s."""

IDLE_WAIT_S = 0.002
"""Wait of the reader thread when no sample was waiting, s (adds at most this much delay)."""


def _pylsl() -> Any:
    try:
        import pylsl
    except ImportError as exc:  # pragma: no cover - pylsl is a declared extra
        raise EmgSourceError("LSL sources need pylsl: pip install 'myohand[devices]'") from exc
    return pylsl


class LslEmg(StreamEmgSource):
    """EMG (raw or level) from an LSL stream; see the module docstring.

    Parameters
    ----------
    name, stream_type : str, optional
        Resolve by stream name or by type (exactly one of them).
    channel : int or sequence of int
        Channel(s) of the stream to use, 0-based.
    mode : {"auto", "raw", "level"}
        What the samples are (see the module docstring).
    resolve_timeout_s : float
        How long ``open`` waits for the stream, s.
    processing, calibration, clock
        As :class:`~controller.devices.emg._stream.StreamEmgSource`.
    """

    kind = "lsl"

    def __init__(
        self,
        name: str | None = None,
        *,
        stream_type: str | None = None,
        channel: int | Sequence[int] = 0,
        mode: Literal["auto", "raw", "level"] = "auto",
        resolve_timeout_s: float = 2.0,
        processing: EmgFilterParams | None = None,
        calibration: Calibration | None = None,
        clock: Callable[[], float] = time.perf_counter,
    ) -> None:
        if (name is None) == (stream_type is None):
            raise ValueError("give exactly one of name and stream_type")
        key = name if name is not None else stream_type
        if not isinstance(key, str) or not key.strip():
            raise ValueError("the LSL stream name or type must be a non-empty string")
        if mode not in ("auto", "raw", "level"):
            raise ValueError(f"mode must be 'auto', 'raw' or 'level', got {mode!r}")
        if not (math.isfinite(resolve_timeout_s) and resolve_timeout_s > 0):
            raise ValueError(f"resolve_timeout_s must be > 0, got {resolve_timeout_s}")
        super().__init__(
            channel=channel,
            mode="raw" if mode == "auto" else mode,
            processing=processing,
            calibration=calibration,
            clock=clock,
        )
        self.name = name
        self.stream_type = stream_type
        self.requested_mode = mode
        self.resolve_timeout_s = float(resolve_timeout_s)
        self._inlet: Any = None
        self._stream: dict[str, object] = {}
        self._correction_s = 0.0
        self._offset_s = 0.0  # source clock minus LSL local clock
        self._next_correction_s = 0.0
        self._last_ts = math.nan
        self._gap_s = math.inf

    def _connect(self) -> tuple[float, int]:
        pylsl = _pylsl()
        prop, value = ("name", self.name) if self.name is not None else ("type", self.stream_type)
        found = pylsl.resolve_byprop(prop, value, 1, self.resolve_timeout_s)
        if not found:
            raise EmgSourceError(
                f"no LSL stream with {prop} {value!r} found within {self.resolve_timeout_s:g} s"
            )
        if len(found) > 1:
            logger.warning(
                "%d LSL streams with %s %r; using the one from %s",
                len(found),
                prop,
                value,
                found[0].hostname(),
            )
        info = found[0]
        stream_type = info.type()
        if self.requested_mode == "auto":
            self.mode = "level" if stream_type.lower() in LEVEL_TYPES else "raw"
        inlet = pylsl.StreamInlet(info, max_buflen=10, recover=True)
        try:
            inlet.open_stream(self.resolve_timeout_s)
            self._correction_s = float(inlet.time_correction(self.resolve_timeout_s))
        except Exception as exc:
            inlet.close_stream()
            raise EmgSourceError(f"LSL stream {value!r} did not answer: {exc}") from exc
        self._inlet = inlet
        self._offset_s = self._clock() - float(pylsl.local_clock())
        self._next_correction_s = self._clock() + TIME_CORRECTION_PERIOD_S
        rate = float(info.nominal_srate())
        self._gap_s = max(2.5 / rate, 0.02) if rate > 0 else math.inf
        self._last_ts = math.nan
        self._stream = {
            "name": info.name(),
            "type": stream_type,
            "source_id": info.source_id(),
            "hostname": info.hostname(),
            "nominal_srate": rate,
            "channel_count": info.channel_count(),
        }
        return (rate if rate > 0 else math.nan), int(info.channel_count())

    def _read(self) -> Block | None:
        inlet = self._inlet
        if inlet is None:
            return None
        now = self._clock()
        if now >= self._next_correction_s:
            self._next_correction_s = now + TIME_CORRECTION_PERIOD_S
            try:
                self._correction_s = float(inlet.time_correction(0.1))
            except Exception:  # the sender is gone: keep the last offset, age grows meanwhile
                logger.debug("LSL time correction unavailable; keeping %.6f s", self._correction_s)
        # Non-blocking pull and our own short wait: a pull with a timeout can block for
        # seconds inside liblsl while it recovers a lost stream, which would stall close().
        data, stamps = inlet.pull_chunk(timeout=0.0, max_samples=1024, as_numpy=True)
        n = len(stamps)
        if n == 0:
            self._stop.wait(IDLE_WAIT_S)
            return None
        ts = np.asarray(stamps, dtype=float)
        gaps = 0
        if math.isfinite(self._gap_s):
            steps = np.diff(ts, prepend=ts[0] if math.isnan(self._last_ts) else self._last_ts)
            gaps = int(np.count_nonzero(steps > self._gap_s))
        self._last_ts = float(ts[-1])
        t_last = self._last_ts + self._correction_s + self._offset_s
        return Block(np.asarray(data, dtype=float).reshape(n, -1), t_last, gaps)

    def _disconnect(self) -> None:
        inlet, self._inlet = self._inlet, None
        if inlet is not None:
            try:
                inlet.close_stream()
            except Exception as exc:  # closing a dead inlet must not fail close()
                logger.debug("closing LSL inlet: %s", exc)

    def _describe(self) -> dict[str, object]:
        return {
            "stream": dict(self._stream),
            "requested": {"name": self.name, "type": self.stream_type},
            "time_correction_s": self._correction_s,
        }
