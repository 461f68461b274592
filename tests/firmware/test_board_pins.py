"""The reference firmware on the simulated board: what its pins and its UART do."""

from __future__ import annotations

import itertools
import math

import numpy as np

from controller.devices.serial.protocol import (
    Ack,
    AckResult,
    Enable,
    Hello,
    HelloReply,
    StatusFlags,
    Torque,
)
from firmware.sim.board import EDGES_PER_REV, F_CPU_HZ, FULL_DUTY_TORQUE_NMM
from firmware.sim.lockstep import LockstepHost

PWM_STEP = 1.0 / 256.0
"""One step of the 8-bit motor PWM (the firmware maps |torque| / 600 N·mm to 0..255)."""


def _enable(host: LockstepHost) -> HelloReply:
    host.run(0.002)  # boot: bytes that arrive before the firmware enables its UART are lost
    host.send(Hello())
    replies = [m for m in host.run(0.005) if isinstance(m, HelloReply)]
    assert replies
    host.send(Enable(1))
    acks = [m for m in host.run(0.005) if isinstance(m, Ack)]
    assert acks and acks[-1].result == AckResult.OK
    return replies[-1]


def test_the_firmware_boots_and_streams_1khz_encoder_frames_with_its_own_clock(
    host: LockstepHost,
) -> None:
    frames = host.encoders(host.run(0.1))
    assert 98 <= len(frames) <= 101
    stamps = [f.timestamp_us for f in frames]
    steps = {b - a for a, b in itertools.pairwise(stamps)}
    assert steps <= {999, 1000, 1001}  # Timer1's 1 kHz tick, read at the tick
    assert abs(stamps[-1] * 1e-6 - host.now_s) < 0.002  # the board's clock is the core's
    hello = [m for m in host.run(0.005) if isinstance(m, HelloReply)]
    assert not hello  # nothing unasked
    host.send(Hello())
    hello = [m for m in host.run(0.005) if isinstance(m, HelloReply)]
    # The firmware counts a whole number of the encoder's edges per count (4 or 2 per line).
    assert hello and EDGES_PER_REV % hello[0].counts_per_rev == 0
    assert hello[0].torque_limit_mnmm == round(FULL_DUTY_TORQUE_NMM * 1000)


def test_torque_reaches_the_motor_pins_with_its_sign_and_the_level_the_vibrotactile_pin(
    host: LockstepHost,
) -> None:
    _enable(host)
    for torque_nmm, level in ((150.0, 3), (-300.0, 0), (450.0, 2)):
        frame = Torque.from_nmm(torque_nmm, level)

        def command(frame: Torque = frame) -> float:
            return host.send(frame)

        host.run(0.01, each_tick=command)
        host.board.record()
        host.run(0.02, each_tick=command)
        history = host.board.history()
        host.board.record(False)
        duty = float(history[:, 1].mean())
        vib = float(history[:, 4].mean())
        # Measured at PB3 x PB1, signed by PB0: within 2 PWM steps of |torque| / 600 N·mm.
        assert abs(duty - torque_nmm / FULL_DUTY_TORQUE_NMM) <= 2 * PWM_STEP, (torque_nmm, duty)
        assert host.board.last is not None and host.board.last.direction is (torque_nmm < 0)
        assert abs(vib - level / 3) <= 2 * PWM_STEP, (level, vib)


def test_the_driver_at_the_pins_gives_the_duty_the_firmware_set(host: LockstepHost) -> None:
    # Held torques whose duty is a whole number of PWM steps d/256 (no carried remainder):
    # over 20 ms the driver's on-time is d/256 within a tenth of a step. (Before the board
    # took OC2A's level from Timer2 while the timer owns the pin, every write to PORTB in the
    # firmware's drive_motor cut the current pulse short: 1.4 steps short at d = 192.)
    _enable(host)
    for d in (1, 57, 128, 192, 255):
        frame = Torque(round(d / 256 * FULL_DUTY_TORQUE_NMM * 1000))

        def command(frame: Torque = frame) -> float:
            return host.send(frame)

        host.run(0.005, each_tick=command)
        host.board.record()
        host.run(0.02, each_tick=command)
        duty = float(host.board.history()[:, 1].mean())
        host.board.record(False)
        assert abs(duty * 256 - d) <= 0.1, (d, duty * 256)


def test_the_encoder_pins_show_the_plant_s_angle_as_it_moves(host: LockstepHost) -> None:
    # Closing free at 150 N·mm (~5 rad/s, ~13 edges a slice): at the end of every slice the
    # pins show the angle the plant has then, within 2 edges (the rounding, the PWM's partial
    # periods in a slice, the duty's carry; they once showed the angle a slice earlier, ~13
    # edges behind: 250 us of sensor delay a real encoder does not have).
    _enable(host)
    host.run(0.02, each_tick=lambda: host.send(Torque.from_nmm(150.0)))
    edges_per_rad = EDGES_PER_REV / (2 * math.pi)
    lag = []
    for _ in range(200):
        if round(host.now_s * 1e6) % 1000 == 0:
            host.send(Torque.from_nmm(150.0))
        pins = host.board.step()
        lag.append(host.board.theta_rad * edges_per_rad - pins.encoder_counts)
    assert 0.2 < host.board.theta_rad < 1.5  # moving all along, off the stops
    assert float(np.max(np.abs(lag))) <= 2.0, (min(lag), max(lag))


def test_the_board_times_the_firmware_s_write_to_the_driver(host: LockstepHost) -> None:
    # From off to full duty (the PWM pin high throughout): the driver's on-time in the slice
    # it turned on is the time since drive_set_s, to a few cycles.
    _enable(host)
    host.run(0.005, each_tick=lambda: host.send(Torque(0)))
    host.send(Torque(round(FULL_DUTY_TORQUE_NMM * 1000)))
    for _ in range(12):
        pins = host.board.step()
        if pins.drive_duty > 0.0:
            break
    assert pins.drive_duty > 0.0 and pins.now_s - pins.slice_s < pins.drive_set_s < pins.now_s
    on_s = pins.drive_duty * pins.slice_s
    assert abs(on_s - (pins.now_s - pins.drive_set_s)) < 8 / F_CPU_HZ, (on_s, pins)


def test_disabled_the_driver_is_off_whatever_the_torque_frames_say(host: LockstepHost) -> None:
    host.run(0.002)
    host.send(Hello())
    host.run(0.005)
    host.board.record()
    frames = host.encoders(host.run(0.05, each_tick=lambda: host.send(Torque.from_nmm(300.0))))
    assert float(abs(host.board.history()[:, 1]).max()) == 0.0
    assert all(not (f.status & StatusFlags.ENABLED) and f.torque_mnmm == 0 for f in frames)


def test_the_encoder_edges_from_the_plant_are_the_firmware_s_counts(host: LockstepHost) -> None:
    hello = _enable(host)
    host.board.record()
    frames = host.encoders(host.run(0.5, each_tick=lambda: host.send(Torque.from_nmm(150.0))))
    history = host.board.history()
    counts_per_rad = hello.counts_per_rev / (2 * math.pi)
    edges_per_count = EDGES_PER_REV // hello.counts_per_rev
    # Closing at ~5 rad/s (~57 edges a tick): when did the plant pass each reported count?
    # The firmware's clock starts at its Timer1 init (after the C start-up), the pins trail
    # the plant by a slice: a constant offset. A lost or extra edge would make it drift.
    moving = [f for f in frames if 20_000 < f.timestamp_us < 250_000]
    assert len(moving) > 200
    passed_s = np.interp([f.counts / counts_per_rad for f in moving], history[:, 2], history[:, 0])
    offset_s = passed_s - np.array([f.timestamp_us for f in moving]) * 1e-6
    assert float(offset_s.max() - offset_s.min()) < 60e-6
    # At rest on the closed stop, the count is the plant's angle, exactly.
    assert host.board.theta_rad > 1.59
    final = frames[-1].counts
    assert host.board.last is not None
    assert abs(final - host.board.last.encoder_counts / edges_per_count) <= 1.0
    assert abs(final - host.board.theta_rad * counts_per_rad) <= 1.0
    assert all(f.faults == 0 for f in frames)
