"""Fixtures for the reference firmware on the simulated board (simavr).

The firmware and the board's shim are built once per session by ``make -C firmware avr sim``;
a missing toolchain (gcc-avr, avr-libc, libsimavr-dev, libelf-dev) fails the tests loudly —
CI installs it (``.ci/run``). ``LockstepHost`` talks to the board over its real pty while
stepping it by hand, so timings at the pins are exact and nothing depends on the machine's
speed (``firmware.sim.lockstep``); the paced tests (wall clock, console) run the board on its
thread instead.
"""

from __future__ import annotations

import subprocess
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from controller.plant import ContactParams, TruePlantParams
from firmware.sim import SimulatedBoard
from firmware.sim.board import DEFAULT_ELF, FIRMWARE_DIR
from firmware.sim.lockstep import LockstepHost

FREE = TruePlantParams(contact=ContactParams(kind="none"))
"""Nothing between the fingers: the finger closes to its stop."""


@pytest.fixture(scope="session")
def firmware_elf() -> Path:
    """The firmware ELF and the board's shim, freshly built (fails if the tools are missing)."""
    proc = subprocess.run(
        ["make", "--no-print-directory", "-C", str(FIRMWARE_DIR), "avr", "sim"],
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert proc.returncode == 0, (
        "building the firmware and the simulated board failed (needs gcc-avr avr-libc "
        f"libsimavr-dev libelf-dev, see .ci/run):\n{proc.stdout}\n{proc.stderr}"
    )
    return DEFAULT_ELF


@pytest.fixture
def make_board(firmware_elf: Path) -> Iterator[Callable[..., SimulatedBoard]]:
    """``make_board(params=None, **kwargs)``: a fresh board, stopped and freed afterwards."""
    boards: list[SimulatedBoard] = []

    def make(params: TruePlantParams | None = None, **kwargs: object) -> SimulatedBoard:
        board = SimulatedBoard(firmware_elf, params, **kwargs)  # type: ignore[arg-type]
        boards.append(board)
        return board

    yield make
    for board in boards:
        board.stop()


@pytest.fixture
def host(make_board: Callable[..., SimulatedBoard]) -> Iterator[LockstepHost]:
    """A lockstep host on a board with nothing between the fingers."""
    h = LockstepHost(make_board(FREE))
    yield h
    h.close()


def wait_until(cond: Callable[[], bool], timeout_s: float = 10.0) -> bool:
    """Poll ``cond`` every millisecond; the timeout only bounds a failing test."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.001)
    return cond()
