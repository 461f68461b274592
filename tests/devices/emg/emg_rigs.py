"""Helpers for the EMG source tests: real-time feeders, the Rig, polling helpers.

Stream names carry a random suffix: other test processes on the machine may run LSL streams
at the same time.
"""

from __future__ import annotations

import os
import threading
import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from controller.core.emg import Calibration
from controller.devices.base import EmgReading, EmgSource

REST_RMS = 5.0
MAX_RMS = 100.0
CALIBRATION = Calibration(rest=0.0, max=200.0)
"""Used by the rigs: E = envelope / 200 (envelope ~3.5 at rest, ~70 at the maximum)."""


def unique(prefix: str) -> str:
    return f"{prefix}-{uuid.uuid4().hex[:10]}"


def wait_until(predicate: Callable[[], bool], timeout_s: float = 5.0, step_s: float = 0.01) -> bool:
    """Poll ``predicate`` until it holds or ``timeout_s`` passes (a bound, not a measurement)."""
    deadline = time.perf_counter() + timeout_s
    while time.perf_counter() < deadline:
        if predicate():
            return True
        time.sleep(step_s)
    return predicate()


def poll(source: EmgSource) -> EmgReading:
    return source.poll(time.perf_counter())


def mean_level(source: EmgSource, duration_s: float = 0.3) -> float:
    """Mean of the polled level over ``duration_s`` (polled every 5 ms)."""
    values = []
    end = time.perf_counter() + duration_s
    while time.perf_counter() < end:
        values.append(poll(source).level)
        time.sleep(0.005)
    return float(np.mean(values))


class Feeder(threading.Thread):
    """Pushes Gaussian EMG in real time: RMS ``REST_RMS + level (MAX_RMS - REST_RMS)``.

    ``push(samples, first_index)`` delivers a block; ``level`` may change at any time.
    """

    def __init__(
        self,
        push: Callable[[np.ndarray, int], None],
        rate_hz: float = 1000.0,
        *,
        n_channels: int = 1,
        signal_channel: int = 0,
        seed: int = 0,
    ) -> None:
        super().__init__(name="emg-feeder", daemon=True)
        self.push = push
        self.rate_hz = rate_hz
        self.n_channels = n_channels
        self.signal_channel = signal_channel
        self.level = 0.0
        self.sent = 0
        self.skip = 0  # samples to leave out at the next push (a simulated dropout)
        self._rng = np.random.default_rng(seed)
        self._halt = threading.Event()

    def run(self) -> None:
        t0 = time.perf_counter()
        while not self._halt.wait(0.005):
            due = int((time.perf_counter() - t0) * self.rate_hz)
            n = due - self.sent
            if n <= 0:
                continue
            rms = REST_RMS + self.level * (MAX_RMS - REST_RMS)
            block = np.zeros((n, self.n_channels))
            block[:, self.signal_channel] = self._rng.standard_normal(n) * rms
            first = self.sent
            self.sent = due
            if self.skip:  # drop the next `skip` samples, keeping the others' indices
                cut = min(self.skip, n)
                block, first = block[cut:], first + cut
                self.skip -= cut
            if block.shape[0]:
                self.push(block, first)

    def stop(self) -> None:
        self._halt.set()
        if self.is_alive():
            self.join(timeout=5.0)


@dataclass
class Rig:
    """A source under test and the means to drive it."""

    source: EmgSource
    drive: Callable[[float], None] | None = None
    nominal_rate_hz: float | None = None
    silence: Callable[[], None] | None = None
    cleanups: list[Callable[[], None]] = field(default_factory=list)

    def close(self) -> None:
        self.source.close()
        for fn in reversed(self.cleanups):
            fn()


def make_lsl_outlet(
    name: str, rate_hz: float = 1000.0, n_channels: int = 1, stream_type: str = "EMG"
) -> Any:
    import pylsl

    info = pylsl.StreamInfo(name, stream_type, n_channels, rate_hz, pylsl.cf_float32, name)
    return pylsl.StreamOutlet(info)


def serial_line_push(fd_holder: dict, rate_hz: float) -> Callable[[np.ndarray, int], None]:
    from controller.devices.emg.serial_emg import format_line

    def push(block: np.ndarray, first: int) -> None:
        fd = fd_holder.get("fd")
        if fd is None:
            return
        period_us = 1e6 / rate_hz
        data = b"".join(
            format_line(round((first + i) * period_us), row) for i, row in enumerate(block)
        )
        try:
            os.write(fd, data)
        except BlockingIOError:
            pass  # nobody reads the port: the data is lost, as from a real device
        except OSError:
            fd_holder["fd"] = None

    return push
