"""Commands into the control loop: a small lock-protected mailbox drained at the start of a tick.

Any thread posts a command; the loop applies every pending command, in order, before it reads
the hand. A poster that needs to know the command took effect waits on ``command.done``
(a :class:`threading.Event`) — the loop sets it after applying the command, and stores an
exception in ``command.error`` if the command was refused.
"""

from __future__ import annotations

import threading
from collections import deque
from dataclasses import dataclass, field
from typing import Any


@dataclass(eq=False)
class Command:
    """Base of every mailbox command; ``done`` is set once the loop has applied it."""

    done: threading.Event = field(default_factory=threading.Event, init=False, repr=False)
    error: BaseException | None = field(default=None, init=False)
    applied_tick: int | None = field(default=None, init=False)

    def wait(self, timeout_s: float) -> bool:
        """Block until the loop applied the command; ``False`` on timeout. Raises its error."""
        if not self.done.wait(timeout_s):
            return False
        if self.error is not None:
            raise self.error
        return True


@dataclass(eq=False)
class Release(Command):
    """Open the hand (the set-point map's release) until the operator grasps again."""


@dataclass(eq=False)
class Grasp(Command):
    """End a release: the set point follows the EMG level again."""


@dataclass(eq=False)
class Estop(Command):
    """Latched emergency stop (the supervisor also latches it at once, from any thread)."""

    cause: str = "operator"


@dataclass(eq=False)
class Reset(Command):
    """Clear latched trips; the controller restarts bumplessly from zero torque."""


@dataclass(eq=False)
class SwapController(Command):
    """Swap in a new, already-checked controller (a ``loop.ActiveController``), bumplessly."""

    active: Any = None


@dataclass(eq=False)
class SetObject(Command):
    """Change the simulated hand's object (a ``ContactParams``)."""

    contact: Any = None


@dataclass(eq=False)
class SetPlant(Command):
    """Change the simulated hand's true plant (a ``TruePlantParams``)."""

    params: Any = None


@dataclass(eq=False)
class Excite(Command):
    """Start a calibration excitation (a ``controller.identify.ExcitationRun``): the loop
    drives its torque through the supervisor instead of the controller's until it ends."""

    run: Any = None


@dataclass(eq=False)
class StopExcitation(Command):
    """End the running excitation now (cancel); the controller restarts bumplessly."""

    reason: str = "cancelled"


class Mailbox:
    """A FIFO of commands, bounded so a flood cannot grow memory without limit.

    Parameters
    ----------
    maxlen : int
        Most pending commands; :meth:`post` refuses more (``OverflowError``) rather than
        dropping a command silently.
    """

    def __init__(self, maxlen: int = 1024) -> None:
        self._lock = threading.Lock()
        self._queue: deque[Command] = deque()
        self._maxlen = maxlen

    def post(self, command: Command) -> Command:
        """Queue ``command`` for the next tick (any thread) and return it."""
        with self._lock:
            if len(self._queue) >= self._maxlen:
                raise OverflowError(f"control mailbox full ({self._maxlen} pending commands)")
            self._queue.append(command)
        return command

    def drain(self) -> tuple[Command, ...]:
        """Take every pending command (control thread). Cheap and lock-free when empty."""
        if not self._queue:  # len() of a deque is atomic under the GIL
            return ()
        with self._lock:
            out = tuple(self._queue)
            self._queue.clear()
        return out

    def __len__(self) -> int:
        return len(self._queue)
