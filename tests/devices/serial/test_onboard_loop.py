"""The console's loop with a hand in onboard mode: it forwards ``alpha`` and reads ``xi_hat``.

A fake onboard hand (the simulated hand's angle, a scripted onboard sample) records what
the loop sends: never TORQUE, one SETPOINT per tick with the loop's own ``alpha``, the
design at start and after a re-tune; the loop records the hand's estimate and torque.
"""

from __future__ import annotations

import math

from controller.design.types import ImcDesign
from controller.devices.base import HandReading
from controller.devices.emg.slider import SliderEmg
from controller.devices.serial.protocol import OnboardPhase
from controller.devices.serial.session import OnboardSample
from controller.devices.simulated import SimulatedHand
from controller.runtime.console import Console, ConsoleConfig


class FakeOnboardHand:
    kind = "serial"
    onboard = True

    def __init__(self) -> None:
        self.sim = SimulatedHand()
        self.setpoints: list[float] = []
        self.torques: list[float] = []
        self.designs: list[ImcDesign] = []
        self.onboard_sample = OnboardSample(-42.5, 17.25, -100.0, 1, OnboardPhase.TRACK)

    def open(self) -> None:
        self.sim.open()

    def close(self) -> None:
        self.sim.close()

    def read(self) -> HandReading:
        return self.sim.read()

    def write(self, torque_nmm: float, feedback_level: int) -> None:
        self.torques.append(torque_nmm)

    def write_setpoint(self, alpha_nmm: float) -> None:
        self.setpoints.append(alpha_nmm)

    def set_design(self, design: ImcDesign) -> None:
        self.designs.append(design)

    def disable(self) -> None:
        self.sim.disable()

    def enable(self) -> None:
        self.sim.enable()

    def stats(self) -> dict[str, object]:
        return {"kind": self.kind}


def test_loop_forwards_alpha_and_records_the_hands_estimate() -> None:
    t = [0.0]

    def clock() -> float:
        return t[0]

    def sleep(dt_s: float) -> None:
        t[0] += max(dt_s, 0.0)

    hand = FakeOnboardHand()
    emg = SliderEmg()
    console = Console(hand, emg, ConsoleConfig(spin_s=0.0), clock=clock, sleep=sleep)  # type: ignore[arg-type]
    console.open()
    try:
        assert [d.rho for d in hand.designs] == [console.config.rho]  # sent at start
        emg.set_level(1.0)
        console.loop.run_ticks(200)
        assert hand.torques == []  # no TORQUE in onboard mode: the hand runs the controller
        assert len(hand.setpoints) == 200
        latest = console.ring.latest()
        assert latest is not None
        _, row = latest
        assert row["alpha_nmm"] == hand.setpoints[-1] == -150.0  # eq. 37 at E = 1
        assert row["xi_hat_nmm"] == -42.5 and row["torque_nmm"] == 17.25
        console.redesign(0.005, 0.02, wait=False)
        console.loop.run_ticks(2)
        assert [d.rho for d in hand.designs][-1] == 0.02  # a re-tune reaches the hand
        assert math.isclose(hand.designs[-1].epsilon, 0.005)
    finally:
        console.stop()
