"""The device protocols every backend implements, and the readings they return.

``Hand``: a motor with an encoder (and, in simulation, the true reflection torque) — only
what real hardware has. A simulated hand steps its own physics inside ``read`` (as
ros2_control's mock hardware does), so the loop drives every hand the same way.
``SimulationControls``: what only a simulated hand has (its object and physics); the console
asks for it explicitly and answers ``NotSupported`` (HTTP 409) without it.
``OnboardController``: a hand that runs the Fig. 2 controller itself (the serial hand in
onboard mode, docs/serial-protocol.md); the loop sends it the set point.
``EmgSource``: a normalised EMG level ``E`` with its age and rate, for the set point.

Methods marked *hot path* run on the control thread at the loop rate and must not block
for longer than a small fraction of a tick.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import StrEnum
from typing import TYPE_CHECKING, Protocol, runtime_checkable

if TYPE_CHECKING:
    from controller.design.types import ImcDesign
    from controller.devices.serial.session import OnboardSample
    from controller.plant.contact import ContactParams
    from controller.plant.true_plant import TruePlantParams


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
        """Latest encoder reading (hot path; called once per tick, before ``write``)."""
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

    def stats(self) -> dict[str, object]:
        """Link statistics for ``/api/health`` (any thread)."""
        ...


@runtime_checkable
class SimulationControls(Protocol):
    """The simulated hand's object and physics (any thread; applied at the next tick)."""

    @property
    def params(self) -> TruePlantParams:
        """The physics in force."""
        ...

    def set_params(self, params: TruePlantParams) -> None:
        """Swap in new physics (model mismatch, object, imperfections)."""
        ...

    def set_object(self, contact: ContactParams) -> None:
        """Swap in a new object, keeping the rest of the physics."""
        ...


@runtime_checkable
class OnboardController(Protocol):
    """A hand that runs the controller itself; ``onboard`` says whether it does now."""

    @property
    def onboard(self) -> bool: ...

    @property
    def onboard_sample(self) -> OnboardSample:
        """The hand's newest ``xi_hat``, torque and feedback level (hot path)."""
        ...

    def write_setpoint(self, alpha_nmm: float) -> None:
        """Send the set point ``alpha`` (hot path, instead of ``write``)."""
        ...

    def set_design(self, design: ImcDesign) -> None:
        """Send a (re)started design; the hand swaps it in bumplessly at its own tick."""
        ...


@dataclass(frozen=True, slots=True)
class EmgReading:
    """The newest normalised EMG level and the health of its stream.

    ``level`` is ``E`` (0 at rest, 1 at the calibrated maximum; values above 1 are allowed),
    ``age_s`` the time since the source last produced a sample, ``rate_hz`` its measured rate,
    ``dropouts`` the number of gaps counted so far. ``sample_t_s`` is the time of the newest
    sample on the loop's clock (a device or LSL timestamp; the slider's set time), NaN when
    unknown: the latency budget's ``source`` stage (``controller.runtime.latency``).
    """

    level: float
    age_s: float = 0.0
    rate_hz: float = math.nan
    dropouts: int = 0
    raw: tuple[float, ...] = field(default=())
    sample_t_s: float = math.nan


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
