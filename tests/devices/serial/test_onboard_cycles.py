"""Cycle budget of the firmware's tick, measured in simavr (firmware/test/bench_avr.c).

The bench ELF loads the paper's controller block through the firmware's own frame handler
and times each ``hand_tick`` with Timer1 at the CPU clock; a variant times one encoder edge
through the firmware's own INT0 handler. Figures (run with ``-s`` to print them) are in
``firmware/README.md``, "Cycle budget". The budget is 16 000 cycles per 1 ms tick.
"""

from __future__ import annotations

import math
import shutil
import subprocess
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from numpy.typing import NDArray

from controller.core.feedback import FeedbackParams
from controller.core.imc import discretise_force_controller
from controller.design.imc import HandModel, hand_design
from controller.devices.serial.onboard import LinkLossParams, block_crc, onboard_block
from firmware.sim.board import Board

FIRMWARE = Path(__file__).resolve().parents[3] / "firmware"
TICK_CYCLES = 16_000
COUNTS_PER_REV = 32768  # ENCODER_COUNTS_PER_REV: one count per edge of A
FLAGS = ["-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic", "-Os", "-fno-ipa-icf"]
MCU = ["-mmcu=atmega328p", "-DF_CPU=16000000UL"]

Bench = Callable[..., NDArray[np.uint16]]


@pytest.fixture(scope="module")
def bench(tmp_path_factory: pytest.TempPathFactory) -> Bench:
    assert shutil.which("avr-gcc"), "the cycle bench needs gcc-avr and avr-libc (see .ci/run)"
    subprocess.run(["make", "-s", "-C", str(FIRMWARE), "sim"], check=True, timeout=300)
    tmp = tmp_path_factory.mktemp("bench")

    def run(part: int, period_s: float = 0.004) -> NDArray[np.uint16]:
        ctrl = discretise_force_controller(hand_design(), period_s)
        block = onboard_block(ctrl, FeedbackParams(), LinkLossParams())
        values = ", ".join(f"{float(v)!r}f" for v in block)
        (tmp / "bench_block.h").write_text(
            f"#define BENCH_NZ {ctrl.n_states}u\n#define BENCH_FLOATS {block.size}u\n"
            f"#define BENCH_CRC 0x{block_crc(block):04X}u\n"
            f"static const float bench_block[{block.size}] = {{{values}}};\n"
        )
        elf = tmp / f"bench{part}.elf"
        sources = [FIRMWARE / n for n in ("test/bench_avr.c", "protocol.c", "hand_logic.c")]
        sources.append(FIRMWARE / "onboard.c")
        if part == 3:  # the firmware's own ISR, its main() renamed away
            obj = tmp / "main_avr.o"
            cmd = ["avr-gcc", *FLAGS, *MCU, "-Dmain=firmware_main", "-c", "-o", str(obj)]
            subprocess.run([*cmd, str(FIRMWARE / "main_avr.c")], check=True, timeout=120)
            sources.append(obj)
        cmd = ["avr-gcc", *FLAGS, *MCU, f"-DBENCH_PART={part}", f"-I{tmp}", "-o", str(elf)]
        subprocess.run([*cmd, *map(str, sources)], check=True, timeout=120)
        board = Board(elf)
        data = b""
        try:
            for _ in range(400):
                board.run_until(board.cycle + 160_000)
                data += board.uart_read()
                if len(data) >= 3 + 1200 + 1:
                    break
        finally:
            board.close()
        assert data[:1] == b"\xa5" and data[1203:1204] == b"\x5a", "the bench did not finish"
        return np.frombuffer(data[3:1203], dtype="<u2")

    return run


def _fastest_closing_rad_s() -> float:
    """Free closing at the full 600 N·mm from rest (the hand's model, eqs 33-35): ``b u``,
    the top speed (the spring only slows it afterwards)."""
    _A, B, _C, _D = HandModel().state_space()
    return float(B[0, 0] * 600.0)


def test_cycle_budget(bench: Bench) -> None:
    edge = bench(3)
    host_tick = bench(4)
    onboard_250 = bench(0, 0.004)
    onboard_1k = bench(0, 0.001)
    step_only = bench(1, 0.004)
    ctrl_ticks = onboard_250[onboard_250 > 4000]
    other_ticks = onboard_250[onboard_250 <= 4000]
    edge_cycles = int(np.max(edge))
    edges_per_ms = _fastest_closing_rad_s() * COUNTS_PER_REV / (2 * math.pi) / 1000.0
    isr_per_ms = edges_per_ms * edge_cycles
    # STATE (32 B) out and SETPOINT (11 B) in per ms, ~50 cycles per byte's interrupt (the
    # handlers' listings: 33 and 36 instructions with entry and exit).
    uart_per_ms = (32 + 11) * 50
    avg_250 = (float(np.sum(onboard_250)) / len(onboard_250)) + isr_per_ms + uart_per_ms
    top = f"encoder at {_fastest_closing_rad_s():.1f} rad/s ({edges_per_ms:.0f} edges/ms)"
    rows = {
        "encoder edge (INT0)": edge_cycles,
        top: isr_per_ms,
        "UART (STATE out, SETPOINT in), per ms": uart_per_ms,
        "host-mode tick": int(np.max(host_tick)),
        "the Fig. 2 step alone (onboard_imc_step)": int(np.max(step_only)),
        "onboard 250 Hz: controller tick": int(np.max(ctrl_ticks)),
        "onboard 250 Hz: other ticks": int(np.max(other_ticks)),
        "onboard 1 kHz: every tick": int(np.max(onboard_1k)),
        "onboard 250 Hz + ISRs at the fastest closing, mean per ms": avg_250,
    }
    for name, cycles in rows.items():
        print(f"{name:60s} {cycles:8.0f} cycles  {100 * cycles / TICK_CYCLES:5.1f} %")
    assert abs(len(ctrl_ticks) - len(onboard_250) / 4) <= 1  # the controller: every 4th tick
    assert edge_cycles <= 60
    assert np.max(host_tick) <= 2_000
    assert np.max(other_ticks) <= 4_000
    # A controller tick fits in one tick by itself, so a tick is late, never lost; the CPU
    # keeps up on average even at the fastest closing. The fixed-point step (~6 400 cycles,
    # was 10 880 in float32) is still far from the 30 % for the worst tick
    # (firmware/README.md says where the cycles go and what is left to do).
    assert np.max(ctrl_ticks) < 0.7 * TICK_CYCLES
    assert np.max(step_only) < 0.45 * TICK_CYCLES
    assert avg_250 < 0.8 * TICK_CYCLES
    # At 1 kHz a tick fits by itself but not with the encoder's interrupts at a fast closing.
    assert np.max(onboard_1k) < 0.7 * TICK_CYCLES
    assert np.max(onboard_1k) + isr_per_ms + uart_per_ms > TICK_CYCLES
