"""EMG over a serial line (pyserial): a simple ASCII stream from a microcontroller's ADC.

Line format (one sample per line, ``\\n`` or ``\\r\\n`` terminated)::

    <t_us>,<v_1>[,<v_2>...]

``t_us`` is the device's microsecond counter (an unsigned integer, wrapping at 2^32 allowed),
``v_i`` the sample of channel ``i`` as a decimal number in the device's units (ADC counts or
µV; a constant offset is removed by the band-pass). Lines starting with ``#`` are comments
(a device may announce itself, e.g. ``# myohand-emg rate_hz=1000``). A line with the wrong
number of fields, an unparsable number or more than :data:`MAX_LINE_BYTES` bytes is counted in
``stats()["bad_lines"]`` and skipped.

Settings: the device path or pyserial URL (``/dev/ttyACM0``, ``/dev/pts/3``, ``loop://``),
``baud`` (115200), ``rate_hz`` (the device's sample rate, 1000 Hz; needed to design the
filters), ``n_channels`` (values per line, 1), ``channel`` and ``mode`` (``raw`` EMG processed
into ``E``, or ``level``: the value already is ``E``).

Clock and dropouts. A serial line has no common clock, so ``age_s`` counts from the arrival of
the newest complete line on the source's clock. A step of ``t_us`` longer than 2.5 sample
periods counts as a dropout. When the port fails (unplugged, pty closed) the reader reopens
it with back-off (0.2 s doubling to 2 s) and ``age_s`` grows meanwhile.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Sequence
from typing import Any, Literal

import numpy as np

from controller.core.emg import Calibration, EmgFilterParams
from controller.devices.emg._stream import Block, EmgSourceError, StreamEmgSource

logger = logging.getLogger(__name__)

MAX_LINE_BYTES = 256
"""Longest accepted line; longer runs without a newline are garbage and dropped."""

READ_TIMEOUT_S = 0.05
"""Longest wait of one read on the reader thread, s."""

_WRAP_US = 1 << 32


def parse_line(line: bytes, n_channels: int) -> tuple[int, list[float]] | None:
    """Parse one line (without its newline) into ``(t_us, values)``; ``None`` if malformed.

    Comment lines (``#...``) and empty lines give ``None`` too; :meth:`SerialEmg.stats`
    counts only malformed ones.
    """
    fields = line.strip().split(b",")
    if len(fields) != n_channels + 1:
        return None
    try:
        t_us = int(fields[0])
        values = [float(f) for f in fields[1:]]
    except ValueError:
        return None
    if t_us < 0 or not all(math.isfinite(v) for v in values):
        return None
    return t_us, values


def format_line(t_us: int, values: Sequence[float]) -> bytes:
    """One line of the format (for emulators and tests)."""
    return (",".join([str(int(t_us) % _WRAP_US), *(f"{v:.6g}" for v in values)]) + "\n").encode()


class SerialEmg(StreamEmgSource):
    """EMG lines from a serial port; see the module docstring.

    Parameters
    ----------
    device : str
        Device path or pyserial URL.
    baud : int
        Baud rate (ignored by ptys and ``loop://``).
    rate_hz : float
        The device's sample rate, Hz.
    n_channels : int
        Values per line.
    channel, mode, processing, calibration, clock
        As :class:`~controller.devices.emg._stream.StreamEmgSource`.
    port_factory : callable, optional
        Opens the port (``serial.serial_for_url`` by default); for tests.
    """

    kind = "serial"

    def __init__(
        self,
        device: str,
        *,
        baud: int = 115200,
        rate_hz: float = 1000.0,
        n_channels: int = 1,
        channel: int | Sequence[int] = 0,
        mode: Literal["raw", "level"] = "raw",
        processing: EmgFilterParams | None = None,
        calibration: Calibration | None = None,
        clock: Callable[[], float] = time.perf_counter,
        port_factory: Callable[[], Any] | None = None,
    ) -> None:
        if not isinstance(device, str) or not device:
            raise ValueError("device must be a non-empty path or URL")
        if isinstance(baud, bool) or not isinstance(baud, int) or baud <= 0:
            raise ValueError(f"baud must be a positive int, got {baud!r}")
        if not (isinstance(rate_hz, int | float) and math.isfinite(rate_hz) and rate_hz > 0):
            raise ValueError(f"rate_hz must be finite and > 0, got {rate_hz!r}")
        if isinstance(n_channels, bool) or not isinstance(n_channels, int) or n_channels < 1:
            raise ValueError(f"n_channels must be an int >= 1, got {n_channels!r}")
        super().__init__(
            channel=channel, mode=mode, processing=processing, calibration=calibration, clock=clock
        )
        self.device = device
        self.baud = baud
        self.rate_hz = float(rate_hz)
        self.n_channels = n_channels
        self._port_factory = port_factory
        self._port: Any = None
        self._buf = bytearray()
        self._last_t_us = -1
        self._gap_us = 2.5e6 / self.rate_hz
        self._bad_lines = 0
        self._lines = 0

    def _open_port(self) -> Any:
        if self._port_factory is not None:
            return self._port_factory()
        import serial

        try:
            return serial.serial_for_url(self.device, baudrate=self.baud, timeout=READ_TIMEOUT_S)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise EmgSourceError(f"cannot open serial EMG {self.device!r}: {exc}") from exc

    def _connect(self) -> tuple[float, int]:
        self._port = self._open_port()
        self._buf.clear()
        self._last_t_us = -1
        return self.rate_hz, self.n_channels

    def _read(self) -> Block | None:
        port = self._port
        if port is None:
            return None
        chunk = port.read(max(1, port.in_waiting))
        if not chunk:
            return None
        buf = self._buf
        buf += chunk
        end = buf.rfind(b"\n")
        if end < 0:
            if len(buf) > MAX_LINE_BYTES:  # garbage without newlines: drop it
                self._bad_lines += 1
                buf.clear()
            return None
        lines = bytes(buf[:end]).split(b"\n")
        del buf[: end + 1]
        rows: list[list[float]] = []
        gaps = 0
        for line in lines:
            stripped = line.strip()
            if not stripped or stripped.startswith(b"#"):
                continue
            parsed = parse_line(stripped, self.n_channels) if len(line) <= MAX_LINE_BYTES else None
            if parsed is None:
                self._bad_lines += 1
                continue
            t_us, values = parsed
            if self._last_t_us >= 0 and (t_us - self._last_t_us) % _WRAP_US > self._gap_us:
                gaps += 1
            self._last_t_us = t_us
            rows.append(values)
        self._lines += len(rows)
        if not rows:
            return None
        return Block(np.asarray(rows, dtype=float), self._clock(), gaps)

    def _disconnect(self) -> None:
        port, self._port = self._port, None
        if port is not None:
            try:
                port.close()
            except Exception as exc:  # a vanished device must not fail close()
                logger.debug("closing serial EMG port: %s", exc)

    def _describe(self) -> dict[str, object]:
        return {
            "device": self.device,
            "baud": self.baud,
            "nominal_rate_hz": self.rate_hz,
            "n_channels": self.n_channels,
            "lines": self._lines,
            "bad_lines": self._bad_lines,
        }
