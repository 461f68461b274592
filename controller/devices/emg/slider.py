"""The operator's slider as an EMG source: the page or ``PUT /api/emg`` sets ``E`` directly."""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable

from controller.devices.base import EmgReading

MAX_LEVEL = 2.0
"""Largest level the slider accepts (E = 1 is the calibrated maximum contraction)."""


class SliderEmg:
    """A level set from any thread and polled by the control loop.

    ``set_level`` validates its argument (finite, ``0 <= level <= MAX_LEVEL``) and raises
    ``ValueError`` naming the bound; ``poll`` never blocks on anything but a short lock.
    The time of the last ``set_level`` (on ``clock``, the loop's) is the reading's
    ``sample_t_s``: the slider's "sample time at the source" for the latency budget.
    """

    kind = "slider"

    def __init__(
        self, level: float = 0.0, *, clock: Callable[[], float] = time.perf_counter
    ) -> None:
        self._lock = threading.Lock()
        self._clock = clock
        self._level = 0.0
        self._set_at_s = math.nan
        self.set_level(level)
        self._set_at_s = math.nan  # the initial level is nobody's sample: no source stage

    def open(self) -> None:
        """Nothing to open; present for the protocol."""

    def close(self) -> None:
        """Nothing to close; present for the protocol."""

    def set_level(self, level: float) -> None:
        if isinstance(level, bool) or not isinstance(level, int | float):
            raise ValueError(f"level must be a number, got {type(level).__name__}")
        if not math.isfinite(level):
            raise ValueError("level must be finite")
        if not 0.0 <= level <= MAX_LEVEL:
            raise ValueError(f"level must be between 0 and {MAX_LEVEL}, got {level}")
        now = self._clock()
        with self._lock:
            self._level = float(level)
            self._set_at_s = now

    @property
    def level(self) -> float:
        with self._lock:
            return self._level

    def poll(self, now_s: float) -> EmgReading:
        """The current level; a slider is never stale (``age_s`` 0)."""
        with self._lock:
            return EmgReading(level=self._level, age_s=0.0, sample_t_s=self._set_at_s)

    def stats(self) -> dict[str, object]:
        return {"kind": self.kind, "level": self.level}
