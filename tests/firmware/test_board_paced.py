"""The simulated board on its own thread, locked to the wall clock: the console's view of it."""

from __future__ import annotations

import selectors
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from controller.devices.base import HandStatus
from controller.devices.serial import LinkState, SerialHand
from controller.plant import ContactParams, TruePlantParams
from firmware.sim import SimulatedBoard

FREE = TruePlantParams(contact=ContactParams(kind="none"))
CLI = [sys.executable, "-m", "server.cli", "emulate"]
ROOT = Path(__file__).resolve().parents[2]


def _wait(cond: Callable[[], bool], timeout_s: float = 10.0) -> bool:
    """Poll ``cond`` every millisecond; the timeout only bounds a failing test."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.001)
    return cond()


def _drive(
    hand: SerialHand, torque_nmm: float, cond: Callable[[], bool], timeout_s: float = 10.0
) -> bool:
    """Write ``torque_nmm`` every millisecond (as the 1 kHz loop does) until ``cond``."""

    def step() -> bool:
        hand.write(torque_nmm, 0)
        return cond()

    return _wait(step, timeout_s)


@pytest.fixture
def running_board(firmware_elf: Path, tmp_path: Path) -> Iterator[SimulatedBoard]:
    board = SimulatedBoard(firmware_elf, FREE, link_path=tmp_path / "hand")
    board.start()
    yield board
    board.stop()


def test_the_board_never_runs_ahead_of_the_wall_clock_and_reports_its_lag(
    firmware_elf: Path,
) -> None:
    board = SimulatedBoard(firmware_elf, FREE)
    try:
        t0 = time.monotonic()
        board.start()  # the board's clock is anchored here, at board time 0
        samples = []
        for _ in range(100):  # 1 s
            time.sleep(0.01)
            samples.append((board.board_time_s, time.monotonic() - t0))
        stats = board.stats()
    finally:
        board.stop()
    # A slice's time is counted when it has run, then the board sleeps until the wall clock
    # catches up: never more than one slice ahead of it, at any moment.
    assert all(b <= w + board.slice_s for b, w in samples)
    board_s, wall_s = samples[-1]
    # Whatever it fell behind is accounted for: slipped, or the current lag (< max_lag_s).
    assert wall_s - board_s <= stats["slipped_s"] + board.max_lag_s + 0.05
    assert stats["slices"] > 0 and 0.0 <= stats["lag_mean_s"] <= stats["lag_max_s"]
    assert board_s > 0.5 * wall_s  # and it keeps up on this machine (2 cores, shared)


def test_unplug_shows_on_the_link_the_driver_stops_and_a_replug_comes_back_safe(
    running_board: SimulatedBoard,
) -> None:
    board = running_board
    assert board.path is not None
    hand = SerialHand(f"serial://{board.path}")
    hand.open()
    try:
        assert _drive(hand, 150.0, lambda: hand.read().theta_rad > 0.3)
        unplug_s = board.board_time_s
        board.close_port()
        assert _drive(hand, 150.0, lambda: hand.read().status is HandStatus.DISCONNECTED)
        assert hand.state in (LinkState.LOST, LinkState.RECONNECTING)
        # No frames reach the board: its protocol watchdog stops the driver (at the pins).
        assert _wait(lambda: board.board_time_s > unplug_s + 0.2)
        assert board.last is not None
        assert board.last.last_drive_s - unplug_s <= 0.100 + 0.002
        board.reopen_port()
        assert _wait(lambda: hand.state is LinkState.CONNECTED)
        assert hand.stats()["reconnects"] == 1
        # Re-handshaken, the board is in its safe state until the host writes again.
        replug_s = board.board_time_s
        assert _wait(lambda: board.board_time_s > replug_s + 0.2)
        assert board.last.last_drive_s < replug_s
        theta = board.theta_rad
        assert _drive(hand, 150.0, lambda: board.theta_rad > theta + 0.05)
        assert hand.read().status is HandStatus.OK
    finally:
        hand.close()


def _first_line(proc: subprocess.Popen[str], timeout_s: float = 60.0) -> str:
    assert proc.stdout is not None
    with selectors.DefaultSelector() as sel:
        sel.register(proc.stdout, selectors.EVENT_READ)
        assert sel.select(timeout_s), "myohand emulate --firmware printed nothing"
        return proc.stdout.readline().strip()


def test_emulate_firmware_prints_the_pty_serves_the_firmware_and_reports_on_exit(
    firmware_elf: Path, tmp_path: Path
) -> None:
    link = tmp_path / "hand"
    argv = [*CLI, "--firmware", str(firmware_elf), "--pty", "--object", "none", "--link", str(link)]
    proc = subprocess.Popen(
        argv, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    try:
        device = _first_line(proc)
        assert device.startswith("/dev/pts/") and str(link.readlink()) == device
        hand = SerialHand(f"serial://{link}")
        hand.open()
        try:
            hello = hand.hello
            assert hello is not None and hello.torque_limit_mnmm == 600_000  # the firmware's
            assert _drive(hand, 150.0, lambda: hand.read().theta_rad > 0.2)
        finally:
            hand.close()
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=30)
        assert proc.returncode == 0, err
        assert "board stopped:" in err and "lag behind the wall clock" in err
        assert not link.is_symlink()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()


def test_emulate_firmware_with_a_missing_elf_is_a_usage_error(tmp_path: Path) -> None:
    proc = subprocess.run(
        [*CLI, "--firmware", str(tmp_path / "nope.elf"), "--pty"],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=60,
        check=False,
    )
    assert proc.returncode == 2 and "nope.elf is missing" in proc.stderr
