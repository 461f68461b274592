"""``myohand emulate``: the pty path on the first line, a working hand behind it, clean exit."""

from __future__ import annotations

import selectors
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

from controller.devices.base import HandStatus
from controller.devices.serial import SerialHand

CLI = [sys.executable, "-m", "server.cli", "emulate"]
ROOT = Path(__file__).resolve().parents[3]


def _first_line(proc: subprocess.Popen[str], timeout_s: float = 30.0) -> str:
    assert proc.stdout is not None
    with selectors.DefaultSelector() as sel:
        sel.register(proc.stdout, selectors.EVENT_READ)
        assert sel.select(timeout_s), "the emulator printed nothing"
        return proc.stdout.readline().strip()


def test_emulate_pty_serves_a_hand_and_exits_cleanly(
    tmp_path: Path, wait_until: Callable[..., bool]
) -> None:
    link = tmp_path / "hand"
    proc = subprocess.Popen(
        [*CLI, "--pty", "--object", "none", "--link", str(link)],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        device = _first_line(proc)
        assert device.startswith("/dev/pts/")
        assert str(link.readlink()) == device
        hand = SerialHand(f"serial://{link}")
        hand.open()
        try:
            assert hand.read().status is HandStatus.OK

            def closing() -> bool:
                hand.write(100.0, 0)
                return hand.read().theta_rad > 0.2

            assert wait_until(closing)
        finally:
            hand.close()
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=30)
        assert proc.returncode == 0, err
        assert "emulator stopped" in err
        assert not link.is_symlink()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()


def test_emulate_sigint_exits_zero() -> None:
    proc = subprocess.Popen(
        [*CLI, "--pty"], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    try:
        assert _first_line(proc).startswith("/dev/pts/")
        time.sleep(0.05)
        proc.send_signal(signal.SIGINT)
        proc.communicate(timeout=30)
        assert proc.returncode == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()


def test_emulate_bad_input_is_a_usage_error() -> None:
    done = subprocess.run(
        [*CLI, "--pty", "--stiffness", "-1"], cwd=ROOT, capture_output=True, text=True, timeout=60
    )
    assert done.returncode == 2
    assert "stiffness_nmm_per_rad" in done.stderr
    done = subprocess.run(CLI, cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert done.returncode == 2
    assert "--pty" in done.stderr
