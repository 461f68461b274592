"""Statistics of one serial link: counters, round-trip time, command latency, tick jitter.

Written by the link and control threads (single writers per field), read by any thread as a
snapshot (:meth:`LinkStats.snapshot`). Hot-path methods allocate nothing.
"""

from __future__ import annotations

import math

COUNTERS = (
    "frames_rx",
    "frames_tx",
    "bad_payloads",
    "lost_frames",
    "timeouts",
    "port_errors",
    "reconnects",
    "handshakes",
    "tx_errors",
    "tx_dropped",
    "tx_partial",
    "bad_commands",
    "hand_watchdog_trips",
    "enable_requests",
    "idle_zero_frames",
    "blocks_sent",
)
"""Every counter :meth:`LinkStats.snapshot` reports (all start at 0)."""


class LinkStats:
    """Counters and timing of a link (see the module docstring)."""

    def __init__(self) -> None:
        self.counters = dict.fromkeys(COUNTERS, 0)
        self._tx_time_s = [math.nan] * 256
        self.rtt_ms = math.nan
        self.latency_ms = math.nan
        self._latency_ms_max = 0.0
        self._latency_ms_mean = 0.0
        self._latency_n = 0
        self._rx_gap_max_s = 0.0
        self._rx_seq = -1
        self._last_cmd_seq = -1
        self._last_ts_us = -1
        self._interval_n = 0
        self._interval_mean_us = 0.0
        self._interval_m2 = 0.0
        self._interval_max_us = 0

    def count(self, name: str, n: int = 1) -> None:
        """Add ``n`` to the counter ``name`` (one of :data:`COUNTERS`)."""
        self.counters[name] += n

    # -- transmit -----------------------------------------------------------------------

    def forget_tx(self, seq: int) -> None:
        """Sequence number ``seq`` is about to be reused: drop its send time."""
        self._tx_time_s[seq] = math.nan

    def sent_command(self, seq: int, now_s: float) -> None:
        """A command frame with ``seq`` went out at ``now_s`` (for the latency)."""
        self._tx_time_s[seq] = now_s

    # -- receive ------------------------------------------------------------------------

    def new_session(self) -> None:
        """A handshake succeeded: sequence and timestamp histories restart."""
        self._rx_seq = -1
        self._last_ts_us = -1

    def received(self, seq: int, now_s: float, last_rx_s: float, connected: bool) -> None:
        """One valid frame arrived: counts it, the gap since the last, lost sequence numbers."""
        self.counters["frames_rx"] += 1
        if connected:
            self._rx_gap_max_s = max(self._rx_gap_max_s, now_s - last_rx_s)
        if self._rx_seq >= 0:
            self.counters["lost_frames"] += (seq - self._rx_seq - 1) & 0xFF
        self._rx_seq = seq

    def pong(self, sent_s: float, now_s: float) -> None:
        self.rtt_ms = (now_s - sent_s) * 1e3

    def command_applied(self, cmd_seq: int, now_s: float) -> None:
        """The hand reports ``cmd_seq`` as its last applied command: latency of that frame."""
        if cmd_seq == self._last_cmd_seq:
            return
        self._last_cmd_seq = cmd_seq
        sent_s = self._tx_time_s[cmd_seq]
        if math.isnan(sent_s):
            return
        self._tx_time_s[cmd_seq] = math.nan
        latency_ms = (now_s - sent_s) * 1e3
        self.latency_ms = latency_ms
        self._latency_n += 1
        self._latency_ms_mean += (latency_ms - self._latency_ms_mean) / self._latency_n
        self._latency_ms_max = max(self._latency_ms_max, latency_ms)

    def hand_timestamp(self, timestamp_us: int) -> None:
        """The hand's tick timestamp (us, wraps at 2^32): Welford mean/variance of intervals."""
        if self._last_ts_us >= 0:
            interval_us = (timestamp_us - self._last_ts_us) & 0xFFFFFFFF
            self._interval_n += 1
            delta = interval_us - self._interval_mean_us
            self._interval_mean_us += delta / self._interval_n
            self._interval_m2 += delta * (interval_us - self._interval_mean_us)
            self._interval_max_us = max(self._interval_max_us, interval_us)
        self._last_ts_us = timestamp_us

    def snapshot(self) -> dict[str, object]:
        """Counters, round-trip time, latency and tick interval (any thread)."""
        n = self._interval_n
        return {
            **self.counters,
            "rtt_ms": self.rtt_ms,
            "latency_ms": self.latency_ms,
            "latency_ms_mean": self._latency_ms_mean if self._latency_n else math.nan,
            "latency_ms_max": self._latency_ms_max,
            "rx_gap_max_ms": self._rx_gap_max_s * 1e3,
            "tick_interval_mean_us": self._interval_mean_us if n else math.nan,
            "tick_interval_std_us": math.sqrt(self._interval_m2 / n) if n > 1 else math.nan,
            "tick_interval_max_us": self._interval_max_us if n else math.nan,
        }
