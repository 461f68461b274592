"""The byte link to the hand: a pyserial port, framed writes and parsed reads.

:class:`SerialTransport` owns the port, the frame parser and the transmit sequence number.
Writes never block: a POSIX port is written with one ``os.write`` on its non-blocking
descriptor (pyserial's timed write raises a timeout when the thread is merely preempted,
even after writing everything). Reads happen on the link thread (:meth:`pump`, waiting) and
on the control thread (:meth:`drain_nowait`, never waiting long); a lock keeps the bytes in
order between them.
"""

from __future__ import annotations

import logging
import os
import select
import threading
from collections.abc import Callable

import serial

from controller.devices.serial.link_stats import LinkStats
from controller.devices.serial.protocol import Frame, FrameParser

log = logging.getLogger(__name__)

READ_TIMEOUT_S = 0.005
"""Longest a link-thread read waits for bytes, s."""
DRAIN_WAIT_S = 0.002
"""Longest :meth:`SerialTransport.drain_nowait` waits for the link thread to let go, s."""


class SerialTransport:
    """One serial port with framing (see the module docstring).

    Parameters
    ----------
    port_name : str
        pyserial port or URL (``/dev/pts/3``, ``loop://``, ``socket://host:port``).
    baudrate : int
        Line rate, baud.
    write_timeout_s : float
        pyserial write timeout (ports without a POSIX descriptor), s.
    stats : LinkStats
        Where transmit counters go.
    on_frame : callable
        Called with each valid frame received, under the receive lock.
    """

    def __init__(
        self,
        port_name: str,
        *,
        baudrate: int,
        write_timeout_s: float,
        stats: LinkStats,
        on_frame: Callable[[Frame], None],
    ) -> None:
        self.port_name = port_name
        self.baudrate = baudrate
        self.write_timeout_s = write_timeout_s
        self.parser = FrameParser()
        self._stats = stats
        self._on_frame = on_frame
        self.tx_lock = threading.Lock()
        self._rx_lock = threading.Lock()
        self._port: serial.SerialBase | None = None
        self._fd: int | None = None
        self._tx_seq = 0

    @property
    def is_open(self) -> bool:
        return self._port is not None

    @property
    def has_fd(self) -> bool:
        """A POSIX descriptor: the control thread can drain it and the link thread poll it."""
        return self._fd is not None

    def open(self) -> None:
        """Open the port and forget any half-received frame.

        Raises
        ------
        serial.SerialException, OSError, ValueError
            The port cannot be opened.
        """
        port = serial.serial_for_url(
            self.port_name,
            baudrate=self.baudrate,
            timeout=READ_TIMEOUT_S,
            write_timeout=self.write_timeout_s,
        )
        try:
            port.reset_input_buffer()
        except (serial.SerialException, OSError):
            log.debug("cannot flush %s", self.port_name)
        fd = getattr(port, "fd", None) if isinstance(port, serial.Serial) else None
        with self.tx_lock:
            self._port = port
            self._fd = fd if isinstance(fd, int) and fd >= 0 else None
        self.parser.reset()

    def close(self) -> None:
        """Close the port (idempotent, never raises)."""
        with self.tx_lock:
            port, self._port = self._port, None
            self._fd = None
        if port is not None:
            try:
                port.close()
            except (serial.SerialException, OSError):
                log.debug("closing %s failed", self.port_name)

    # -- transmit -------------------------------------------------------------------------

    def next_seq(self) -> int:
        """The sequence number the next frame goes out with (read with ``tx_lock`` held)."""
        return self._tx_seq

    def write_locked(self, data: bytes | bytearray) -> bool:
        """Write one frame without blocking (call with ``tx_lock`` held); never raises.

        A full buffer drops the frame (``tx_dropped``); a short write leaves a torn frame
        that the hand's parser skips (``tx_partial``). Returns whether it went out.
        """
        port = self._port
        stats = self._stats
        stats.forget_tx(self._tx_seq)
        if port is None:
            stats.count("tx_dropped")
            return False
        try:
            fd = self._fd
            if fd is not None:
                written = os.write(fd, data)
                if written < len(data):
                    stats.count("tx_partial")
            else:
                port.write(data)
        except BlockingIOError:
            stats.count("tx_dropped")
            return False
        except (serial.SerialException, OSError, ValueError, TypeError) as exc:
            stats.count("tx_errors")
            errors = stats.counters["tx_errors"]
            if errors in (1, 10, 100) or errors % 1000 == 0:  # throttled: this is the hot path
                log.warning("serial write to %s failed: %s", self.port_name, exc)
            return False
        self._tx_seq = (self._tx_seq + 1) & 0xFF
        stats.count("frames_tx")
        return True

    def send(self, encode: Callable[[int], bytes]) -> tuple[int, bool]:
        """Frame with the next sequence number (``encode(seq)``) and write it.

        Returns ``(seq, sent)``. Any thread; never blocks on the line.
        """
        with self.tx_lock:
            seq = self._tx_seq
            return seq, self.write_locked(encode(seq))

    # -- receive --------------------------------------------------------------------------

    def pump(self, wait_s: float = READ_TIMEOUT_S) -> None:
        """Wait up to ``wait_s`` for bytes, then read and dispatch them (link thread).

        On a POSIX port the wait is outside the receive lock and the read-and-parse inside
        it, so :meth:`drain_nowait` on the control thread can read too without reordering.

        Raises
        ------
        serial.SerialException
            The port is closed or the device hung up.
        """
        port = self._port
        if port is None:
            raise serial.SerialException("port closed")
        fd = self._fd
        if fd is None:
            with self._rx_lock:
                self._feed(port.read(max(1, port.in_waiting)))
            return
        readable, _, _ = select.select([fd], [], [], wait_s)
        if not readable:
            return
        with self._rx_lock:
            data = _read_nowait(fd)
            if not data:
                # Either drain_nowait took the bytes first, or the device hung up: a hung-up
                # tty stays "readable" with nothing to read (checked again under the lock).
                readable, _, _ = select.select([fd], [], [], 0)
                if readable and not _read_nowait(fd):
                    raise serial.SerialException(f"{self.port_name} disconnected")
                return
            self._feed(data)

    def drain_nowait(self, fresh: bool) -> None:
        """Read whatever the port holds now (control thread, hot path; errors left to pump).

        The link thread may be starved of the GIL by busy threads in the same process; the
        loop still gets the newest frame the OS has. With the link thread inside the port
        and the reading ``fresh``, returns at once; stale, it waits at most
        :data:`DRAIN_WAIT_S` (which releases the GIL so the link thread can finish).
        """
        fd = self._fd
        if fd is None:
            return
        if not self._rx_lock.acquire(blocking=False):
            if fresh:
                return
            if not self._rx_lock.acquire(timeout=DRAIN_WAIT_S):
                return
        try:
            self._feed(_read_nowait(fd))
        except OSError:
            pass
        finally:
            self._rx_lock.release()

    def _feed(self, data: bytes) -> None:
        if data:
            for frame in self.parser.feed(data):
                self._on_frame(frame)


def _read_nowait(fd: int) -> bytes:
    try:
        return os.read(fd, 4096)
    except BlockingIOError:
        return b""
