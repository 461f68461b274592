"""The one console type the server and the trials see: :class:`ConsolePort`.

Two consoles implement it:

- :class:`controller.runtime.console.Console` runs the loop as a thread of the caller;
- :class:`controller.runtime.process.ProcessConsole` runs that very ``Console`` in a child
  process (the server's default, so the web server's GIL never stalls a tick) and answers
  every member over one RPC, with the telemetry ring in shared memory.

The protocol is flat on purpose: a caller never reaches through the console to its loop,
supervisor or devices (those live in another process in the default mode). What a caller may
do is here; ``tests/controller/runtime/test_console_contract.py`` runs one contract suite
over both implementations.

Errors, the same from both: ``ValueError`` and ``DesignError`` for a refused request (the
loop keeps what it had), :class:`NotSupported` for a request that does not apply to this
console (a simulated-hand change on hardware, a level for a device EMG source),
``TimeoutError`` when the loop did not apply a command in time, and from a process console
:class:`~controller.runtime.process.LoopProcessError` once its process is gone.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, Protocol, runtime_checkable

if TYPE_CHECKING:
    import numpy as np
    from numpy.typing import NDArray

    from controller.devices.emg.manager import EmgService
    from controller.plant.contact import ContactParams
    from controller.plant.true_plant import TruePlantParams
    from controller.runtime.console import ConsoleConfig
    from controller.runtime.events import EventBus
    from controller.runtime.telemetry import TelemetryRing


class NotSupported(RuntimeError):
    """The request does not apply to this console (e.g. a plant change on a serial hand)."""


@runtime_checkable
class ConsolePort(Protocol):
    """A control loop with its devices, telemetry and safety, started and stopped as one."""

    config: ConsoleConfig
    """Rates, initial design, set point, limits (fixed for the console's life)."""
    ring: TelemetryRing
    """The loop's samples (single writer: the loop; readers copy, never block it)."""
    events: EventBus
    """Trips, clears, limits, controller swaps (and whatever services publish)."""

    # ------------------------------------------------------------------ lifecycle
    def open(self) -> None:
        """Open the devices (no loop yet); idempotent."""
        ...

    def start(self) -> None:
        """Open the devices if needed and start the loop and its watchdog; idempotent."""
        ...

    def stop(self) -> None:
        """Stop the loop (hand disabled) and close the devices; idempotent."""
        ...

    # ------------------------------------------------------------------ operator
    @property
    def emg_settable(self) -> bool:
        """Whether the operator sets the EMG level (the slider is the source)."""
        ...

    def set_emg_level(self, level: float) -> None:
        """Set the slider's level ``E`` (``NotSupported`` for a device source)."""
        ...

    def emg_level(self) -> float | None:
        """The active source's level ``E`` now, ``None`` if it has none."""
        ...

    def release(self, wait: bool = False) -> None:
        """Open the hand (the set point's release level) until a grasp."""
        ...

    def grasp(self, wait: bool = False) -> None:
        """End a release: the set point follows the EMG level again."""
        ...

    @property
    def released(self) -> bool:
        """Whether the hand is held open by a release."""
        ...

    def estop(self, cause: str = "operator") -> None:
        """Latch the emergency stop: zero torque from the next tick. Never raises."""
        ...

    def reset(self, wait: bool = True) -> None:
        """Clear latched trips; the controller restarts bumplessly from zero torque."""
        ...

    def redesign(self, epsilon: float, rho: float, wait: bool = True) -> dict[str, Any]:
        """Design, check and swap in a new controller bumplessly; its report."""
        ...

    @property
    def design_report(self) -> dict[str, Any]:
        """The design report of the controller in use."""
        ...

    # ------------------------------------------------------------------ hand model
    def start_identification(
        self, confirm_free: bool = False, duration_s: float | None = None
    ) -> dict[str, Any]:
        """Start a calibration run on the free hand (the operator confirms: ``confirm_free``);
        ``ValueError`` with the reason if refused. Its state: :meth:`identification`."""
        ...

    def identification(self) -> dict[str, Any]:
        """The last calibration: ``state`` (``none`` | ``running`` | ``done`` | ``failed`` |
        ``aborted``), ``progress``, ``reason``, and once done ``fit`` and ``plot``."""
        ...

    def cancel_identification(self) -> dict[str, Any]:
        """End the running calibration now (the controller restarts bumplessly)."""
        ...

    def apply_identification(self, wait: bool = True) -> dict[str, Any]:
        """Design for the identified model (stability checked; ``DesignError`` with the
        reason if refused, ``ValueError`` without one) and swap it in bumplessly."""
        ...

    def hand_model(self) -> dict[str, Any]:
        """The model the controller in use was designed for and its source."""
        ...

    def trust(self) -> dict[str, Any]:
        """The estimate's trust (``level``, ``reason``, ``reasons``) and the bias band at the
        newest sample (``band_low_nmm``, ``band_high_nmm``, ...)."""
        ...

    # ------------------------------------------------------------------ simulation
    @property
    def simulated(self) -> bool:
        """Whether the hand is the simulated one (the object and the physics can change)."""
        ...

    @property
    def plant(self) -> TruePlantParams:
        """The simulated hand's physics (the configured ones on hardware)."""
        ...

    def set_object(self, contact: ContactParams, wait: bool = True) -> None:
        """Put another object in the simulated hand (``NotSupported`` on hardware)."""
        ...

    def set_plant(self, k_scale: float, c_scale: float, wait: bool = True) -> TruePlantParams:
        """Change the simulated hand's true spring and damping (``NotSupported`` on hardware)."""
        ...

    # ------------------------------------------------------------------ services and status
    @property
    def emg_manager(self) -> EmgService | None:
        """The EMG service (source switch, calibration), ``None`` for a fixed source."""
        ...

    def status(self) -> dict[str, Any]:
        """The page's ``status`` frame in one call: ``loop``, ``latency``, ``safety``,
        ``released``, ``controller``, ``emg_settable``, ``simulated``, ``trust``,
        ``identification``."""
        ...

    def loop_stats(self) -> dict[str, Any]:
        """The loop's health: ``running``, ``ticks``, ``overruns``, lateness, rate, ``t_s``."""
        ...

    def recent_lateness_s(self) -> NDArray[np.float64]:
        """Lateness of the loop's last ticks, oldest first, s (benchmarks)."""
        ...

    def latency(self) -> dict[str, dict[str, Any]]:
        """The console's stages of the latency budget: ``source`` (EMG sample -> the tick
        that used it), ``processing`` (the filters' group delay, from the design), ``tick``
        (tick -> torque written); each ``{"n", "p50_ms", "p95_ms", "max_ms"}``
        (``controller.runtime.latency``)."""
        ...

    def safety(self) -> dict[str, Any]:
        """The supervisor's state (``tripped``, ``cause``, ...) and the watchdog's trips."""
        ...

    def controller_info(self) -> dict[str, Any]:
        """The controller in use, the set point and the feedback map."""
        ...

    def hand_info(self) -> dict[str, Any]:
        """The hand's kind and link statistics."""
        ...

    def emg_info(self) -> dict[str, Any]:
        """The EMG source's kind, statistics and settability."""
        ...

    def snapshot(self) -> dict[str, Any]:
        """What a trial records about the console when it starts (devices, seed, object,
        design report, set point, feedback)."""
        ...
