"""Calibration on the serial hand: the console identifies the emulated firmware's hand over a
real pseudo-terminal.

The emulator (``controller.devices.serial.emulator``, what ``myohand emulate --pty`` runs)
simulates a free hand with a mismatched spring, damping and Coulomb friction; everything the
console knows comes through the serial protocol (encoder counts, torque in mN·mm). The link
timeout is 0.5 s instead of 50 ms, as in the other serial tests on a shared machine: a lost
link trips ``hand`` and ends the run (the safety behaviour), which a busy test machine would
otherwise provoke.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path

import pytest

from controller.devices.emg.slider import SliderEmg
from controller.devices.serial import Emulator, SerialHand, SerialHandSettings
from controller.plant import ContactParams, TruePlantParams
from controller.runtime.console import Console, ConsoleConfig
from controller.runtime.supervisor import SafetyLimits

PLANT = TruePlantParams(
    k_scale=1.3, c_scale=1.2, coulomb_nmm=2.0, contact=ContactParams(kind="none")
)


def test_identification_over_the_serial_link(
    make_emulator: Callable[..., Emulator], tmp_path: Path
) -> None:
    emulator = make_emulator(PLANT, link_path=tmp_path / "hand")
    path = emulator.start()
    settings = SerialHandSettings(link_timeout_s=0.5, handshake_timeout_s=5.0)
    # A shared test machine stalls threads for 100 ms at times (the watchdog is tested with
    # the supervisor).
    config = ConsoleConfig(limits=SafetyLimits(watchdog_s=2.0))
    console = Console(SerialHand(f"serial://{path}", settings=settings), SliderEmg(), config)
    try:
        console.start()
        assert console.simulated is False
        # Held open at the stop first (the controller closes a free hand to the other stop).
        console.release(wait=True)
        time.sleep(1.0)
        # A loop starved for tens of ms (a shared, overloaded test machine) makes a real
        # hand's record meaningless and the guard refuses it; the run is tried again (never
        # skipped). The fit on the clock is tested without load in tests/controller/identify.
        for _attempt in range(3):
            assert console.start_identification(True, 8.0)["state"] == "running"
            assert console.safety()["tripped"] is False
            deadline = time.monotonic() + 40.0
            while console.identification()["state"] == "running" and time.monotonic() < deadline:
                time.sleep(0.2)
            ident = console.identification()
            if not (
                ident["state"] == "failed" and "timing was irregular" in (ident["reason"] or "")
            ):
                break
            time.sleep(2.0)
        assert ident["state"] == "done", (ident.get("reason"), ident.get("timing"))
        fit = ident["fit"]
        assert fit["spring_nmm_per_rad"] == pytest.approx(6.0 * 1.3, rel=0.03)
        assert fit["damping_nmms_per_rad"] == pytest.approx(27.5 * 1.2, rel=0.03)
        assert fit["coulomb_used"] and fit["coulomb_nmm"] == pytest.approx(2.0, rel=0.15)
        assert ident["excitation"]["torque_peak_nmm"] <= ident["excitation"]["torque_max_nmm"]
        # A command-to-motor delay is searched for; over the pty it is at most a few ticks.
        assert 0.0 <= fit["delay_ticks"] < 5.0
        applied = console.apply_identification()
        assert applied["model"]["source"] == "identified"
        assert console.trust()["source"] == "identified"
        assert console.safety()["tripped"] is False
    finally:
        console.stop()
