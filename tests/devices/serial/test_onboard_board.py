"""Onboard mode on the simulated board (the firmware ELF on simavr, the plant on its pins).

The board is stepped in lockstep by this test (250 µs slices, 1 ms of board time per host
tick), so nothing depends on the machine's speed. Equivalence: the paper grasp in the Python
fast simulator, in host mode over the board (the host runs ``controller/core`` and sends
TORQUE), and in onboard mode on the board (the firmware runs the controller, the host sends
SETPOINT) gives the same ``xi_hat`` and true grip within 1 % of the step, tick by tick over
the whole trace, when the simulator is given the delay the board really has from an encoder
sample to the torque computed from it (measured at the pins in the same run: the firmware's
tick, plus host mode's tick of transport); settled, also against the simulator without it.
Then the onboard safety paths, measured at the motor pins: link loss (hold, ramp, off) and
e-stop.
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
from firmware.sim.board import DEFAULT_ELF, F_CPU_HZ, FIRMWARE_DIR, PinReport

STEP_NMM = 150.0  # the grasp's largest set point (E = 1: alpha = -150 N·mm)
TICKS_PER_STEP = 1  # the host's default onboard controller period: every 1 ms tick
LINK = LinkLossParams(hold_s=0.2, ramp_nmm_per_s=400.0, release_nmm=50.0)
TICK_S = 1e-3  # the firmware's tick
TCCR1B = 0x81  # Timer1's clock select: the firmware's micros() counts from the write that sets it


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
    pins: list[PinReport] = field(default_factory=list)
    clock_origin_s: float = math.nan

    def __post_init__(self) -> None:
        self.fd = os.open(self.board.open_port(), os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        tty.setraw(self.fd)
        self.clock_origin_s = self._boot_to_timer1()

    def _boot_to_timer1(self) -> float:
        """Run the core from power-on, 8 cycles at a time, until the firmware starts Timer1:
        the zero of its microsecond clock (the frames' timestamps), after the C start-up.
        Then on to the next slice boundary, so the slices keep their grid."""
        core, slice_cycles = self.board.board, self.board.slice_cycles
        while not core.peek(TCCR1B)[0]:
            assert core.cycle < F_CPU_HZ // 10, "the firmware did not start Timer1 in 0.1 s"
            core.run_until(core.cycle + 8)
        origin_s = core.cycle / F_CPU_HZ
        core.run_until(-(-core.cycle // slice_cycles) * slice_cycles)
        return origin_s

    def send(self, msg: Message) -> int:
        self.seq = (self.seq + 1) % 256
        frame = msg.encode(self.seq)  # type: ignore[union-attr]
        assert os.write(self.fd, frame) == len(frame)
        return self.seq

    def slices(self, n: int) -> list[Message]:
        out: list[Message] = []
        for _ in range(n):
            self.pins.append(self.board.step())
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
    doc = preset("paper-grasp").model_dump(mode="json")
    doc["emg"]["steps"] = [[0.0, 0.6], [1.5, 1.0]]
    return Scenario.model_validate({**doc, "duration_s": 3.0})


@pytest.fixture(scope="module")
def reference(scenario: Scenario) -> SimResult:
    """The paper's loop in the Python simulator (the torque acts from the tick it is computed)."""
    return simulate(scenario)


def _with_delay(scenario: Scenario, delay_ticks: float, ticks_per_step: int) -> Scenario:
    """The scenario at the controller's rate, its torque acting ``delay_ticks`` (of that rate)
    after the tick that computed it."""
    doc = scenario.model_dump(mode="json")
    doc["hand"]["actuation_delay_ticks"] = delay_ticks
    return Scenario.model_validate({**doc, "rate_hz": 1.0 / (ticks_per_step * TICK_S)})


@dataclass(frozen=True)
class BoardRun:
    """The grasp on the board, per controller step ``j`` (the simulator's tick ``j``).

    ``grip_nmm`` is the true grip at step ``j``'s encoder sample (the simulator's sign, < 0
    squeezing); ``delay_s`` the board time from that sample to the firmware's write of the
    torque computed from it to the driver (NaN where the write changed nothing at the pins).
    """

    t_s: NDArray[np.float64]
    xi_hat_nmm: NDArray[np.float64]
    alpha_nmm: NDArray[np.float64]
    grip_nmm: NDArray[np.float64]
    delay_s: NDArray[np.float64]


def _run_grasp(
    host: Lockstep, ref: SimResult, *, onboard: bool, ticks_per_step: int = TICKS_PER_STEP
) -> BoardRun:
    """The scenario's set points on the board; per controller step its estimate, its set
    point, the true grip at its encoder sample and the delay from that sample to the pins.

    Onboard, the host sends the set point every 1 ms of board time. In host mode it steps the
    controller on each ENCODER frame as soon as the frame is in (the board's next slice) and
    sends the torque at once.
    """
    counts_per_rad = host.open(onboard=onboard, ticks_per_step=ticks_per_step)
    host.board.record()
    n_frames, n_pins = len(host.frames), len(host.pins)
    alpha = ref.columns["alpha_nmm"]
    ctrl = discretise_force_controller(hand_design(), 1e-3)
    arrays, z = ctrl.arrays(), ctrl.initial_state()
    # per step: the frame of its encoder sample, its estimate, its set point, its torque
    steps: list[tuple[int, float, float, int]] = []
    if onboard:
        for k in range(len(alpha)):
            host.send(Setpoint(float(alpha[k])))
            host.slices(4)
    else:
        while len(steps) < len(alpha):
            seen = len(host.frames)
            host.slices(1)
            for i in range(seen, len(host.frames)):
                y = host.frames[i].counts / counts_per_rad
                u, xi_hat = imc_step(arrays, z, y, alpha[len(steps)], 600.0)
                cmd = Torque.from_nmm(u)
                host.send(cmd)
                steps.append((i - n_frames, xi_hat, float(alpha[len(steps)]), cmd.torque_mnmm))
    frames = host.frames[n_frames:]
    if onboard:
        # Step 0 is the first tick that used the scenario's set point; the controller then
        # steps every ticks_per_step ticks and holds its outputs in between.
        i0 = next(i for i, f in enumerate(frames) if getattr(f, "alpha_nmm", None) == alpha[0])
        for i in range(i0, len(frames), ticks_per_step):
            f = frames[i]
            assert isinstance(f, State)
            held = frames[i : i + ticks_per_step]
            assert all(h.torque_mnmm == f.torque_mnmm for h in held), "not a step tick"
            steps.append((i, f.xi_hat_nmm, f.alpha_nmm, f.torque_mnmm))
    frame_s = host.clock_origin_s + np.array([f.timestamp_us for f in frames]) * 1e-6
    at, xi_hat, used_alpha, torque = (np.array(c) for c in zip(*steps, strict=True))
    sample_s = frame_s[at]  # the firmware reads the encoder as it stamps the tick
    history = host.board.history()  # per slice: board time, duty, theta, grip (> 0), vib
    grip = -np.interp(sample_s, history[:, 0], history[:, 3])
    # When a step's torque reached the driver: the first tick at or after its sample that
    # applied it (its frame reports the applied torque), then that tick's write to the driver
    # (duty, direction, enable: one burst within the tick). A step whose torque repeats one of
    # the last few is left out: its tick would be ambiguous.
    writes = np.unique([p.drive_set_s for p in host.pins[n_pins:] if p.drive_set_s > 0.0])
    applied = np.array([f.torque_mnmm for f in frames])
    delay_s = np.full(len(steps), math.nan)
    for j in range(4, len(steps)):
        if torque[j] in torque[j - 4 : j]:
            continue
        later = np.flatnonzero(applied[at[j] :] == torque[j])
        if len(later) == 0:
            continue
        tick_s = frame_s[at[j] + later[0]]
        w = writes[np.searchsorted(writes, tick_s) :]
        if len(w) and w[0] < tick_s + TICK_S:
            delay_s[j] = w[0] - sample_s[j]
    t_s = np.arange(len(steps)) * ticks_per_step * TICK_S
    return BoardRun(
        t_s=t_s, xi_hat_nmm=xi_hat, alpha_nmm=used_alpha, grip_nmm=grip, delay_s=delay_s
    )


def _settled(ref: SimResult, run: BoardRun) -> list[tuple[float, ...]]:
    """Per EMG segment (its last 20 %): sim xi_hat, run xi_hat, sim grip, run grip."""
    out: list[tuple[float, ...]] = []
    for seg in ref.segments():
        t = run.t_s
        sel = (t >= seg.t1_s - 0.2 * (seg.t1_s - seg.t0_s)) & (t < seg.t1_s - 1e-9)
        out.append(
            (
                seg.xi_hat_nmm,
                float(np.mean(run.xi_hat_nmm[sel])),
                seg.xi_true_nmm,
                float(np.mean(run.grip_nmm[sel])),
            )
        )
    return out


def _whole_trace(ref: SimResult, run: BoardRun) -> tuple[float, float]:
    """Largest |run - sim| of xi_hat and of the true grip, tick by tick, over the whole run."""
    n = min(len(run.t_s), ref.n_samples)
    assert np.array_equal(run.alpha_nmm[:n], ref.columns["alpha_nmm"][:n])  # the same ticks
    d_xi = run.xi_hat_nmm[:n] - ref.columns["xi_hat_nmm"][:n]
    d_grip = run.grip_nmm[:n] - ref.columns["xi_true_nmm"][:n]
    return float(np.max(np.abs(d_xi))), float(np.max(np.abs(d_grip)))


@pytest.mark.parametrize(
    "ticks_per_step", [0, 1, 4], ids=["host-mode", "onboard-1kHz", "onboard-250Hz"]
)
def test_board_grasp_follows_the_python_simulator(
    lockstep: Lockstep, scenario: Scenario, reference: SimResult, ticks_per_step: int
) -> None:
    """ticks_per_step 0: host mode (the host runs the controller at 1 kHz, TORQUE frames);
    1: onboard at 1 kHz (the default); 4: onboard at 250 Hz (discretised at 4 ms)."""
    onboard = ticks_per_step > 0
    period = max(ticks_per_step, 1)
    run = _run_grasp(lockstep, reference, onboard=onboard, ticks_per_step=period)
    # The delay the board has, measured at its pins in this run: the simulator is given it.
    delay_s = run.delay_s[np.isfinite(run.delay_s)]
    assert len(delay_s) > 0.3 * len(run.t_s)  # the transients change the torque every step
    delay_ticks = float(np.median(delay_s)) / (period * TICK_S)
    delayed = simulate(_with_delay(scenario, delay_ticks, period))
    whole_xi, whole_grip = _whole_trace(delayed, run)
    # The same run against the simulator without the delay (the paper's loop), for contrast.
    undelayed_xi, undelayed_grip = _whole_trace(simulate(_with_delay(scenario, 0.0, period)), run)
    settled = _settled(reference, run)
    err = [(round(rx - sx, 3), round(rg - sg, 3)) for sx, rx, sg, rg in settled]
    p5, p95 = np.percentile(delay_s, [5, 95]) * 1e3
    print(
        f"{'host' if not onboard else f'onboard/{ticks_per_step}'}: settled (dxi_hat, dgrip) "
        f"{err} N.mm; delay {np.median(delay_s) * 1e3:.3f} ms ({p5:.3f}..{p95:.3f}); whole "
        f"trace |dxi_hat| {whole_xi:.2f}, |dgrip| {whole_grip:.2f} N.mm (without the delay "
        f"{undelayed_xi:.2f}, {undelayed_grip:.2f})"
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
    # The whole trace, transients included, tick by tick: within 1 % of the step.
    assert whole_xi < 0.01 * STEP_NMM and whole_grip < 0.01 * STEP_NMM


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
