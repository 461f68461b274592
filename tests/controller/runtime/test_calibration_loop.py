"""The calibration run inside the loop (fake clock, ticks run by the test): through the
supervisor, ended by trips, a bumpless hand-back, and apply's checked re-design."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest

from controller.devices.base import HandReading
from controller.identify import ExcitationParams
from controller.plant.contact import ContactParams
from controller.plant.true_plant import TruePlantParams
from controller.runtime.console import Console
from controller.runtime.supervisor import SafetyLimits

ConsoleMaker = Callable[..., Console]
FREE = TruePlantParams(k_scale=1.3, c_scale=1.15, contact=ContactParams(kind="none"))
RUN_S = 5.0


def _run(console: Console, ticks: int) -> dict[str, np.ndarray]:
    start = console.ring.next_seq
    console.loop.run_ticks(ticks)
    _, cols, _ = console.ring.read_since(start)
    return cols


def test_run_identifies_and_hands_back_bumplessly(make_console: ConsoleMaker) -> None:
    console = make_console(plant=FREE)
    console.loop.run_ticks(200)
    console.start_identification(True, RUN_S)
    cols = _run(console, int(RUN_S * 1000) + 200)
    ident = console.identification()
    assert ident["state"] == "done"
    assert ident["fit"]["spring_ratio"] == pytest.approx(1.3, rel=0.01)
    assert ident["fit"]["damping_ratio"] == pytest.approx(1.15, rel=0.01)
    assert not console.loop.excitation_running
    # The hand-back: the torque and the estimate continue across the last tick of the run.
    end = int(RUN_S * 1000)  # the run's ticks start at the first tick of the block
    # The first controller tick continues the run's last torque; then the controller moves
    # on at its own speed (the free hand closes toward the target), as after a reset.
    u = cols["torque_nmm"]
    assert abs(u[end] - u[end - 1]) < 1e-3
    assert abs(u[end + 1] - u[end]) < 10.0
    dxi = np.abs(np.diff(cols["xi_hat_nmm"][end - 5 : end + 5]))
    assert dxi.max() < 1.0
    assert not console.safety()["tripped"]


def test_torque_and_joint_bounds_of_the_supervisor_hold_during_the_run(
    make_console: ConsoleMaker,
) -> None:
    limits = SafetyLimits(torque_limit_nmm=12.0)
    console = make_console(plant=FREE, limits=limits)
    console.start_identification(True, RUN_S)
    session = console.model_service.session
    assert session is not None and session.run.torque_max_nmm == 12.0  # the run's own bound
    # Even a run asking for far more gets only what the supervisor lets through.
    session.run.torque_max_nmm = 1e4
    session.run.params = ExcitationParams(duration_s=RUN_S, kp_nmm_per_rad=5e3)
    cols = _run(console, int(RUN_S * 1000))
    assert np.max(np.abs(cols["torque_nmm"])) <= 12.0 + 1e-12
    assert console.safety()["torque_limited_ticks"] > 0
    assert np.all(cols["theta_rad"] <= limits.theta_max_rad)
    with pytest.raises(ValueError, match="does not fit"):
        make_console(plant=FREE, limits=SafetyLimits(theta_max_rad=0.8)).start_identification(
            True, RUN_S
        )


def test_estop_and_a_sensor_fault_abort_the_run(make_console: ConsoleMaker) -> None:
    console = make_console(plant=FREE)
    console.start_identification(True, RUN_S)
    console.loop.run_ticks(1500)
    console.estop("test")
    cols = _run(console, 100)
    ident = console.identification()
    assert ident["state"] == "aborted" and "trip: estop" in ident["reason"]
    assert np.all(cols["torque_nmm"][2:] == 0.0)
    console.reset()
    console.loop.run_ticks(50)
    assert not console.safety()["tripped"] and not console.loop.excitation_running

    console.start_identification(True, RUN_S)
    console.loop.run_ticks(1000)
    hand = console.hand
    original = hand.read
    hand.read = lambda: HandReading(float("nan"), float("nan"))  # type: ignore[method-assign]
    console.loop.run_ticks(5)
    hand.read = original  # type: ignore[method-assign]
    ident = console.identification()
    assert ident["state"] == "aborted" and "sensor" in ident["reason"]


def test_apply_redesigns_for_the_identified_model_and_keeps_it(make_console: ConsoleMaker) -> None:
    console = make_console(plant=FREE)
    with pytest.raises(ValueError, match="no identified model"):
        console.apply_identification()
    console.start_identification(True, RUN_S)
    console.loop.run_ticks(int(RUN_S * 1000) + 10)
    result = console.apply_identification(wait=False)
    console.loop.run_ticks(10)
    model = result["model"]
    assert model["source"] == "identified"
    assert model["spring_nmm_per_rad"] == pytest.approx(7.8, rel=0.01)
    design = console.loop.active.design
    assert design.A[0, 0] == pytest.approx(-7.8 / (27.5 * 1.15), rel=0.01)
    # A later re-design keeps the identified model.
    console.redesign(0.005, 0.02, wait=False)
    console.loop.run_ticks(10)
    assert console.loop.active.design.A[0, 0] == pytest.approx(design.A[0, 0])
    assert console.hand_model()["source"] == "identified"
    assert console.trust()["level"] == "good"
