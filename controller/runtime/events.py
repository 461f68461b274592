"""Safety and runtime events, published off the control thread.

The control thread (and the watchdog) call :meth:`EventBus.publish`, which only appends to a
bounded deque and sets a flag; a dispatcher thread logs each event and hands it to every
listener (the websocket hub, the trial recorder, ...). A slow or failing listener therefore
never delays a tick. Events are plain JSON-ready dicts::

    {"type": "event", "kind": "trip" | "limit" | "clear" | "warning" | "info",
     "cause": str, "t_s": float, "message": str, ...}
"""

from __future__ import annotations

import logging
import threading
from collections import deque
from collections.abc import Callable
from typing import Any

logger = logging.getLogger(__name__)

Event = dict[str, Any]
Listener = Callable[[Event], None]

_LOG_LEVELS = {"trip": logging.WARNING, "warning": logging.WARNING, "limit": logging.INFO}


def make_event(kind: str, cause: str, t_s: float, message: str, **extra: Any) -> Event:
    """Build an event dict (see the module docstring for the fields)."""
    return {"type": "event", "kind": kind, "cause": cause, "t_s": t_s, "message": message, **extra}


class EventBus:
    """Bounded, non-blocking publish; delivery on a dispatcher thread.

    Parameters
    ----------
    history : int
        Recent events kept for :meth:`recent` (``GET /api/state``).
    max_pending : int
        Undelivered events kept; beyond it the oldest is dropped and counted.
    """

    def __init__(self, history: int = 100, max_pending: int = 1000) -> None:
        self._pending: deque[Event] = deque(maxlen=max_pending)
        self._recent: deque[Event] = deque(maxlen=history)
        self._listeners: list[Listener] = []
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.published = 0
        self.dropped = 0

    def subscribe(self, listener: Listener) -> Callable[[], None]:
        """Call ``listener(event)`` for each later event (dispatcher thread).

        Returns a function that unsubscribes it.
        """
        with self._lock:
            self._listeners.append(listener)

        def unsubscribe() -> None:
            with self._lock:
                if listener in self._listeners:
                    self._listeners.remove(listener)

        return unsubscribe

    def publish(self, event: Event, *, keep: bool = True) -> None:
        """Queue an event (any thread, never blocks on listeners).

        ``keep=False`` leaves it out of :meth:`recent` (progress messages such as a study's
        ``{"type": "study", ...}`` would push the safety events out of the history)."""
        if len(self._pending) == self._pending.maxlen:
            self.dropped += 1
        self._pending.append(event)
        if keep:
            self._recent.append(event)
        self.published += 1
        self._wake.set()

    def recent(self) -> list[Event]:
        """The most recent events, oldest first."""
        return list(self._recent)

    def start(self) -> None:
        """Start the dispatcher thread (idempotent)."""
        if self._thread is not None and self._thread.is_alive():
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="myohand-events", daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 2.0) -> None:
        """Deliver what is pending, then stop the dispatcher (idempotent)."""
        thread = self._thread
        if thread is None:
            return
        self._stop.set()
        self._wake.set()
        thread.join(timeout_s)
        self._thread = None

    def flush(self) -> None:
        """Deliver every pending event now, on the calling thread (tests, shutdown)."""
        while True:
            try:
                event = self._pending.popleft()
            except IndexError:
                return
            self._deliver(event)

    def _run(self) -> None:
        while not self._stop.is_set():
            self._wake.wait(0.5)
            self._wake.clear()
            self.flush()
        self.flush()

    def _deliver(self, event: Event) -> None:
        level = _LOG_LEVELS.get(str(event.get("kind")), logging.INFO)
        logger.log(level, "%s %s: %s", event.get("kind"), event.get("cause"), event.get("message"))
        with self._lock:
            listeners = list(self._listeners)
        for listener in listeners:
            try:
                listener(event)
            except Exception:
                logger.exception("event listener %r failed", listener)
