"""The safety supervisor: every torque the control loop sends to the motor goes through it.

What it enforces, in the order the loop applies it each tick:

0. Sensor check — a measured angle that is not finite (a broken encoder, a corrupt frame) or
   further than ``sensor_margin_rad`` beyond the joint limits (physically impossible: the hard
   stops are there) latches a ``sensor`` trip before the controller sees it
   (:meth:`SafetySupervisor.check_sensor`); the loop then skips the controller step, so its
   state is not poisoned, and restarts it bumplessly from the next good reading.
1. EMG watchdog — an EMG reading older than ``emg_timeout_s`` (or non-finite) is stale; the
   supervisor then *holds* the last good level or *releases* the hand (``emg_stale_action``).
2. Target limits — ``alpha`` is clamped to ``[-grip_limit_nmm, +grip_limit_nmm]`` and its rate
   of change to ``alpha_slew_nmm_per_s``.
3. Torque bounds — ``|u| <= torque_limit_nmm``; within ``joint_margin_rad`` of a joint limit the
   bound toward that limit tapers linearly to zero (and is zero beyond it), so the return
   springs move the finger back to the safe side without a torque step.
4. Trips (latched, torque off until :meth:`SafetySupervisor.reset`): the emergency stop, an
   estimated grip ``|xi_hat|`` above ``grip_trip_nmm``, and the loop watchdog
   (:class:`LoopWatchdog`, a separate thread that disables the hand when the loop's heartbeat is
   older than ``watchdog_s``).

Why ``watchdog_s = 0.1`` s by default: the watchdog must catch a loop that has really stopped
(a deadlock, a crashed device call), not scheduler noise. On a shared 2-core machine start-up
and heavy load (50 telemetry clients competing for the GIL) stall the loop thread for 66-88 ms
now and then; 50 ms tripped spuriously. 0.1 s is still 100 ticks at 1 kHz, and the same as the
serial hand's own firmware watchdog (0.1 s), which stops the motor on the hand itself whatever
the host does; a shorter host watchdog adds nothing the firmware does not already give.

Every trip, clear and limit entry is an event on the :class:`~controller.runtime.events.EventBus`
(limit events are throttled per cause).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from typing import Any, Literal

from controller.runtime.events import EventBus, make_event

logger = logging.getLogger(__name__)

EmgStaleAction = Literal["hold", "release"]


@dataclass(frozen=True)
class SafetyLimits:
    """Limits of the supervisor; validated at construction (errors name the field).

    Parameters
    ----------
    torque_limit_nmm : float
        Largest motor torque magnitude, N·mm.
    grip_limit_nmm : float
        Largest target magnitude ``|alpha|``, N·mm.
    grip_trip_nmm : float
        Estimated grip ``|xi_hat|`` beyond which the supervisor trips, N·mm.
    theta_min_rad, theta_max_rad : float
        Joint limits, rad.
    joint_margin_rad : float
        Width of the zone inside each joint limit where the torque bound tapers, rad.
    alpha_slew_nmm_per_s : float
        Largest rate of change of ``alpha``, N·mm/s.
    watchdog_s : float
        Largest age of the loop heartbeat before the hand is disabled, s (0.1; see the module
        docstring for why).
    emg_timeout_s : float
        Largest age of an EMG reading before it is stale, s.
    emg_stale_action : {"hold", "release"}
        What a stale EMG stream does: hold the last good level, or release the hand.
    limit_event_interval_s : float
        Shortest interval between two limit events of the same cause, s.
    sensor_margin_rad : float
        How far beyond ``[theta_min_rad, theta_max_rad]`` a measured angle may be before it
        counts as a broken sensor (a ``sensor`` trip), rad (> 0, 0.5).
    """

    torque_limit_nmm: float = 400.0
    grip_limit_nmm: float = 300.0
    grip_trip_nmm: float = 450.0
    theta_min_rad: float = 0.0
    theta_max_rad: float = 1.6
    joint_margin_rad: float = 0.05
    alpha_slew_nmm_per_s: float = 5000.0
    watchdog_s: float = 0.1
    emg_timeout_s: float = 0.25
    emg_stale_action: EmgStaleAction = "hold"
    limit_event_interval_s: float = 1.0
    sensor_margin_rad: float = 0.5

    def __post_init__(self) -> None:
        positive = (
            "torque_limit_nmm",
            "grip_limit_nmm",
            "grip_trip_nmm",
            "alpha_slew_nmm_per_s",
            "watchdog_s",
            "emg_timeout_s",
            "sensor_margin_rad",
        )
        for name in positive:
            value = getattr(self, name)
            if not (_is_number(value) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
        for name in (
            "theta_min_rad",
            "theta_max_rad",
            "joint_margin_rad",
            "limit_event_interval_s",
        ):
            value = getattr(self, name)
            if not (_is_number(value) and math.isfinite(value)):
                raise ValueError(f"{name} must be a finite number, got {value!r}")
        if self.joint_margin_rad < 0 or self.limit_event_interval_s < 0:
            raise ValueError("joint_margin_rad and limit_event_interval_s must be >= 0")
        if self.theta_max_rad - self.theta_min_rad <= 2 * self.joint_margin_rad:
            raise ValueError(
                "theta_max_rad must exceed theta_min_rad by more than 2 * joint_margin_rad, got "
                f"[{self.theta_min_rad}, {self.theta_max_rad}] with margin {self.joint_margin_rad}"
            )
        if self.grip_trip_nmm < self.grip_limit_nmm:
            raise ValueError(
                f"grip_trip_nmm ({self.grip_trip_nmm}) must be >= grip_limit_nmm "
                f"({self.grip_limit_nmm})"
            )
        if self.emg_stale_action not in ("hold", "release"):
            raise ValueError(
                f"emg_stale_action must be 'hold' or 'release', got {self.emg_stale_action!r}"
            )


def _is_number(value: object) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool)


class SafetySupervisor:
    """Limits and latched trips between the controller and the motor.

    The ``filter_*`` and ``torque_bounds`` methods run on the control thread and must not
    block; :meth:`estop`, :meth:`trip`, :meth:`reset` and :meth:`state` are safe from any
    thread.

    Parameters
    ----------
    limits : SafetyLimits
        The limits.
    events : EventBus
        Where trips, clears and limit entries are published.
    """

    def __init__(self, limits: SafetyLimits, events: EventBus) -> None:
        self.limits = limits
        self.events = events
        self._lock = threading.Lock()
        self._tripped = False
        self._trip_cause: str | None = None
        self._trip_message = ""
        self._t_s = 0.0
        self._alpha_nmm = 0.0
        self._emg_good = 0.0
        self._emg_stale = False
        self._active_limits: set[str] = set()
        self._last_limit_event_s: dict[str, float] = {}
        self.trips = 0
        self.torque_limited_ticks = 0
        self.reset_count = 0

    # ----------------------------------------------------------------- any thread
    @property
    def tripped(self) -> bool:
        """True while a latched trip (e-stop, watchdog, grip) holds the torque at zero."""
        return self._tripped

    @property
    def trip_cause(self) -> str | None:
        return self._trip_cause

    @property
    def emg_release(self) -> bool:
        """True while a stale EMG stream asks the loop to release the hand."""
        return self._emg_stale and self.limits.emg_stale_action == "release"

    def estop(self, cause: str = "operator") -> None:
        """Latch the emergency stop at once (any thread); the next tick writes zero torque."""
        self.trip("estop", f"emergency stop ({cause})")

    def trip(self, cause: str, message: str, **extra: Any) -> bool:
        """Latch a trip (any thread). Returns ``False`` if already tripped (first cause wins)."""
        with self._lock:
            if self._tripped:
                return False
            self._tripped = True
            self._trip_cause = cause
            self._trip_message = message
            self.trips += 1
        self.events.publish(make_event("trip", cause, self._t_s, message, **extra))
        return True

    def reset(self) -> bool:
        """Clear a latched trip (explicit recovery). Returns whether anything was cleared.

        The loop calls this from its mailbox so the controller is re-initialised on the
        same tick.
        """
        with self._lock:
            was = self._tripped
            cause = self._trip_cause
            self._tripped = False
            self._trip_cause = None
            self._trip_message = ""
            self.reset_count += 1
        if was:
            self.events.publish(make_event("clear", str(cause), self._t_s, f"reset after {cause}"))
        return was

    def state(self) -> dict[str, object]:
        """JSON-ready summary for ``/api/state`` and ``/api/health``."""
        return {
            "tripped": self._tripped,
            "cause": self._trip_cause,
            "message": self._trip_message,
            "trips": self.trips,
            "emg_stale": self._emg_stale,
            "active_limits": sorted(self._active_limits),
            "torque_limited_ticks": self.torque_limited_ticks,
            "limits": asdict(self.limits),
        }

    # ----------------------------------------------------------------- control thread
    def check_sensor(self, theta_rad: float) -> bool:
        """Whether the measured angle is usable; trips ``sensor`` if not. Hot path.

        Usable: finite and within ``sensor_margin_rad`` of ``[theta_min_rad, theta_max_rad]``.
        """
        lim = self.limits
        margin = lim.sensor_margin_rad
        if (
            math.isfinite(theta_rad)
            and lim.theta_min_rad - margin <= theta_rad <= lim.theta_max_rad + margin
        ):
            return True
        if not math.isfinite(theta_rad):
            why = "is not finite (broken encoder or corrupt reading)"
        else:
            why = (
                f"is outside the physical range [{lim.theta_min_rad - margin:g}, "
                f"{lim.theta_max_rad + margin:g}] rad (joint limits +/- {margin:g} rad)"
            )
        self.trip(
            "sensor",
            f"sensor fault: measured angle {theta_rad!r} rad {why}; hand disabled",
            theta_rad=theta_rad if math.isfinite(theta_rad) else None,
        )
        return False

    def begin_tick(self, t_s: float, alpha_nmm: float | None = None) -> None:
        """Note the control time of this tick (used to stamp events). Hot path."""
        self._t_s = t_s
        if alpha_nmm is not None:
            self._alpha_nmm = alpha_nmm

    def filter_emg(self, level: float, age_s: float) -> float:
        """The EMG level to use this tick: the reading, or the last good one when stale."""
        stale = not (math.isfinite(level) and math.isfinite(age_s)) or age_s > (
            self.limits.emg_timeout_s
        )
        if stale != self._emg_stale:
            self._emg_stale = stale
            if stale:
                msg = (
                    f"EMG stale (age {age_s:.3f} s > {self.limits.emg_timeout_s} s): "
                    f"{self.limits.emg_stale_action}"
                )
                self.events.publish(make_event("warning", "emg_stale", self._t_s, msg))
            else:
                self.events.publish(make_event("clear", "emg_stale", self._t_s, "EMG fresh"))
        if stale:
            return self._emg_good
        self._emg_good = level
        return level

    def filter_alpha(self, alpha_cmd_nmm: float, dt_s: float) -> float:
        """Clamp the target to the grip limit and its slew rate. Hot path."""
        lim = self.limits.grip_limit_nmm
        target = alpha_cmd_nmm if math.isfinite(alpha_cmd_nmm) else self._alpha_nmm
        target = min(lim, max(-lim, target))
        step = self.limits.alpha_slew_nmm_per_s * dt_s
        alpha = self._alpha_nmm + min(step, max(-step, target - self._alpha_nmm))
        self._alpha_nmm = alpha
        return alpha

    def torque_bounds(self, theta_rad: float) -> tuple[float, float]:
        """``(lo, hi)`` torque bounds at this angle, N·mm: zero when tripped. Hot path."""
        if self._tripped:
            return 0.0, 0.0
        lim = self.limits.torque_limit_nmm
        hi, lo = lim, -lim
        margin = self.limits.joint_margin_rad
        to_max = self.limits.theta_max_rad - theta_rad
        to_min = theta_rad - self.limits.theta_min_rad
        if not math.isfinite(theta_rad):
            return 0.0, 0.0
        if to_max < margin:
            hi = lim * max(0.0, to_max / margin) if margin > 0 else 0.0
        if to_min < margin:
            lo = -lim * max(0.0, to_min / margin) if margin > 0 else 0.0
        self._note_limit("joint_max", to_max < margin, f"theta {theta_rad:.3f} rad near max")
        self._note_limit("joint_min", to_min < 0.0, f"theta {theta_rad:.3f} rad below min")
        return lo, hi

    def filter_torque(self, u_cmd_nmm: float, theta_rad: float, xi_hat_nmm: float) -> float:
        """The torque the motor may get this tick. Trips on an excessive grip. Hot path."""
        if not math.isfinite(xi_hat_nmm) or abs(xi_hat_nmm) > self.limits.grip_trip_nmm:
            self.trip(
                "grip",
                f"estimated grip {abs(xi_hat_nmm):.1f} N·mm beyond {self.limits.grip_trip_nmm}",
                xi_hat_nmm=xi_hat_nmm if math.isfinite(xi_hat_nmm) else None,
            )
        lo, hi = self.torque_bounds(theta_rad)
        u = u_cmd_nmm if math.isfinite(u_cmd_nmm) else 0.0
        limited = u > hi or u < lo
        if limited:
            u = min(hi, max(lo, u))
            if not self._tripped:
                self.torque_limited_ticks += 1
        self._note_limit(
            "torque",
            limited and not self._tripped and abs(u) >= self.limits.torque_limit_nmm,
            f"torque command {u_cmd_nmm:.1f} N·mm clamped to {u:.1f}",
        )
        return u

    def _note_limit(self, cause: str, active: bool, message: str) -> None:
        if active == (cause in self._active_limits):
            return
        if not active:
            self._active_limits.discard(cause)
            return
        self._active_limits.add(cause)
        last = self._last_limit_event_s.get(cause, -math.inf)
        if self._t_s - last >= self.limits.limit_event_interval_s:
            self._last_limit_event_s[cause] = self._t_s
            self.events.publish(make_event("limit", cause, self._t_s, message))


class LoopWatchdog:
    """Disables the hand when the control loop's heartbeat is older than ``watchdog_s``.

    Runs its own thread. The loop calls :meth:`heartbeat` every tick (hot path: one attribute
    store); :meth:`check` may also be called directly (tests, with an injected clock).

    Parameters
    ----------
    supervisor : SafetySupervisor
        Latches the ``watchdog`` trip.
    disable : callable
        Puts the hand in its safe state (``Hand.disable``); called from the watchdog thread
        while the loop is stalled.
    clock : callable, optional
        Seconds, the same clock as the loop's (``time.perf_counter``).
    """

    def __init__(
        self,
        supervisor: SafetySupervisor,
        disable: Callable[[], None],
        clock: Callable[[], float] = time.perf_counter,
    ) -> None:
        self.supervisor = supervisor
        self._disable = disable
        self._clock = clock
        self._last_beat_s: float | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.trips = 0

    def heartbeat(self, now_s: float) -> None:
        """The loop is alive at ``now_s`` (hot path)."""
        self._last_beat_s = now_s

    def disarm(self) -> None:
        """Stop watching until the next heartbeat (the loop is stopping)."""
        self._last_beat_s = None

    def check(self, now_s: float | None = None) -> bool:
        """Trip if the heartbeat is stale; returns whether this call tripped."""
        beat = self._last_beat_s
        if beat is None:
            return False
        now = self._clock() if now_s is None else now_s
        age = now - beat
        if age <= self.supervisor.limits.watchdog_s:
            return False
        self._last_beat_s = None  # one trip per stall; the next heartbeat re-arms
        self.trips += 1
        # Latch first, so a loop that wakes up now sees the watchdog trip, not a disabled hand.
        self.supervisor.trip(
            "watchdog",
            f"control loop stalled: no tick for {age * 1e3:.1f} ms "
            f"(> {self.supervisor.limits.watchdog_s * 1e3:.0f} ms); hand disabled",
            stall_s=age,
        )
        try:
            self._disable()
        except Exception:
            logger.exception("watchdog could not disable the hand")
        return True

    def start(self) -> None:
        """Start the watchdog thread (idempotent)."""
        if self._thread is not None and self._thread.is_alive():
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="myohand-watchdog", daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 1.0) -> None:
        """Stop the watchdog thread (idempotent)."""
        self.disarm()
        thread = self._thread
        if thread is None:
            return
        self._stop.set()
        thread.join(timeout_s)
        self._thread = None

    def _run(self) -> None:
        period = self.supervisor.limits.watchdog_s / 5.0
        while not self._stop.wait(period):
            self.check()
