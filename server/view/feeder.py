"""The feeder thread: moves the 3D view from the latest telemetry sample, so the control
thread never touches viser."""

from __future__ import annotations

import collections
import logging
import math
import threading
import time
from collections.abc import Callable, Mapping

from controller.validation import require_positive
from server.view.scene import HandScene

__all__ = ["SceneFeeder"]

logger = logging.getLogger(__name__)


class SceneFeeder:
    """Daemon thread that feeds ``HandScene.update`` from the latest telemetry sample.

    Parameters
    ----------
    scene : HandScene
        The scene to update.
    latest : callable
        Returns the latest sample (column name -> value), or ``(seq, sample)`` as
        ``TelemetryRing.latest`` does, or None before the first one; must not block.
    object_info : callable
        Returns ``(object_kind, contact_rad)`` of the simulated object.
    rate_hz : float
        Update rate, Hz (deadlines advance by the period; late frames are skipped).
    clock : callable
        Monotonic time in s (injected for tests).
    """

    def __init__(
        self,
        scene: HandScene,
        latest: Callable[[], Mapping[str, float] | tuple[int, Mapping[str, float]] | None],
        object_info: Callable[[], tuple[str, float]],
        rate_hz: float = 40.0,
        *,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        require_positive("rate_hz", rate_hz)
        self._scene = scene
        self._latest = latest
        self._object_info = object_info
        self._period_s = 1.0 / rate_hz
        self._rate_hz = float(rate_hz)
        self._clock = clock
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._updates = 0
        self._errors = 0
        self._last_error_log_s = -math.inf
        # Times of the updates in the last second, for the achieved rate.
        self._stamps: collections.deque[float] = collections.deque(maxlen=4 * int(rate_hz) + 8)

    def start(self) -> None:
        """Start the thread; idempotent."""
        if self._thread is not None and self._thread.is_alive():
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="myohand-scene-feeder", daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 2.0) -> None:
        """Stop the thread and join it (at most ``timeout_s``); idempotent."""
        self._stop.set()
        thread = self._thread
        if thread is None:
            return
        thread.join(timeout_s)
        if thread.is_alive():
            logger.warning("scene feeder did not stop within %.1f s", timeout_s)
        else:
            self._thread = None

    @property
    def running(self) -> bool:
        """Whether the feeder thread is alive."""
        return self._thread is not None and self._thread.is_alive()

    @property
    def updates(self) -> int:
        """Number of ``update`` calls that reached a running scene."""
        return self._updates

    def update_hz(self) -> float:
        """Achieved update rate over the last second, Hz (0 when idle)."""
        stamps = tuple(self._stamps)
        now = self._clock()
        recent = [t for t in stamps if now - t <= 1.0]
        if len(recent) < 2:
            return 0.0
        span = recent[-1] - recent[0]
        return (len(recent) - 1) / span if span > 0 else 0.0

    def stats(self) -> dict[str, object]:
        """``{"port", "clients", "update_hz", "updates", "errors", "rate_hz"}`` for health."""
        return {
            "port": self._scene.port,
            "clients": self._scene.clients(),
            "update_hz": round(self.update_hz(), 1),
            "updates": self._updates,
            "errors": self._errors,
            "rate_hz": self._rate_hz,
        }

    def _run(self) -> None:
        next_s = self._clock()
        while not self._stop.is_set():
            self._tick()
            next_s += self._period_s
            now = self._clock()
            if next_s < now:
                # Fell behind (scene busy, machine loaded): skip missed frames, no burst.
                next_s = now + self._period_s
            self._stop.wait(next_s - now)

    def _tick(self) -> None:
        try:
            item = self._latest()
            if item is None:
                return
            sample = item[1] if isinstance(item, tuple) else item
            kind, contact_rad = self._object_info()
            if self._scene.update(sample, object_kind=kind, contact_rad=contact_rad):
                self._updates += 1
                self._stamps.append(self._clock())
        except Exception:
            self._errors += 1
            now = self._clock()
            if now - self._last_error_log_s > 5.0:
                self._last_error_log_s = now
                logger.exception("scene update failed (%d so far)", self._errors)
