"""``SerialHand``: the real hand over a serial link (pyserial), protocol in ``protocol.py``.

One link thread owns the port: it opens it, does the HELLO handshake, reads and parses
frames, keeps the newest encoder reading, sends heartbeats, notices a silent link and
reconnects with back-off. The control thread only calls ``read`` (returns the newest
reading) and ``write`` (one small frame, short write timeout); neither blocks on the link
nor raises.

Safe state: the hand itself zeroes the torque and disables the driver when TORQUE frames
stop for its watchdog time, and on every HELLO. The host sends nothing but the handshake
while the link is down, so a lost link always leaves the motor unpowered; after a
successful re-handshake the driver stays disabled until the host's next ``write`` (or, if
the host called ``disable``, until ``enable``). ``open`` leaves the driver enabled.
While the host has not written for ``idle_s`` (the loop not started yet, or stalled), the
link thread commands zero torque with each heartbeat: the motor stops pushing but the
hand's watchdog stays quiet; only a dead host process lets the watchdog trip.
"""

from __future__ import annotations

import logging
import math
import os
import select
import struct
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from enum import StrEnum
from urllib.parse import parse_qs, urlsplit

import serial

from controller.devices.base import HandReading, HandStatus
from controller.devices.serial.protocol import (
    PROTOCOL_VERSION,
    Ack,
    AckResult,
    Config,
    Enable,
    Encoder,
    Frame,
    FrameParser,
    Heartbeat,
    Hello,
    HelloReply,
    MsgType,
    Pong,
    ProtocolError,
    StatusFlags,
    Torque,
    crc16_ccitt_false,
    decode_message,
    fault_names,
    require_int,
    torque_to_wire,
)

log = logging.getLogger(__name__)

_HELLO_RETRY_S = 0.1
_ENABLE_RETRY_S = 0.05
_LINK_POLL_S = 0.005
_DRAIN_WAIT_S = 0.002
"""Longest ``read`` waits for the link thread to let go of the port (stale readings only)."""
_READ_TIMEOUT_S = 0.005
_TORQUE_FRAME = struct.Struct("<2sBBBiB")
_TORQUE_FRAME_SIZE = _TORQUE_FRAME.size + 2


class SerialHandError(ConnectionError):
    """The port cannot be opened or the hand does not answer the handshake (names the port)."""


class LinkState(StrEnum):
    """State of the link thread."""

    CLOSED = "closed"
    CONNECTED = "connected"
    LOST = "lost"
    """Port open but no frames within ``link_timeout_s``: re-handshaking."""
    RECONNECTING = "reconnecting"
    """Port gone: retrying to open it with back-off."""


@dataclass(frozen=True)
class SerialHandSettings:
    """Timing and limits of a ``SerialHand``; validated when built.

    Parameters
    ----------
    baudrate : int
        Line rate, baud (1 kHz encoder frames need at least 460800).
    handshake_timeout_s : float
        How long ``open`` waits for HELLO_REPLY and the ACKs, s.
    link_timeout_s : float
        No frame from the hand for longer than this means the link is lost, s.
    write_timeout_s : float
        Serial write timeout on the control thread, s.
    heartbeat_s : float
        Period of HEARTBEAT probes (round-trip time), s.
    rate_hz : int
        Encoder frame rate asked of the hand, Hz.
    watchdog_ms : int
        The hand's torque watchdog, ms.
    torque_limit_nmm : float or None
        Torque limit configured into the hand, N·mm; None keeps the hand's own.
    reconnect_min_s, reconnect_max_s : float
        Back-off bounds between attempts to reopen a vanished port, s.
    idle_s : float
        With no ``write`` for this long, the link thread commands zero torque (with each
        heartbeat) instead of letting the hand's watchdog trip, s.
    """

    baudrate: int = 1_000_000
    handshake_timeout_s: float = 0.5
    link_timeout_s: float = 0.05
    write_timeout_s: float = 0.002
    heartbeat_s: float = 0.02
    rate_hz: int = 1000
    watchdog_ms: int = 100
    torque_limit_nmm: float | None = None
    reconnect_min_s: float = 0.1
    reconnect_max_s: float = 2.0
    idle_s: float = 0.05

    def __post_init__(self) -> None:
        positive = (
            "handshake_timeout_s",
            "link_timeout_s",
            "write_timeout_s",
            "heartbeat_s",
            "reconnect_min_s",
            "reconnect_max_s",
            "idle_s",
        )
        for name in positive:
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
        require_int("baudrate", self.baudrate, 1, 100_000_000)
        require_int("rate_hz", self.rate_hz, 1, 10_000)
        require_int("watchdog_ms", self.watchdog_ms, 10, 5000)
        limit = self.torque_limit_nmm
        if limit is not None and not (math.isfinite(limit) and 0 < limit < 2_000_000):
            raise ValueError(f"torque_limit_nmm must be in (0, 2e6) or None, got {limit!r}")
        if self.reconnect_max_s < self.reconnect_min_s:
            raise ValueError("reconnect_max_s must be >= reconnect_min_s")


def parse_port(url_or_port: str) -> tuple[str, dict[str, str]]:
    """Split ``serial:///dev/pts/3?baudrate=115200`` into the pyserial port and options.

    A plain path (``/dev/ttyUSB0``, ``COM3``) and pyserial URLs (``loop://``,
    ``socket://host:port``, ``rfc2217://...``) pass through unchanged.

    Raises
    ------
    ValueError
        An empty port, or an option other than ``baudrate``.
    """
    if not isinstance(url_or_port, str) or not url_or_port.strip():
        raise ValueError("port must be a non-empty string such as serial:///dev/ttyUSB0")
    if not url_or_port.startswith("serial://"):
        return url_or_port, {}
    parts = urlsplit(url_or_port)
    port = parts.netloc + parts.path
    if not port:
        raise ValueError(f"no device in {url_or_port!r} (expected serial:///dev/ttyUSB0)")
    options = {key: values[-1] for key, values in parse_qs(parts.query).items()}
    unknown = set(options) - {"baudrate"}
    if unknown:
        raise ValueError(f"unknown option(s) {sorted(unknown)} in {url_or_port!r}")
    return port, options


class SerialHand:
    """The hand behind a serial port (``Hand`` protocol, ``kind = "serial"``).

    Parameters
    ----------
    url_or_port : str
        ``serial:///dev/pts/3``, ``/dev/pts/3`` or a pyserial URL (``loop://``,
        ``socket://127.0.0.1:7000``). ``serial://...?baudrate=N`` overrides ``baudrate``.
    baudrate : int
        Line rate, baud.
    timeout_s : float
        Handshake timeout of ``open``, s.
    settings : SerialHandSettings, optional
        The other timings and limits (``baudrate``/``timeout_s`` override its fields).
    clock : callable
        Monotonic clock in s (injected for tests).
    """

    kind = "serial"

    def __init__(
        self,
        url_or_port: str,
        *,
        baudrate: int = 1_000_000,
        timeout_s: float = 0.5,
        settings: SerialHandSettings | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        port, options = parse_port(url_or_port)
        if "baudrate" in options:
            try:
                baudrate = int(options["baudrate"])
            except ValueError:
                raise ValueError(f"baudrate in {url_or_port!r} must be an integer") from None
        base = settings or SerialHandSettings()
        self.settings = SerialHandSettings(
            **{**base.__dict__, "baudrate": baudrate, "handshake_timeout_s": timeout_s}
        )
        self.port_name = port
        self._clock = clock
        self._parser = FrameParser()
        self._tx_lock = threading.Lock()
        self._rx_lock = threading.Lock()
        self._port: serial.SerialBase | None = None
        self._fd: int | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._state = LinkState.CLOSED
        self._tx_seq = 0
        self._torque_buf = bytearray(_TORQUE_FRAME_SIZE)
        self._tx_time_s = [math.nan] * 256
        self._hello: HelloReply | None = None
        self._counts_per_rad = 1.0
        self._acks: dict[tuple[int, int], int] = {}
        self._hand_enabled = False
        self._host_enabled = False
        self._last_enable_tx_s = -math.inf
        self._enable_since_s = math.nan
        self._last_write_s = -math.inf
        self._last_rx_s = -math.inf
        self._reading = HandReading(theta_rad=0.0, status=HandStatus.DISCONNECTED)
        self._theta_rad = 0.0
        self._faults: tuple[str, ...] = ()
        self._rx_seq = -1
        self._last_cmd_seq = -1
        self._last_ts_us = -1
        self._heartbeat_nonce = -1
        self._heartbeat_tx_s = math.nan
        self._next_heartbeat_s = 0.0
        self._counters = dict.fromkeys(
            (
                "frames_rx",
                "frames_tx",
                "bad_payloads",
                "lost_frames",
                "timeouts",
                "port_errors",
                "reconnects",
                "handshakes",
                "tx_errors",
                "tx_dropped",
                "tx_partial",
                "bad_commands",
                "hand_watchdog_trips",
                "enable_requests",
                "idle_zero_frames",
            ),
            0,
        )
        self._rtt_ms = math.nan
        self._latency_ms = math.nan
        self._latency_ms_max = 0.0
        self._latency_ms_mean = 0.0
        self._rx_gap_max_s = 0.0
        self._latency_n = 0
        self._interval_n = 0
        self._interval_mean_us = 0.0
        self._interval_m2 = 0.0
        self._interval_max_us = 0

    # -- lifecycle ------------------------------------------------------------------------

    def open(self) -> None:
        """Open the port, shake hands and start the link thread (no-op if already open).

        Raises
        ------
        SerialHandError
            The port cannot be opened, or the hand does not answer (message names the port),
            or it speaks another protocol version, or refuses the configuration.
        """
        if self._thread is not None:
            return
        self._stop.clear()
        try:
            self._open_port()
        except (serial.SerialException, OSError, ValueError) as exc:
            raise SerialHandError(f"cannot open serial port {self.port_name}: {exc}") from exc
        try:
            self._handshake(strict=True)
        except (serial.SerialException, OSError) as exc:
            self._close_port()
            raise SerialHandError(f"serial port {self.port_name} failed: {exc}") from exc
        except SerialHandError:
            self._close_port()
            raise
        self._thread = threading.Thread(
            target=self._run, name=f"serial-hand {self.port_name}", daemon=True
        )
        self._thread.start()

    def close(self) -> None:
        """Disable the hand (best effort), stop the link thread and close the port. Idempotent."""
        thread, self._thread = self._thread, None
        self._stop.set()
        if thread is not None:
            thread.join(timeout=2.0)
            if thread.is_alive():
                log.warning("serial hand link thread on %s did not stop", self.port_name)
        self._send_safe_state()
        self._close_port()
        self._state = LinkState.CLOSED

    def __enter__(self) -> SerialHand:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- hot path -------------------------------------------------------------------------

    def read(self) -> HandReading:
        """The newest encoder reading; DISCONNECTED when the link is down or silent.

        Runs on the control thread; never blocks, never raises. It first drains the port
        without waiting, so the reading is the newest frame the OS holds.
        """
        if self._state is LinkState.CONNECTED:
            self._drain_nowait()
        now = self._clock()
        if self._state is LinkState.CONNECTED and (
            now - self._last_rx_s <= self.settings.link_timeout_s
        ):
            reading = self._reading
            if reading.status is HandStatus.FAULT:
                return reading
            if not self._host_enabled:
                if reading.status is HandStatus.OK:
                    return HandReading(
                        reading.theta_rad, math.nan, HandStatus.DISABLED, reading.faults
                    )
                return reading
            if reading.status is HandStatus.DISABLED:
                self._maybe_reenable(now)
                if now - self._enable_since_s <= self.settings.link_timeout_s:
                    # Re-enabling (after open, a handshake or the hand's watchdog): the
                    # hand has not answered yet; it reads DISABLED if it does not in time.
                    return HandReading(reading.theta_rad, math.nan, HandStatus.OK, reading.faults)
            return reading
        return HandReading(
            theta_rad=self._theta_rad,
            status=HandStatus.DISCONNECTED,
            faults=("link_lost",),
        )

    def write(self, torque_nmm: float, feedback_level: int) -> None:
        """Send a torque command (N·mm) and the vibrotactile level.

        Runs on the control thread: one 12-byte frame with a short write timeout; dropped
        (and counted) while the link is down or after ``disable``. A NaN torque is sent as
        zero. If the hand turned itself off (its watchdog, a re-handshake) while the host
        still wants it enabled, ENABLE is re-sent (at most every 50 ms). Never raises.
        """
        try:
            torque_mnmm = torque_to_wire(torque_nmm)
        except (TypeError, ValueError):
            self._counters["bad_commands"] += 1
            torque_mnmm = 0
        if self._state is not LinkState.CONNECTED or not self._host_enabled:
            self._counters["tx_dropped"] += 1
            return
        levels = self._hello.feedback_levels if self._hello is not None else 1
        try:
            level = min(max(int(feedback_level), 0), max(levels - 1, 0))
        except (TypeError, ValueError, OverflowError):
            self._counters["bad_commands"] += 1
            level = 0
        now = self._clock()
        self._last_write_s = now
        if not self._hand_enabled:
            self._maybe_reenable(now)
        with self._tx_lock:
            seq = self._tx_seq
            buf = self._torque_buf
            _TORQUE_FRAME.pack_into(buf, 0, b"\xa5\x5a", 5, MsgType.TORQUE, seq, torque_mnmm, level)
            struct.pack_into("<H", buf, _TORQUE_FRAME.size, crc16_ccitt_false(buf[2:-2]))
            if self._write_locked(buf):
                self._tx_time_s[seq] = now

    def disable(self) -> None:
        """Zero torque and driver off until :meth:`enable` (or a new ``open``).

        Hot path, idempotent, never raises; readings report ``DISABLED`` from now on.
        """
        self._host_enabled = False
        self._send_safe_state()

    def enable(self) -> None:
        """Leave the safe state: send ENABLE; later writes apply torque again (any thread)."""
        self._host_enabled = True
        self._enable_since_s = math.nan
        if self._state is LinkState.CONNECTED:
            self._request_enable(self._clock())

    def _maybe_reenable(self, now: float) -> None:
        """The host wants the driver on but the hand is off: ask, at most every 50 ms."""
        if now - self._last_enable_tx_s > _ENABLE_RETRY_S:
            self._request_enable(now)

    def _request_enable(self, now: float) -> None:
        if math.isnan(self._enable_since_s):
            self._enable_since_s = now
        self._last_enable_tx_s = now
        self._counters["enable_requests"] += 1
        self._send_message(Enable(1))

    def advance(self, dt_s: float) -> None:
        """No-op: the real hand moves by itself."""

    # -- extras ---------------------------------------------------------------------------

    @property
    def state(self) -> LinkState:
        return self._state

    @property
    def hello(self) -> HelloReply | None:
        """The hand's answer to the last handshake (versions, encoder resolution)."""
        return self._hello

    def stats(self) -> dict[str, object]:
        """Link statistics (any thread): counters, state, round-trip time, latency, jitter."""
        hello = self._hello
        n = self._interval_n
        out: dict[str, object] = {
            "kind": self.kind,
            "port": self.port_name,
            "state": str(self._state),
            "enabled": self._hand_enabled,
            **self._counters,
            **self._parser.stats(),
            "rtt_ms": self._rtt_ms,
            "latency_ms": self._latency_ms,
            "latency_ms_mean": self._latency_ms_mean if self._latency_n else math.nan,
            "latency_ms_max": self._latency_ms_max,
            "rx_age_ms": (self._clock() - self._last_rx_s) * 1e3,
            "rx_gap_max_ms": self._rx_gap_max_s * 1e3,
            "tick_interval_mean_us": self._interval_mean_us if n else math.nan,
            "tick_interval_std_us": math.sqrt(self._interval_m2 / n) if n > 1 else math.nan,
            "tick_interval_max_us": self._interval_max_us if n else math.nan,
        }
        if hello is not None:
            out["protocol_version"] = hello.protocol_version
            out["firmware"] = f"{hello.fw_major}.{hello.fw_minor}.{hello.fw_patch}"
            out["counts_per_rad"] = hello.counts_per_rad
            out["torque_limit_nmm"] = hello.torque_limit_mnmm / 1000.0
        return out

    # -- transmit -------------------------------------------------------------------------

    def _write_locked(self, data: bytes | bytearray) -> bool:
        """Write one frame without blocking (call with ``_tx_lock`` held); never raises.

        A POSIX port is written with one ``os.write`` on its non-blocking descriptor:
        pyserial's timed write raises a timeout when the thread is merely preempted, even
        after writing everything. A full buffer drops the frame (``tx_dropped``); a short
        write leaves a torn frame that the hand's parser skips (``tx_partial``).
        """
        port = self._port
        self._tx_time_s[self._tx_seq] = math.nan
        if port is None:
            self._counters["tx_dropped"] += 1
            return False
        try:
            fd = self._fd
            if fd is not None:
                written = os.write(fd, data)
                if written < len(data):
                    self._counters["tx_partial"] += 1
            else:
                port.write(data)
        except BlockingIOError:
            self._counters["tx_dropped"] += 1
            return False
        except (serial.SerialException, OSError, ValueError, TypeError) as exc:
            self._counters["tx_errors"] += 1
            errors = self._counters["tx_errors"]
            if errors in (1, 10, 100) or errors % 1000 == 0:  # throttled: this is the hot path
                log.warning("serial write to %s failed: %s", self.port_name, exc)
            return False
        self._tx_seq = (self._tx_seq + 1) & 0xFF
        self._counters["frames_tx"] += 1
        return True

    def _send_message(self, msg: Hello | Enable | Config | Heartbeat | Torque) -> int:
        """Send one message; returns its sequence number."""
        with self._tx_lock:
            seq = self._tx_seq
            self._write_locked(msg.encode(seq))
            return seq

    def _send_safe_state(self) -> None:
        if self._port is None:
            return
        self._send_message(Torque(0, 0))
        self._send_message(Enable(0))

    # -- port and handshake ---------------------------------------------------------------

    def _open_port(self) -> None:
        port = serial.serial_for_url(
            self.port_name,
            baudrate=self.settings.baudrate,
            timeout=_READ_TIMEOUT_S,
            write_timeout=self.settings.write_timeout_s,
        )
        try:
            port.reset_input_buffer()
        except (serial.SerialException, OSError):
            log.debug("cannot flush %s", self.port_name)
        fd = getattr(port, "fd", None) if isinstance(port, serial.Serial) else None
        with self._tx_lock:
            self._port = port
            self._fd = fd if isinstance(fd, int) and fd >= 0 else None
        self._parser.reset()

    def _close_port(self) -> None:
        with self._tx_lock:
            port, self._port = self._port, None
            self._fd = None
        if port is not None:
            try:
                port.close()
            except (serial.SerialException, OSError):
                log.debug("closing %s failed", self.port_name)

    def _handshake(self, *, strict: bool) -> bool:
        """HELLO -> HELLO_REPLY, then safe state and CONFIG (ACKed). Runs on the link thread
        (or in ``open`` before it starts). ``strict`` raises ``SerialHandError`` on failure;
        otherwise returns False."""
        timeout_s = self.settings.handshake_timeout_s if strict else _HELLO_RETRY_S * 2
        self._hello = None
        deadline = self._clock() + timeout_s
        while self._hello is None:
            self._send_message(Hello(PROTOCOL_VERSION))
            if not self._pump_until(lambda: self._hello is not None, _HELLO_RETRY_S, deadline):
                if self._clock() >= deadline:
                    if strict:
                        raise SerialHandError(
                            f"no answer from the hand on {self.port_name} within {timeout_s:g} s"
                            f" (is it powered, and the baud rate {self.settings.baudrate}?)"
                        )
                    return False
        hello = self._hello
        if hello.protocol_version != PROTOCOL_VERSION:
            message = (
                f"the hand on {self.port_name} speaks protocol version"
                f" {hello.protocol_version}, this host speaks {PROTOCOL_VERSION}"
            )
            self._hello = None
            if strict:
                raise SerialHandError(message)
            log.error("%s", message)
            return False
        if hello.counts_per_rev <= 0:
            self._hello = None
            if strict:
                raise SerialHandError(f"the hand on {self.port_name} reports 0 counts per rev")
            return False
        self._counts_per_rad = hello.counts_per_rad
        self._rx_seq = -1
        self._last_ts_us = -1
        self._hand_enabled = False
        self._enable_since_s = math.nan
        self._send_safe_state()
        limit_nmm = self.settings.torque_limit_nmm
        limit_mnmm = hello.torque_limit_mnmm if limit_nmm is None else torque_to_wire(limit_nmm)
        config = Config(self.settings.rate_hz, self.settings.watchdog_ms, limit_mnmm)
        seq = self._send_message(config)
        key = (int(MsgType.CONFIG), seq)
        self._pump_until(lambda: key in self._acks, timeout_s, self._clock() + timeout_s)
        result = self._acks.pop(key, None)
        if result != AckResult.OK:
            reason = "no ACK" if result is None else AckResult(result).name
            message = f"the hand on {self.port_name} did not accept {config} ({reason})"
            if strict:
                raise SerialHandError(message)
            log.error("%s", message)
            return False
        if strict:
            # open(): the driver comes up enabled, so the first reading is OK.
            seq = self._send_message(Enable(1))
            key = (int(MsgType.ENABLE), seq)
            self._pump_until(lambda: key in self._acks, timeout_s, self._clock() + timeout_s)
            result = self._acks.pop(key, None)
            if result != AckResult.OK:
                reason = "no ACK" if result is None else AckResult(result).name
                raise SerialHandError(f"the hand on {self.port_name} refused ENABLE ({reason})")
            self._host_enabled = True
            self._last_enable_tx_s = self._clock()
            self._pump_until(lambda: self._hand_enabled, timeout_s, self._clock() + timeout_s)
        self._counters["handshakes"] += 1
        self._last_rx_s = self._clock()
        self._state = LinkState.CONNECTED
        log.info(
            "serial hand on %s: protocol %d, firmware %d.%d.%d, %d counts/rev",
            self.port_name,
            hello.protocol_version,
            hello.fw_major,
            hello.fw_minor,
            hello.fw_patch,
            hello.counts_per_rev,
        )
        return True

    def _pump_until(self, done: Callable[[], bool], slice_s: float, deadline_s: float) -> bool:
        """Read and dispatch until ``done()``, for at most ``slice_s`` or until ``deadline_s``."""
        end = min(self._clock() + slice_s, deadline_s)
        while not done():
            if self._clock() >= end or self._stop.is_set():
                return False
            self._pump()
        return True

    def _pump(self, wait_s: float = _READ_TIMEOUT_S) -> None:
        """Wait up to ``wait_s`` for bytes, then read and dispatch them (link thread).

        On a POSIX port the wait is outside ``_rx_lock`` and the read-and-parse inside it,
        so ``read`` on the control thread can drain the port too without reordering bytes.
        """
        port = self._port
        if port is None:
            raise serial.SerialException("port closed")
        fd = self._fd
        if fd is None:
            with self._rx_lock:
                data = port.read(max(1, port.in_waiting))
                self._feed(data)
            return
        readable, _, _ = select.select([fd], [], [], wait_s)
        if not readable:
            return
        with self._rx_lock:
            data = self._read_nowait(fd)
            if not data:
                # Either read() took the bytes first, or the device hung up: a hung-up tty
                # stays "readable" with nothing to read (checked again under the lock).
                readable, _, _ = select.select([fd], [], [], 0)
                if readable and not self._read_nowait(fd):
                    raise serial.SerialException(f"{self.port_name} disconnected")
                return
            self._feed(data)

    @staticmethod
    def _read_nowait(fd: int) -> bytes:
        try:
            return os.read(fd, 4096)
        except BlockingIOError:
            return b""

    def _feed(self, data: bytes) -> None:
        if data:
            for frame in self._parser.feed(data):
                self._dispatch(frame)

    def _drain_nowait(self) -> None:
        """Read whatever the port holds now, without blocking (control thread, hot path).

        The link thread may be starved of the GIL by busy threads in the same process; the
        loop still gets the newest frame the OS has. Errors are left to the link thread.
        Waits (at most ``_DRAIN_WAIT_S``) only when the reading is stale and the link thread
        holds the port.
        """
        fd = self._fd
        if fd is None:
            return
        if not self._rx_lock.acquire(blocking=False):
            if self._clock() - self._last_rx_s <= self.settings.link_timeout_s / 2:
                return  # the link thread is reading right now and the reading is fresh
            # Stale, and the link thread holds the lock (preempted inside it?): waiting
            # releases the GIL so it can finish; bounded, so the tick still goes on.
            if not self._rx_lock.acquire(timeout=_DRAIN_WAIT_S):
                return
        try:
            self._feed(self._read_nowait(fd))
        except OSError:
            pass
        finally:
            self._rx_lock.release()

    # -- receive --------------------------------------------------------------------------

    def _dispatch(self, frame: Frame) -> None:
        now = self._clock()
        self._counters["frames_rx"] += 1
        if self._state is LinkState.CONNECTED:
            self._rx_gap_max_s = max(self._rx_gap_max_s, now - self._last_rx_s)
        if self._rx_seq >= 0:
            self._counters["lost_frames"] += (frame.seq - self._rx_seq - 1) & 0xFF
        self._rx_seq = frame.seq
        try:
            msg = decode_message(frame)
        except ProtocolError as exc:
            self._counters["bad_payloads"] += 1
            log.debug("bad frame from %s: %s", self.port_name, exc)
            return
        if isinstance(msg, Encoder):
            self._on_encoder(msg, now)
        elif isinstance(msg, HelloReply):
            self._hello = msg
            self._last_rx_s = now
        elif isinstance(msg, Ack):
            self._acks[(msg.acked_type, msg.acked_seq)] = msg.result
            if len(self._acks) > 64:
                self._acks.clear()
            self._last_rx_s = now
        elif isinstance(msg, Pong):
            if msg.nonce == self._heartbeat_nonce:
                self._rtt_ms = (now - self._heartbeat_tx_s) * 1e3
            self._last_rx_s = now
        else:
            self._counters["bad_payloads"] += 1

    def _on_encoder(self, msg: Encoder, now: float) -> None:
        self._last_rx_s = now
        theta_rad = msg.counts / self._counts_per_rad
        was_enabled = self._hand_enabled
        self._hand_enabled = bool(msg.status & StatusFlags.ENABLED)
        if self._hand_enabled:
            self._enable_since_s = math.nan
        if was_enabled and msg.status & StatusFlags.WATCHDOG:
            self._counters["hand_watchdog_trips"] += 1
            log.warning("the hand on %s tripped its torque watchdog", self.port_name)
        faults = fault_names(msg.faults, msg.status)
        if msg.faults:
            status = HandStatus.FAULT
        elif not self._hand_enabled:
            status = HandStatus.DISABLED
        else:
            status = HandStatus.OK
        self._theta_rad = theta_rad
        self._reading = HandReading(theta_rad=theta_rad, status=status, faults=faults)
        if msg.cmd_seq != self._last_cmd_seq:
            self._last_cmd_seq = msg.cmd_seq
            sent_s = self._tx_time_s[msg.cmd_seq]
            if not math.isnan(sent_s):
                self._tx_time_s[msg.cmd_seq] = math.nan
                latency_ms = (now - sent_s) * 1e3
                self._latency_ms = latency_ms
                self._latency_n += 1
                self._latency_ms_mean += (latency_ms - self._latency_ms_mean) / self._latency_n
                self._latency_ms_max = max(self._latency_ms_max, latency_ms)
        if self._last_ts_us >= 0:
            interval_us = (msg.timestamp_us - self._last_ts_us) & 0xFFFFFFFF
            # Welford's running mean and variance of the hand's tick interval.
            self._interval_n += 1
            delta = interval_us - self._interval_mean_us
            self._interval_mean_us += delta / self._interval_n
            self._interval_m2 += delta * (interval_us - self._interval_mean_us)
            self._interval_max_us = max(self._interval_max_us, interval_us)
        self._last_ts_us = msg.timestamp_us

    # -- link thread ----------------------------------------------------------------------

    def _run(self) -> None:
        backoff_s = self.settings.reconnect_min_s
        while not self._stop.is_set():
            try:
                if self._port is None:
                    try:
                        self._open_port()
                    except (serial.SerialException, OSError, ValueError) as exc:
                        log.debug("reopen %s failed: %s", self.port_name, exc)
                        self._stop.wait(backoff_s)
                        backoff_s = min(backoff_s * 2.0, self.settings.reconnect_max_s)
                        continue
                    log.info("serial port %s reopened", self.port_name)
                if self._state is not LinkState.CONNECTED:
                    if self._handshake(strict=False):
                        self._counters["reconnects"] += 1
                        backoff_s = self.settings.reconnect_min_s
                        log.info("serial hand link on %s resumed", self.port_name)
                    continue
                if self._fd is not None:
                    # Connected, the control thread's read() drains the port every tick;
                    # polling at 200 Hz (not waking per frame) keeps GIL handoffs rare.
                    self._stop.wait(_LINK_POLL_S)
                    self._pump(0.0)
                else:
                    self._pump()
                now = self._clock()
                if now - self._last_rx_s > self.settings.link_timeout_s:
                    self._link_lost(LinkState.LOST, "timeouts", "no frames")
                elif now >= self._next_heartbeat_s:
                    self._next_heartbeat_s = now + self.settings.heartbeat_s
                    self._heartbeat_nonce = int(now * 1e6) & 0xFFFFFFFF
                    self._heartbeat_tx_s = now
                    self._send_message(Heartbeat(self._heartbeat_nonce))
                    if self._host_enabled and now - self._last_write_s > self.settings.idle_s:
                        # No write() for a while (loop not started, or stalled): command zero
                        # torque, so the motor stops pushing but the watchdog stays quiet.
                        self._counters["idle_zero_frames"] += 1
                        self._send_message(Torque(0, 0))
            except (serial.SerialException, OSError, ValueError, TypeError) as exc:
                self._close_port()
                self._link_lost(LinkState.RECONNECTING, "port_errors", str(exc))
                self._stop.wait(backoff_s)
            except Exception:  # the link thread must survive anything to keep retrying
                log.exception("serial hand link thread on %s", self.port_name)
                self._close_port()
                self._link_lost(LinkState.RECONNECTING, "port_errors", "internal error")
                self._stop.wait(backoff_s)

    def _link_lost(self, state: LinkState, counter: str, reason: str) -> None:
        if self._state is LinkState.CONNECTED:
            self._counters[counter] += 1
            log.warning("serial hand link on %s lost: %s", self.port_name, reason)
        self._state = state
        self._hand_enabled = False
