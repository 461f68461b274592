"""The control loop: its own thread, a fixed rate, read -> step -> supervise -> write -> publish.

Timing follows ros2_control's controller manager: absolute deadlines (``next += period``), the
measured period, and overruns counted and skipped — a tick that starts more than one period
late does not try to catch up; the deadlines skip ahead to the next one in the future.
Physics and control time advance by exactly one period per tick (``t_s = tick * dt_s``), so a
simulated run is deterministic for a seed whatever the wall-clock jitter.

Waiting for a deadline is a hybrid sleep: ``sleep`` until ``spin_s`` before the deadline, then
short ``sleep(0)`` yields until it passes (Linux's timer slack makes a plain sleep ~50-100 µs
late). Clock and sleep are injected; tests drive :meth:`ControlLoop.run_ticks` with a fake
clock and ``spin_s=0``.

Per tick: drain the mailbox -> ``hand.read()`` -> sensor check -> EMG poll (EMG watchdog) ->
set point (target limits) -> controller step (``imc_step``) -> supervisor (torque bounds,
trips) -> ``hand.write`` (or ``hand.disable`` while tripped) -> ring append -> watchdog
heartbeat. A simulated hand steps its physics inside ``read`` (the tick the previous ``write``
began). With an :class:`~controller.devices.base.OnboardController` hand in onboard mode (the
serial hand with ``?mode=onboard``) the hand runs the controller: the loop sends ``alpha``
(``hand.write_setpoint``), takes ``xi_hat`` and the torque from ``hand.onboard_sample``, and
sends each (re)started design with ``hand.set_design``. Object and physics changes go to a
hand with :class:`~controller.devices.base.SimulationControls`; without them they are refused.

A bad angle (non-finite, or beyond the joint limits by more than ``sensor_margin_rad``) trips
``sensor`` and the controller step is skipped that tick (zero torque, the estimate held), so
NaN never enters the controller state; the first good reading afterwards restarts the
controller bumplessly from it, and :class:`~controller.runtime.mailbox.Reset` clears the trip.
"""

from __future__ import annotations

import logging
import math
import os
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from controller.columns import SAMPLE_COLUMNS
from controller.core.feedback import (
    FeedbackMap,
    FeedbackParams,
    feedback_step,
    new_feedback_state,
)
from controller.core.imc import DiscreteForceController, imc_step
from controller.core.setpoint import (
    SetpointMap,
    SetpointParams,
    new_setpoint_state,
    setpoint_grasp,
    setpoint_release,
    setpoint_step,
)
from controller.design.types import DesignError, ImcDesign
from controller.devices.base import (
    EmgSource,
    Hand,
    HandStatus,
    OnboardController,
    SimulationControls,
)
from controller.plant.true_plant import (
    TruePlantParams,
    new_plant_state,
    new_rng,
    pack_plant_params,
    plant_advance,
)
from controller.runtime.bumpless import bumpless_state
from controller.runtime.events import make_event
from controller.runtime.latency import LoopLatency
from controller.runtime.mailbox import (
    Command,
    Estop,
    Excite,
    Grasp,
    Mailbox,
    Release,
    Reset,
    SetObject,
    SetPlant,
    StopExcitation,
    SwapController,
)
from controller.runtime.supervisor import LoopWatchdog, SafetySupervisor
from controller.runtime.telemetry import TelemetryRing

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class ActiveController:
    """A checked design with its discrete controller (swapped in as one unit).

    Raises
    ------
    ValueError
        If the controller is not a single-input Fig. 2 force controller.
    DesignError
        If the discrete controller has non-finite matrices or is unstable at its tick
        (spectral radius of ``Ad`` >= 1); the message names ``epsilon``, ``rho`` and the tick.
    """

    design: ImcDesign
    controller: DiscreteForceController

    def __post_init__(self) -> None:
        ctrl = self.controller
        if ctrl.structure != "fig2" or ctrl.n_inputs != 1:
            raise ValueError("the loop runs a single-input Fig. 2 force controller")
        where = (
            f"epsilon {self.design.epsilon:g}, rho {self.design.rho:g} s at the tick "
            f"{ctrl.dt_s:g} s"
        )
        bad = [
            name
            for name, m in (("Ad", ctrl.Ad), ("Bd", ctrl.Bd), ("Cd", ctrl.Cd), ("Dd", ctrl.Dd))
            if not np.all(np.isfinite(m))
        ]
        if bad:
            raise DesignError(
                f"{where}: the discrete controller has non-finite entries in {', '.join(bad)} "
                "(the design is too extreme for this tick)"
            )
        try:
            radius = float(np.max(np.abs(np.linalg.eigvals(ctrl.Ad))))
        except np.linalg.LinAlgError as exc:
            raise DesignError(f"{where}: the discrete controller's poles failed ({exc})") from exc
        if not radius < 1.0:
            raise DesignError(
                f"{where}: the discrete controller is unstable (spectral radius {radius:.6f} "
                ">= 1); the design is too fast for this tick: raise rho or epsilon, or the rate"
            )


class _Timing:
    """Recent tick timings in preallocated arrays (written by the loop, read by any thread)."""

    def __init__(self, window: int) -> None:
        self.window = window
        self.lateness_s = np.zeros(window)
        self.period_s = np.zeros(window)
        self.cost_s = np.zeros(window)
        self.count = 0

    def record(self, lateness_s: float, period_s: float, cost_s: float) -> None:
        i = self.count % self.window
        self.lateness_s[i] = lateness_s
        self.period_s[i] = period_s
        self.cost_s[i] = cost_s
        self.count += 1

    def recent_lateness_s(self) -> NDArray[np.float64]:
        """Lateness of the last ``window`` ticks (fewer at first), oldest first, s."""
        n = min(self.count, self.window)
        end = self.count % self.window
        if n < self.window:
            return self.lateness_s[:n].copy()
        return np.concatenate([self.lateness_s[end:], self.lateness_s[:end]])

    def summary(self) -> dict[str, float]:
        n = min(self.count, self.window)
        if n == 0:
            nan = math.nan
            return {
                "rate_hz": nan,
                "lateness_p50_ms": nan,
                "lateness_p99_ms": nan,
                "lateness_max_ms": nan,
                "tick_cost_mean_ms": nan,
                "period_mean_ms": nan,
            }
        late = self.lateness_s[:n].copy()
        period = self.period_s[:n].copy()
        cost = self.cost_s[:n].copy()
        valid = period[period > 0]
        mean_period = float(valid.mean()) if valid.size else math.nan
        p50, p99 = np.percentile(late, [50, 99])
        return {
            "rate_hz": 1.0 / mean_period if mean_period > 0 else math.nan,
            "lateness_p50_ms": float(p50) * 1e3,
            "lateness_p99_ms": float(p99) * 1e3,
            "lateness_max_ms": float(late.max()) * 1e3,
            "tick_cost_mean_ms": float(cost.mean()) * 1e3,
            "period_mean_ms": mean_period * 1e3,
        }


class Pacer:
    """Absolute-deadline pacing with the hybrid sleep; shared by the loop and the bare baseline.

    :meth:`wait` blocks until the next deadline and advances it by one period; a wake-up more
    than one period late skips (and counts) the missed deadlines instead of catching up.

    Parameters
    ----------
    period_s : float
        Tick period, s.
    clock, sleep : callable
        Seconds, and a sleep function.
    spin_s : float
        How long before each deadline to stop sleeping and yield with ``sleep(0)``, s.
    """

    def __init__(
        self,
        period_s: float,
        *,
        clock: Callable[[], float] = time.perf_counter,
        sleep: Callable[[float], None] = time.sleep,
        spin_s: float = 2e-4,
    ) -> None:
        self.period_s = period_s
        self._clock = clock
        self._sleep = sleep
        self.spin_s = spin_s
        self._next_s: float | None = None
        self.overruns = 0

    def restart(self) -> None:
        """The next :meth:`wait` starts a new schedule one period from then."""
        self._next_s = None

    def wait(self) -> tuple[float, float]:
        """Wait for the next deadline; returns ``(start_s, lateness_s)`` of this tick."""
        clock, sleep, period = self._clock, self._sleep, self.period_s
        if self._next_s is None:
            self._next_s = clock() + period
        deadline = self._next_s
        remaining = deadline - clock()
        if remaining > self.spin_s:
            sleep(remaining - self.spin_s)
        if self.spin_s > 0.0:
            while clock() < deadline:
                sleep(0.0)
        start = clock()
        lateness = start - deadline
        if lateness > period:
            # Late by more than a period: do not catch up, skip to the next future deadline.
            skipped = math.floor(lateness / period)
            self.overruns += skipped
            deadline += skipped * period
        self._next_s = deadline + period
        return start, lateness


class ControlLoop:
    """The fixed-rate control thread of the console.

    Parameters
    ----------
    hand : Hand
        The hand (opened by the caller).
    emg : EmgSource
        The EMG source (opened by the caller).
    active : ActiveController
        The initial, checked controller.
    setpoint : SetpointMap
        Eq. 37 with release.
    feedback : FeedbackMap
        Bio-feedback level from ``xi_hat``.
    supervisor : SafetySupervisor
        Limits and trips; every torque goes through it.
    ring : TelemetryRing
        Where each tick's sample goes; needs the sample columns (docs/design.md §7, "Sample
        columns"), in the order of ``controller.columns.SAMPLE_COLUMNS``.
    mailbox : Mailbox
        Commands, drained at the start of each tick.
    watchdog : LoopWatchdog, optional
        Started and stopped with the loop; fed a heartbeat every tick.
    rate_hz : float
        Tick rate, Hz (1000).
    clock, sleep : callable
        Seconds and a sleep function (``time.perf_counter`` and ``time.sleep``).
    spin_s : float
        How long before a deadline the loop stops sleeping and yields instead, s.
    stats_window : int
        Ticks over which lateness percentiles and the rate are computed.
    rt_priority : int
        SCHED_FIFO priority of the loop thread (1..99), 0 for the normal scheduler. Needs
        CAP_SYS_NICE; if refused the loop logs a warning and runs at normal priority.
    """

    def __init__(
        self,
        hand: Hand,
        emg: EmgSource,
        active: ActiveController,
        setpoint: SetpointMap,
        feedback: FeedbackMap,
        supervisor: SafetySupervisor,
        ring: TelemetryRing,
        mailbox: Mailbox,
        *,
        watchdog: LoopWatchdog | None = None,
        rate_hz: float = 1000.0,
        clock: Callable[[], float] = time.perf_counter,
        sleep: Callable[[float], None] = time.sleep,
        spin_s: float = 2e-4,
        stats_window: int = 5000,
        rt_priority: int = 0,
    ) -> None:
        if not (isinstance(rate_hz, int | float) and math.isfinite(rate_hz) and rate_hz > 0):
            raise ValueError(f"rate_hz must be a finite number > 0, got {rate_hz!r}")
        if not (math.isfinite(spin_s) and spin_s >= 0):
            raise ValueError(f"spin_s must be a finite number >= 0, got {spin_s!r}")
        if isinstance(rt_priority, bool) or not isinstance(rt_priority, int):
            raise ValueError(f"rt_priority must be an int, got {rt_priority!r}")
        if not 0 <= rt_priority <= 99:
            raise ValueError(f"rt_priority must be in 0..99 (0 = off), got {rt_priority}")
        self.rt_priority = rt_priority
        self.rt_active = False
        self.hand = hand
        self.emg = emg
        self.setpoint = setpoint
        self.feedback = feedback
        self.supervisor = supervisor
        self.ring = ring
        self.mailbox = mailbox
        self.watchdog = watchdog
        self.rate_hz = float(rate_hz)
        self.dt_s = 1.0 / self.rate_hz
        self._clock = clock
        self._sleep = sleep
        self.spin_s = float(spin_s)
        if abs(setpoint.dt_s - self.dt_s) > 1e-12:
            raise ValueError(f"setpoint dt_s {setpoint.dt_s} differs from the loop's {self.dt_s}")

        # Onboard mode (docs/serial-protocol.md): the hand runs the controller; the loop sends
        # the set point and reads the hand's estimate instead of stepping its own.
        self._onboard: OnboardController | None = (
            hand if isinstance(hand, OnboardController) and hand.onboard else None
        )
        self.simulation: SimulationControls | None = (
            hand if isinstance(hand, SimulationControls) else None
        )
        """The hand's simulation controls, ``None`` on hardware."""
        self._row = np.full(len(ring.columns), math.nan)
        try:
            self._ix = tuple(ring.column_index(name) for name in SAMPLE_COLUMNS)
        except KeyError as exc:
            raise ValueError(f"ring has no column {exc}") from exc
        self._install(active, np.zeros(active.controller.n_states))
        self._pending_restart: tuple[ActiveController, float] | None = None
        self._excitation: Any = None
        """The calibration run driving the torque (``controller.identify.ExcitationRun``)."""
        self._first_tick = True
        self._timing = _Timing(stats_window)
        self.latency = LoopLatency()
        """The budget's loop stages (``source``, ``tick``; ``controller.runtime.latency``)."""

        self.ticks = 0
        self.last_u_nmm = 0.0
        self.last_xi_hat_nmm = 0.0
        self.last_theta_rad = 0.0
        self.last_alpha_nmm = 0.0
        self.hand_faults = 0
        self.sensor_faults = 0
        self._sensor_bad = False
        self.tick_errors = 0
        self._disabled = False
        self.pacer = Pacer(self.dt_s, clock=clock, sleep=sleep, spin_s=self.spin_s)
        self._last_start_s: float | None = None

        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._lifecycle = threading.Lock()
        self._warm_up()

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> None:
        """Start the loop thread (idempotent)."""
        with self._lifecycle:
            if self._thread is not None and self._thread.is_alive():
                return
            self._stop.clear()
            self.pacer.restart()
            self._thread = threading.Thread(target=self._run, name="myohand-loop", daemon=True)
            self._thread.start()
            if self.watchdog is not None:
                self.watchdog.start()

    def stop(self, timeout_s: float = 2.0) -> None:
        """Stop the loop thread, join it, and put the hand in its safe state (idempotent)."""
        with self._lifecycle:
            thread = self._thread
            if self.watchdog is not None:
                self.watchdog.stop()
            if thread is None:
                return
            self._stop.set()
            thread.join(timeout_s)
            if thread.is_alive():
                logger.error("control loop did not stop within %.1f s", timeout_s)
            self._thread = None
            try:
                self.hand.disable()
            except Exception:
                logger.exception("could not disable the hand on stop")

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    @property
    def controller_state(self) -> NDArray[np.float64]:
        """A copy of the controller state ``z`` (diagnostics and tests; not the hot path)."""
        return self._z.copy()

    @property
    def active(self) -> ActiveController:
        """The controller in use (swapped atomically by the loop)."""
        return self._active

    # ------------------------------------------------------------------ timing
    def _run(self) -> None:
        if self.rt_priority:
            self._enter_realtime()
        logger.info("control loop running at %.0f Hz", self.rate_hz)
        while not self._stop.is_set():
            try:
                self._paced_tick()
            except Exception as exc:
                self._tick_failed(exc)
        logger.info("control loop stopped after %d ticks (%d overruns)", self.ticks, self.overruns)

    def _enter_realtime(self) -> None:
        """Ask Linux for SCHED_FIFO on this thread (needs CAP_SYS_NICE; refused is fine)."""
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(self.rt_priority))
        except (AttributeError, OSError) as exc:
            logger.warning(
                "control loop: real-time priority %d refused (%s); running at normal priority",
                self.rt_priority,
                exc,
            )
            return
        self.rt_active = True
        logger.info("control loop: SCHED_FIFO priority %d", self.rt_priority)

    def _tick_failed(self, exc: Exception) -> None:
        """A tick raised (a device error, say): trip, disable the hand, keep the loop alive."""
        self.tick_errors += 1
        if self.tick_errors == 1 or self.tick_errors % 1000 == 0:
            logger.error("control tick failed (%d so far): %r", self.tick_errors, exc, exc_info=exc)
        self.supervisor.trip("loop_error", f"control tick failed: {exc!r}")
        try:
            self.hand.disable()
            self._disabled = True
        except Exception:
            logger.exception("could not disable the hand after a failed tick")

    def run_ticks(self, n: int) -> None:
        """Run ``n`` paced ticks on the calling thread (tests and benchmarks, loop not started)."""
        if self.running:
            raise RuntimeError("run_ticks needs the loop thread stopped")
        for _ in range(n):
            try:
                self._paced_tick()
            except Exception as exc:
                self._tick_failed(exc)

    def _paced_tick(self) -> None:
        start, lateness = self.pacer.wait()
        measured = start - self._last_start_s if self._last_start_s is not None else 0.0
        self._last_start_s = start
        self.step_once(start)
        self._timing.record(lateness, measured, self._clock() - start)

    @property
    def overruns(self) -> int:
        """Deadlines skipped because a tick started more than one period late."""
        return self.pacer.overruns

    # ------------------------------------------------------------------ one tick
    def step_once(self, now_s: float | None = None) -> None:
        """One control tick (hot path: control thread; allocates no arrays on the normal path).

        ``now_s`` is the clock's time of the tick, used for EMG ages. The sample time is
        ``ticks * dt_s`` (a simulated hand steps one fixed tick per read).
        """
        now = self._clock() if now_s is None else now_s
        dt = self.dt_s
        t_s = self.ticks * dt
        sup = self.supervisor
        sup.begin_tick(t_s)
        for command in self.mailbox.drain():
            self._apply(command)

        reading = self.hand.read()
        theta = reading.theta_rad
        sensor_ok = sup.check_sensor(theta)
        if not sensor_ok:
            # Never feed a bad angle to the controller: hold the last good one for the record
            # and skip the controller step below (its state stays as it was).
            self.sensor_faults += 1
            self._sensor_bad = True
            theta = self.last_theta_rad
        elif self._sensor_bad:
            # The first good reading after bad ones: the held state is stale (y_prev, the
            # observer without its inputs), so restart from this reading at zero torque.
            self._sensor_bad = False
            if self._pending_restart is None:
                self._pending_restart = (self._active, 0.0)
        emg = self.emg.poll(now)
        self.latency.on_emg(emg.sample_t_s, now)
        level = sup.filter_emg(emg.level, emg.age_s)
        if sup.emg_release and not self.setpoint.released:
            self.setpoint.release()
        alpha = sup.filter_alpha(self.setpoint.step(level), dt)

        if reading.status is not HandStatus.OK and not sup.tripped:
            self.hand_faults += 1
            sup.trip(
                "hand",
                f"hand reports {reading.status.value} {', '.join(reading.faults)}".rstrip(),
            )
        if self._first_tick and sensor_ok:
            self._first_tick = False
            if theta != 0.0 and self._pending_restart is None:
                # The zero state is the hand at rest at theta = 0; anywhere else start
                # bumplessly from zero torque.
                self._pending_restart = (self._active, 0.0)
        onboard = self._onboard
        if sensor_ok and onboard is not None:
            # The controller runs on the hand (onboard mode): it gets alpha below and reports
            # its estimate and torque; the supervisor still trips on them (grip, bounds).
            if self._pending_restart is not None:
                self._complete_restart(theta, alpha)
            sample = onboard.onboard_sample
            u, xi_hat = sample.torque_nmm, sample.xi_hat_nmm
            if not math.isfinite(xi_hat):
                xi_hat = self.last_xi_hat_nmm
            sup.filter_torque(u, theta, xi_hat)
        elif sensor_ok:
            if self._pending_restart is not None:
                self._complete_restart(theta, alpha)
            u_cmd, xi_hat = imc_step(
                self._arrays, self._z, theta, alpha, self.supervisor.limits.torque_limit_nmm
            )
            # A calibration run asks for its own torque; the supervisor bounds it all the same
            # and the observer below sees what was applied (xi_hat stays the model's reading).
            excitation = self._excitation
            u_req = u_cmd if excitation is None else excitation.command(theta)
            u = sup.filter_torque(u_req, theta, xi_hat)
            if u != u_cmd:
                # The observer model must see the torque the motor really gets (estimate
                # stays honest): z_next is linear in v_applied with the column Bd[:, 2].
                np.multiply(self._bd_v, u - u_cmd, out=self._dz)
                np.add(self._z, self._dz, out=self._z)
        else:
            u, xi_hat = 0.0, self.last_xi_hat_nmm  # tripped: torque off, estimate held
        level_fb, step = self.feedback.step(xi_hat)
        if sup.tripped:
            if not self._disabled:
                self.hand.disable()
                self._disabled = True
            u = 0.0
        elif onboard is not None:
            onboard.write_setpoint(alpha)
            self._disabled = False
        else:
            self.hand.write(u, step)
            self._disabled = False
        written = self._clock()
        self.latency.on_written(now, written)

        if self._excitation is not None:
            self._excitation_tick(theta, u, xi_hat, now)

        row, ix = self._row, self._ix
        row[ix[0]] = t_s
        row[ix[1]] = level
        row[ix[2]] = alpha
        row[ix[3]] = xi_hat
        row[ix[4]] = reading.xi_true_nmm
        row[ix[5]] = theta
        row[ix[6]] = u
        row[ix[7]] = level_fb
        self.ring.append(row, written)
        self.last_u_nmm = u
        self.last_xi_hat_nmm = xi_hat
        self.last_theta_rad = theta
        self.last_alpha_nmm = alpha
        self.ticks += 1
        if self.watchdog is not None:
            self.watchdog.heartbeat(self._clock())

    # ------------------------------------------------------------------ commands
    def _apply(self, command: Command) -> None:
        try:
            if isinstance(command, Estop):
                self.supervisor.estop(command.cause)
            elif isinstance(command, Reset):
                if self.supervisor.reset():
                    self.hand.enable()
                    self._disabled = False
                    # Restart from zero torque with the estimate the observer kept honest.
                    self._restart(self._active, u_nmm=0.0)
            elif isinstance(command, Release):
                self.setpoint.release()
            elif isinstance(command, Grasp):
                self.setpoint.grasp()
            elif isinstance(command, SwapController):
                self._restart(command.active, u_nmm=self.last_u_nmm)
            elif isinstance(command, Excite):
                self._start_excitation(command.run)
            elif isinstance(command, StopExcitation):
                if self._excitation is not None:
                    self._excitation.abort(command.reason)
                    self._end_excitation(self.last_u_nmm)
            elif isinstance(command, SetObject):
                self._simulation_controls().set_object(command.contact)
            elif isinstance(command, SetPlant):
                self._simulation_controls().set_params(command.params)
            else:
                raise TypeError(f"unknown command {type(command).__name__}")
        except Exception as exc:
            command.error = exc
            logger.warning("command %s refused: %s", type(command).__name__, exc)
        command.applied_tick = self.ticks
        command.done.set()

    def _start_excitation(self, run: Any) -> None:
        if self._onboard is not None:
            raise ValueError("the hand runs the controller onboard: calibrate in host mode")
        if self.supervisor.tripped:
            raise ValueError(f"tripped ({self.supervisor.trip_cause}): reset first")
        if self._excitation is not None:
            raise ValueError("a calibration is already running")
        run.start(self.last_theta_rad)
        self._excitation = run
        self._publish("info", "identification", "calibration excitation started")

    def _excitation_tick(self, theta: float, u: float, xi_hat: float, now_s: float) -> None:
        run = self._excitation
        if self.supervisor.tripped:
            run.abort(f"trip: {self.supervisor.trip_cause}")
        else:
            run.record(theta, u, xi_hat, now_s)
        if run.finished:
            self._end_excitation(u)

    def _end_excitation(self, u_nmm: float) -> None:
        """The run is over: the controller takes the hand back bumplessly (a tripped loop
        restarts it on reset instead)."""
        run, self._excitation = self._excitation, None
        if not self.supervisor.tripped:
            self._restart(self._active, u_nmm=u_nmm)
        level = "info" if run.state == "done" else "warning"
        text = "calibration excitation " + (
            "done" if run.state == "done" else f"aborted: {run.reason}"
        )
        self._publish(level, "identification", text)

    def _publish(self, level: str, cause: str, text: str) -> None:
        self.supervisor.events.publish(make_event(level, cause, self.ticks * self.dt_s, text))

    @property
    def excitation_running(self) -> bool:
        """Whether a calibration run drives the hand now."""
        return self._excitation is not None

    def _simulation_controls(self) -> SimulationControls:
        # The console refuses these on hardware (NotSupported) before they get here.
        if self.simulation is None:
            kind = getattr(self.hand, "kind", type(self.hand).__name__)
            raise TypeError(
                f"the {kind} hand has no simulation controls; this needs the simulated hand"
            )
        return self.simulation

    def _restart(self, active: ActiveController, *, u_nmm: float) -> None:
        """Start ``active`` bumplessly in this tick, once its ``y`` and ``alpha`` are known."""
        self._pending_restart = (active, u_nmm)

    def _complete_restart(self, theta_rad: float, alpha_nmm: float) -> None:
        pending = self._pending_restart
        if pending is None:
            return
        self._pending_restart = None
        active, u_nmm = pending
        z = bumpless_state(
            active.controller,
            np.array([theta_rad]),
            np.array([self.last_xi_hat_nmm]),
            np.array([u_nmm]),
            np.array([alpha_nmm]),
        )
        self._install(active, z)
        self.supervisor.events.publish(
            make_event(
                "info",
                "controller",
                self.ticks * self.dt_s,
                f"controller (re)started: epsilon {active.design.epsilon:g}, "
                f"rho {active.design.rho:g}",
            )
        )

    def _install(self, active: ActiveController, z: NDArray[np.float64]) -> None:
        if self._onboard is not None:
            # The hand runs the controller: send it the design (it swaps bumplessly at its
            # own tick); a refusal keeps the hand on its previous design.
            try:
                self._onboard.set_design(active.design)
            except Exception as exc:
                logger.error("onboard controller not sent to the hand: %s", exc)
        self._arrays = active.controller.arrays()
        self._z = np.ascontiguousarray(z, dtype=float)
        self._bd_v = np.ascontiguousarray(active.controller.Bd[:, 2])
        self._dz = np.zeros_like(self._bd_v)
        self._active = active

    def _warm_up(self) -> None:
        """Compile (or load from numba's cache) every kernel a tick calls, on scratch state.

        A first call inside the loop would stall it for milliseconds to seconds.
        """
        arrays = self._active.controller.arrays()
        imc_step(arrays, self._z.copy(), 0.0, 0.0, 1.0)
        sp_p, sp_s = SetpointParams().pack(), new_setpoint_state()
        setpoint_step(sp_p, sp_s, 0.0, self.dt_s)
        setpoint_release(sp_s)
        setpoint_grasp(sp_p, sp_s)
        feedback_step(FeedbackParams().pack(), new_feedback_state(), 0.0)
        plant = TruePlantParams()
        plant_p = pack_plant_params(plant)
        plant_advance(plant_p, new_plant_state(plant), new_rng(0), 0.0, self.dt_s)

    # ------------------------------------------------------------------ stats
    def recent_lateness_s(self) -> NDArray[np.float64]:
        """Lateness of the last ``stats_window`` ticks, oldest first, s (benchmarks)."""
        return self._timing.recent_lateness_s()

    def latency_stages(self) -> dict[str, dict[str, Any]]:
        """The budget's ``source`` and ``tick`` stages over their windows (any thread)."""
        return self.latency.summary()

    def stats(self) -> dict[str, Any]:
        """Loop health for ``/api/health`` (any thread)."""
        out: dict[str, Any] = {
            "running": self.running,
            "target_rate_hz": self.rate_hz,
            "ticks": self.ticks,
            "overruns": self.overruns,
            "hand_faults": self.hand_faults,
            "sensor_faults": self.sensor_faults,
            "tick_errors": self.tick_errors,
            "realtime": self.rt_active,
            "t_s": self.ticks * self.dt_s,
        }
        out.update(self._timing.summary())
        return out
