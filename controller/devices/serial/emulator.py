"""The hand's firmware, emulated: a simulated hand behind the serial protocol at 1 kHz.

Per tick (``1 / rate_hz``): read the host's bytes and act on its frames, run the torque
watchdog, apply the last torque command (zero when disabled or faulted, clipped to the
limit), advance the plant one tick, send the ENCODER frame. The plant is a
:class:`controller.devices.simulated.SimulatedHand` (the same plant and
object models the console simulates).

The byte stream is a pseudo-terminal (``Emulator.open_pty``: the host opens the printed
``/dev/pts/N``, or the symlink ``link_path`` the emulator re-points each time it makes a
new pty) or an existing serial device (``Emulator(port=...)``).

Fault injection (any thread, applied at the next tick): :meth:`inject_garbage`,
:meth:`corrupt_crc`, :meth:`split_frames`, :meth:`pause` / :meth:`resume`,
:meth:`set_faults`, :meth:`close_port` / :meth:`reopen_port`.
"""

from __future__ import annotations

import contextlib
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
from typing import Protocol

import serial

from controller.devices.serial.protocol import (
    MESSAGE_TYPES,
    PROTOCOL_VERSION,
    Ack,
    AckResult,
    Config,
    Enable,
    Encoder,
    FaultFlags,
    FrameParser,
    Heartbeat,
    Hello,
    HelloReply,
    MsgType,
    Pong,
    ProtocolError,
    StatusFlags,
    Torque,
    decode_message,
    require_int,
    torque_from_wire,
    torque_to_wire,
)
from controller.devices.simulated import SimulatedHand

log = logging.getLogger(__name__)

FIRMWARE_VERSION = (0, 1, 0)
"""Version the emulator reports as its firmware."""
_MAX_CATCH_UP_S = 0.05
"""Later than this behind schedule, the emulator skips ahead instead of bursting ticks."""


@dataclass(frozen=True)
class EmulatorSettings:
    """Firmware parameters of the emulated hand.

    Parameters
    ----------
    tick_rate_hz : int
        Control tick and plant step rate, Hz (1000).
    counts_per_rev : int
        Encoder resolution reported in HELLO_REPLY, counts per revolution of theta.
    watchdog_ms : int
        Initial torque watchdog, ms (CONFIG may change it).
    torque_limit_nmm : float
        Hardware torque limit, N·mm; CONFIG may lower it, never raise it.
    feedback_levels : int
        Number of vibrotactile levels (level 0 is off).
    """

    tick_rate_hz: int = 1000
    counts_per_rev: int = 65536
    watchdog_ms: int = 100
    torque_limit_nmm: float = 600.0
    feedback_levels: int = 4

    def __post_init__(self) -> None:
        require_int("tick_rate_hz", self.tick_rate_hz, 1, 10_000)
        require_int("counts_per_rev", self.counts_per_rev, 1, 2**32 - 1)
        require_int("watchdog_ms", self.watchdog_ms, 10, 5000)
        require_int("feedback_levels", self.feedback_levels, 1, 255)
        limit = self.torque_limit_nmm
        if not (isinstance(limit, int | float) and math.isfinite(limit) and 0 < limit < 2e6):
            raise ValueError(f"torque_limit_nmm must be in (0, 2e6), got {limit!r}")


class _Transport(Protocol):
    path: str

    def fileno(self) -> int: ...

    def read(self) -> bytes: ...

    def write(self, data: bytes) -> int: ...

    def close(self) -> None: ...


class _PtyTransport:
    """The master side of a fresh pseudo-terminal; the slave stays open so that the pty
    survives the host closing and reopening it."""

    def __init__(self) -> None:
        self._master, self._slave = os.openpty()
        try:
            # Raw mode: no echo, no line editing, 8-bit clean, before any host opens it.
            tty.setraw(self._slave)
            os.set_blocking(self._master, False)
            self.path = os.ttyname(self._slave)
        except OSError:
            self.close()
            raise

    def fileno(self) -> int:
        return self._master

    def read(self) -> bytes:
        try:
            return os.read(self._master, 4096)
        except BlockingIOError:
            return b""
        except OSError as exc:
            if exc.errno == errno.EIO:  # no slave open: nothing to read
                return b""
            raise

    def write(self, data: bytes) -> int:
        try:
            return os.write(self._master, data)
        except BlockingIOError:
            return 0  # the host is not reading and the pty buffer is full

    def close(self) -> None:
        for fd in (self._master, self._slave):
            with contextlib.suppress(OSError):
                os.close(fd)
        self._master = self._slave = -1


class _SerialTransport:
    """An existing serial device (or pyserial URL), non-blocking."""

    def __init__(self, port: str, baudrate: int) -> None:
        self.path = port
        self._port = serial.serial_for_url(port, baudrate=baudrate, timeout=0, write_timeout=0)

    def fileno(self) -> int:
        return int(self._port.fileno())

    def read(self) -> bytes:
        return bytes(self._port.read(4096))

    def write(self, data: bytes) -> int:
        n = self._port.write(data)
        return len(data) if n is None else int(n)

    def close(self) -> None:
        self._port.close()


class Emulator:
    """The emulated hand firmware; ``start``/``stop`` run it on a thread, ``run`` in the caller.

    Parameters
    ----------
    hand : SimulatedHand, optional
        The plant (stepped one tick per emulated firmware tick); a default one (sponge) at
        the tick rate when omitted.
    settings : EmulatorSettings, optional
        Firmware parameters.
    port : str, optional
        An existing serial device to serve on instead of a new pseudo-terminal.
    baudrate : int
        Baud rate of ``port``.
    link_path : str or Path, optional
        A symlink re-pointed at every new pty (hosts open this path to survive a reopen).
    clock, sleep : callable
        Monotonic clock and sleep in s (injected for tests).
    """

    def __init__(
        self,
        hand: SimulatedHand | None = None,
        *,
        settings: EmulatorSettings | None = None,
        port: str | None = None,
        baudrate: int = 1_000_000,
        link_path: str | Path | None = None,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        self.settings = settings or EmulatorSettings()
        self.dt_s = 1.0 / self.settings.tick_rate_hz
        if hand is None:
            hand = SimulatedHand(dt_s=self.dt_s)
        self.hand = hand
        self._port_name = port
        self._baudrate = baudrate
        self.link_path = None if link_path is None else Path(link_path)
        self._clock = clock
        self._sleep = sleep
        self._counts_per_rad = self.settings.counts_per_rev / (2.0 * math.pi)
        self._io_lock = threading.Lock()
        self._inject_lock = threading.Lock()
        self._transport: _Transport | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._parser = FrameParser()
        self._t0_s = clock()
        # Firmware state.
        self._enabled = False
        self._status_latch = 0
        self._faults = 0
        self._torque_cmd_mnmm = 0
        self._applied_mnmm = 0
        self._level = 0
        self._cmd_seq = 0
        self._last_torque_rx_s = -math.inf
        self._watchdog_s = self.settings.watchdog_ms / 1000.0
        self._limit_mnmm = torque_to_wire(self.settings.torque_limit_nmm)
        self._decimation = 1
        self._since_frame = 0
        self._tx_seq = 0
        self._ticks = 0
        # Fault injection.
        self._garbage = bytearray()
        self._corrupt = 0
        self._split = 0
        self._split_rest = b""
        self._paused = False
        # Statistics.
        self._counters = dict.fromkeys(
            (
                "ticks",
                "overruns",
                "frames_tx",
                "frames_rx",
                "bad_payloads",
                "tx_dropped_bytes",
                "watchdog_trips",
                "hellos",
                "port_reopens",
            ),
            0,
        )
        self._late_n = 0
        self._late_mean_s = 0.0
        self._late_m2 = 0.0
        self._late_max_s = 0.0

    # -- lifecycle ------------------------------------------------------------------------

    @property
    def device_path(self) -> str | None:
        """The device the emulator serves on now (``/dev/pts/N``), None while closed."""
        transport = self._transport
        return None if transport is None else transport.path

    @property
    def path(self) -> str | None:
        """What a host should open: ``link_path`` if given, else ``device_path``."""
        return str(self.link_path) if self.link_path is not None else self.device_path

    def fileno(self) -> int:
        """The descriptor the emulator reads the host's bytes from (``select``); -1 if closed."""
        transport = self._transport
        return -1 if transport is None else transport.fileno()

    def open_port(self) -> str:
        """Open the pty (or the device) if not open; returns ``path``."""
        with self._io_lock:
            if self._transport is None:
                self._transport = self._make_transport()
                self._parser.reset()
        path = self.path
        if path is None:
            raise RuntimeError("emulator port did not open")
        return path

    def start(self) -> str:
        """Open the port and run the firmware loop on a thread; returns ``path``."""
        path = self.open_port()
        if self._thread is None:
            self._stop.clear()
            self._thread = threading.Thread(target=self.run, name="hand-emulator", daemon=True)
            self._thread.start()
        return path

    def stop(self) -> None:
        """Stop the loop, close the port and remove the symlink. Idempotent."""
        self._stop.set()
        thread, self._thread = self._thread, None
        if thread is not None:
            thread.join(timeout=2.0)
        self.close_port()
        if self.link_path is not None:
            with contextlib.suppress(OSError):
                self.link_path.unlink()

    def __enter__(self) -> Emulator:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def run(self, stop: threading.Event | None = None) -> None:
        """Run ticks on absolute deadlines until ``stop`` (or :meth:`stop`) is set."""
        stop_event = stop or self._stop
        next_s = self._clock()
        while not (stop_event.is_set() or self._stop.is_set()):
            now = self._clock()
            late_s = now - next_s
            self._record_lateness(late_s)
            self.tick(now)
            next_s += self.dt_s
            delay_s = next_s - self._clock()
            if delay_s > 0:
                self._sleep(delay_s)
            elif delay_s < -_MAX_CATCH_UP_S:
                self._counters["overruns"] += 1
                next_s = self._clock()

    # -- the firmware tick ----------------------------------------------------------------

    def tick(self, now_s: float | None = None) -> None:
        """One firmware tick at time ``now_s`` (the clock's now by default)."""
        now = self._clock() if now_s is None else now_s
        timestamp_us = round((now - self._t0_s) * 1e6) & 0xFFFFFFFF
        with self._io_lock:
            transport = self._transport
            if transport is not None:
                try:
                    data = transport.read()
                except OSError as exc:
                    log.warning("emulator port %s failed: %s", transport.path, exc)
                    data = b""
                for frame in self._parser.feed(data):
                    self._counters["frames_rx"] += 1
                    try:
                        msg = decode_message(frame)
                    except ProtocolError:
                        self._counters["bad_payloads"] += 1
                        if frame.type < 0x80:
                            known = frame.type in MESSAGE_TYPES
                            result = AckResult.BAD_PAYLOAD if known else AckResult.UNKNOWN_TYPE
                            self._send(Ack(frame.type, frame.seq, result).encode)
                        continue
                    self._handle(msg, frame.seq, now, timestamp_us)
        if self._enabled and now - self._last_torque_rx_s > self._watchdog_s:
            self._counters["watchdog_trips"] += 1
            self._status_latch |= StatusFlags.WATCHDOG
            self._disable()
            log.info("emulator: torque watchdog tripped")
        if self._faults and self._enabled:
            self._disable()
        command = self._torque_cmd_mnmm if self._enabled else 0
        applied = min(max(command, -self._limit_mnmm), self._limit_mnmm)
        status = self._status_latch
        if applied != command:
            status |= StatusFlags.SATURATED
        if self._enabled:
            status |= StatusFlags.ENABLED
        self._applied_mnmm = applied
        self.hand.write(torque_from_wire(applied), self._level if self._enabled else 0)
        self.hand.step()  # the physics under the emulated firmware: one tick, this torque
        reading = self.hand.peek()
        counts = round(reading.theta_rad * self._counts_per_rad)
        self._ticks += 1
        self._counters["ticks"] += 1
        self._since_frame += 1
        if self._since_frame >= self._decimation:
            self._since_frame = 0
            encoder = Encoder(timestamp_us, counts, applied, status, self._faults, self._cmd_seq)
            with self._io_lock:
                self._send(encoder.encode, encoder=True)

    def _handle(self, msg: object, seq: int, now: float, timestamp_us: int) -> None:
        if isinstance(msg, Torque):
            self._torque_cmd_mnmm = msg.torque_mnmm
            self._level = min(msg.feedback_level, self.settings.feedback_levels - 1)
            self._cmd_seq = seq
            self._last_torque_rx_s = now
        elif isinstance(msg, Heartbeat):
            self._send(Pong(msg.nonce, timestamp_us).encode)
        elif isinstance(msg, Hello):
            # A new session starts in the safe state, whatever the old one was doing.
            self._counters["hellos"] += 1
            self._disable()
            self._status_latch = 0
            self._send(
                HelloReply(
                    PROTOCOL_VERSION,
                    *FIRMWARE_VERSION,
                    self.settings.counts_per_rev,
                    self.settings.tick_rate_hz // self._decimation,
                    round(self._watchdog_s * 1000),
                    self._limit_mnmm,
                    self.settings.feedback_levels,
                ).encode
            )
        elif isinstance(msg, Enable):
            result = AckResult.OK
            if msg.enable and self._faults:
                result = AckResult.REFUSED
            elif msg.enable:
                self._enabled = True
                self._status_latch &= ~StatusFlags.WATCHDOG
                self._last_torque_rx_s = now
            else:
                self._disable()
            self._send(Ack(MsgType.ENABLE, seq, result).encode)
        elif isinstance(msg, Config):
            hardware_mnmm = torque_to_wire(self.settings.torque_limit_nmm)
            ok = (
                1 <= msg.rate_hz <= self.settings.tick_rate_hz
                and 10 <= msg.watchdog_ms <= 5000
                and 0 < msg.torque_limit_mnmm <= hardware_mnmm
            )
            if ok:
                # Round half up in integers, as the C firmware does.
                tick_hz = self.settings.tick_rate_hz
                self._decimation = max(1, (tick_hz + msg.rate_hz // 2) // msg.rate_hz)
                self._watchdog_s = msg.watchdog_ms / 1000.0
                self._limit_mnmm = msg.torque_limit_mnmm
            self._send(Ack(MsgType.CONFIG, seq, AckResult.OK if ok else AckResult.REFUSED).encode)
        else:
            # A hand-to-host type arriving here (an echo, a crossed cable): ignore it.
            self._counters["bad_payloads"] += 1

    def _disable(self) -> None:
        self._enabled = False
        self._torque_cmd_mnmm = 0

    def _send(self, encode: Callable[[int], bytes], *, encoder: bool = False) -> None:
        """Encode with the next sequence number and write (call with ``_io_lock`` held)."""
        transport = self._transport
        frame = encode(self._tx_seq)
        self._tx_seq = (self._tx_seq + 1) & 0xFF
        if transport is None or self._paused:
            return
        with self._inject_lock:
            out = self._split_rest + bytes(self._garbage)
            self._split_rest = b""
            self._garbage.clear()
            if encoder and self._corrupt:
                self._corrupt -= 1
                frame = frame[:-1] + bytes((frame[-1] ^ 0xFF,))
            if encoder and self._split:
                self._split -= 1
                half = len(frame) // 2
                frame, self._split_rest = frame[:half], frame[half:]
        out += frame
        try:
            written = transport.write(out)
        except OSError as exc:
            log.debug("emulator write to %s failed: %s", transport.path, exc)
            written = 0
        if written < len(out):
            self._counters["tx_dropped_bytes"] += len(out) - written
        else:
            self._counters["frames_tx"] += 1

    def _record_lateness(self, late_s: float) -> None:
        # Welford's running statistics of how late each tick starts (the tick jitter).
        self._late_n += 1
        delta = late_s - self._late_mean_s
        self._late_mean_s += delta / self._late_n
        self._late_m2 += delta * (late_s - self._late_mean_s)
        self._late_max_s = max(self._late_max_s, late_s)

    # -- transports -----------------------------------------------------------------------

    def _make_transport(self) -> _Transport:
        if self._port_name is not None:
            return _SerialTransport(self._port_name, self._baudrate)
        transport = _PtyTransport()
        if self.link_path is not None:
            # Atomic re-point: a host opening the link never sees it missing or half-made.
            tmp = self.link_path.with_name(f".{self.link_path.name}.{os.getpid()}.tmp")
            with contextlib.suppress(FileNotFoundError):
                tmp.unlink()
            os.symlink(transport.path, tmp)
            os.replace(tmp, self.link_path)
        return transport

    # -- fault injection ------------------------------------------------------------------

    def inject_garbage(self, data: bytes) -> None:
        """Write ``data`` into the stream before the next frame."""
        with self._inject_lock:
            self._garbage += data

    def corrupt_crc(self, n_frames: int = 1) -> None:
        """Flip the CRC of the next ``n_frames`` ENCODER frames."""
        with self._inject_lock:
            self._corrupt += n_frames

    def split_frames(self, n_frames: int = 1) -> None:
        """Send the next ``n_frames`` ENCODER frames in two halves, one tick apart."""
        with self._inject_lock:
            self._split += n_frames

    def pause(self) -> None:
        """Stop sending anything (the plant and the watchdog keep running)."""
        self._paused = True

    def resume(self) -> None:
        self._paused = False

    @property
    def paused(self) -> bool:
        return self._paused

    def set_faults(self, faults: int | FaultFlags) -> None:
        """Raise hardware fault bits (0 clears them); any fault disables the driver."""
        self._faults = int(faults) & 0xFF

    def close_port(self) -> None:
        """Close the pty (it vanishes, as an unplugged cable). Idempotent."""
        with self._io_lock:
            transport, self._transport = self._transport, None
            if transport is not None:
                transport.close()

    def reopen_port(self) -> str:
        """Make a new pty (re-pointing ``link_path``); returns ``path``."""
        self.close_port()
        self._counters["port_reopens"] += 1
        return self.open_port()

    # -- observation ----------------------------------------------------------------------

    @property
    def enabled(self) -> bool:
        return self._enabled

    @property
    def applied_torque_nmm(self) -> float:
        """Torque applied in the last tick, N·mm."""
        return torque_from_wire(self._applied_mnmm)

    @property
    def feedback_level(self) -> int:
        """The vibrotactile level the host last sent (0 while disabled)."""
        return self._level if self._enabled else 0

    def stats(self) -> dict[str, object]:
        """Tick and link counters, and the tick lateness (jitter) in microseconds."""
        n = self._late_n
        return {
            "path": self.path,
            "device": self.device_path,
            "enabled": self._enabled,
            "faults": self._faults,
            "paused": self._paused,
            "applied_torque_nmm": self.applied_torque_nmm,
            **self._counters,
            **{f"parser_{key}": value for key, value in self._parser.stats().items()},
            "late_mean_us": self._late_mean_s * 1e6 if n else math.nan,
            "late_std_us": math.sqrt(self._late_m2 / n) * 1e6 if n > 1 else math.nan,
            "late_max_us": self._late_max_s * 1e6 if n else math.nan,
        }
