"""``SerialHand`` in onboard mode against the simulated board running on its own thread,
then the console (``myohand serve``'s ``Console``) on it.

The host driver end to end: the handshake uploads the controller block and selects onboard
mode, ``write_setpoint`` squeezes, ``onboard_sample`` and ``stats()`` show the hand's estimate
and its link-loss phase, a re-tune reaches the board. Durations are counted in board time, so
a slow machine only makes the test slower.
"""

from __future__ import annotations

import subprocess
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from controller.design.imc import hand_design
from controller.devices.base import HandStatus
from controller.devices.emg.slider import SliderEmg
from controller.devices.serial import SerialHand, SerialHandSettings
from controller.devices.serial.onboard import LinkLossParams
from controller.devices.serial.protocol import OnboardPhase
from controller.runtime.console import Console, ConsoleConfig
from firmware.sim import SimulatedBoard
from firmware.sim.board import DEFAULT_ELF, FIRMWARE_DIR


@pytest.fixture(scope="module")
def elf() -> Path:
    proc = subprocess.run(
        ["make", "--no-print-directory", "-C", str(FIRMWARE_DIR), "avr", "sim"],
        capture_output=True,
        text=True,
        timeout=300,
        check=False,
    )
    assert proc.returncode == 0, f"building the firmware and board failed:\n{proc.stderr}"
    return DEFAULT_ELF


@pytest.fixture
def board(elf: Path, tmp_path: Path) -> Iterator[SimulatedBoard]:
    b = SimulatedBoard(elf, link_path=tmp_path / "hand", max_lag_s=1.0)
    b.start()
    yield b
    b.stop()


def _for_board_time(
    board: SimulatedBoard,
    seconds: float,
    each: Callable[[], None],
    until: Callable[[], bool] = lambda: False,
) -> None:
    """Call ``each`` for ``seconds`` of board time, or until ``until()`` is true."""
    end = board.board_time_s + seconds
    deadline = time.monotonic() + 60 * seconds + 30  # only bounds a broken board
    while board.board_time_s < end and not until():
        assert time.monotonic() < deadline, "the simulated board stopped advancing"
        each()
        time.sleep(0.0005)


def test_onboard_serial_hand_squeezes_reports_and_shows_link_loss(
    board: SimulatedBoard, tmp_path: Path
) -> None:
    settings = SerialHandSettings(
        link_timeout_s=0.5,  # the board may run slower than real time here
        handshake_timeout_s=5.0,
        link_loss=LinkLossParams(hold_s=0.3, ramp_nmm_per_s=400.0, release_nmm=50.0),
    )
    hand = SerialHand(f"serial://{tmp_path / 'hand'}?mode=onboard", settings=settings)
    assert hand.onboard
    hand.open()
    try:
        assert hand.read().status is HandStatus.OK
        hand.write(100.0, 0)  # never TORQUE in onboard mode
        assert hand.stats()["bad_commands"] == 1

        def squeeze() -> None:
            hand.write_setpoint(-120.0)
            hand.read()

        _for_board_time(board, 1.5, squeeze)
        sample = hand.onboard_sample
        assert board.grip_nmm == pytest.approx(120.0, rel=0.05)
        assert sample.xi_hat_nmm == pytest.approx(-120.0, rel=0.05)
        assert sample.alpha_nmm == -120.0 and sample.phase is OnboardPhase.TRACK
        stats = hand.stats()
        assert stats["mode"] == "onboard" and stats["onboard_phase"] == "track"
        assert stats["blocks_sent"] == 1
        # A re-tune goes to the board over the link; the grip goes on.
        hand.set_design(hand_design(rho=0.02))
        # (the link thread sends it, CTRL_DATA by CTRL_DATA, each acknowledged: a starved
        # host can take longer than the board, which keeps real time)
        _for_board_time(board, 3.0, squeeze, until=lambda: hand.stats()["blocks_sent"] == 2)
        _for_board_time(board, 0.3, squeeze)
        assert hand.stats()["blocks_sent"] == 2
        assert board.grip_nmm == pytest.approx(120.0, rel=0.05)
        # The host's loop stalls (no read, no set point; the link thread keeps the link up):
        # the board holds the grip, and the host shows it.
        _for_board_time(board, 0.25, lambda: None)
        assert hand.onboard_sample.phase is OnboardPhase.HOLD
        assert hand.stats()["onboard_phase"] == "hold"
        assert board.grip_nmm == pytest.approx(120.0, rel=0.05)
        _for_board_time(board, 0.35, lambda: None)
        assert hand.onboard_sample.phase is OnboardPhase.RAMP
        _for_board_time(board, 0.6, lambda: None)
        assert hand.onboard_sample.phase is OnboardPhase.OFF
        assert hand.stats()["enabled"] is False and hand.stats()["state"] == "connected"
        assert board.grip_nmm < 5.0  # released
    finally:
        hand.close()


def test_console_in_onboard_mode_grasps_on_the_board(board: SimulatedBoard, tmp_path: Path) -> None:
    settings = SerialHandSettings(link_timeout_s=0.5, handshake_timeout_s=5.0)
    hand = SerialHand(f"serial://{tmp_path / 'hand'}?mode=onboard", settings=settings)
    emg = SliderEmg()
    console = Console(hand, emg, ConsoleConfig())
    console.open()
    try:
        console.start()
        emg.set_level(1.0)  # eq. 37: alpha = -150 N·mm
        _for_board_time(board, 2.0, lambda: None)
        assert board.grip_nmm == pytest.approx(150.0, abs=0.05 * 150.0)
        latest = console.ring.latest()
        assert latest is not None
        _, row = latest
        assert row["alpha_nmm"] == -150.0
        assert row["xi_hat_nmm"] == pytest.approx(-150.0, abs=0.05 * 150.0)  # the board's
        stats = hand.stats()
        assert stats["bad_commands"] == 0  # the loop never wrote a torque
        assert stats["onboard_phase"] == "track" and not console.supervisor.tripped
        # A re-tune from the console (the page's and REST's redesign) reaches the board as a
        # new block, and the grip goes on under it.
        blocks = stats["blocks_sent"]
        report = console.redesign(epsilon=0.02, rho=0.02)
        assert report["rho"] == pytest.approx(0.02)
        sent = lambda: hand.stats()["blocks_sent"] == blocks + 1  # noqa: E731
        _for_board_time(board, 3.0, lambda: None, until=sent)
        _for_board_time(board, 0.5, lambda: None)
        assert sent()
        assert board.grip_nmm == pytest.approx(150.0, abs=0.05 * 150.0)
        assert not console.supervisor.tripped
    finally:
        console.stop()
