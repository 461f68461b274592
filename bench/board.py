"""The simulated board's speed and its lag behind the wall clock (``python -m bench board``).

- ``core_cpu_s_per_board_s``: CPU seconds simavr alone takes per second of board time (the
  firmware idle, streaming its 1 kHz ENCODER frames); its inverse is the speed-up over real time.
- ``step_cpu_s_per_board_s``: the same for the whole board step (core, pins, plant, pty) with
  a lockstep host commanding 150 N·mm every millisecond, so the encoder edges flow.
- ``paced_*``: the board on its thread, locked to the wall clock, a ``SerialHand`` writing at
  1 kHz for ``PACED_S``: how far behind it fell (mean and max over slices), its slips.

Needs ``make -C firmware avr sim``.
"""

from __future__ import annotations

import time
from collections.abc import Iterator

from controller.devices.serial import SerialHand
from controller.devices.serial.protocol import Enable, Hello, Torque
from controller.plant import ContactParams, TruePlantParams
from firmware.sim import SimulatedBoard
from firmware.sim.board import F_CPU_HZ
from firmware.sim.lockstep import LockstepHost

BOARD_S = 2.0
PACED_S = 5.0
FREE = TruePlantParams(contact=ContactParams(kind="none"))


def _core_cpu() -> float:
    board = SimulatedBoard(params=FREE)
    try:
        board.board.run_until(F_CPU_HZ // 100)  # boot
        t0 = time.process_time()
        board.board.run_until(board.board.cycle + int(BOARD_S * F_CPU_HZ))
        return (time.process_time() - t0) / BOARD_S
    finally:
        board.stop()


def _step_cpu() -> float:
    board = SimulatedBoard()  # the sponge: the finger moves, then squeezes
    host = LockstepHost(board)
    try:
        host.run(0.002)
        host.send(Hello())
        host.run(0.005)
        host.send(Enable(1))
        host.run(0.005)
        t0 = time.process_time()
        host.run(BOARD_S, each_tick=lambda: host.send(Torque.from_nmm(150.0)))
        return (time.process_time() - t0) / BOARD_S
    finally:
        host.close()
        board.stop()


def _paced() -> dict[str, float]:
    board = SimulatedBoard()
    board.start()
    hand = SerialHand(f"serial://{board.path}")
    try:
        hand.open()
        deadline = time.monotonic() + PACED_S
        while time.monotonic() < deadline:
            hand.write(150.0, 1)
            time.sleep(0.001)
        return board.stats()
    finally:
        hand.close()
        board.stop()


def run() -> Iterator[tuple[str, float]]:
    core = _core_cpu()
    yield "core_cpu_s_per_board_s", core
    yield "core_speed_x_real_time", 1.0 / core
    step = _step_cpu()
    yield "step_cpu_s_per_board_s", step
    yield "step_speed_x_real_time", 1.0 / step
    stats = _paced()
    yield "paced_board_s", stats["board_time_s"]
    yield "paced_lag_mean_ms", 1e3 * stats["lag_mean_s"]
    yield "paced_lag_max_ms", 1e3 * stats["lag_max_s"]
    yield "paced_slips", stats["slips"]
    yield "paced_slipped_ms", 1e3 * stats["slipped_s"]
