"""One contract for every ``Hand``: the simulated hand, the serial hand over the Python
emulator, and the serial hand over the reference firmware on the simulated board.

All run the same free plant (no object). The simulated hand moves one tick per ``advance``;
the emulator and the board (``firmware/sim``: the firmware binary in simavr, locked to the
wall clock) run their own 1 kHz clock behind a pseudo-terminal, so the rig writes once per
millisecond and waits (with a generous bound that only limits a failure).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Iterator

import pytest

from controller.devices.base import Hand, HandReading, HandStatus
from controller.devices.serial import Emulator, SerialHand
from controller.devices.simulated import SimulatedHand
from controller.plant import ContactParams, TruePlantParams
from firmware.sim.board import DEFAULT_ELF, SimulatedBoard

FREE = TruePlantParams(contact=ContactParams(kind="none"))
DT_S = 0.001


class Rig:
    """A hand and a way to let time pass: one tick per read (sim) or wall-clock ms (serial)."""

    def __init__(self, hand: Hand, *, simulated: bool) -> None:
        self.hand = hand
        self.simulated = simulated

    def run(
        self,
        torque_nmm: float | None,
        until: Callable[[HandReading], bool],
        max_ticks: int = 5000,
    ) -> bool:
        """Write ``torque_nmm`` (None: do not write) each tick until ``until(read())``."""
        deadline = time.monotonic() + 10.0
        for _ in range(max_ticks):
            if torque_nmm is not None:
                self.hand.write(torque_nmm, 1)
            if not self.simulated:
                time.sleep(DT_S)
            if until(self.hand.read()):
                return True
            if not self.simulated and time.monotonic() > deadline:
                break
        return until(self.hand.read())


@pytest.fixture(params=["sim", "serial", "board"])
def rig(request: pytest.FixtureRequest) -> Iterator[Rig]:
    if request.param == "sim":
        hand = SimulatedHand(FREE, dt_s=DT_S)
        hand.open()
        yield Rig(hand, simulated=True)
        hand.close()
        return
    device: Emulator | SimulatedBoard
    if request.param == "serial":
        device = Emulator(SimulatedHand(FREE, dt_s=DT_S))
    else:
        device = SimulatedBoard(DEFAULT_ELF, FREE)  # make firmware builds the ELF
    path = device.start()
    serial_hand = SerialHand(f"serial://{path}")
    try:
        serial_hand.open()
        yield Rig(serial_hand, simulated=False)
    finally:
        serial_hand.close()
        device.stop()


def test_protocol_and_kind(rig: Rig) -> None:
    assert isinstance(rig.hand, Hand)
    # A simulated hand says "sim"; the emulator and the firmware's board speak the serial
    # protocol, so their hand says "serial".
    assert rig.hand.kind == ("sim" if isinstance(rig.hand, SimulatedHand) else "serial")
    stats = rig.hand.stats()
    assert isinstance(stats, dict)
    assert stats["kind"] == rig.hand.kind


def test_open_hand_reads_ok_at_rest(rig: Rig) -> None:
    reading = rig.hand.read()
    assert isinstance(reading, HandReading)
    assert reading.status is HandStatus.OK
    assert reading.faults == ()
    assert reading.theta_rad == pytest.approx(0.0, abs=1e-3)


def test_a_constant_torque_closes_the_hand(rig: Rig) -> None:
    assert rig.run(100.0, lambda r: r.theta_rad > 0.3)
    # Still closing, and the readings stay healthy.
    theta = rig.hand.read().theta_rad
    assert rig.run(100.0, lambda r: r.theta_rad > theta + 0.05)
    assert rig.hand.read().status is HandStatus.OK


def test_disable_gives_zero_torque_until_enable(rig: Rig) -> None:
    assert rig.run(100.0, lambda r: r.theta_rad > 0.3)
    rig.hand.disable()
    rig.hand.disable()  # idempotent
    assert rig.hand.read().status is HandStatus.DISABLED
    theta = rig.hand.read().theta_rad
    # Writes are ignored while disabled: the return springs open the hand.
    assert rig.run(100.0, lambda r: r.theta_rad < theta - 0.01)
    assert rig.hand.read().status is HandStatus.DISABLED
    rig.hand.enable()  # type: ignore[attr-defined]
    assert rig.hand.read().status is HandStatus.OK
    assert rig.run(100.0, lambda r: r.theta_rad > theta)


def test_nan_torque_is_zero_and_never_raises(rig: Rig) -> None:
    assert not rig.run(math.nan, lambda r: r.theta_rad > 0.01, max_ticks=200)
    assert rig.hand.read().status is HandStatus.OK


def test_close_is_idempotent_and_read_survives(rig: Rig) -> None:
    rig.hand.close()
    rig.hand.close()
    reading = rig.hand.read()
    assert reading.status is not HandStatus.OK
    rig.hand.write(10.0, 0)
    rig.hand.disable()
    rig.hand.open()
    assert rig.hand.read().status is HandStatus.OK
    assert rig.run(100.0, lambda r: r.theta_rad > 0.1)
