"""The firmware's cycle budget, measured in simavr (the test, the bench and the README's table).

Two kinds of measurement, both on simavr's ATmega328P at 16 MHz (16 000 cycles per 1 ms tick):

- **the bench ELF** (``firmware/test/bench_avr.c``, built here with the paper's controller
  block): it loads the block through the firmware's own frame handler and times each call
  (``hand_tick`` in onboard or host mode, the controller step alone, one encoder edge through
  the firmware's INT0 handler) with Timer1 counting CPU cycles;
- **the firmware ELF on the simulated board** (:func:`board_profile`): the paper grasp in
  onboard mode over the board's pty in lockstep, the core's cycles profiled per function
  (``firmware/sim/profile.py``), so the interrupt handlers' cost is *measured* under the real
  traffic (STATE frames out, SETPOINT frames in, the encoder's edges), and the ticks' spacing
  is read from the STATE frames' timestamps (a tick served late or merged shows there).

Needs gcc-avr, avr-libc, simavr and the shim (``make firmware``).
"""

from __future__ import annotations

import dataclasses
import math
import shutil
import subprocess
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from firmware.sim.board import FIRMWARE_DIR, Board

TICK_CYCLES = 16_000
"""CPU cycles per 1 ms tick at 16 MHz."""
COUNTS_PER_REV = 32768
"""``ENCODER_COUNTS_PER_REV`` in main_avr.c: one count per edge of A."""
FLAGS = ["-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic", "-Os", "-fno-ipa-icf"]
MCU = ["-mmcu=atmega328p", "-DF_CPU=16000000UL"]
BENCH_TICKS = 600
"""Calls timed per bench run (``BENCH_TICKS`` in bench_avr.c)."""

PART_TICK, PART_STEP, PART_FEEDBACK, PART_EDGE, PART_HOST_TICK, PART_STEP_OUT = 0, 1, 2, 3, 4, 5
PART_TICK_OUT = 6
"""``BENCH_PART`` of bench_avr.c: the onboard ``hand_tick``, the controller step alone, the
feedback step, one encoder edge (the firmware's own INT0), the host-mode ``hand_tick``, the
controller step's results on pseudo-random inputs (:meth:`Bench.step_results`); 6 the whole
onboard step's from pseudo-random encoder counts (:meth:`Bench.tick_results`)."""


def fastest_closing_rad_s() -> float:
    """Free closing at the full 600 N·mm from rest (the hand's model, eqs 33-35): ``b u``,
    the top speed (the spring only slows it afterwards)."""
    from controller.design.imc import HandModel

    _A, B, _C, _D = HandModel().state_space()
    return float(B[0, 0] * 600.0)


def fastest_edges_per_ms() -> float:
    """INT0 interrupts per ms at :func:`fastest_closing_rad_s` (one per edge of A)."""
    return fastest_closing_rad_s() * COUNTS_PER_REV / (2.0 * math.pi) / 1000.0


class Bench:
    """Builds and runs ``bench_avr.c`` in a scratch directory (removed by :meth:`close`)."""

    def __init__(self, workdir: str | Path | None = None) -> None:
        if not shutil.which("avr-gcc"):
            raise RuntimeError("the cycle bench needs gcc-avr and avr-libc (see .ci/run)")
        self._own = workdir is None
        self.dir = Path(tempfile.mkdtemp(prefix="myohand-bench-") if workdir is None else workdir)
        self.dir.mkdir(parents=True, exist_ok=True)

    def close(self) -> None:
        if self._own:
            shutil.rmtree(self.dir, ignore_errors=True)

    def __enter__(self) -> Bench:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def build(self, part: int, period_s: float = 0.001) -> Path:
        """The bench ELF for ``part`` with the paper controller discretised at ``period_s``."""
        from controller.core.feedback import FeedbackParams
        from controller.core.imc import discretise_force_controller
        from controller.design.imc import hand_design
        from controller.devices.serial.onboard import (
            LinkLossParams,
            block_crc,
            block_nz,
            onboard_block,
        )

        ctrl = discretise_force_controller(hand_design(), period_s)
        block = onboard_block(ctrl, FeedbackParams(), LinkLossParams())
        values = ", ".join(f"{float(v)!r}f" for v in block)
        tag = f"{part}_{round(period_s * 1e6)}"
        inc = self.dir / tag
        inc.mkdir(exist_ok=True)
        (inc / "bench_block.h").write_text(
            f"#define BENCH_NZ {block_nz(block)}u\n#define BENCH_FLOATS {block.size}u\n"
            f"#define BENCH_CRC 0x{block_crc(block):04X}u\n"
            f"static const float bench_block[{block.size}] = {{{values}}};\n"
        )
        elf = inc / "bench.elf"
        sources = [FIRMWARE_DIR / n for n in ("test/bench_avr.c", "protocol.c", "hand_logic.c")]
        sources.append(FIRMWARE_DIR / "onboard.c")
        if part == PART_EDGE:  # the firmware's own ISR, its main() renamed away
            obj = inc / "main_avr.o"
            cmd = ["avr-gcc", *FLAGS, *MCU, "-Dmain=firmware_main", "-c", "-o", str(obj)]
            subprocess.run([*cmd, str(FIRMWARE_DIR / "main_avr.c")], check=True, timeout=120)
            sources.append(obj)
        cmd = ["avr-gcc", *FLAGS, *MCU, f"-DBENCH_PART={part}", f"-I{inc}", "-o", str(elf)]
        subprocess.run([*cmd, *map(str, sources)], check=True, timeout=120)
        return elf

    def _output(self, part: int, period_s: float, per_call: int) -> bytes:
        board = Board(self.build(part, period_s))
        data = b""
        need = 3 + per_call * BENCH_TICKS + 1
        try:
            for _ in range(1000):
                board.run_until(board.cycle + 160_000)
                data += board.uart_read()
                if len(data) >= need:
                    break
        finally:
            board.close()
        if data[:1] != b"\xa5" or data[need - 1 : need] != b"\x5a":
            raise RuntimeError(f"the bench (part {part}) did not finish: {data[:8]!r}")
        return data[3 : need - 1]

    def run(self, part: int, period_s: float = 0.001) -> NDArray[np.uint16]:
        """The cycles of each of the :data:`BENCH_TICKS` timed calls."""
        return np.frombuffer(self._output(part, period_s, 2), dtype="<u2").copy()

    def step_results(self, period_s: float = 0.001) -> tuple[int, NDArray[np.int32]]:
        """The AVR's controller step on bench_avr.c's pseudo-random inputs (:func:`step_inputs`):
        ``(nz, rows)``, a row per call: ``u, xi_hat, z_0 .. z_nz-1`` after it."""
        from controller.core.imc import discretise_force_controller
        from controller.design.imc import hand_design
        from controller.devices.serial.onboard import onboard_realisation

        ctrl = discretise_force_controller(hand_design(), period_s)
        nz = onboard_realisation(ctrl).n_states
        raw = self._output(PART_STEP_OUT, period_s, 4 * (2 + nz))
        return nz, np.frombuffer(raw, dtype="<i4").reshape(BENCH_TICKS, 2 + nz).copy()

    def tick_results(self) -> tuple[int, NDArray[np.int32]]:
        """The AVR's ``onboard_step`` on :func:`tick_counts` (1 kHz controller): ``(nz,
        rows)``, a row per call: ``u, xi_hat, z_0 .. z_nz-1`` after it."""
        from controller.core.imc import discretise_force_controller
        from controller.design.imc import hand_design
        from controller.devices.serial.onboard import onboard_realisation

        nz = onboard_realisation(discretise_force_controller(hand_design(), 0.001)).n_states
        raw = self._output(PART_TICK_OUT, 0.001, 4 * (2 + nz))
        return nz, np.frombuffer(raw, dtype="<i4").reshape(BENCH_TICKS, 2 + nz).copy()


def tick_counts() -> list[int]:
    """bench_avr.c's encoder counts for :meth:`Bench.tick_results`, per call."""
    x, out = 54321, []
    for _ in range(BENCH_TICKS):
        x = (x * 1103515245 + 12345) % 2**32
        out.append((x >> 15) - 65536)
    return out


def step_inputs(nz: int) -> list[tuple[int, int, list[int] | None]]:
    """bench_avr.c's inputs for :meth:`Bench.step_results`, per call: ``(y, alpha, z)``, ``z``
    the states it writes before the step (None: it keeps them)."""
    x, out = 12345, []
    m32 = 2**32

    def lcg() -> int:
        nonlocal x
        x = (x * 1103515245 + 12345) % m32
        return x

    def i32(u: int) -> int:
        return u - m32 if u >= 2**31 else u

    for k in range(BENCH_TICKS):
        y = i32(lcg()) >> (9 if k & 7 else 1)
        alpha = lcg() % 4000001 - 2000000
        z = [i32(lcg()) for _ in range(nz)] if (k & 15) == 15 else None
        out.append((y, alpha, z))
    return out


def encoder_isr_cycles_per_ms(edges_per_ms: float, ms: int = 20) -> float:
    """The firmware ELF on the bare board (no host, no plant), its encoder pins driven at
    ``edges_per_ms`` quadrature edges of A per ms (twice that of A and B): the INT0 handler's
    cycles per ms, measured by the profile (entry and exit included)."""
    from firmware.sim.board import DEFAULT_ELF
    from firmware.sim.profile import by_function, handler_name

    board = Board(DEFAULT_ELF)
    try:
        board.run_until(TICK_CYCLES * 10)  # boot
        board.profile(True)
        start = board.cycle
        # A and B edges alternate: 2 board edges per edge of A
        board.set_encoder(round(2 * edges_per_ms * ms), TICK_CYCLES * ms)
        board.run_until(start + TICK_CYCLES * ms)
        prof = by_function(DEFAULT_ELF, board.profile_read())
        cycles = {handler_name(k): v for k, v in prof.items()}
    finally:
        board.close()
    return cycles.get("INT0", 0) / ms


@dataclass
class BoardProfile:
    """The firmware on the simulated board over a grasp (:func:`board_profile`)."""

    board_ms: float
    cycles: dict[str, int]
    """Cycles per function (interrupt handlers by name: ``INT0``, ``USART_RX``, ...)."""
    tick_dt_us: NDArray[np.int64]
    """Spacing of consecutive STATE frames' timestamps (one per tick when on time)."""
    states: int
    bad_frames: int
    """Frames the host's parser refused (CRC, length) or bytes it dropped: a STATE frame the
    firmware cut short (its TX ring full) would show here, not as a lost tick."""
    bytes_in: int
    bytes_out: int
    trace: dict[str, NDArray[np.float64]] = field(default_factory=dict)

    def per_ms(self, name: str) -> float:
        return self.cycles.get(name, 0) / self.board_ms

    @property
    def late_ticks(self) -> int:
        """Ticks served more than 100 µs late or merged into the next (spacing > 1.1 ms)."""
        return int(np.sum(self.tick_dt_us > 1100))

    @property
    def missed_ticks(self) -> int:
        """Ticks never served: the milliseconds the STATE frames span, less the frames (a tick
        the main loop could not serve before the next one fired merged into it)."""
        span_ms = float(np.sum(self.tick_dt_us)) / 1000.0
        return max(0, round(span_ms) + 1 - self.states) if self.states else 0


def board_profile(
    ticks_per_step: int = 1, duration_s: float = 1.0, *, free_closing: bool = False
) -> BoardProfile:
    """The paper grasp (E = 0.6 then 1.0) in onboard mode on the simulated board, lockstep,
    its cycles profiled from the first set point on. ``free_closing``: nothing between the
    fingers and a set point far beyond the torque limit, so the hand closes at full torque
    (the encoder's fastest edge rate) until its stop."""
    from controller.core.feedback import FeedbackParams
    from controller.core.imc import discretise_force_controller
    from controller.design.imc import hand_design
    from controller.devices.serial.onboard import (
        LinkLossParams,
        block_crc,
        block_frames,
        block_nz,
        onboard_block,
    )
    from controller.devices.serial.protocol import (
        Ack,
        AckResult,
        Config,
        CtrlCommit,
        Enable,
        Hello,
        Message,
        Mode,
        ModeMsg,
        Setpoint,
        State,
    )
    from controller.plant import ContactParams
    from controller.sim.presets import preset
    from controller.sim.simulate import simulate
    from firmware.sim.board import DEFAULT_ELF, SimulatedBoard
    from firmware.sim.lockstep import LockstepHost
    from firmware.sim.profile import by_function, handler_name

    sc = preset("paper-grasp")
    emg = sc.emg.model_copy(update={"steps": [[0.0, 0.6], [duration_s / 2, 1.0]]})
    sc = sc.model_copy(update={"duration_s": duration_s, "emg": emg})
    ref = simulate(sc)
    params = sc.plant_params()
    if free_closing:
        params = dataclasses.replace(params, contact=ContactParams(kind="none"))
    sim = SimulatedBoard(DEFAULT_ELF, params, seed=sc.seed)
    host = LockstepHost(sim)
    try:

        def request(msg: Message) -> None:
            host.send(msg)
            seq = host.seq
            for _ in range(40):
                for reply in host.run(sim.slice_s):
                    if isinstance(reply, Ack) and reply.acked_seq == seq:
                        if reply.result != AckResult.OK:
                            raise RuntimeError(f"the board refused {msg!r}: {reply.result}")
                        return
            raise RuntimeError(f"no ACK for {msg!r}")

        host.run(0.01)
        host.send(Hello())
        host.run(0.002)
        request(Config(1000, 100, 600_000))
        ctrl = discretise_force_controller(hand_design(), ticks_per_step * 1e-3)
        block = onboard_block(ctrl, FeedbackParams(), LinkLossParams())
        for msg in block_frames(block):
            request(msg)
        request(CtrlCommit(block_nz(block), block_crc(block)))
        request(ModeMsg(Mode.ONBOARD))
        request(Enable(1))
        host.received.clear()
        sim.board.profile(True)
        start = sim.board.cycle
        alpha = ref.columns["alpha_nmm"]
        if free_closing:
            alpha = np.full(len(alpha), -1500.0)
        grip = np.zeros(len(alpha))
        sent = 0
        for k, a in enumerate(alpha):
            setpoint = Setpoint(float(a))
            host.send(setpoint)
            sent += len(setpoint.encode(0))
            host.run(1e-3)
            grip[k] = -sim.grip_nmm
        board_ms = (sim.board.cycle - start) / (TICK_CYCLES)
        prof = sim.board.profile_read()
        sim.board.profile(False)
        states = [m for m in host.received if isinstance(m, State)]
        ts = np.array([s.timestamp_us for s in states], dtype=np.int64)
        cycles = {handler_name(k): v for k, v in by_function(DEFAULT_ELF, prof).items()}
        n = min(len(states), len(alpha))
        trace = {
            "grip_nmm": grip,
            "ref_grip_nmm": ref.columns["xi_true_nmm"],
            "xi_hat_nmm": np.array([s.xi_hat_nmm for s in states[:n]]),
            "ref_xi_hat_nmm": ref.columns["xi_hat_nmm"][:n],
        }
        return BoardProfile(
            board_ms=board_ms,
            cycles=cycles,
            tick_dt_us=np.diff(ts),
            states=len(states),
            bad_frames=host.parser.crc_errors
            + host.parser.length_errors
            + host.parser.dropped_bytes,
            bytes_in=sent,
            bytes_out=sum(len(s.encode(0)) for s in states),
            trace=trace,
        )
    finally:
        host.close()
