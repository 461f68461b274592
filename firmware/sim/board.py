"""The simulated board: the reference firmware's ELF on simavr, the hand's plant on its pins.

``Board`` is the ctypes face of ``firmware/sim/board.c`` (built by ``make -C firmware sim``):
an ATmega328P at 16 MHz running the ELF in slices, with the UART bytes, the motor and
vibrotactile PWM measured at the pins, the quadrature encoder and the fault inputs exchanged
between slices.

``SimulatedBoard`` closes the loop and serves the UART on a pseudo-terminal. Per slice
(``slice_us``, 250 µs by default):

1. the host's bytes from the pty go to the UART receiver (simavr paces them at 1 Mbaud);
2. the core runs to the end of the slice;
3. the motor torque is the driver's on-time at the pins (OC2A high *and* enable high, signed
   by the direction pin) over the slice times the full-duty torque (600 N·mm, the firmware's
   ``HW_TORQUE_LIMIT_MNMM``);
4. the plant (:func:`controller.plant.plant_advance`: eqs 31–35 with the same contact models
   as the simulated hand) advances one slice with that torque;
5. the encoder's edges (``EDGES_PER_REV``) are spread evenly over the next slice, up to the
   angle the plant will have at its end if the torque stays as it was (so the pins follow the
   plant rather than trail it by a slice);
6. the bytes the firmware sent go to the pty.

The simulation is locked to the wall clock: after each slice it sleeps until the wall clock has
caught up, so the firmware is never more than one slice ahead of real time. When the machine
cannot keep up, the board falls behind; beyond ``max_lag_s`` it slips (re-anchors its clock,
counted in ``stats()``, with its lag) rather than bursting to catch up, and drops the host's
bytes that arrived in the skipped time.
"""

from __future__ import annotations

import contextlib
import ctypes
import errno
import logging
import math
import os
import threading
import time
import tty
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from controller.plant import (
    TruePlantParams,
    new_plant_state,
    new_rng,
    pack_plant_params,
    plant_advance,
    plant_reset,
)
from controller.plant.true_plant import S_MEAS, S_THETA, S_XI

log = logging.getLogger(__name__)

FIRMWARE_DIR = Path(__file__).resolve().parents[1]
"""``firmware/``: the default ELF and the shim are built here by its Makefile."""
DEFAULT_ELF = FIRMWARE_DIR / "myohand.elf"
SHIM = FIRMWARE_DIR / "sim" / "build" / "libmyohandboard.so"
F_CPU_HZ = 16_000_000
"""The board's clock (an Arduino Uno/Nano class ATmega328P)."""
EDGES_PER_REV = 65536
"""The encoder's quadrature edges (A and B) per finger revolution: 512 lines x 4 x 32:1 gear.
This is the hardware; the firmware may count fewer of them (``ENCODER_COUNTS_PER_REV`` in
``main_avr.c``, 2 per line if it decodes the edges of A only)."""
UART_BYTE_CYCLES = 160
"""One byte at 1 Mbaud, 8N1 (10 bits), in core cycles."""
MAX_PENDING_BYTES = 65536
"""Host bytes held for the UART at most (a second and a half at 1 Mbaud)."""
SLIP_KEEP_BYTES = 64
"""Host bytes kept across a slip (a few frames; the rest of the backlog is dropped)."""
FULL_DUTY_TORQUE_NMM = 600.0
"""Motor torque at 100 % PWM duty, as ``HW_TORQUE_LIMIT_MNMM`` in ``main_avr.c``."""


class BoardError(RuntimeError):
    """The shim or the ELF could not be loaded, or the core stopped."""


class _Outputs(ctypes.Structure):
    _fields_ = [  # the layout of board_outputs in board.c
        ("cycles", ctypes.c_uint64),
        ("drive_cycles", ctypes.c_int64),
        ("pwm_high_cycles", ctypes.c_uint64),
        ("vib_high_cycles", ctypes.c_uint64),
        ("last_drive_cycle", ctypes.c_uint64),
        ("drive_set_cycle", ctypes.c_uint64),
        ("now", ctypes.c_uint64),
        ("resets", ctypes.c_uint32),
        ("last_reset_cycle", ctypes.c_uint64),
        ("pwm", ctypes.c_uint8),
        ("dir", ctypes.c_uint8),
        ("enable", ctypes.c_uint8),
        ("vib", ctypes.c_uint8),
        ("encoder", ctypes.c_int32),
        ("rx_dropped", ctypes.c_uint32),
        ("tx_dropped", ctypes.c_uint32),
    ]


@dataclass(frozen=True)
class PinReport:
    """What the board's pins did over one slice (see ``board.c``).

    ``drive_duty`` is the signed fraction of the slice the motor driver was on (PWM high and
    enable high; positive closes); ``pwm_duty`` the fraction PB3 was high whatever the
    enable; ``vib_duty`` the vibrotactile PWM's; ``last_drive_s`` the board time the driver
    was last on (0 if never); ``drive_set_s`` the board time the firmware last changed the
    driver's setting (the duty OCR2A, the direction or the enable; 0 if never): when a
    torque it computed reached the motor; ``resets`` the watchdog resets so far.
    """

    now_s: float
    slice_s: float
    drive_duty: float
    pwm_duty: float
    vib_duty: float
    last_drive_s: float
    drive_set_s: float
    resets: int
    last_reset_s: float
    enable: bool
    direction: bool
    encoder_counts: int
    rx_dropped: int
    tx_dropped: int


def _load_shim(path: Path) -> ctypes.CDLL:
    if not path.is_file():
        raise BoardError(f"{path} is missing: build it with `make -C firmware sim`")
    lib = ctypes.CDLL(str(path))
    vp, u8p = ctypes.c_void_p, ctypes.POINTER(ctypes.c_uint8)
    lib.board_new.argtypes = [ctypes.c_char_p, ctypes.c_uint32]
    lib.board_new.restype = vp
    lib.board_free.argtypes = [vp]
    lib.board_run_until.argtypes = [vp, ctypes.c_uint64]
    lib.board_run_until.restype = ctypes.c_int
    lib.board_uart_write.argtypes = [vp, u8p, ctypes.c_uint32]
    lib.board_uart_write.restype = ctypes.c_uint32
    lib.board_uart_read.argtypes = [vp, u8p, ctypes.c_uint32]
    lib.board_uart_read.restype = ctypes.c_uint32
    lib.board_set_encoder.argtypes = [vp, ctypes.c_int32, ctypes.c_uint32]
    lib.board_set_inputs.argtypes = [vp, ctypes.c_uint8, ctypes.c_uint8]
    lib.board_take_outputs.argtypes = [vp, ctypes.POINTER(_Outputs)]
    lib.board_hang.argtypes = [vp]
    lib.board_hang.restype = ctypes.c_int
    lib.board_profile.argtypes = [vp, ctypes.c_int]
    lib.board_profile.restype = ctypes.c_int
    lib.board_profile_read.argtypes = [vp, ctypes.POINTER(ctypes.c_uint64), ctypes.c_uint32]
    lib.board_profile_read.restype = ctypes.c_uint32
    lib.board_peek.argtypes = [vp, ctypes.c_uint16]
    lib.board_peek.restype = ctypes.c_uint8
    return lib


class Board:
    """The firmware on simavr's ATmega328P, its pins reachable between slices.

    Not thread-safe: one thread runs it (``SimulatedBoard`` does).
    """

    def __init__(self, elf: str | Path = DEFAULT_ELF, *, shim: str | Path = SHIM) -> None:
        elf = Path(elf)
        if not elf.is_file():
            raise BoardError(f"{elf} is missing: build it with `make -C firmware avr`")
        self._lib = _load_shim(Path(shim))
        handle = self._lib.board_new(str(elf).encode(), F_CPU_HZ)
        if not handle:
            raise BoardError(f"simavr could not load {elf} on an atmega328p")
        self._b: int | None = handle
        self._out = _Outputs()
        self._rx = (ctypes.c_uint8 * 65536)()
        self.cycle = 0

    def close(self) -> None:
        """Free the core. Idempotent."""
        if self._b is not None:
            self._lib.board_free(self._b)
            self._b = None

    def _handle(self) -> int:
        if self._b is None:
            raise BoardError("the board is closed")
        return self._b

    def run_until(self, cycle: int) -> None:
        """Run the core until its cycle counter reaches ``cycle``."""
        state = self._lib.board_run_until(self._handle(), cycle)
        if state != 0:
            raise BoardError(f"the core stopped (simavr state {state})")
        self.cycle = max(self.cycle, cycle)

    def uart_write(self, data: bytes) -> int:
        """Queue host bytes for the UART receiver; returns how many were accepted."""
        if not data:
            return 0
        buf = (ctypes.c_uint8 * len(data)).from_buffer_copy(data)
        return int(self._lib.board_uart_write(self._handle(), buf, len(data)))

    def uart_read(self) -> bytes:
        """The bytes the firmware has sent since the last call."""
        n = self._lib.board_uart_read(self._handle(), self._rx, len(self._rx))
        return bytes(self._rx[:n])

    def set_encoder(self, counts: int, over_cycles: int) -> None:
        """Move the encoder to ``counts``, its edges spread over the next ``over_cycles``."""
        self._lib.board_set_encoder(self._handle(), counts, over_cycles)

    def set_inputs(self, *, over_current: bool, limit_switch: bool) -> None:
        """Assert (True) or release the over-current and limit-switch inputs (active low)."""
        self._lib.board_set_inputs(self._handle(), int(over_current), int(limit_switch))

    def hang(self) -> None:
        """Stop the main loop (the PC parks on a self-jump in unused flash; ISRs still run)."""
        if self._lib.board_hang(self._handle()) != 0:
            raise BoardError("the firmware fills the flash: no free word to park the PC on")

    def profile(self, on: bool = True) -> None:
        """Start (from zero) or stop the cycle profile (``firmware/sim/profile.py``)."""
        if self._lib.board_profile(self._handle(), int(on)) != 0:
            raise BoardError("no memory for the cycle profile")

    def profile_read(self) -> np.ndarray:
        """Cycles per flash word of the program counter since :meth:`profile` (uint64)."""
        out = np.zeros(16384, dtype=np.uint64)
        ptr = out.ctypes.data_as(ctypes.POINTER(ctypes.c_uint64))
        n = self._lib.board_profile_read(self._handle(), ptr, len(out))
        return out[:n]

    def peek(self, addr: int, n: int = 1) -> bytes:
        """``n`` bytes of the core's data space from ``addr`` (RAM, I/O, registers)."""
        return bytes(self._lib.board_peek(self._handle(), (addr + i) & 0xFFFF) for i in range(n))

    def take(self) -> PinReport:
        """What the pins did since the last call."""
        self._lib.board_take_outputs(self._handle(), ctypes.byref(self._out))
        o = self._out
        span = max(int(o.cycles), 1)
        return PinReport(
            now_s=o.now / F_CPU_HZ,
            slice_s=o.cycles / F_CPU_HZ,
            drive_duty=o.drive_cycles / span,
            pwm_duty=o.pwm_high_cycles / span,
            vib_duty=o.vib_high_cycles / span,
            last_drive_s=o.last_drive_cycle / F_CPU_HZ,
            drive_set_s=o.drive_set_cycle / F_CPU_HZ,
            resets=int(o.resets),
            last_reset_s=o.last_reset_cycle / F_CPU_HZ,
            enable=bool(o.enable),
            direction=bool(o.dir),
            encoder_counts=int(o.encoder),
            rx_dropped=int(o.rx_dropped),
            tx_dropped=int(o.tx_dropped),
        )


class _Pty:
    """The master side of a fresh raw pseudo-terminal; the slave stays open so that the pty
    survives the host closing and reopening it."""

    def __init__(self) -> None:
        self.master, self._slave = os.openpty()
        try:
            tty.setraw(self._slave)
            os.set_blocking(self.master, False)
            self.path = os.ttyname(self._slave)
        except OSError:
            self.close()
            raise

    def read(self) -> bytes:
        try:
            return os.read(self.master, 4096)
        except BlockingIOError:
            return b""
        except OSError as exc:
            if exc.errno == errno.EIO:
                return b""
            raise

    def write(self, data: bytes) -> int:
        try:
            return os.write(self.master, data)
        except BlockingIOError:
            return 0

    def close(self) -> None:
        for fd in (self.master, self._slave):
            with contextlib.suppress(OSError):
                os.close(fd)
        self.master = self._slave = -1


class SimulatedBoard:
    """The firmware, its plant and its pty, locked to the wall clock (see the module doc).

    Parameters
    ----------
    elf : str or Path
        The firmware (``firmware/myohand.elf``).
    params : TruePlantParams, optional
        The hand and the object (a sponge by default), as ``myohand emulate``.
    slice_us : int
        Simulated time between exchanges with the plant and the pty, µs (50..2000).
    link_path : str or Path, optional
        A symlink re-pointed at every new pty (hosts open it to survive an unplug).
    max_lag_s : float
        Furthest the board may fall behind the wall clock before it slips.
    seed : int
        Seed of the plant's encoder noise (if ``params`` has any).
    clock, sleep : callable
        Monotonic clock and sleep, s.
    """

    def __init__(
        self,
        elf: str | Path = DEFAULT_ELF,
        params: TruePlantParams | None = None,
        *,
        slice_us: int = 250,
        link_path: str | Path | None = None,
        max_lag_s: float = 0.02,
        seed: int = 0,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        if (
            isinstance(slice_us, bool)
            or not isinstance(slice_us, int)
            or not (50 <= slice_us <= 2000)
        ):
            raise ValueError(f"slice_us must be an integer in 50..2000, got {slice_us!r}")
        if not (math.isfinite(max_lag_s) and max_lag_s > 0.0):
            raise ValueError(f"max_lag_s must be > 0, got {max_lag_s!r}")
        self.params = params or TruePlantParams()
        self.board = Board(elf)
        self.slice_cycles = slice_us * F_CPU_HZ // 1_000_000
        self.slice_s = self.slice_cycles / F_CPU_HZ
        self.link_path = None if link_path is None else Path(link_path)
        self.max_lag_s = max_lag_s
        self._clock = clock
        self._sleep = sleep
        self._p = pack_plant_params(self.params)
        self._s = new_plant_state(self.params)
        self._rng = new_rng(seed)
        plant_reset(self._p, self._s, self._rng, 0.0)
        self._edges_per_rad = EDGES_PER_REV / (2.0 * math.pi)
        self._lock = threading.Lock()  # inputs and the pty, set from other threads
        self._pty: _Pty | None = None
        self._pending = b""
        self._uart_bytes_per_slice = self.slice_cycles // UART_BYTE_CYCLES + 4
        self._over_current = False
        self._limit_switch = False
        self._hang = False
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self.last: PinReport | None = None
        self._history: list[tuple[float, float, float, float, float]] = []
        self._record = False
        self._stats = {
            "slices": 0,
            "slips": 0,
            "slipped_s": 0.0,
            "lag_max_s": 0.0,
            "slip_dropped_bytes": 0,
            "rx_overflow_bytes": 0,
        }
        self._lag_sum_s = 0.0

    # -- lifecycle ------------------------------------------------------------------------

    @property
    def device_path(self) -> str | None:
        """The pty the board serves on now, None while unplugged."""
        pty = self._pty
        return None if pty is None else pty.path

    @property
    def path(self) -> str | None:
        """What a host should open: ``link_path`` if given, else ``device_path``."""
        return str(self.link_path) if self.link_path is not None else self.device_path

    def open_port(self) -> str:
        """Make the pty (re-pointing ``link_path``) if there is none; returns ``path``."""
        with self._lock:
            if self._pty is None:
                pty = _Pty()
                if self.link_path is not None:
                    tmp = self.link_path.with_name(f".{self.link_path.name}.{os.getpid()}.tmp")
                    with contextlib.suppress(FileNotFoundError):
                        tmp.unlink()
                    os.symlink(pty.path, tmp)
                    os.replace(tmp, self.link_path)
                self._pty = pty
                self._pending = b""
        path = self.path
        if path is None:
            raise BoardError("the pty did not open")
        return path

    def close_port(self) -> None:
        """Unplug: close the pty (the host's reads fail, as with a pulled cable)."""
        with self._lock:
            pty, self._pty = self._pty, None
            if pty is not None:
                pty.close()

    def reopen_port(self) -> str:
        """Plug in again: a new pty (``link_path`` re-pointed); returns ``path``."""
        self.close_port()
        return self.open_port()

    def start(self) -> str:
        """Open the pty and run the board on a thread; returns ``path``."""
        path = self.open_port()
        if self._thread is None:
            self._stop.clear()
            self._thread = threading.Thread(target=self.run, name="simulated-board", daemon=True)
            self._thread.start()
        return path

    def stop(self) -> None:
        """Stop the thread, close the pty, remove the link, free the core. Idempotent."""
        self._stop.set()
        thread, self._thread = self._thread, None
        if thread is not None:
            thread.join(timeout=5.0)
        self.close_port()
        if self.link_path is not None:
            with contextlib.suppress(OSError):
                self.link_path.unlink()
        if thread is not None and thread.is_alive():
            log.warning("the board's thread did not stop in 5 s; its core is left allocated")
            return
        self.board.close()

    def __enter__(self) -> SimulatedBoard:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # -- inputs (any thread; applied at the next slice) -----------------------------------

    def set_faults(self, *, over_current: bool = False, limit_switch: bool = False) -> None:
        """Drive the over-current comparator and limit-switch inputs."""
        with self._lock:
            self._over_current = over_current
            self._limit_switch = limit_switch

    def hang(self) -> None:
        """Hang the firmware's main loop at the next slice (see :meth:`Board.hang`)."""
        with self._lock:
            self._hang = True

    def record(self, on: bool = True) -> None:
        """Start (clearing it) or stop recording the per-slice history (:meth:`history`)."""
        with self._lock:
            if on:
                self._history = []
            self._record = on

    def history(self) -> np.ndarray:
        """Recorded slices: columns board time s, drive duty, theta rad, grip N·mm, vib duty.

        The grip is the object's reaction on the finger (minus the external torque).
        """
        with self._lock:
            return np.array(self._history, dtype=float).reshape(-1, 5)

    # -- the loop -------------------------------------------------------------------------

    @property
    def theta_rad(self) -> float:
        """The true finger angle now."""
        return float(self._s[S_THETA])

    @property
    def grip_nmm(self) -> float:
        """The true grip: the object's (and stops') reaction on the finger, N·mm, >= 0 closing."""
        return float(-self._s[S_XI])

    @property
    def board_time_s(self) -> float:
        """Simulated time since the board was powered."""
        return self.board.cycle / F_CPU_HZ

    def step(self) -> PinReport:
        """One slice (steps 1–6 of the module doc), not paced. Runs on the board's thread."""
        b = self.board
        with self._lock:
            pty = self._pty
            if pty is not None:
                self._pending += pty.read()
                if len(self._pending) > MAX_PENDING_BYTES:  # a flood: a real UART loses it too
                    self._stats["rx_overflow_bytes"] += len(self._pending) - MAX_PENDING_BYTES
                    self._pending = self._pending[-MAX_PENDING_BYTES:]
            if self._pending:
                # No more than the UART can take in this slice: the backlog stays here, where
                # a slip can drop it (below), not in the shim's queue.
                n = b.uart_write(self._pending[: self._uart_bytes_per_slice])
                self._pending = self._pending[n:]
            b.set_inputs(over_current=self._over_current, limit_switch=self._limit_switch)
            if self._hang:
                self._hang = False
                b.hang()
        b.run_until(b.cycle + self.slice_cycles)
        pins = b.take()
        torque = pins.drive_duty * FULL_DUTY_TORQUE_NMM
        plant_advance(self._p, self._s, self._rng, torque, pins.slice_s)
        # The edges run over the next slice to where the plant will be at its end if the
        # torque stays as it was over this one (a copy of the state and of the noise's random
        # state, so the prediction draws the noise the plant will), so the pins show the angle
        # as it moves; aiming at the angle *now* made them trail the plant by a slice, 250 us
        # of sensor delay a real encoder does not have. A torque change within the next slice
        # is caught up by the slice after it (the pins stay within 2 edges of the plant).
        ahead, ahead_rng = self._s.copy(), self._rng.copy()
        plant_advance(self._p, ahead, ahead_rng, torque, self.slice_s)
        counts = round(float(ahead[S_MEAS]) * self._edges_per_rad)
        b.set_encoder(counts, self.slice_cycles)
        out = b.uart_read()
        with self._lock:
            if out and self._pty is not None:
                self._pty.write(out)  # a host not reading loses bytes, as on a real UART
            if self._record:
                self._history.append(
                    (pins.now_s, pins.drive_duty, self.theta_rad, self.grip_nmm, pins.vib_duty)
                )
        self.last = pins
        return pins

    def run(self, stop: threading.Event | None = None) -> None:
        """Run slices locked to the wall clock until ``stop`` (or :meth:`stop`) is set."""
        stop_event = stop or self._stop
        t0 = self._clock() - self.board_time_s
        while not (stop_event.is_set() or self._stop.is_set()):
            self.step()
            ahead_s = (t0 + self.board_time_s) - self._clock()
            if ahead_s > 0.0:
                self._sleep(ahead_s)
            else:
                lag_s = -ahead_s
                self._lag_sum_s += lag_s
                self._stats["lag_max_s"] = max(self._stats["lag_max_s"], lag_s)
                if lag_s > self.max_lag_s:
                    self._stats["slips"] += 1
                    self._stats["slipped_s"] += lag_s
                    t0 += lag_s
                    self._drop_backlog()
            self._stats["slices"] += 1

    def _drop_backlog(self) -> None:
        """At a slip, the host's bytes that arrived during the skipped wall time never reach
        the firmware (they would have been received in board time that does not exist): keep
        the newest ``SLIP_KEEP_BYTES`` (the parser resyncs on them), drop the rest, count it.
        Without this a board that fell behind would act on ever older commands."""
        with self._lock:
            if self._pty is not None:
                for _ in range(64):  # bounded: the pty holds a few KiB
                    data = self._pty.read()
                    if not data:
                        break
                    self._pending += data
            drop = max(len(self._pending) - SLIP_KEEP_BYTES, 0)
            self._pending = self._pending[drop:]
        self._stats["slip_dropped_bytes"] += drop

    def stats(self) -> dict[str, float]:
        """Slices run, lag behind the wall clock (mean over all slices, max), slips."""
        n = max(int(self._stats["slices"]), 1)
        return {
            **self._stats,
            "board_time_s": self.board_time_s,
            "lag_mean_s": self._lag_sum_s / n,
            "resets": float(self.last.resets if self.last else 0),
        }
