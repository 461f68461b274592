"""The console against the real firmware: ``myohand serve --hand serial://PTY`` on the board.

The paper's grasp (a sponge, the default object) with the slider and with scripted EMG (the
console's ``script:FILE`` source), run twice on the same scenario: over the simulated board
(the firmware ELF on simavr) and over the Python emulator (``myohand emulate``'s). The true
grip comes from the plant behind each (the board's, and the emulator's ``SimulatedHand``); the
set point map is the console's default, ``grip = 100 + 50 E`` N·mm.
"""

from __future__ import annotations

import json
import os
import subprocess
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import httpx
import numpy as np
import pytest

from bench._serve import spawn_serve
from controller.devices.serial import Emulator, EmulatorSettings
from controller.devices.simulated import SimulatedHand
from controller.plant import TruePlantParams
from firmware.sim import SimulatedBoard

SPONGE = TruePlantParams()
"""The paper's grasp: the default sponge (as ``myohand emulate``'s default)."""


def _target_grip_nmm(level: float) -> float:
    return 100.0 + 50.0 * level  # alpha = -(50 E + 100), the console's default map


@dataclass
class Segment:
    """One hold of the scenario: the target grip, the step into it and the grip measured."""

    name: str
    target_nmm: float
    step_nmm: float
    grip_nmm: float = float("nan")

    @property
    def error_nmm(self) -> float:
        return self.grip_nmm - self.target_nmm


class _Serve:
    """``myohand serve`` on a free loopback port, for the serial hand at ``device``."""

    def __init__(self, device: str, data_dir: Path, log: Path) -> None:
        env = {k: v for k, v in os.environ.items() if k != "MYOHAND_TOKEN"}
        self.data_dir = data_dir
        self.log = log
        self.proc, self.base = spawn_serve(
            data_dir, log, env=env, args=["--hand", f"serial://{device}"], timeout_s=120.0
        )

    def healthy(self) -> bool:
        assert self.proc.poll() is None, self.log.read_text()[-3000:]
        try:
            health = httpx.get(self.base + "/api/health", timeout=1).json()
        except (httpx.HTTPError, ValueError):
            return False
        return bool(health.get("hand", {}).get("state") == "connected")

    def get(self, path: str) -> dict:  # type: ignore[type-arg]
        return httpx.get(self.base + path, timeout=5).json()  # type: ignore[no-any-return]

    def post(self, path: str, **kwargs: object) -> httpx.Response:
        r = httpx.post(self.base + path, timeout=10, **kwargs)  # type: ignore[arg-type]
        assert r.is_success, r.text
        return r

    def put(self, path: str, **kwargs: object) -> httpx.Response:
        r = httpx.put(self.base + path, timeout=10, **kwargs)  # type: ignore[arg-type]
        assert r.is_success, r.text
        return r

    def stop(self) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()


def _wait(cond: Callable[[], bool], timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if cond():
            return True
        time.sleep(0.02)
    return cond()


class _Tripped(Exception):
    """The console tripped during a hold (its safety state is the argument)."""


def _hold(serve: _Serve, grip: Callable[[], float], seconds: float, tail_s: float = 0.3) -> float:
    """Sample the true grip every 5 ms for ``seconds``; the mean over the last ``tail_s``.

    The console must not trip during the hold (a link loss would show here, not only as a
    dropped grip). A trip left from before the hold (the hand connecting, a link loss on a
    starved machine) is cleared first, as the operator would.
    """
    if serve.get("/api/health")["safety"]["tripped"]:
        serve.post("/api/reset")
    trips = serve.get("/api/health")["safety"]["trips"]
    samples: list[tuple[float, float]] = []
    t0 = time.monotonic()
    while (t := time.monotonic() - t0) < seconds:
        samples.append((t, grip()))
        time.sleep(0.005)
    tail = np.array([g for t, g in samples if t >= seconds - tail_s])
    safety = serve.get("/api/health")["safety"]
    if safety["trips"] != trips or safety["tripped"]:
        raise _Tripped(safety)
    return float(tail.mean())


def _scenario(serve: _Serve, grip: Callable[[], float], attempts: int = 3) -> list[Segment]:
    """:func:`_scenario_once`, again from the start (at most ``attempts`` times) if the
    console tripped during a hold: on a starved machine the link times out now and then
    (50 ms without a frame), which is the machine's doing, not the firmware's. Every attempt
    that completes is a clean run; the grip figures are asserted on it."""
    assert _wait(serve.healthy, 240.0), serve.log.read_text()[-3000:]  # bounds a failure only
    failures: list[str] = []
    for _ in range(attempts):
        try:
            return _scenario_once(serve, grip)
        except _Tripped as exc:
            failures.append(str(exc))
            serve.put("/api/emg/source", json={"url": "slider"})
    raise AssertionError(f"the console tripped in each of {attempts} attempts: {failures}")


def _scenario_once(serve: _Serve, grip: Callable[[], float]) -> list[Segment]:
    """Release, grasp with the slider at 1.0, then scripted EMG: E = 0.2, then 1.0."""
    serve.post("/api/reset")  # a trip while the hand was connecting
    serve.put("/api/emg", json={"level": 1.0})
    serve.post("/api/release")
    released = Segment("released", 0.0, 0.0, _hold(serve, grip, 1.0))
    serve.post("/api/grasp")
    slider = Segment("slider E=1.0", _target_grip_nmm(1.0), _target_grip_nmm(1.0))
    slider.grip_nmm = _hold(serve, grip, 2.5)
    # Scripted EMG: the console's script source (steps from the first poll after the switch).
    # (a file in the console's EMG script folder, <data-dir>/scripts: the API opens no other)
    script = serve.data_dir / "scripts" / "steps.json"
    script.parent.mkdir(parents=True, exist_ok=True)
    script.write_text(json.dumps({"steps": [[0.0, 0.2], [3.0, 1.0]]}))
    serve.put("/api/emg/source", json={"url": "script:steps.json"})
    step = _target_grip_nmm(1.0) - _target_grip_nmm(0.2)
    # Each tail ends ~0.3 s before the next step (the script starts at the loop's next poll).
    low = Segment("scripted E=0.2", _target_grip_nmm(0.2), step, _hold(serve, grip, 2.7))
    high = Segment("scripted E=1.0", _target_grip_nmm(1.0), step, _hold(serve, grip, 3.0))
    serve.put("/api/emg/source", json={"url": "slider"})
    return [released, slider, low, high]


def _on_board(firmware_elf: Path, tmp_path: Path) -> list[Segment]:
    board = SimulatedBoard(firmware_elf, SPONGE, link_path=tmp_path / "board")
    board.start()
    serve = _Serve(str(tmp_path / "board"), tmp_path / "data-board", tmp_path / "board.log")
    try:
        return _scenario(serve, lambda: board.grip_nmm)
    finally:
        serve.stop()
        board.stop()


def _on_emulator(tmp_path: Path) -> list[Segment]:
    hand = SimulatedHand(SPONGE, dt_s=1e-3, seed=0)
    settings = EmulatorSettings(torque_limit_nmm=SPONGE.torque_limit_nmm)
    emulator = Emulator(hand, settings=settings, link_path=tmp_path / "emu")
    emulator.start()
    serve = _Serve(str(tmp_path / "emu"), tmp_path / "data-emu", tmp_path / "emu.log")
    try:
        return _scenario(serve, lambda: -hand.read().xi_true_nmm)
    finally:
        serve.stop()
        emulator.stop()


@pytest.mark.slow
def test_the_paper_grasp_on_the_firmware_reaches_the_target_as_on_the_python_emulator(
    firmware_elf: Path, tmp_path: Path
) -> None:
    # One after the other: two consoles' 1 kHz loops at once would starve a 2-core machine.
    on_emulator = _on_emulator(tmp_path)
    on_board = _on_board(firmware_elf, tmp_path)
    for emu, board in zip(on_emulator, on_board, strict=True):
        if emu.step_nmm == 0.0:  # released: the finger is off the sponge
            assert abs(board.grip_nmm) < 1.0 and abs(emu.grip_nmm) < 1.0
            continue
        tol = 0.05 * emu.step_nmm
        assert abs(emu.error_nmm) <= tol, emu
        assert abs(board.error_nmm) <= tol, board
        assert abs(board.grip_nmm - emu.grip_nmm) <= tol, (board, emu)
