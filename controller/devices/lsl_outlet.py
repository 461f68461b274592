"""An LSL outlet of the console's grip, target, angle and feedback level (for lab recorders).

:class:`LslOutlet` publishes one float32 sample per control-loop sample on a stream named
``myohand`` (type ``Grip``, source id ``myohand-grip``), with four channels:

=========  ===========  ======  ===============================================
label      column       unit    meaning
=========  ===========  ======  ===============================================
grip       -xi_hat_nmm  N.mm    estimated grip (positive while squeezing)
target     -alpha_nmm   N.mm    grip target from the set point (positive squeeze)
angle      theta_rad    rad     motor / finger angle, closing positive
feedback   feedback     1       bio-feedback level (0..1 continuous or the step)
=========  ===========  ======  ===============================================

The labels, units and types are in the stream's XML description (``desc/channels``), as
LabRecorder and XDF readers expect. The outlet runs on its own thread, reading the telemetry
ring every ``period_s`` (never the control thread). Timestamps are on ``pylsl.local_clock``:
``anchor + t_s``, the anchor set at the first read so that the newest sample is stamped with
the read's time, and set again whenever the stamps drift more than :data:`REANCHOR_S` from
the clock; so the stream is as regular as the loop and within 20 ms of the LSL clock (plus at
most ``period_s`` of read latency).
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Mapping
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

logger = logging.getLogger(__name__)

CHANNELS: tuple[tuple[str, str, str, str, float], ...] = (
    # label, telemetry column, unit, LSL channel type, sign applied to the column
    ("grip", "xi_hat_nmm", "N.mm", "Force", -1.0),
    ("target", "alpha_nmm", "N.mm", "Force", -1.0),
    ("angle", "theta_rad", "rad", "Angle", 1.0),
    ("feedback", "feedback_level", "1", "Level", 1.0),
)
"""The outlet's channels: label, source column, unit, type, sign."""

REANCHOR_S = 0.02
"""Largest drift between the stamps (anchor + t_s) and the LSL clock before re-anchoring, s."""


class TelemetrySource(Protocol):
    """What the outlet reads: :class:`controller.runtime.telemetry.TelemetryRing`."""

    @property
    def next_seq(self) -> int: ...

    def read_since(
        self, next_seq: int, max_n: int | None = None
    ) -> tuple[int, Mapping[str, NDArray[np.float64]], int]: ...


class LslOutlet:
    """Publish the telemetry ring's grip, target, angle and feedback as an LSL stream.

    Parameters
    ----------
    telemetry : TelemetrySource
        The ring buffer (``next_seq`` and ``read_since``).
    rate_hz : float
        The loop's rate, the stream's nominal rate, Hz.
    name, stream_type, source_id : str
        Stream metadata.
    period_s : float
        Interval between reads of the ring, s.
    reanchor_s : float
        Largest drift of the stamps from the LSL clock before they are re-anchored, s.
    """

    def __init__(
        self,
        telemetry: TelemetrySource,
        *,
        rate_hz: float = 1000.0,
        name: str = "myohand",
        stream_type: str = "Grip",
        source_id: str = "myohand-grip",
        period_s: float = 0.02,
        reanchor_s: float = REANCHOR_S,
    ) -> None:
        if not rate_hz > 0 or not period_s > 0 or not reanchor_s > 0:
            raise ValueError("rate_hz, period_s and reanchor_s must be > 0")
        self.reanchor_s = float(reanchor_s)
        self._telemetry = telemetry
        self.rate_hz = float(rate_hz)
        self.name = name
        self.stream_type = stream_type
        self.source_id = source_id
        self.period_s = float(period_s)
        self._outlet: Any = None
        self._pylsl: Any = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._next_seq = 0
        self.samples_sent = 0
        self.dropped = 0
        self.reanchors = 0
        self._anchor_s: float | None = None

    def _make_info(self) -> Any:
        pylsl = self._pylsl
        info = pylsl.StreamInfo(
            self.name,
            self.stream_type,
            len(CHANNELS),
            self.rate_hz,
            pylsl.cf_float32,
            self.source_id,
        )
        desc = info.desc()
        channels = desc.append_child("channels")
        for label, column, unit, kind, _ in CHANNELS:
            ch = channels.append_child("channel")
            ch.append_child_value("label", label)
            ch.append_child_value("unit", unit)
            ch.append_child_value("type", kind)
            ch.append_child_value("source", column)
        acq = desc.append_child("acquisition")
        acq.append_child_value("manufacturer", "myohand")
        acq.append_child_value("model", "IMC sensorless force control console")
        return info

    def start(self) -> None:
        """Create the outlet and start publishing from the ring's newest sample (idempotent)."""
        if self._thread is not None:
            return
        import pylsl

        self._pylsl = pylsl
        self._outlet = pylsl.StreamOutlet(self._make_info())
        self._next_seq = self._telemetry.next_seq
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="lsl-outlet", daemon=True)
        self._thread.start()
        logger.info("LSL outlet %r (%s) publishing", self.name, self.stream_type)

    def stop(self) -> None:
        """Stop publishing and destroy the outlet (idempotent)."""
        self._stop.set()
        thread, self._thread = self._thread, None
        if thread is not None:
            thread.join(timeout=5.0)
        self._outlet = None  # liblsl destroys the outlet with its last reference

    def __enter__(self) -> LslOutlet:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _run(self) -> None:
        while not self._stop.wait(self.period_s):
            try:
                self.publish_once()
            except Exception:  # never let a bad batch kill the outlet
                logger.exception("LSL outlet publish failed")

    def publish_once(self) -> int:
        """Read what is new in the ring and push it (the outlet thread); returns the count."""
        outlet = self._outlet
        if outlet is None:
            return 0
        seq0, cols, dropped = self._telemetry.read_since(self._next_seq)
        t_s = np.asarray(cols["t_s"], dtype=float)
        n = t_s.size
        self.dropped += dropped
        if n == 0:
            return 0
        self._next_seq = seq0 + n
        chunk = np.empty((n, len(CHANNELS)), dtype=np.float32)
        for i, (_, column, _, _, sign) in enumerate(CHANNELS):
            chunk[:, i] = sign * np.asarray(cols[column], dtype=float)
        now = float(self._pylsl.local_clock())
        # Stamp by the samples' own t_s on a fixed anchor, so the stream is as regular as the
        # loop; re-anchor when that drifts from the LSL clock (loop overruns, a restart).
        if self._anchor_s is None or abs(self._anchor_s + t_s[-1] - now) > self.reanchor_s:
            self._anchor_s = now - float(t_s[-1])
            self.reanchors += 1
        stamps = self._anchor_s + t_s
        outlet.push_chunk(chunk, stamps.tolist())
        self.samples_sent += n
        return n

    def stats(self) -> dict[str, object]:
        return {
            "name": self.name,
            "type": self.stream_type,
            "running": self._thread is not None,
            "samples_sent": self.samples_sent,
            "dropped": self.dropped,
            "reanchors": self.reanchors,
            "consumers": bool(self._outlet is not None and self._outlet.have_consumers()),
        }
