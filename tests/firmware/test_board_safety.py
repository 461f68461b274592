"""Safety of the reference firmware, measured at the motor driver's pins on the simulated board.

"Driver on" is PB3 (OC2A PWM) high while PB1 (enable) is high; ``PinReport.last_drive_s`` is
the board time it last was. Every test runs the board in lockstep with its host
(``firmware.sim.lockstep``), so the times are the core's cycles, not the machine's.
"""

from __future__ import annotations

import pytest

from controller.devices.serial.protocol import (
    Ack,
    AckResult,
    Enable,
    FaultFlags,
    Hello,
    HelloReply,
    StatusFlags,
    Torque,
)
from firmware.sim.lockstep import TICK_S, LockstepHost

PWM_PERIOD_S = 256 / 16e6
"""Timer2's fast PWM period (62.5 kHz): the driver's on-time is resolved to one period."""
WDT_TIMEOUT_S = (2048 << 2) / 128_000
"""The AVR watchdog at WDTO_60MS: 8192 cycles of its 128 kHz oscillator, 64 ms."""


def _session(host: LockstepHost) -> None:
    host.run(0.002)  # boot
    host.send(Hello())
    assert any(isinstance(m, HelloReply) for m in host.run(0.005))
    _enable(host)


def _enable(host: LockstepHost) -> AckResult:
    host.send(Enable(1))
    acks = [m for m in host.run(0.005) if isinstance(m, Ack)]
    assert acks
    return AckResult(acks[-1].result)


def _driving(host: LockstepHost, seconds: float, torque_nmm: float = 150.0) -> float:
    """Command ``torque_nmm`` every tick for ``seconds``; returns the last frame's arrival."""
    arrivals: list[float] = []
    host.run(seconds, each_tick=lambda: arrivals.append(host.send(Torque.from_nmm(torque_nmm))))
    assert host.board.last is not None and host.now_s - host.board.last.last_drive_s < 1e-4
    return arrivals[-1]


def test_a_silent_host_turns_the_driver_off_within_the_protocol_watchdog(
    host: LockstepHost,
) -> None:
    _session(host)
    last_torque_s = _driving(host, 0.05)
    frames = host.encoders(host.run(0.2))  # the host stops sending
    assert host.board.last is not None
    off_after_s = host.board.last.last_drive_s - last_torque_s
    # Held until the 100 ms watchdog (not dropped early), off at its first tick after it.
    assert 0.100 - TICK_S <= off_after_s <= 0.100 + TICK_S + PWM_PERIOD_S, off_after_s
    assert frames[-1].status & StatusFlags.WATCHDOG and not frames[-1].status & StatusFlags.ENABLED
    assert frames[-1].torque_mnmm == 0


def test_an_estop_frame_turns_the_driver_off_within_one_tick_of_its_arrival(
    host: LockstepHost,
) -> None:
    _session(host)
    _driving(host, 0.03)
    arrival_s = host.send(Enable(0))  # what the console's e-stop sends (after TORQUE 0)
    # The host keeps commanding torque: the firmware must ignore it once disabled.
    host.run(0.02, each_tick=lambda: host.send(Torque.from_nmm(150.0)))
    assert host.board.last is not None
    off_after_s = host.board.last.last_drive_s - arrival_s
    assert 0.0 <= off_after_s <= TICK_S + PWM_PERIOD_S, off_after_s


@pytest.mark.parametrize(
    ("fault", "flag"),
    [("over_current", FaultFlags.OVER_CURRENT), ("limit_switch", FaultFlags.LIMIT_SWITCH)],
)
def test_a_fault_input_turns_the_driver_off_and_latches_until_re_enabled(
    host: LockstepHost, fault: str, flag: FaultFlags
) -> None:
    _session(host)
    _driving(host, 0.03)
    fault_s = host.now_s
    host.board.set_faults(**{fault: True})
    frames = host.encoders(host.run(0.01, each_tick=lambda: host.send(Torque.from_nmm(150.0))))
    assert host.board.last is not None
    assert host.board.last.last_drive_s - fault_s <= TICK_S + host.board.slice_s
    assert frames[-1].faults & flag and not frames[-1].status & StatusFlags.ENABLED
    assert _enable(host) is AckResult.REFUSED  # refused while the fault is there
    host.board.set_faults()  # the fault clears...
    off_since_s = host.now_s
    host.run(0.05, each_tick=lambda: host.send(Torque.from_nmm(150.0)))
    assert host.board.last.last_drive_s < off_since_s  # ...the driver stays off (latched)
    assert _enable(host) is AckResult.OK
    _driving(host, 0.01)  # on again after ENABLE


def test_the_avr_watchdog_resets_a_hung_main_loop_and_the_board_comes_back_safe(
    host: LockstepHost,
) -> None:
    _session(host)
    _driving(host, 0.03)
    hang_s = host.now_s
    host.board.hang()  # the main loop stops; the interrupts keep running
    frames = host.encoders(host.run(0.1))
    pins = host.board.last
    assert pins is not None and pins.resets == 1
    reset_after_s = pins.last_reset_s - hang_s
    # The last wdt_reset() was at most a loop iteration before the hang.
    assert WDT_TIMEOUT_S - 0.002 <= reset_after_s <= WDT_TIMEOUT_S + host.board.slice_s
    # Hung, the main loop serves no tick: after 3 unserved ticks the tick interrupt turns the
    # driver off, long before the reset (the protocol watchdog, in the main loop, cannot).
    assert pins.last_drive_s - hang_s <= 0.0045
    assert pins.last_drive_s <= pins.last_reset_s + 1e-6
    # After the reset: a fresh firmware (its clock restarted), not enabled, torque ignored.
    assert frames[-1].timestamp_us < 50_000 and not frames[-1].status & StatusFlags.ENABLED
    # The incremental encoder's zero is lost: the count restarted at 0 with the finger where
    # it was (the host must re-home after a reset; the new HELLO tells it one happened).
    assert pins.encoder_counts - frames[-1].counts > 1000
    host.run(0.05, each_tick=lambda: host.send(Torque.from_nmm(150.0)))
    assert host.board.last is not None and host.board.last.last_drive_s <= pins.last_reset_s + 1e-6
    _session(host)
    _driving(host, 0.01)
