"""Cycle budget of the firmware's tick, measured in simavr (``firmware/sim/cycles.py``).

The bench ELF (``firmware/test/bench_avr.c``) loads the paper's controller block through the
firmware's own frame handler and times each ``hand_tick`` with Timer1 at the CPU clock; a
variant times one encoder edge through the firmware's own INT0 handler, another returns the
AVR's controller step on pseudo-random inputs (checked bit for bit against the host's
emulation). On the simulated board, the firmware's cycles are profiled per function while it
runs the grasp at 1 kHz: the interrupt handlers' cost under the real traffic, and the STATE
frames' timestamps show whether any tick was late or lost. ``pytest -s`` prints the table
(``firmware/README.md``, "Onboard mode and the cycle budget"). The budget is 16 000 cycles
per 1 ms tick.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest

from controller.core.imc import discretise_force_controller
from controller.design.imc import hand_design
from controller.devices.serial.onboard import fixed_point, onboard_realisation
from firmware.sim.cycles import (
    PART_EDGE,
    PART_HOST_TICK,
    PART_STEP,
    PART_TICK,
    TICK_CYCLES,
    Bench,
    board_profile,
    encoder_isr_cycles_per_ms,
    fastest_edges_per_ms,
    step_inputs,
    tick_counts,
)


@pytest.fixture(scope="module")
def bench() -> Iterator[Bench]:
    with Bench() as b:
        yield b


@pytest.mark.parametrize("period_s", [0.001, 0.004])
def test_the_avr_step_is_the_hosts_emulation_bit_for_bit(bench: Bench, period_s: float) -> None:
    """The assembly inner loop and the C around it, on the AVR, against FixedPointController:
    600 steps of pseudo-random operands, every 16th from arbitrary int32 states."""
    nz, rows = bench.step_results(period_s)
    fp = fixed_point(onboard_realisation(discretise_force_controller(hand_design(), period_s)))
    z = [0] * nz
    for (y, alpha, z_set), row in zip(step_inputs(nz), rows, strict=True):
        if z_set is not None:
            z = list(z_set)
        u, xi = fp.step(z, y, alpha, 600_000)
        assert [u, xi, *z] == [int(v) for v in row]
    assert np.max(np.abs(rows[:, 0])) == 600_000  # the inputs reached the torque limit
    assert np.max(np.abs(rows[:, 2:])) == 2**29  # and the states' saturation


def test_the_avr_tick_from_encoder_counts_is_the_hosts_emulation(bench: Bench) -> None:
    """The whole onboard step on the AVR from the encoder count (y by the AVR's own 32 x 32
    conversion, saturated beyond its bound) against the host's emulation: 600 pseudo-random
    counts in +-65 536 (the bound is +-41 721), after the bench's start (a bumpless restart
    at y = 0, then one step there)."""
    nz, rows = bench.tick_results()
    assert nz == 3
    fp = fixed_point(onboard_realisation(discretise_force_controller(hand_design(), 0.001)))
    # the hand's own numbers (float32, as main_avr.c and hand_init compute them)
    rad_per_count = np.float32(6.28318530718) / np.float32(32768)
    y_per_count = np.float32(2.0**27) * rad_per_count
    q = round(float(y_per_count) * 65536.0)
    c_max = int(np.float32(2.0**30) / y_per_count)
    alpha, limit = -150_000, 600_000
    z = fp.bumpless(0, 0, 0, alpha)
    fp.step(z, 0, alpha, limit)
    saturated = 0
    for counts, row in zip(tick_counts(), rows, strict=True):
        if abs(counts) <= c_max:
            y = (counts * q + 2**15) >> 16
        else:
            y, saturated = (2**30 if counts > 0 else -(2**30)), saturated + 1
        u, xi = fp.step(z, y, alpha, limit)
        assert [u, xi, *z] == [int(v) for v in row], counts
    assert saturated > 50 and min(tick_counts()) < 0 < max(tick_counts())


def test_cycle_budget(bench: Bench) -> None:
    edge = int(np.max(bench.run(PART_EDGE)))
    host_tick = int(np.max(bench.run(PART_HOST_TICK)))
    step = int(np.max(bench.run(PART_STEP, 0.001)))
    tick_1k = bench.run(PART_TICK, 0.001)
    tick_250 = bench.run(PART_TICK, 0.004)
    edges_per_ms = fastest_edges_per_ms()
    encoder = encoder_isr_cycles_per_ms(edges_per_ms)
    rows = {
        "encoder edge (INT0, bench)": edge,
        f"encoder at the fastest closing ({edges_per_ms:.0f} edges/ms, on the board)": encoder,
        "host-mode tick": host_tick,
        "the Fig. 2 step alone (onboard_imc_step)": step,
        "onboard 1 kHz: worst tick": int(np.max(tick_1k)),
        "onboard 250 Hz: controller tick": int(np.max(tick_250)),
        "onboard 250 Hz: other ticks": int(np.min(tick_250)),
    }
    for name, cycles in rows.items():
        print(f"{name:70s} {cycles:8.0f} cycles  {100 * cycles / TICK_CYCLES:5.1f} %")
    assert abs(int(np.sum(tick_250 > 4000)) - len(tick_250) / 4) <= 1  # every 4th tick steps
    assert edge <= 40
    assert encoder == pytest.approx(edges_per_ms * edge, rel=0.1)
    assert host_tick <= 2_000
    # The budget (issue 13): the worst onboard tick at 1 kHz within 30 % of the 16 000 cycles
    # (simavr counts cycles exactly: the same firmware and inputs give the same figure).
    assert np.max(tick_1k) <= 0.30 * TICK_CYCLES
    # and with the encoder at its fastest and the UART's measured load, a third stays idle
    assert np.max(tick_1k) + encoder + 0.13 * TICK_CYCLES < 0.70 * TICK_CYCLES


def test_onboard_at_1khz_on_the_board_keeps_every_tick() -> None:
    """The grasp at 1 kHz on the simulated board: no tick late or lost, and the interrupt
    handlers' cost per byte and per ms measured under the real traffic."""
    prof = board_profile(ticks_per_step=1, duration_s=0.6)
    rx = prof.cycles.get("USART_RX", 0) / prof.bytes_in
    tx = prof.cycles.get("USART_UDRE", 0) / prof.bytes_out
    uart_per_ms = prof.per_ms("USART_RX") + prof.per_ms("USART_UDRE")
    print(
        f"board 1 kHz, {prof.board_ms:.0f} ms: {prof.states} STATE frames, late "
        f"{prof.late_ticks}, lost {prof.missed_ticks}; UART RX {rx:.1f} cycles/byte, TX "
        f"{tx:.1f} cycles/byte, {uart_per_ms:.0f} cycles/ms "
        f"({100 * uart_per_ms / TICK_CYCLES:.1f} %); INT0 {prof.per_ms('INT0'):.0f}/ms; "
        f"idle {prof.per_ms('main'):.0f}/ms"
    )
    assert prof.states >= prof.board_ms - 2
    assert prof.missed_ticks == 0
    assert 30 <= rx <= 90 and 30 <= tx <= 90
    assert uart_per_ms < 0.25 * TICK_CYCLES
    # The worst case: a free closing at the full torque (the encoder's fastest edge rate):
    # the tick, the frame handling and the interrupts still fit the millisecond, no tick late.
    free = board_profile(ticks_per_step=1, duration_s=0.3, free_closing=True)
    print(
        f"free closing at 600 N.mm: INT0 up to {fastest_edges_per_ms():.0f} edges/ms, late "
        f"{free.late_ticks}, lost {free.missed_ticks}, spacing {free.tick_dt_us.max()} us max"
    )
    assert free.missed_ticks == 0 and free.late_ticks == 0
    assert np.all(free.tick_dt_us < 1100)
