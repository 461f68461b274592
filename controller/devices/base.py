"""The two device protocols every backend implements, and the readings they return.

``Hand``: a motor with an encoder (and, in simulation, the true reflection torque).
``EmgSource``: a normalised EMG level ``E`` with its age and rate, for the set point.

Methods marked *hot path* run on the control thread at the loop rate and must not block
for longer than a small fraction of a tick.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Protocol, runtime_checkable


class HandStatus(StrEnum):
    """Link and driver state of a hand."""

    OK = "ok"
    DISABLED = "disabled"
    DISCONNECTED = "disconnected"
    FAULT = "fault"


@dataclass(frozen=True, slots=True)
class HandReading:
    """One encoder reading.

    ``xi_true_nmm`` is the simulator's true reflection torque, NaN on real hardware.
    ``faults`` names active fault flags (empty when healthy).
    """

    theta_rad: float
    xi_true_nmm: float = math.nan
    status: HandStatus = HandStatus.OK
    faults: tuple[str, ...] = ()


@runtime_checkable
class Hand(Protocol):
    """A hand the control loop can drive. Lifecycle: ``open`` once, ``close`` idempotent."""

    kind: str

    def open(self) -> None: ...

    def close(self) -> None: ...

    def read(self) -> HandReading:
        """Latest encoder reading (hot path)."""
        ...

    def write(self, torque_nmm: float, feedback_level: int) -> None:
        """Command a motor torque and the vibrotactile level (hot path)."""
        ...

    def disable(self) -> None:
        """Torque zero and driver off: the safe state (hot path, idempotent)."""
        ...

    def enable(self) -> None:
        """Leave the safe state: later writes apply torque again (after an explicit reset)."""
        ...

    def advance(self, dt_s: float) -> None:
        """Advance simulated physics by one tick; a no-op on hardware (hot path)."""
        ...

    def stats(self) -> dict[str, object]:
        """Link statistics for ``/api/health`` (any thread)."""
        ...


@dataclass(frozen=True, slots=True)
class EmgReading:
    """The newest normalised EMG level and the health of its stream.

    ``level`` is ``E`` (0 at rest, 1 at the calibrated maximum; values above 1 are allowed),
    ``age_s`` the time since the source last produced a sample, ``rate_hz`` its measured rate,
    ``dropouts`` the number of gaps counted so far.
    """

    level: float
    age_s: float = 0.0
    rate_hz: float = math.nan
    dropouts: int = 0
    raw: tuple[float, ...] = field(default=())


@runtime_checkable
class EmgSource(Protocol):
    """A source of the EMG level. ``poll`` never blocks (hot path).

    ``kind`` names the source (``slider``, ``lsl``, ...); read-only, so a source that switches
    devices behind it (``EmgManager``) may report the active one.
    """

    @property
    def kind(self) -> str: ...

    def open(self) -> None: ...

    def close(self) -> None: ...

    def poll(self, now_s: float) -> EmgReading: ...

    def stats(self) -> dict[str, object]: ...
