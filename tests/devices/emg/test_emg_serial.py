"""SerialEmg: the line format, garbage and gaps, over a pty and over pyserial's loop://."""

from __future__ import annotations

import math
import os

import numpy as np
import pytest
import serial
from emg_rigs import poll, wait_until

from controller.core.emg import Calibration
from controller.devices.emg.serial_emg import SerialEmg, format_line, parse_line


def test_line_format_round_trip() -> None:
    assert parse_line(format_line(123456, [1.5, -2.25]), 2) == (123456, [1.5, -2.25])
    assert format_line(2**32 + 5, [0.0]) == b"5,0\n"  # the counter wraps
    assert parse_line(b"12,abc", 1) is None
    assert parse_line(b"12,1,2", 1) is None  # wrong field count
    assert parse_line(b"-3,1", 1) is None
    assert parse_line(b"5,nan", 1) is None


def _loop_source(**kwargs) -> tuple[SerialEmg, serial.SerialBase]:
    port = serial.serial_for_url("loop://", timeout=0.05)
    src = SerialEmg("loop://", port_factory=lambda: port, **kwargs)
    return src, port


def test_garbage_comments_and_gaps_are_counted_over_loop() -> None:
    src, port = _loop_source(mode="level")
    src.open()
    try:
        port.write(b"# myohand-emg rate_hz=1000\n")
        port.write(b"\x00\xff\x17garbage\n")  # a bad line
        port.write(b"x" * 400)  # a run without newline: dropped as garbage
        port.write(b"\n1000,0.25\n2000,0.5\n")
        assert wait_until(lambda: poll(src).level == 0.5)
        port.write(b"9000,0.75\n")  # 7 ms after the previous sample at 1 kHz: one gap
        assert wait_until(lambda: poll(src).level == 0.75)
        stats = src.stats()
        assert stats["bad_lines"] == 2
        assert stats["lines"] == 3
        assert poll(src).dropouts == 1
        # 9000 -> 4294967000 us is a gap; 4294967000 -> 500 wraps at 2^32 (796 us): not one.
        port.write(b"4294967000,1.0\n500,1.25\n")
        assert wait_until(lambda: poll(src).level == 1.25)
        assert poll(src).dropouts == 2
    finally:
        src.close()


def test_raw_lines_are_processed_and_partial_lines_wait(tmp_path) -> None:
    src, port = _loop_source(rate_hz=1000.0, calibration=Calibration(rest=0.0, max=1.0))
    src.open()
    try:
        t = np.arange(1000)
        x = np.sin(2 * np.pi * 101.3 * t / 1000.0)
        data = b"".join(format_line(int(i * 1000), [v]) for i, v in zip(t, x, strict=True))
        port.write(data[:-3])  # the last line incomplete
        assert wait_until(lambda: src.stats()["lines"] == 999)
        port.write(data[-3:])
        assert wait_until(lambda: src.stats()["lines"] == 1000)
        # a unit sine in band: envelope towards 2/pi
        assert poll(src).level == pytest.approx(2 / math.pi, rel=0.05)
        assert poll(src).dropouts == 0
    finally:
        src.close()


def test_pty_closed_makes_the_stream_stale_and_errors_are_counted(serial_rig) -> None:
    src = serial_rig.source
    src.open()
    assert wait_until(lambda: poll(src).age_s < 0.1)
    serial_rig.feeder.stop()
    fd = serial_rig.fds.pop("fd")
    os.close(fd)  # the device goes away
    assert wait_until(lambda: poll(src).age_s > 0.5, timeout_s=5.0)
    assert wait_until(lambda: src.stats()["errors"] >= 1, timeout_s=5.0)


def test_bad_settings_are_refused() -> None:
    with pytest.raises(ValueError, match="baud"):
        SerialEmg("/dev/null", baud=0)
    with pytest.raises(ValueError, match="rate_hz"):
        SerialEmg("/dev/null", rate_hz=-1.0)
    with pytest.raises(ValueError, match="mode"):
        SerialEmg("/dev/null", mode="fancy")  # type: ignore[arg-type]
    src = SerialEmg("/dev/h7-no-such-port")
    with pytest.raises(Exception, match="cannot open serial EMG"):
        src.open()
