"""SimulatedHand: the Hand protocol over the true-plant kernel."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from controller.core.imc import ImcController, discretise_force_controller
from controller.design.imc import hand_design
from controller.devices.base import Hand, HandStatus
from controller.devices.simulated import SimulatedHand
from controller.plant import ContactParams, TruePlantParams
from controller.sim import simulate


def test_implements_the_protocol_and_starts_at_rest() -> None:
    hand = SimulatedHand()
    assert isinstance(hand, Hand) and hand.kind == "sim"
    with hand:
        r = hand.read()
        assert r.theta_rad == 0.0 and r.xi_true_nmm == 0.0 and r.status == HandStatus.OK
        assert hand.stats()["ticks"] == 0


def test_one_tick_per_read_as_the_loop_reads() -> None:
    # The loop's pattern: read (completes the tick the last write began), then write.
    a = SimulatedHand(TruePlantParams(contact=ContactParams(kind="none")))
    b = SimulatedHand(TruePlantParams(contact=ContactParams(kind="none")))
    assert a.read().theta_rad == 0.0  # the first read: the initial state, no step
    for _ in range(200):
        a.write(3.0, 0)
        a.read()
        b.write(3.0, 0)
        b.step()
    assert a.peek().theta_rad == b.peek().theta_rad
    expected = 3.0 / 6.0 * (1 - np.exp(-6.0 * 0.2 / 27.5))
    assert a.peek().theta_rad == pytest.approx(expected, abs=1e-12)
    assert a.stats()["ticks"] == 200


def test_torque_is_clipped_and_disable_is_the_safe_state() -> None:
    hand = SimulatedHand(TruePlantParams(torque_limit_nmm=100.0))
    hand.open()
    hand.write(1e4, 2)
    assert hand.torque_nmm == 100.0
    hand.write(float("nan"), 0)
    assert hand.torque_nmm == 0.0
    hand.write(50.0, 0)
    hand.disable()
    assert hand.torque_nmm == 0.0 and hand.peek().status == HandStatus.DISABLED
    hand.write(50.0, 0)
    hand.step()
    assert hand.theta_true_rad == 0.0  # disabled: writes do not move the motor
    hand.enable()
    hand.write(50.0, 0)
    hand.step()
    assert hand.theta_true_rad > 0.0
    hand.close()


def test_live_loop_reproduces_the_fast_simulator() -> None:
    # the same kernels: a Python per-tick loop over SimulatedHand equals simulate()
    doc = {"duration_s": 1.0, "emg": {"steps": [[0, 1.0]]}, "hand": {"noise_rad": 1e-4}, "seed": 5}
    fast = simulate(doc)
    hand = SimulatedHand(TruePlantParams(noise_rad=1e-4), seed=5)
    ctrl = ImcController(discretise_force_controller(hand_design(), 0.001))
    xi_hat = np.empty(1000)
    for k in range(1000):
        u, xi_hat[k] = ctrl.step(hand.read().theta_rad, -150.0)
        hand.write(u, 0)
    np.testing.assert_array_equal(xi_hat, fast.columns["xi_hat_nmm"])


def test_object_and_params_swap_at_the_next_tick_from_another_thread() -> None:
    hand = SimulatedHand(TruePlantParams(contact=ContactParams(kind="none")))
    for _ in range(300):
        hand.write(100.0, 0)
        hand.step()
    assert hand.peek().xi_true_nmm == 0.0  # free, still closing (about 1 rad)
    worker = threading.Thread(
        target=hand.set_object, args=(ContactParams(kind="rigid", contact_rad=0.1),)
    )
    worker.start()
    worker.join(timeout=5)
    assert hand.params.contact.kind == "none"  # not yet: applied at the next step
    hand.step()
    assert hand.params.contact.kind == "rigid"
    for _ in range(50):
        hand.step()
    assert hand.peek().xi_true_nmm == pytest.approx(-(100.0 - 6.0 * hand.theta_true_rad), rel=1e-6)
    hand.set_params(
        TruePlantParams(delay_ticks=5, contact=ContactParams(kind="rigid", contact_rad=0.1))
    )
    hand.step()
    assert len(hand.delay_line) == 6
    assert hand.peek().theta_rad == pytest.approx(hand.theta_true_rad, abs=1e-6)


def test_an_actuation_delay_holds_back_what_the_loop_writes() -> None:
    # A simulated link's latency: what the loop writes drives the motor 2 ticks later; the
    # physics can change to it (or back) while running, the angle kept.
    hand = SimulatedHand(TruePlantParams(contact=ContactParams(kind="none")))
    hand.open()
    hand.write(30.0, 0)
    hand.step()
    assert hand.theta_true_rad > 0.0
    hand.set_params(TruePlantParams(actuation_delay_ticks=2.0, contact=ContactParams(kind="none")))
    theta = []
    for _ in range(4):
        hand.write(-300.0, 0)  # opening hard from now on
        hand.step()
        theta.append(hand.theta_true_rad)
    assert theta[0] > 0.0 and theta[1] > 0.0  # the commands in flight were dropped: no torque
    assert theta[1] < theta[0]  # the spring alone, slowly
    assert theta[2] < 0.0 and theta[3] < 0.0  # then -300 N·mm: pressed on the open stop
    hand.close()


def test_bad_arguments_are_refused() -> None:
    with pytest.raises(ValueError, match="dt_s"):
        SimulatedHand(dt_s=0.0)
    with pytest.raises(ValueError, match="contact"):
        SimulatedHand().set_object("sponge")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="params"):
        SimulatedHand().set_params(None)  # type: ignore[arg-type]
