"""Fixtures for the serial hand tests: emulators on real pseudo-terminals, cleaned up."""

from __future__ import annotations

import array
import fcntl
import os
import termios
import time
from collections.abc import Callable, Iterator

import pytest

from controller.devices.serial import Emulator
from controller.devices.simulated import SimulatedHand
from controller.plant import ContactParams, TruePlantParams

FREE = TruePlantParams(contact=ContactParams(kind="none"))
"""A hand with nothing between the fingers: theta follows the first-order plant to the stop."""


def _wait_until(cond: Callable[[], bool], timeout_s: float = 10.0) -> bool:
    """Poll ``cond`` every millisecond; True as soon as it holds, False after ``timeout_s``.

    The generous timeout only bounds a failing test; nothing asserts how fast it happens.
    """
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.001)
    return cond()


@pytest.fixture
def wait_until() -> Callable[..., bool]:
    """``wait_until(cond, timeout_s=10)``: poll until ``cond()`` holds (see ``_wait_until``)."""
    return _wait_until


def _pending(fd: int) -> int:
    count = array.array("i", [0])
    fcntl.ioctl(fd, termios.FIONREAD, count)
    return count[0]


def _pty_write(emulator: Emulator, fd: int, data: bytes) -> None:
    """Write ``data`` to the host end of the emulator's pty and wait until it is readable.

    A pty hands bytes to the other side asynchronously; a test that ticks the emulator by
    hand waits, so each tick sees exactly the frames written before it.
    """
    before = _pending(emulator.fileno())
    os.write(fd, data)
    _wait_until(lambda: _pending(emulator.fileno()) >= before + len(data))


@pytest.fixture
def pty_write() -> Callable[[Emulator, int, bytes], None]:
    """``pty_write(emulator, fd, data)``: see ``_pty_write``."""
    return _pty_write


@pytest.fixture
def make_emulator() -> Iterator[Callable[..., Emulator]]:
    """Build emulators (free hand unless told otherwise); all are stopped at teardown."""
    made: list[Emulator] = []

    def make(params: TruePlantParams = FREE, **kwargs: object) -> Emulator:
        emulator = Emulator(SimulatedHand(params), **kwargs)  # type: ignore[arg-type]
        made.append(emulator)
        return emulator

    yield make
    for emulator in made:
        emulator.stop()
