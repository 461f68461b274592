"""The onboard firmware's cycle budget, measured in simavr (``python -m bench firmware_cycles``).

Every figure is measured (``firmware/sim/cycles.py``), in cycles of the ATmega328P at 16 MHz
and as a fraction of the 16 000-cycle 1 ms tick:

- ``step_cycles``, ``tick_1khz_worst_cycles``, ``tick_250hz_*``, ``host_tick_cycles``: the
  bench ELF (``firmware/test/bench_avr.c``) timing each call with Timer1, the paper's
  controller loaded through the firmware's own frame handler;
- ``encoder_edge_cycles``: one edge through the firmware's INT0 handler (bench ELF);
  ``encoder_isr_fastest_per_ms_cycles``: the firmware ELF on the board with its encoder pins
  driven at the fastest closing (free, 600 N·mm), the handler's cycles profiled;
- ``uart_*``: the firmware ELF on the simulated board running the paper grasp onboard at
  1 kHz (STATE out every tick, SETPOINT in every ms), the UART handlers' cycles profiled,
  per byte and per ms; ``board_1khz_*``: that run's ticks (late > 0.1 ms, lost) and the
  main loop's idle polling.

Needs gcc-avr, avr-libc and simavr (``make firmware``); ~15 s.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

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
)


def run() -> Iterator[tuple[str, float]]:
    with Bench() as bench:
        step = int(np.max(bench.run(PART_STEP, 0.001)))
        tick_1k = int(np.max(bench.run(PART_TICK, 0.001)))
        tick_250 = bench.run(PART_TICK, 0.004)
        host = int(np.max(bench.run(PART_HOST_TICK)))
        edge = int(np.max(bench.run(PART_EDGE)))
    edges = fastest_edges_per_ms()
    encoder = encoder_isr_cycles_per_ms(edges)
    prof = board_profile(ticks_per_step=1, duration_s=1.0)
    uart = prof.per_ms("USART_RX") + prof.per_ms("USART_UDRE")
    cycles = {
        "step_cycles": step,
        "tick_1khz_worst_cycles": tick_1k,
        "tick_250hz_controller_cycles": int(np.max(tick_250)),
        "tick_250hz_between_cycles": int(np.min(tick_250)),
        "host_tick_cycles": host,
        "encoder_isr_fastest_per_ms_cycles": encoder,
        "uart_isr_per_ms_cycles": uart,
        "board_1khz_idle_per_ms_cycles": prof.per_ms("main"),
    }
    for name, value in cycles.items():
        yield name, float(value)
        yield name.replace("_cycles", "_of_budget"), float(value) / TICK_CYCLES
    yield "encoder_edge_cycles", float(edge)
    yield "encoder_fastest_edges_per_ms", edges
    yield "uart_rx_cycles_per_byte", prof.cycles.get("USART_RX", 0) / max(prof.bytes_in, 1)
    yield "uart_tx_cycles_per_byte", prof.cycles.get("USART_UDRE", 0) / max(prof.bytes_out, 1)
    yield "uart_link_use_of_1mbaud", (prof.bytes_in + prof.bytes_out) * 10 / (prof.board_ms * 1e3)
    yield "tick_1khz_worst_plus_isrs_fastest_of_budget", (tick_1k + encoder + uart) / TICK_CYCLES
    yield "board_1khz_ticks", float(prof.states)
    yield "board_1khz_late_ticks", float(prof.late_ticks)
    yield "board_1khz_lost_ticks", float(prof.missed_ticks)
