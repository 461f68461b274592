"""ControlLoop: pacing with a fake clock, the tick's data flow, safety, and controller swaps."""

from __future__ import annotations

import dataclasses
import math
import threading
import time
from collections.abc import Callable
from re import search as re_search
from typing import Any

import numpy as np
import pytest

from controller.core.imc import discretise_force_controller, imc_step
from controller.core.setpoint import SetpointParams
from controller.design import hand_design
from controller.design.types import DesignError
from controller.devices.base import EmgReading, HandReading, HandStatus
from controller.devices.emg.slider import SliderEmg
from controller.devices.simulated import SimulatedHand
from controller.plant.contact import ContactParams
from controller.plant.true_plant import TruePlantParams
from controller.runtime.console import Console, ConsoleConfig, NotSupported
from controller.runtime.loop import ActiveController
from controller.runtime.mailbox import SetObject, SwapController
from controller.runtime.supervisor import SafetyLimits
from controller.sim.simulate import simulate

ConsoleMaker = Callable[..., Console]
FakeClock = Any  # the conftest's fake clock (callable, with sleep() and advance())

OPEN_LIMITS = SafetyLimits(
    torque_limit_nmm=600.0,
    grip_limit_nmm=1e6,
    grip_trip_nmm=1e6,
    theta_min_rad=-10.0,
    theta_max_rad=10.0,
    joint_margin_rad=0.0,
    alpha_slew_nmm_per_s=1e9,
)
"""Limits that never bind, so the loop must reproduce the bare closed loop exactly."""


def _samples(console: Console) -> dict[str, np.ndarray]:
    _, cols, dropped = console.ring.read_since(0)
    assert dropped == 0
    return cols


# ------------------------------------------------------------------------- pacing
def test_runs_n_ticks_on_absolute_deadlines(make_console: ConsoleMaker, clock: FakeClock) -> None:
    console = make_console()
    start = clock()
    console.loop.run_ticks(500)
    cols = _samples(console)
    assert console.loop.ticks == 500
    np.testing.assert_allclose(cols["t_s"], np.arange(500) * 1e-3, atol=1e-12)
    assert np.array_equal(cols["seq"], np.arange(500))
    # Each tick waited exactly for its deadline: the clock stands at start + 500 periods.
    assert clock() == pytest.approx(start + 0.5, abs=1e-9)
    stats = console.loop.stats()
    assert stats["overruns"] == 0
    assert stats["rate_hz"] == pytest.approx(1000.0, rel=1e-9)
    assert stats["lateness_max_ms"] == pytest.approx(0.0, abs=1e-6)


def test_overruns_are_counted_and_skipped(make_console: ConsoleMaker, clock: FakeClock) -> None:
    console = make_console()
    hand = console.hand
    slow_tick = 100
    original_read = hand.read

    def read() -> HandReading:
        if console.loop.ticks == slow_tick:
            clock.advance(3.5e-3)  # this tick takes 3.5 periods
        return original_read()

    hand.read = read  # type: ignore[method-assign]
    console.loop.run_ticks(300)
    stats = console.loop.stats()
    # Tick 101 starts 2.5 periods late: two deadlines are skipped, not caught up.
    assert stats["overruns"] == 2
    assert stats["lateness_max_ms"] == pytest.approx(2.5, abs=1e-6)
    assert console.loop.ticks == 300  # physics still advanced once per executed tick
    cols = _samples(console)
    np.testing.assert_allclose(np.diff(cols["t_s"]), 1e-3, atol=1e-12)


def test_loop_reproduces_the_closed_loop_simulator(make_console: ConsoleMaker) -> None:
    """Same kernels, same order of operations: the live loop equals controller.sim exactly."""
    sponge = ContactParams(kind="sponge", contact_rad=0.35, stiffness_nmm_per_rad=300.0)
    console = make_console(plant=TruePlantParams(contact=sponge), limits=OPEN_LIMITS)
    console.loop.run_ticks(1000)
    console.set_emg_level(1.0)
    console.loop.run_ticks(1000)
    live = _samples(console)
    ref = simulate(
        {
            "duration_s": 2.0,
            "object": {"kind": "sponge", "contact_rad": 0.35, "stiffness_nmm_per_rad": 300.0},
            "emg": {"kind": "steps", "steps": [[0.0, 0.0], [1.0, 1.0]]},
        }
    ).columns
    for name in ("alpha_nmm", "theta_rad", "torque_nmm", "xi_hat_nmm", "xi_true_nmm"):
        np.testing.assert_allclose(live[name], ref[name], rtol=1e-9, atol=1e-9, err_msg=name)
    # And the physics is right: a sponge at 300 N·mm/rad settles at 0.35 + 150/300 rad.
    assert live["theta_rad"][-1] == pytest.approx(0.35 + 150.0 / 300.0, abs=2e-3)
    assert live["xi_true_nmm"][-1] == pytest.approx(-150.0, abs=1.0)


# ------------------------------------------------------------------------- safety
def test_estop_zeroes_torque_within_one_tick_and_latches(make_console: ConsoleMaker) -> None:
    console = make_console()
    console.loop.run_ticks(1500)
    assert abs(console.loop.last_u_nmm) > 50.0  # squeezing the sponge
    console.estop("test")
    console.loop.run_ticks(1)
    assert console.loop.last_u_nmm == 0.0
    assert console.hand.stats()["enabled"] is False
    _seq0, cols, _ = console.ring.read_since(console.ring.next_seq - 1)
    assert cols["torque_nmm"][0] == 0.0
    console.loop.run_ticks(1000)
    tail = console.ring.read_since(console.ring.next_seq - 1000)[1]
    assert np.all(tail["torque_nmm"] == 0.0)
    assert tail["theta_rad"][-1] < tail["theta_rad"][0] - 0.1  # the springs open the hand
    assert console.supervisor.tripped
    console.reset()  # the loop is not running: the command waits in the mailbox
    console.loop.run_ticks(1)
    assert not console.supervisor.tripped
    assert console.hand.stats()["enabled"] is True
    assert abs(console.loop.last_u_nmm) < 10.0  # bumpless from zero torque
    console.loop.run_ticks(3000)
    assert console.ring.latest()[1]["xi_true_nmm"] == pytest.approx(-100.0, abs=1.0)  # type: ignore[index]


def test_excessive_grip_trips(make_console: ConsoleMaker) -> None:
    limits = SafetyLimits(grip_limit_nmm=300.0, grip_trip_nmm=300.0, alpha_slew_nmm_per_s=1e9)
    setpoint = SetpointParams(gain_nmm=-150.0)  # level 2 asks for -400 N·mm; clamped to -300
    console = make_console(limits=limits, setpoint=setpoint)
    console.set_emg_level(2.0)
    console.loop.run_ticks(3000)
    assert console.supervisor.tripped and console.supervisor.trip_cause == "grip"
    assert console.loop.last_u_nmm == 0.0
    assert min(_samples(console)["alpha_nmm"]) >= -300.0


def test_watchdog_disables_a_stalled_loop() -> None:
    """A real loop thread stalls inside hand.read: the watchdog thread disables the hand."""
    stall = threading.Event()
    tripped = threading.Event()

    class StallingHand(SimulatedHand):
        def read(self) -> HandReading:
            if stall.is_set():
                tripped.wait(10.0)  # stuck until the watchdog has acted
                stall.clear()
            return super().read()

    config = ConsoleConfig(limits=SafetyLimits(watchdog_s=0.2))
    console = Console(StallingHand(), SliderEmg(), config)
    console.events.subscribe(lambda e: tripped.set() if e["cause"] == "watchdog" else None)
    with console:
        deadline = time.monotonic() + 10.0
        while console.loop.ticks < 200 and time.monotonic() < deadline:
            time.sleep(0.01)
        stall.set()
        assert tripped.wait(10.0), "watchdog did not trip"
        assert console.supervisor.trip_cause == "watchdog"
        assert console.hand.stats()["enabled"] is False
        ticks = console.loop.ticks
        while console.loop.ticks < ticks + 100 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert console.loop.ticks >= ticks + 100  # the loop itself carries on, torque off
        assert console.loop.last_u_nmm == 0.0
    assert not console.loop.running


class _StaleEmg:
    kind = "test"

    def __init__(self) -> None:
        self.age_s = 0.0

    def open(self) -> None: ...

    def close(self) -> None: ...

    def poll(self, now_s: float) -> EmgReading:
        return EmgReading(level=0.5, age_s=self.age_s)

    def stats(self) -> dict[str, object]:
        return {}


def test_stale_emg_releases_the_hand_when_configured(make_console: ConsoleMaker) -> None:
    emg = _StaleEmg()
    console = make_console(emg=emg, limits=SafetyLimits(emg_stale_action="release"))
    console.loop.run_ticks(100)
    assert console.loop.last_alpha_nmm == pytest.approx(-125.0)
    emg.age_s = 1.0
    console.loop.run_ticks(100)
    assert console.loop.setpoint.released
    assert console.loop.last_alpha_nmm == pytest.approx(console.loop.setpoint.params.release_nmm)
    assert console.supervisor.state()["emg_stale"] is True
    with pytest.raises(NotSupported):
        console.set_emg_level(0.3)


def test_hand_fault_and_tick_errors_trip_but_the_loop_lives(make_console: ConsoleMaker) -> None:
    console = make_console()
    original = console.hand.read
    mode: dict[str, Any] = {"fault": False, "raise": False}

    def read() -> HandReading:
        if mode["raise"]:
            mode["raise"] = False
            raise OSError("link gone")
        r = original()
        return (
            dataclasses.replace(r, status=HandStatus.FAULT, faults=("overcurrent",))
            if mode["fault"]
            else r
        )

    console.hand.read = read  # type: ignore[method-assign]
    console.loop.run_ticks(10)
    mode["fault"] = True
    console.loop.run_ticks(1)
    assert console.supervisor.trip_cause == "hand"
    assert "overcurrent" in str(console.supervisor.state()["message"])
    mode["fault"] = False
    console.reset()
    console.loop.run_ticks(1)
    assert not console.supervisor.tripped
    mode["raise"] = True
    console.loop.run_ticks(5)
    assert console.loop.tick_errors == 1
    assert console.supervisor.trip_cause == "loop_error"
    assert console.loop.ticks == 10 + 1 + 1 + 4  # the failed tick did not count


# ------------------------------------------------------------------------- commands
def test_bumpless_controller_swap(make_console: ConsoleMaker) -> None:
    console = make_console()
    console.set_emg_level(1.0)
    console.loop.run_ticks(3000)
    u_before, xi_before = console.loop.last_u_nmm, console.loop.last_xi_hat_nmm
    assert u_before > 100.0
    report = console.redesign(0.01, 0.03)  # posts the swap; applied on the next tick
    assert report["stable"] is True
    console.loop.run_ticks(1)
    assert console.loop.active.design.epsilon == 0.01
    # Continuity: the first torque of the new controller is within 1 N·mm of the old one...
    assert abs(console.loop.last_u_nmm - u_before) < 1.0
    assert abs(console.loop.last_xi_hat_nmm - xi_before) < 1.0
    # ...where a cold start of the same controller would jump by far more.
    design = hand_design(0.01, 0.03)
    ctrl = discretise_force_controller(design, 1e-3)
    theta = console.loop.last_theta_rad
    u_cold, _ = imc_step(ctrl.arrays(), ctrl.initial_state(), theta, -150.0, 600.0)
    assert abs(u_cold - u_before) > 50.0
    console.loop.run_ticks(3000)
    assert console.ring.latest()[1]["xi_true_nmm"] == pytest.approx(-150.0, abs=1.0)  # type: ignore[index]


def test_refused_designs_leave_the_running_controller(make_console: ConsoleMaker) -> None:
    console = make_console()
    before = console.loop.active
    for eps, rho in ((0.0, 0.015), (0.004, -1.0), (math.nan, 0.015), (0.004, math.inf)):
        with pytest.raises(DesignError):
            console.redesign(eps, rho)
    console.loop.run_ticks(10)
    assert console.loop.active is before
    assert console.design_report["F_eps"] == [[pytest.approx(-239.17, abs=0.01)]]


def test_active_controller_refuses_an_unstable_discretisation() -> None:
    design = hand_design()
    ctrl = discretise_force_controller(design, 1e-3)
    unstable = dataclasses.replace(ctrl, Ad=ctrl.Ad * 1.5)
    # A DesignError (so the console answers 422) naming the design and the tick.
    with pytest.raises(
        DesignError,
        match=r"^epsilon 0.00408, rho 0.015 s at the tick 0.001 s: the discrete controller "
        r"is unstable \(spectral radius 1.4",
    ):
        ActiveController(design, unstable)


def test_active_controller_refuses_non_finite_matrices() -> None:
    design = hand_design()
    ctrl = discretise_force_controller(design, 1e-3)
    broken = dataclasses.replace(ctrl, Ad=np.full_like(ctrl.Ad, np.inf))
    with pytest.raises(DesignError, match=r"non-finite entries in Ad"):
        ActiveController(design, broken)


def test_object_and_plant_changes_reach_the_simulated_hand(make_console: ConsoleMaker) -> None:
    console = make_console()
    console.set_object(ContactParams(kind="rigid", contact_rad=0.5))
    console.set_plant(k_scale=1.5, c_scale=0.8)
    console.loop.run_ticks(2000)
    params = console.hand.params  # type: ignore[attr-defined]
    assert (params.k_scale, params.c_scale, params.contact.kind) == (1.5, 0.8, "rigid")
    assert console.ring.latest()[1]["theta_rad"] == pytest.approx(0.5, abs=0.01)  # type: ignore[index]


class _HardwareLikeHand:
    """A hand without simulation hooks (like the serial hand), stuck at 0.4 rad."""

    kind = "serial"

    def open(self) -> None: ...

    def close(self) -> None: ...

    def read(self) -> HandReading:
        return HandReading(theta_rad=0.4)

    def write(self, torque_nmm: float, feedback_level: int) -> None: ...

    def disable(self) -> None: ...

    def enable(self) -> None: ...

    def stats(self) -> dict[str, object]:
        return {}


def test_object_change_on_a_hand_without_it_is_refused(make_console: ConsoleMaker) -> None:
    console = make_console(hand=_HardwareLikeHand())
    with pytest.raises(NotSupported):
        console.set_object(ContactParams())
    with pytest.raises(NotSupported):
        console.set_plant(1.0, 1.0)
    # A command that slips past the console is refused by the loop, which keeps ticking.
    cmd = console.mailbox.post(SetObject(contact=ContactParams()))
    console.loop.run_ticks(3)
    assert cmd.done.is_set() and isinstance(cmd.error, TypeError)
    assert console.loop.ticks == 3 and console.loop.tick_errors == 0


def test_swap_command_of_a_new_controller_via_mailbox(make_console: ConsoleMaker) -> None:
    console = make_console()
    console.loop.run_ticks(500)
    design = hand_design(0.004, 0.02)
    cmd = console.mailbox.post(
        SwapController(active=ActiveController(design, discretise_force_controller(design, 1e-3)))
    )
    console.loop.run_ticks(1)
    assert cmd.done.is_set() and cmd.error is None and cmd.applied_tick == 500
    assert console.loop.active.design.rho == 0.02


def test_start_stop_are_idempotent_and_the_thread_ticks() -> None:
    console = Console(SimulatedHand(), SliderEmg())
    console.start()
    console.start()
    deadline = time.monotonic() + 10.0
    while console.loop.ticks < 100 and time.monotonic() < deadline:
        time.sleep(0.01)
    assert console.loop.running
    console.stop()
    console.stop()
    ticks = console.loop.ticks
    assert ticks >= 100
    assert not console.loop.running
    time.sleep(0.02)
    assert console.loop.ticks == ticks
    assert not any(t.name in ("myohand-loop", "myohand-watchdog") for t in threading.enumerate())


def test_a_hand_starting_away_from_zero_starts_without_a_torque_step(
    make_console: ConsoleMaker,
) -> None:
    class HeldHand(_HardwareLikeHand):
        """Holds still at 0.4 rad (a hand that was left half closed)."""

    console = make_console(hand=HeldHand())
    console.loop.run_ticks(1)
    # A zero controller state would command about -80 N·mm and estimate +700 N·mm at once.
    assert abs(console.loop.last_u_nmm) < 1.0
    assert console.loop.last_xi_hat_nmm == pytest.approx(0.0, abs=1e-6)


# ------------------------------------------------------------------------- sensor faults
def _glitching(console: Console) -> dict[str, Any]:
    """Make the hand return ``bad["theta"]`` as its angle once (then the real angle again)."""
    original = console.hand.read
    bad: dict[str, Any] = {"theta": None}

    def read() -> HandReading:
        reading = original()
        value, bad["theta"] = bad["theta"], None
        return reading if value is None else dataclasses.replace(reading, theta_rad=value)

    console.hand.read = read  # type: ignore[method-assign]
    return bad


@pytest.mark.parametrize(
    ("theta", "why"),
    [
        (math.nan, "is not finite"),
        (math.inf, "is not finite"),
        (5.0, r"outside the physical range \[-0.5, 2.1\] rad"),
    ],
)
def test_a_bad_angle_trips_sensor_and_the_controller_resumes_cleanly(
    make_console: ConsoleMaker, theta: float, why: str
) -> None:
    # Regression: a NaN angle tripped as "hand" (or, fed to imc_step, poisoned the state).
    console = make_console()
    events: list[dict[str, Any]] = []
    console.events.subscribe(events.append)
    bad = _glitching(console)
    console.set_emg_level(1.0)
    console.loop.run_ticks(3000)
    assert console.loop.last_u_nmm > 100.0  # squeezing the sponge at -150 N·mm
    z_before = console.loop.controller_state
    bad["theta"] = theta
    console.loop.run_ticks(1)
    assert console.supervisor.trip_cause == "sensor"
    assert re_search(why, str(console.supervisor.state()["message"]))
    assert console.loop.sensor_faults == 1 and console.loop.hand_faults == 0
    assert console.loop.last_u_nmm == 0.0
    assert console.hand.stats()["enabled"] is False
    # The bad value never reached the controller: its state is exactly as before.
    assert np.array_equal(console.loop.controller_state, z_before)
    row = console.ring.latest()[1]  # type: ignore[index]
    assert row["torque_nmm"] == 0.0 and math.isfinite(row["theta_rad"])  # type: ignore[index]
    console.loop.run_ticks(500)  # good readings again, still latched: torque stays off
    tail = console.ring.read_since(console.ring.next_seq - 500)[1]
    assert np.all(tail["torque_nmm"] == 0.0)
    assert np.all(np.isfinite(console.loop.controller_state))
    console.reset()
    console.loop.run_ticks(1)
    assert not console.supervisor.tripped
    assert abs(console.loop.last_u_nmm) < 10.0  # bumpless from zero torque
    console.loop.run_ticks(3000)
    assert console.ring.latest()[1]["xi_true_nmm"] == pytest.approx(-150.0, abs=1.0)  # type: ignore[index]
    console.events.flush()
    trips = [e for e in events if e["kind"] == "trip"]
    assert [e["cause"] for e in trips] == ["sensor"]


def test_a_bad_angle_while_already_tripped_is_counted_and_kept_out(
    make_console: ConsoleMaker,
) -> None:
    console = make_console()
    bad = _glitching(console)
    console.set_emg_level(1.0)
    console.loop.run_ticks(1000)
    console.estop("test")
    console.loop.run_ticks(10)
    z_before = console.loop.controller_state
    bad["theta"] = math.nan
    console.loop.run_ticks(1)
    assert console.supervisor.trip_cause == "estop"  # the first cause wins
    assert console.loop.sensor_faults == 1
    assert np.array_equal(console.loop.controller_state, z_before)
