"""The running console: hand, EMG source, control loop, telemetry, supervisor, as one unit.

:class:`Console` implements :class:`~controller.runtime.port.ConsolePort` with the loop as a
thread of the caller (``controller.runtime.process`` runs this very class in a child process
for the server). It builds the loop from a :class:`ConsoleConfig`, starts and stops it with its
helper threads, and turns operator requests into loop commands. Every request is validated
*before* it reaches the loop, so a bad one raises here (``ValueError``, ``DesignError``,
:class:`NotSupported`) and the loop keeps running with what it had.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from controller.core.feedback import FeedbackMap, FeedbackParams
from controller.core.imc import discretise_force_controller
from controller.core.setpoint import SetpointMap, SetpointParams
from controller.design import hand_design
from controller.design.types import DesignError
from controller.devices.base import EmgSource, Hand
from controller.devices.emg.manager import EmgManager
from controller.plant.contact import ContactParams
from controller.plant.hand import HandModel
from controller.plant.true_plant import TruePlantParams
from controller.runtime.events import EventBus
from controller.runtime.latency import constant_stage
from controller.runtime.loop import ActiveController, ControlLoop
from controller.runtime.mailbox import (
    Command,
    Grasp,
    Mailbox,
    Release,
    Reset,
    SetObject,
    SetPlant,
    SwapController,
)
from controller.runtime.model import ModelService
from controller.runtime.port import NotSupported
from controller.runtime.supervisor import LoopWatchdog, SafetyLimits, SafetySupervisor
from controller.runtime.telemetry import DEFAULT_CAPACITY, TelemetryRing
from controller.sim.samples import SAMPLE_COLUMNS
from controller.validation import require_positive

__all__ = ["COMMAND_TIMEOUT_S", "Console", "ConsoleConfig", "NotSupported", "build_controller"]

logger = logging.getLogger(__name__)

COMMAND_TIMEOUT_S = 1.0
"""How long a request waits for the loop to apply its command."""


@dataclass(frozen=True)
class ConsoleConfig:
    """How to build a console (the server maps its settings onto this).

    Parameters
    ----------
    rate_hz : float
        Loop rate, Hz.
    spin_s : float
        Busy-wait before each deadline, s.
    epsilon, rho : float
        Initial design (eq. 4 and 6).
    setpoint : SetpointParams
        Eq. 37 and release.
    feedback : FeedbackParams
        Bio-feedback map.
    limits : SafetyLimits
        Supervisor limits.
    ring_capacity : int
        Telemetry samples kept.
    rt_priority : int
        SCHED_FIFO priority of the loop thread, 0 = normal scheduling.
    """

    rate_hz: float = 1000.0
    spin_s: float = 2e-4
    epsilon: float = 0.00408
    rho: float = 0.015
    setpoint: SetpointParams = field(default_factory=SetpointParams)
    feedback: FeedbackParams = field(default_factory=FeedbackParams)
    limits: SafetyLimits = field(default_factory=SafetyLimits)
    ring_capacity: int = DEFAULT_CAPACITY
    rt_priority: int = 0

    def __post_init__(self) -> None:
        require_positive("rate_hz", self.rate_hz)

    @property
    def dt_s(self) -> float:
        return 1.0 / self.rate_hz


def build_controller(
    epsilon: float, rho: float, dt_s: float, hand: HandModel | None = None
) -> tuple[ActiveController, dict]:
    """Design, check and discretise a controller off the control thread.

    ``hand`` is the model designed for (the paper's by default; an identified one after a
    calibration is applied). Returns the controller and its design report. Raises
    ``DesignError`` with the reason when the design is refused or not stable.
    """
    from controller.design.report import design_report

    for name, value in (("epsilon", epsilon), ("rho", rho)):
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise DesignError(f"{name} must be a number, got {type(value).__name__}")
        require_positive(name, value, error=DesignError)
    where = f"epsilon {epsilon:g}, rho {rho:g}"
    try:
        design = hand_design(epsilon=float(epsilon), rho=float(rho), hand=hand)
        report = design_report(design)
    except DesignError:
        raise
    except (ValueError, ArithmeticError, np.linalg.LinAlgError) as exc:
        # Extreme values can defeat the numerics before the design can say why.
        raise DesignError(f"{where}: the design cannot be computed ({exc})") from exc
    if not report.get("stable", False):
        raise DesignError(
            f"design with {where} is not stable "
            f"(eigenvalues of A_e: {report.get('eigenvalues_Ae')})"
        )
    try:
        controller = discretise_force_controller(design, dt_s)
        matrices = (controller.Ad, controller.Bd, controller.Cd, controller.Dd)
        if not all(np.all(np.isfinite(m)) for m in matrices):
            raise ValueError("the discrete controller has non-finite entries")
        active = ActiveController(design, controller)
    except (ValueError, ArithmeticError, np.linalg.LinAlgError) as exc:
        raise DesignError(f"{where} at dt {dt_s:g} s: {exc}") from exc
    return active, report


class Console:
    """A control loop with its devices, telemetry and safety, started and stopped as one.

    Parameters
    ----------
    hand : Hand
        Built, not opened (the console opens and closes it).
    emg : EmgSource
        Built, not opened.
    config : ConsoleConfig
        Rates, design, set point, limits.
    plant : TruePlantParams, optional
        The simulated hand's current physics (what object and mismatch changes start from).
    clock, sleep : callable
        Injected into the loop (tests).
    """

    def __init__(
        self,
        hand: Hand,
        emg: EmgSource,
        config: ConsoleConfig | None = None,
        *,
        plant: TruePlantParams | None = None,
        clock: Callable[[], float] = time.perf_counter,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        self.config = ConsoleConfig() if config is None else config
        self.hand = hand
        self.emg = emg
        self._plant = plant if plant is not None else TruePlantParams()
        self.events = EventBus()
        self.supervisor = SafetySupervisor(self.config.limits, self.events)
        self.watchdog = LoopWatchdog(self.supervisor, self._watchdog_disable, clock=clock)
        self.ring = TelemetryRing(SAMPLE_COLUMNS, self.config.ring_capacity)
        self.mailbox = Mailbox()
        active, self._report = build_controller(
            self.config.epsilon, self.config.rho, self.config.dt_s
        )
        self.loop = ControlLoop(
            hand,
            emg,
            active,
            SetpointMap(self.config.setpoint, dt_s=self.config.dt_s),
            FeedbackMap(self.config.feedback),
            self.supervisor,
            self.ring,
            self.mailbox,
            watchdog=self.watchdog,
            rate_hz=self.config.rate_hz,
            clock=clock,
            sleep=sleep,
            spin_s=self.config.spin_s,
            rt_priority=self.config.rt_priority,
        )
        self._lock = threading.Lock()
        self._opened = False
        self._delay_cache: tuple[object, float] | None = None
        self.model_service = ModelService(self)
        """Calibration (identify, apply) and trust: ``controller.runtime.model``."""

    # ------------------------------------------------------------------ lifecycle
    def open(self) -> None:
        """Open the devices and start the event dispatcher (no loop thread yet); idempotent."""
        with self._lock:
            if self._opened:
                return
            self.hand.open()
            try:
                self.emg.open()
            except Exception:
                self.hand.close()
                raise
            self.events.start()
            self._opened = True

    def start(self) -> None:
        """Open the devices if needed and start the loop and the watchdog (idempotent)."""
        self.open()
        self.loop.start()

    def stop(self) -> None:
        """Stop the loop (hand disabled), close the devices, stop the dispatcher (idempotent)."""
        self.loop.stop()
        with self._lock:
            if not self._opened:
                return
            self._opened = False
            for closer in (self.emg.close, self.hand.close):
                try:
                    closer()
                except Exception:
                    logger.exception("closing %r failed", closer)
            self.events.stop()

    def __enter__(self) -> Console:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def _watchdog_disable(self) -> None:
        self.hand.disable()

    # ------------------------------------------------------------------ commands
    def _post(self, command: Command, wait: bool) -> None:
        self.mailbox.post(command)
        if wait and self.loop.running and not command.wait(COMMAND_TIMEOUT_S):
            raise TimeoutError(f"the control loop did not apply {type(command).__name__}")

    @property
    def emg_settable(self) -> bool:
        """Whether the EMG level can be set by the operator (the slider)."""
        return callable(getattr(self.emg, "set_level", None))

    def set_emg_level(self, level: float) -> None:
        """Set the slider's level ``E`` (any thread; the next tick uses it).

        Raises ``NotSupported`` for a device EMG source, ``ValueError`` for a bad level.
        """
        setter = getattr(self.emg, "set_level", None)
        if not callable(setter):
            raise NotSupported(
                f"the EMG level comes from the {getattr(self.emg, 'kind', '?')} source; "
                "it cannot be set by hand"
            )
        setter(level)

    def emg_level(self) -> float | None:
        """The slider's level while it is the source, else the newest sample's ``E``;
        ``None`` before the first tick."""
        for source in (self.emg, getattr(self.emg, "slider", None)):
            level = getattr(source, "level", None)
            if self.emg_settable and isinstance(level, int | float):
                return float(level)
        latest = self.ring.latest()
        return None if latest is None else float(latest[1]["emg"])

    @property
    def released(self) -> bool:
        """Whether the hand is held open by a release."""
        return bool(self.loop.setpoint.released)

    def release(self, wait: bool = False) -> None:
        """Open the hand (set point to the release level) until a grasp or a fresh contraction."""
        self._post(Release(), wait)

    def grasp(self, wait: bool = False) -> None:
        """End a release: the set point follows the EMG level again."""
        self._post(Grasp(), wait)

    def estop(self, cause: str = "operator") -> None:
        """Latch the emergency stop now (the next tick writes zero torque and disables the hand)."""
        self.supervisor.estop(cause)

    def reset(self, wait: bool = True) -> None:
        """Clear latched trips; the controller restarts bumplessly from zero torque."""
        self._post(Reset(), wait)

    @property
    def plant(self) -> TruePlantParams:
        """The simulated hand's physics as last set (the configured ones on hardware)."""
        return self._plant

    @property
    def simulated(self) -> bool:
        """Whether the hand has simulation controls (its object and physics can change)."""
        return self.loop.simulation is not None

    def set_object(self, contact: ContactParams, wait: bool = True) -> None:
        """Put another object in the simulated hand (``NotSupported`` on hardware)."""
        if not self.simulated:
            raise NotSupported("the object can only be changed on the simulated hand")
        self._post(SetObject(contact=contact), wait)
        self._plant = dataclasses.replace(self._plant, contact=contact)

    def set_plant(self, k_scale: float, c_scale: float, wait: bool = True) -> TruePlantParams:
        """Change the simulated hand's true spring and damping (model mismatch)."""
        if not self.simulated:
            raise NotSupported("model mismatch can only be set on the simulated hand")
        params = dataclasses.replace(self.plant, k_scale=k_scale, c_scale=c_scale)
        self._post(SetPlant(params=params), wait)
        self._plant = params
        return params

    def redesign(self, epsilon: float, rho: float, wait: bool = True) -> dict:
        """Design, check and swap in a new controller bumplessly; returns its report.

        Raises ``DesignError`` with the reason if it is refused; the loop keeps the old one.
        """
        active, report = build_controller(epsilon, rho, self.config.dt_s, self.model_service.model)
        self._post(SwapController(active=active), wait)
        self._report = report
        return report

    # ------------------------------------------------------------------ hand model
    def start_identification(
        self, confirm_free: bool = False, duration_s: float | None = None
    ) -> dict[str, Any]:
        """Start a calibration run on the free hand (see :mod:`controller.runtime.model`)."""
        return self.model_service.start(confirm_free, duration_s)

    def identification(self) -> dict[str, Any]:
        """The last calibration: state, progress, the fit and its plot."""
        return self.model_service.status()

    def cancel_identification(self) -> dict[str, Any]:
        """End the running calibration now."""
        return self.model_service.cancel()

    def apply_identification(self, wait: bool = True) -> dict[str, Any]:
        """Re-design for the identified model, checked, and swap it in bumplessly."""
        result = self.model_service.apply(wait)
        return result

    def hand_model(self) -> dict[str, Any]:
        """The model the controller in use was designed for, and its source."""
        return self.model_service.model_info()

    def trust(self) -> dict[str, Any]:
        """The estimate's trust verdict and bias band at the newest sample."""
        return self.model_service.trust()

    @property
    def design_report(self) -> dict:
        """The design report of the controller in use."""
        return self._report

    @property
    def emg_manager(self) -> EmgManager | None:
        """The EMG service (source switch, calibration) when the source is an
        :class:`~controller.devices.emg.manager.EmgManager`, else ``None``."""
        return self.emg if isinstance(self.emg, EmgManager) else None

    # ------------------------------------------------------------------ status
    def status(self) -> dict[str, Any]:
        """What the page's ``status`` frame shows, in one call (one RPC for a process console).

        Returns ``loop`` (:meth:`ControlLoop.stats`), ``latency`` (:meth:`latency`),
        ``safety`` (:meth:`safety`),
        ``released``, ``controller`` (``epsilon``, ``rho``), ``emg_settable``, ``simulated``.
        """
        design = self.loop.active.design
        return {
            "loop": self.loop_stats(),
            "latency": self.latency(),
            "safety": self.safety(),
            "released": self.released,
            "controller": {"epsilon": design.epsilon, "rho": design.rho},
            "emg_settable": self.emg_settable,
            "simulated": self.simulated,
            "trust": self.trust(),
            "identification": {
                k: v for k, v in self.identification().items() if k in ("state", "progress")
            },
        }

    def loop_stats(self) -> dict[str, Any]:
        """:meth:`ControlLoop.stats`: running, ticks, overruns, lateness, rate, ``t_s``."""
        return self.loop.stats()

    def recent_lateness_s(self) -> NDArray[np.float64]:
        """Lateness of the loop's last ticks, oldest first, s (benchmarks)."""
        return self.loop.recent_lateness_s()

    def latency(self) -> dict[str, dict[str, Any]]:
        """The console's stages of the latency budget (``controller.runtime.latency``):
        ``source`` (EMG sample -> tick), ``processing`` (the active source's filter group
        delay, from its design; 0 without processing) and ``tick`` (tick -> torque written),
        each ``{"n", "p50_ms", "p95_ms", "max_ms"}``."""
        stages = self.loop.latency_stages()
        return {
            "source": stages["source"],
            "processing": constant_stage(self._processing_delay_ms()),
            "tick": stages["tick"],
        }

    def _processing_delay_ms(self) -> float:
        source: Any = self.emg
        if isinstance(source, EmgManager):
            source = source.active
        processor = getattr(source, "processor", None)
        if processor is None:
            return 0.0
        key = (id(processor), processor.params)
        cached = self._delay_cache
        if cached is not None and cached[0] == key:
            return cached[1]
        delay = float(processor.delay_ms)  # scipy's group delay: once per design
        self._delay_cache = (key, delay)
        return delay

    def safety(self) -> dict[str, Any]:
        return {**self.supervisor.state(), "watchdog_trips": self.watchdog.trips}

    def snapshot(self) -> dict[str, Any]:
        """What a trial records about the console: devices, seed, object (simulated hand),
        design report, set point and feedback parameters, and the status calls' answers."""
        out: dict[str, Any] = {
            "rate_hz": float(self.config.rate_hz),
            "hand_kind": getattr(self.hand, "kind", None),
            "emg_kind": getattr(self.emg, "kind", None),
            "seed": getattr(self.hand, "seed", None),
        }
        calls = (
            ("hand", self.hand_info),
            ("emg", self.emg_info),
            ("controller", self.controller_info),
            ("safety", self.safety),
        )
        for key, call in calls:
            try:
                out[key] = call()
            except Exception:
                logger.exception("snapshot: %s() failed", key)
        if self.simulated:
            out["plant"] = dataclasses.asdict(self.plant)
            out["object"] = dataclasses.asdict(self.plant.contact)
        out["design"] = dict(self._report)
        out["hand_model"] = self.hand_model()
        out["trust"] = self.trust()
        out["model_belief"] = self.model_service.belief().as_dict()
        out["setpoint"] = dataclasses.asdict(self.loop.setpoint.params)
        out["feedback"] = dataclasses.asdict(self.loop.feedback.params)
        return out

    def controller_info(self) -> dict[str, Any]:
        design = self.loop.active.design
        return {
            "epsilon": design.epsilon,
            "rho": design.rho,
            "F_eps": float(design.F_eps.ravel()[0]),
            "A_f": float(design.A_f.ravel()[0]),
            "dt_s": self.config.dt_s,
            "setpoint": dataclasses.asdict(self.loop.setpoint.params),
            "released": self.loop.setpoint.released,
            "feedback": dataclasses.asdict(self.config.feedback),
        }

    def hand_info(self) -> dict[str, Any]:
        try:
            stats = dict(self.hand.stats())
        except Exception as exc:
            stats = {"error": repr(exc)}
        stats.setdefault("kind", getattr(self.hand, "kind", "?"))
        if self.simulated:
            stats["plant"] = dataclasses.asdict(self.plant)
        return stats

    def emg_info(self) -> dict[str, Any]:
        try:
            stats = dict(self.emg.stats())
        except Exception as exc:
            stats = {"error": repr(exc)}
        stats.setdefault("kind", getattr(self.emg, "kind", "?"))
        stats["settable"] = self.emg_settable
        return stats
