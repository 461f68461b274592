"""Onboard mode on the simulated board (the firmware ELF on simavr, the plant on its pins).

The board is stepped in lockstep by this test (250 µs slices, 1 ms of board time per host
tick), so nothing depends on the machine's speed. Equivalence: the paper grasp in the Python
fast simulator, in host mode over the board (the host runs ``controller/core`` and sends
TORQUE), and in onboard mode on the board (the firmware runs the controller, the host sends
SETPOINT) settles to the same ``xi_hat`` and true grip within 1 % of the step. Then the
onboard safety paths, measured at the motor pins: link loss (hold, ramp, off) and e-stop.
"""

from __future__ import annotations

import math
import os
import subprocess
import tty
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest
from numpy.typing import NDArray

from controller.core.feedback import FeedbackParams
from controller.core.imc import discretise_force_controller, imc_step
from controller.design.imc import hand_design
from controller.devices.serial.onboard import (
    LinkLossParams,
    block_crc,
    block_frames,
    block_nz,
    onboard_block,
)
from controller.devices.serial.protocol import (
    Ack,
    AckResult,
    Config,
    CtrlCommit,
    Enable,
    Encoder,
    FrameParser,
    Hello,
    HelloReply,
    Message,
    Mode,
    ModeMsg,
    OnboardPhase,
    Setpoint,
    State,
    StatusFlags,
    Torque,
    decode_message,
)
from controller.sim.presets import preset
from controller.sim.scenario import Scenario
from controller.sim.simulate import SimResult, simulate
from firmware.sim import SimulatedBoard
from firmware.sim.board import DEFAULT_ELF, FIRMWARE_DIR

STEP_NMM = 150.0  # the grasp's largest set point (E = 1: alpha = -150 N·mm)
TICKS_PER_STEP = 1  # the host's default onboard controller period: every 1 ms tick
LINK = LinkLossParams(hold_s=0.2, ramp_nmm_per_s=400.0, release_nmm=50.0)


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


@dataclass
class Lockstep:
    """The host end of the board's pty, advancing the board by whole slices."""

    board: SimulatedBoard
    fd: int = -1
    seq: int = 0
    parser: FrameParser = field(default_factory=FrameParser)
    frames: list[Encoder | State] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.fd = os.open(self.board.open_port(), os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        tty.setraw(self.fd)

    def send(self, msg: Message) -> int:
        self.seq = (self.seq + 1) % 256
        frame = msg.encode(self.seq)  # type: ignore[union-attr]
        assert os.write(self.fd, frame) == len(frame)
        return self.seq

    def slices(self, n: int) -> list[Message]:
        out: list[Message] = []
        for _ in range(n):
            self.board.step()
            while True:
                try:
                    data = os.read(self.fd, 65536)
                except BlockingIOError:
                    break
                if not data:
                    break
                out.extend(decode_message(f) for f in self.board_frames(data))
        self.frames.extend(m for m in out if isinstance(m, Encoder | State))
        return out

    def board_frames(self, data: bytes) -> list:  # type: ignore[type-arg]
        return self.parser.feed(data)

    def request(self, msg: Message) -> int | None:
        seq = self.send(msg)
        for _ in range(40):
            for reply in self.slices(1):
                if isinstance(reply, Ack) and reply.acked_seq == seq:
                    return reply.result
        return None

    def open(self, *, onboard: bool, ticks_per_step: int = TICKS_PER_STEP) -> float:
        """Handshake (and the onboard block and mode); returns the encoder's counts/rad."""
        self.slices(40)  # the firmware boots
        self.send(Hello())
        (hello,) = [m for m in self.slices(8) if isinstance(m, HelloReply)]
        assert self.request(Config(1000, 100, 600_000)) == AckResult.OK
        if onboard:
            ctrl = discretise_force_controller(hand_design(), ticks_per_step * 1e-3)
            block = onboard_block(ctrl, FeedbackParams(), LINK)
            for msg in block_frames(block):
                assert self.request(msg) == AckResult.OK
            assert self.request(CtrlCommit(block_nz(block), block_crc(block))) == AckResult.OK
            assert self.request(ModeMsg(Mode.ONBOARD)) == AckResult.OK
        assert self.request(Enable(1)) == AckResult.OK
        return hello.counts_per_rad

    def close(self) -> None:
        os.close(self.fd)
        self.board.stop()


@pytest.fixture
def lockstep(elf: Path, scenario: Scenario) -> Iterator[Lockstep]:
    host = Lockstep(SimulatedBoard(elf, scenario.plant_params(), seed=scenario.seed))
    yield host
    host.close()


@pytest.fixture(scope="module")
def scenario() -> Scenario:
    sc = preset("paper-grasp")
    emg = sc.emg.model_copy(update={"steps": [[0.0, 0.6], [1.5, 1.0]]})
    return sc.model_copy(update={"duration_s": 3.0, "emg": emg})


@pytest.fixture(scope="module")
def reference(scenario: Scenario) -> SimResult:
    return simulate(scenario)


def _run_grasp(
    host: Lockstep, ref: SimResult, *, onboard: bool, ticks_per_step: int = TICKS_PER_STEP
) -> dict[str, NDArray[np.float64]]:
    """The scenario's set points, one per 1 ms of board time; xi_hat and the true grip."""
    counts_per_rad = host.open(onboard=onboard, ticks_per_step=ticks_per_step)
    alpha = ref.columns["alpha_nmm"]
    n = len(alpha)
    xi_hat, grip = np.full(n, math.nan), np.full(n, math.nan)
    ctrl = discretise_force_controller(hand_design(), 1e-3)
    arrays, z = ctrl.arrays(), ctrl.initial_state()
    for k in range(n):
        if onboard:
            host.send(Setpoint(float(alpha[k])))
        host.slices(4)
        grip[k] = -host.board.grip_nmm  # the sim's sign: closing reaction negative
        last = host.frames[-1]
        if onboard:
            if isinstance(last, State):  # the first tick after ENABLE may have none yet
                xi_hat[k] = last.xi_hat_nmm
        else:
            u, xi_hat[k] = imc_step(arrays, z, last.counts / counts_per_rad, alpha[k], 600.0)
            host.send(Torque.from_nmm(u))
    return {"xi_hat_nmm": xi_hat, "grip_nmm": grip}


def _settled(ref: SimResult, run: dict[str, NDArray[np.float64]]) -> list[tuple[float, ...]]:
    """Per EMG segment (its last 20 %): sim xi_hat, run xi_hat, sim grip, run grip."""
    t = ref.columns["t_s"]
    out: list[tuple[float, ...]] = []
    for seg in ref.segments():
        sel = (t >= seg.t1_s - 0.2 * (seg.t1_s - seg.t0_s)) & (t < seg.t1_s - 1e-9)
        out.append(
            (
                seg.xi_hat_nmm,
                float(np.mean(run["xi_hat_nmm"][sel])),
                seg.xi_true_nmm,
                float(np.mean(run["grip_nmm"][sel])),
            )
        )
    return out


@pytest.mark.parametrize(
    "ticks_per_step", [0, 1, 4], ids=["host-mode", "onboard-1kHz", "onboard-250Hz"]
)
def test_board_grasp_settles_as_the_python_simulator(
    lockstep: Lockstep, reference: SimResult, ticks_per_step: int
) -> None:
    """ticks_per_step 0: host mode (the host runs the controller at 1 kHz, TORQUE frames);
    1: onboard at 1 kHz (the default); 4: onboard at 250 Hz (discretised at 4 ms)."""
    onboard = ticks_per_step > 0
    run = _run_grasp(lockstep, reference, onboard=onboard, ticks_per_step=max(ticks_per_step, 1))
    settled = _settled(reference, run)
    # The whole trace too (printed with -s; firmware/README.md): transients included.
    ok = ~np.isnan(run["xi_hat_nmm"])
    whole_xi = float(np.max(np.abs(run["xi_hat_nmm"][ok] - reference.columns["xi_hat_nmm"][ok])))
    whole_grip = float(np.max(np.abs(run["grip_nmm"] - reference.columns["xi_true_nmm"])))
    err = [(round(rx - sx, 3), round(rg - sg, 3)) for sx, rx, sg, rg in settled]
    print(
        f"{'host' if not onboard else f'onboard/{ticks_per_step}'}: settled (dxi_hat, dgrip) "
        f"{err} N.mm; whole trace |dxi_hat| {whole_xi:.2f}, |dgrip| {whole_grip:.2f} N.mm"
    )
    assert len(settled) == 2
    for sim_xi, run_xi, sim_grip, run_grip in settled:
        assert abs(sim_grip) > 0.6 * STEP_NMM  # the hand really squeezes
        assert abs(run_xi - sim_xi) < 0.01 * STEP_NMM, settled
        assert abs(run_grip - sim_grip) < 0.01 * STEP_NMM, settled
    if onboard:
        states = [f for f in lockstep.frames if isinstance(f, State)]
        assert len(states) > 0.99 * len(reference.columns["t_s"])  # no tick lost
        assert all(f.status & StatusFlags.ONBOARD and not f.faults for f in states)
        assert lockstep.board.stats()["resets"] == 0
        # no tick lost or merged: the STATE frames' own timestamps (the firmware's clock when
        # it served the tick) 1 ms apart, a tick served late by at most a fraction of one
        gaps = np.diff([f.timestamp_us for f in states])
        print(f"  tick spacing {gaps.min()}..{gaps.max()} us, {np.sum(gaps > 1100)} late > 0.1 ms")
        assert np.all((gaps > 500) & (gaps < 1500)), np.unique(gaps)
    if ticks_per_step == 1:
        # At the console's own rate the onboard controller is the simulator's, discretised
        # the same way: its transients follow the simulator's within a few N.mm
        # (fixed point, the encoder's counts, the pins' PWM; measured ~11 and ~9).
        assert whole_xi < 0.15 * STEP_NMM and whole_grip < 0.15 * STEP_NMM


def test_onboard_link_loss_holds_ramps_then_stops_the_motor(
    lockstep: Lockstep, reference: SimResult
) -> None:
    lockstep.open(onboard=True)
    for _ in range(800):  # squeeze at -120 N·mm for 0.8 s
        lockstep.send(Setpoint(-120.0))
        lockstep.slices(4)
    grip_before = lockstep.board.grip_nmm
    assert grip_before == pytest.approx(120.0, rel=0.05)
    lockstep.frames.clear()
    lockstep.slices(4 * 1000)  # the host falls silent for 1 s
    states = [f for f in lockstep.frames if isinstance(f, State)]
    assert len(states) == len(lockstep.frames)
    phases = [OnboardPhase(f.phase) for f in states]
    t_us = np.array([f.timestamp_us for f in states], dtype=float)
    t_us -= t_us[0]
    first = {p: t_us[phases.index(p)] / 1e6 for p in OnboardPhase if p in phases}
    # The watchdog notices at 100 ms, holds 0.2 s, ramps 170 N·mm at 400 N·mm/s (0.43 s).
    assert first[OnboardPhase.HOLD] == pytest.approx(0.1, abs=0.01)
    assert first[OnboardPhase.RAMP] == pytest.approx(0.3, abs=0.01)
    assert first[OnboardPhase.OFF] == pytest.approx(0.3 + 170 / 400, abs=0.02)
    hold = [f for f, p in zip(states, phases, strict=True) if p is OnboardPhase.HOLD]
    assert all(f.alpha_nmm == -120.0 for f in hold)  # the grip is held through the stall
    off = [f for f, p in zip(states, phases, strict=True) if p is OnboardPhase.OFF]
    assert all(f.torque_mnmm == 0 and not f.status & StatusFlags.ENABLED for f in off)
    assert all(f.status & StatusFlags.WATCHDOG for f in off)
    # At the pins: the driver is off once the ramp ended.
    lockstep.slices(8)
    assert lockstep.board.last is not None and lockstep.board.last.drive_duty == 0.0


def test_onboard_estop_stops_the_motor_within_a_tick(
    lockstep: Lockstep, reference: SimResult
) -> None:
    lockstep.open(onboard=True)
    for _ in range(300):
        lockstep.send(Setpoint(-120.0))
        lockstep.slices(4)
    assert lockstep.board.last is not None and lockstep.board.last.drive_duty != 0.0
    lockstep.send(Enable(0))
    lockstep.slices(1)  # the frame's last byte arrives within this slice
    # The main loop reads it after the tick it is in (an onboard controller step, ~1 ms with
    # the interrupts) and cuts the driver at once.
    duties = [lockstep.board.step().drive_duty for _ in range(8)]
    stopped_after = next(i for i, d in enumerate(duties) if d == 0.0)
    assert stopped_after <= 5, duties  # within 1.25 ms of the frame's arrival
    assert all(d == 0.0 for d in duties[stopped_after:])
    lockstep.send(Setpoint(-120.0))  # set points do not re-enable
    lockstep.slices(20)
    assert lockstep.board.last.drive_duty == 0.0
    assert not lockstep.frames[-1].status & StatusFlags.ENABLED
