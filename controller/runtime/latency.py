"""The loop's part of the latency budget (issue 14): windows of per-stage delays, p50/p95.

The budget follows one EMG sample from the muscle to the operator's screen. The stages, in
order (:data:`STAGES`; the server adds its own, ``server.latency``):

=============  ===========================================================  ===============
stage          from → to                                                    measured by
=============  ===========================================================  ===============
``command``    websocket command received → applied by the console          server
``source``     EMG sample time at the source (device / LSL timestamp, the   the loop
               slider's set time) → the tick that used it first
``processing`` the EMG filters' group delay (from the design, a constant)   the design
``tick``       that tick's start → torque written to the hand               the loop
``publish``    torque written (the ring) → telemetry frame sent             server
``network``    frame sent → received by the page (clock offset like NTP)    page + server
``draw``       frame received → drawn by the page                           page
=============  ===========================================================  ===============

:class:`StageWindow` is a preallocated window of the last ``n`` values of one stage,
written by one thread (allocation free) and summarised by any other (a copy, then
percentiles); a summary racing a write may see one value twice or a stale one, never a torn
number (a float64 store is atomic on the CPUs the loop runs on).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

STAGES = ("command", "source", "processing", "tick", "publish", "network", "draw")
"""Every stage of the budget, in the order of the pipeline (the page's bar, ``/metrics``)."""

STAGE_LABELS = {
    "command": "command received → applied",
    "source": "EMG sample → tick",
    "processing": "filter group delay",
    "tick": "tick → torque written",
    "publish": "torque written → frame sent",
    "network": "frame sent → received",
    "draw": "received → drawn",
}
"""What each stage measures, for the page and the documentation."""

LOOP_WINDOW = 4096
"""Values kept per loop stage (4 s of ticks at 1 kHz)."""


class StageWindow:
    """The last ``size`` values of one stage, s (single writer, any reader)."""

    __slots__ = ("count", "size", "values")

    def __init__(self, size: int = LOOP_WINDOW) -> None:
        if isinstance(size, bool) or not isinstance(size, int) or size < 1:
            raise ValueError(f"size must be an int >= 1, got {size!r}")
        self.size = size
        self.values = np.zeros(size)
        self.count = 0

    def add(self, value_s: float) -> None:
        """Record one delay, s (hot path: no allocation)."""
        self.values[self.count % self.size] = value_s
        self.count += 1

    def summary(self) -> dict[str, Any]:
        """``{"n", "p50_ms", "p95_ms", "max_ms"}`` over the window (NaN when empty)."""
        n = min(self.count, self.size)
        if n == 0:
            return {"n": 0, "p50_ms": math.nan, "p95_ms": math.nan, "max_ms": math.nan}
        values = self.values[:n].copy()
        p50, p95 = np.percentile(values, [50, 95])
        return {
            "n": int(self.count),
            "p50_ms": float(p50) * 1e3,
            "p95_ms": float(p95) * 1e3,
            "max_ms": float(values.max()) * 1e3,
        }


def constant_stage(value_ms: float) -> dict[str, Any]:
    """A stage known from the design (the filters' group delay): p50 = p95 = the value."""
    value = float(value_ms)
    return {"n": 1, "p50_ms": value, "p95_ms": value, "max_ms": value, "constant": True}


class LoopLatency:
    """The loop's stages: ``source`` (sample → tick) and ``tick`` (tick → torque written).

    The loop calls :meth:`on_emg` with the reading's ``sample_t_s`` every tick (only a new
    sample is recorded: the tick that used it first) and :meth:`on_written` once the torque
    is written. Both on the control thread, allocation free.
    """

    def __init__(self, size: int = LOOP_WINDOW) -> None:
        self.source = StageWindow(size)
        self.tick = StageWindow(size)
        self._last_sample_t_s = math.nan

    def on_emg(self, sample_t_s: float, tick_start_s: float) -> None:
        if sample_t_s != self._last_sample_t_s and sample_t_s == sample_t_s:  # new, not NaN
            self._last_sample_t_s = sample_t_s
            age = tick_start_s - sample_t_s
            self.source.add(age if age > 0.0 else 0.0)

    def on_written(self, tick_start_s: float, written_s: float) -> None:
        self.tick.add(written_s - tick_start_s)

    def summary(self) -> dict[str, dict[str, Any]]:
        return {"source": self.source.summary(), "tick": self.tick.summary()}
