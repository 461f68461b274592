"""The latency budget, live: the server's stages, the pages' reports, the clock offset.

The budget follows the EMG signal from the muscle to the operator's screen, stage by stage
(:data:`controller.runtime.latency.STAGES`): ``command`` (a websocket command received →
applied by the console), ``source`` (EMG sample time at the source → the tick that used it),
``processing`` (the filters' group delay, from the design), ``tick`` (→ torque written),
``publish`` (torque written → telemetry frame sent), ``network`` (frame sent → received by the
page) and ``draw`` (received → drawn by the page). The console measures ``source``,
``processing`` and ``tick`` (``ConsolePort.latency``); this module the rest, each over a
sliding window of its last :data:`SERVER_WINDOW` values, and :meth:`LatencyBudget.summary`
puts them together, in order, with p50 and p95 (``/api/health`` ``latency``, ``/metrics``
``myohand_latency_seconds{stage, quantile}``, the ``status`` frames, the page's bar).

``publish`` is measured per frame and client when the send completes: the age of the
frame's newest sample (its write time is the ring's stamp, ``TelemetryRing.latest_stamp``)
plus half the frame's span, i.e. the wait of the frame's *mean* sample.

The page's part. A page that wants its stages counted speaks two messages (``server.ws``):

- ``{"type": "clock", "t0": ms}``: its send time on its own clock; the server answers
  ``{"type": "clock", "t0", "t1", "t2"}`` with its receive and send times (ms, on its
  ``time.perf_counter`` clock). The page stamps the answer's arrival ``t3``; as in NTP,
  ``offset = ((t1 - t0) + (t2 - t3)) / 2`` (server minus page) and
  ``round trip = (t3 - t0) - (t2 - t1)`` (:func:`clock_offset`).
- ``{"type": "latency", "clock": [t0, t3] | null, "frames": [[last_seq, rx_ms, drawn_ms], ...]}``:
  the arrival of an answer the server sent (it computes the offset itself from the four
  stamps, only for a ``t0`` it answered), and for up to :data:`MAX_REPORT_FRAMES` frames
  (by the sequence number of their last sample) when they arrived and were drawn.

The estimate of a page's offset is the one of the smallest round trip among its last
:data:`CLOCK_SAMPLES` exchanges (NTP's clock filter): its error is at most half that round
trip. ``network`` needs the estimate; ``draw`` (two page times) does not. A report can only
add values to these two windows, clamped to ``0 .. MAX_STAGE_S``: it changes no state of the
console, and its rate is bounded per client (``server.ws``).
"""

from __future__ import annotations

import math
from collections import OrderedDict, deque
from typing import Any

from controller.runtime.latency import STAGE_LABELS, STAGES, StageWindow

SERVER_WINDOW = 4096
"""Values kept per server or page stage (about 2 s of frames for 50 clients at 50 Hz)."""

CLOCK_SAMPLES = 8
"""Exchanges a page's offset estimate is chosen from (the smallest round trip wins)."""

ECHOES_KEPT = 16
"""Clock answers remembered per client (a report naming another ``t0`` is ignored)."""

SENT_KEPT = 256
"""Frames per reporting client whose send time is remembered (5 s at 50 Hz)."""

MAX_REPORT_FRAMES = 32
"""Frames one ``latency`` report may name."""

MAX_STAGE_S = 10.0
"""Largest delay a page's report may add, s (beyond: not counted)."""

MAX_RTT_S = 5.0
"""Largest round trip an exchange may have to count, s."""


def clock_offset(t0: float, t1: float, t2: float, t3: float) -> tuple[float, float]:
    """``(offset, round trip)`` of one exchange, NTP style (any one unit for all four).

    ``t0`` the client's send time and ``t3`` its receive time (client clock), ``t1`` the
    server's receive time and ``t2`` its send time (server clock). ``offset`` is server minus
    client: a client time ``t`` is ``t + offset`` on the server's clock, to within half the
    round trip.
    """
    return ((t1 - t0) + (t2 - t3)) / 2.0, (t3 - t0) - (t2 - t1)


class ClockFilter:
    """One page's clock: the answers the server sent and the offset estimate (event loop)."""

    def __init__(self) -> None:
        self._echoes: OrderedDict[float, tuple[float, float]] = OrderedDict()
        self._samples: deque[tuple[float, float]] = deque(maxlen=CLOCK_SAMPLES)

    def echo(self, t0_ms: float, t1_ms: float, t2_ms: float) -> None:
        """The server answered ``t0`` at ``t1`` (received) and ``t2`` (sent), ms."""
        self._echoes[t0_ms] = (t1_ms, t2_ms)
        while len(self._echoes) > ECHOES_KEPT:
            self._echoes.popitem(last=False)

    def complete(self, t0_ms: float, t3_ms: float) -> tuple[float, float] | None:
        """The page received the answer to ``t0`` at ``t3``: ``(offset_ms, rtt_ms)`` of the
        exchange, or ``None`` (an answer the server did not send, or an impossible round
        trip)."""
        times = self._echoes.pop(t0_ms, None)
        if times is None:
            return None
        offset, rtt = clock_offset(t0_ms, times[0], times[1], t3_ms)
        if not (math.isfinite(offset) and 0.0 <= rtt <= MAX_RTT_S * 1e3):
            return None
        self._samples.append((rtt, offset))
        return offset, rtt

    def estimate(self) -> tuple[float, float] | None:
        """``(offset_ms, rtt_ms)`` of the smallest round trip among the recent exchanges."""
        if not self._samples:
            return None
        rtt, offset = min(self._samples)
        return offset, rtt


class SentFrames:
    """When each recent frame was sent to one client, by its last sample's ``seq``."""

    def __init__(self) -> None:
        self._sent: OrderedDict[int, float] = OrderedDict()

    def add(self, last_seq: int, sent_s: float) -> None:
        self._sent[last_seq] = sent_s
        if len(self._sent) > SENT_KEPT:
            self._sent.popitem(last=False)

    def pop(self, last_seq: int) -> float | None:
        return self._sent.pop(last_seq, None)


class LatencyBudget:
    """The server's windows (``command``, ``publish``, ``network``, ``draw``) and the whole
    budget's summary. Written on the event loop only."""

    def __init__(self, window: int = SERVER_WINDOW) -> None:
        names = ("command", "publish", "network", "draw")
        self.windows = {name: StageWindow(window) for name in names}
        self.reports = 0
        self.clock: tuple[float, float] | None = None
        """The newest page offset estimate, ``(offset_ms, rtt_ms)``."""

    def add(self, stage: str, value_s: float) -> None:
        self.windows[stage].add(value_s)

    def on_report(
        self,
        clock: ClockFilter,
        sent: SentFrames,
        frames: list[tuple[int, float, float]],
    ) -> int:
        """A page's ``latency`` report: ``network`` and ``draw`` for the frames it names that
        were sent to it. Returns how many frames counted."""
        self.reports += 1
        estimate = clock.estimate()
        if estimate is not None:
            self.clock = estimate
        counted = 0
        for last_seq, rx_ms, drawn_ms in frames:
            sent_s = sent.pop(last_seq)
            if sent_s is None:
                continue
            counted += 1
            draw_s = (drawn_ms - rx_ms) / 1e3
            if 0.0 <= draw_s <= MAX_STAGE_S:
                self.windows["draw"].add(draw_s)
            if estimate is not None:
                network_s = (rx_ms + estimate[0]) / 1e3 - sent_s
                if -MAX_STAGE_S <= network_s <= MAX_STAGE_S:
                    # Within the estimate's error a frame can seem to arrive before it left.
                    self.windows["network"].add(max(network_s, 0.0))
        return counted

    def summary(self, console_stages: dict[str, dict[str, Any]] | None) -> dict[str, Any]:
        """The budget: ``stages`` (every stage in pipeline order: ``stage``, ``label``,
        ``n``, ``p50_ms``, ``p95_ms``, ``max_ms``), ``total_p50_ms`` and ``total_p95_ms``
        (the sums over the stages with values: the p95 sum bounds the p95 of the whole),
        ``clock`` (the newest page offset estimate and its round trip, ms)."""
        stages: list[dict[str, Any]] = []
        given = console_stages or {}
        for name in STAGES:
            if name in self.windows:
                figures = self.windows[name].summary()
            else:
                figures = dict(given.get(name) or {"n": 0, "p50_ms": math.nan, "p95_ms": math.nan})
            stages.append(
                {
                    "stage": name,
                    "label": STAGE_LABELS[name],
                    "n": int(figures.get("n") or 0),
                    "p50_ms": _ms(figures.get("p50_ms")),
                    "p95_ms": _ms(figures.get("p95_ms")),
                    "max_ms": _ms(figures.get("max_ms")),
                }
            )
        counted = [s for s in stages if s["n"] and math.isfinite(s["p50_ms"])]
        clock = self.clock
        return {
            "stages": stages,
            "total_p50_ms": sum(s["p50_ms"] for s in counted) if counted else math.nan,
            "total_p95_ms": sum(s["p95_ms"] for s in counted) if counted else math.nan,
            "clock": {
                "offset_ms": clock[0] if clock else None,
                "rtt_ms": clock[1] if clock else None,
                "reports": self.reports,
            },
        }


def _ms(value: object) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        return math.nan
    return float(value)
