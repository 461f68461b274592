"""The closed-loop simulator: the issue's must-be-true settling, mismatch bias, determinism."""

from __future__ import annotations

import control
import numpy as np
import pytest

from controller.design.imc import hand_design
from controller.design.structures import fig2_closed_loop, with_contact
from controller.plant import (
    HandModel,
    new_plant_state,
    new_rng,
    pack_plant_params,
    plant_advance,
    plant_reset,
)
from controller.plant.true_plant import S_MEAS
from controller.sim import SAMPLE_COLUMNS, preset, simulate
from controller.sim.scenario import Scenario, load_scenario


@pytest.fixture(scope="module")
def paper() -> object:
    return simulate(preset("paper-grasp"))


def test_columns_shape_and_timing(paper) -> None:
    assert tuple(paper.columns) == SAMPLE_COLUMNS
    assert paper.n_samples == 10_000
    np.testing.assert_allclose(paper.columns["t_s"][:3], [0.0, 0.001, 0.002])
    assert paper.columns["t_s"][-1] == pytest.approx(9.999)
    short = simulate({"duration_s": 5.0})
    assert short.n_samples == 5000


def test_exact_model_settles_every_segment_to_alpha(paper) -> None:
    segments = paper.segments()
    assert [s.emg for s in segments] == [0.0, 0.6, 1.0, 0.2]
    for seg in segments:
        assert seg.t1_s - seg.t0_s >= 2.0
        alpha = -50.0 * seg.emg - 100.0  # eq. 37, computed here from E
        assert seg.alpha_nmm == pytest.approx(alpha)
        assert seg.xi_true_nmm == pytest.approx(alpha, rel=0.01)
        assert seg.xi_hat_nmm == pytest.approx(seg.xi_true_nmm, rel=0.01)
        assert seg.theta_rad == pytest.approx(0.35 + abs(alpha) / 300.0, rel=0.01)


def _mismatched(k_scale: float, c_scale: float) -> Scenario:
    sc = preset("paper-grasp")
    return sc.model_copy(
        update={"hand": sc.hand.model_copy(update={"k_scale": k_scale, "c_scale": c_scale})}
    )


def test_stiffer_spring_gives_the_dc_bias_the_algebra_predicts() -> None:
    # At DC the loop forces xi_hat -> alpha (eq. 25) whatever the plant; the true reflection
    # differs by the spring torque the model does not know: xi_hat - xi = (K_model - K_true) theta.
    res = simulate(_mismatched(1.3, 1.2))
    for seg in res.segments():
        assert seg.xi_hat_nmm == pytest.approx(seg.alpha_nmm, rel=0.005)
        predicted = (6.0 - 7.8) * seg.theta_rad
        assert seg.bias_nmm == pytest.approx(predicted, rel=0.05)
        assert seg.bias_nmm < -1.0  # reported, not hidden: about 1 % of the grip
        assert seg.xi_true_ripple_nmm < 0.5


def test_k_plus_30_c_minus_20_is_unstable_in_contact_and_the_summary_shows_it() -> None:
    # Independent check (design.structures): the continuous loop around the true plant with
    # 20 % less damping, in contact with the 300 N·mm/rad sponge, has a pole in the RHP.
    hand = HandModel().scaled(1.3, 0.8)
    d_total = hand.damping_nmms_per_rad + 0.2  # the sponge's damping adds to the hand's
    A_t = np.array([[-hand.spring_nmm_per_rad / d_total]])
    B_t = np.array([[1.0 / d_total]])
    cl = with_contact(fig2_closed_loop(hand_design(), A_true=A_t, B_true=B_t), 300.0)
    assert np.max(np.linalg.eigvals(cl.A).real) > 0.0
    assert np.max(control.poles(with_contact(fig2_closed_loop(hand_design()), 300.0)).real) < 0
    res = simulate(_mismatched(1.3, 0.8))
    ripples = [seg.xi_true_ripple_nmm for seg in res.segments()]
    assert min(ripples) > 50.0  # a limit cycle between the stops, in plain sight
    assert np.max(np.abs(res.columns["torque_nmm"])) == pytest.approx(600.0)


def test_same_seed_same_run_and_noise_changes_with_the_seed() -> None:
    doc = {
        "duration_s": 1.0,
        "hand": {"noise_rad": 0.001, "encoder_counts_per_rad": 2000},
        "emg": {"steps": [[0, 0.5]]},
        "seed": 7,
    }
    a, b = simulate(doc), simulate(doc)
    for name in SAMPLE_COLUMNS:
        np.testing.assert_array_equal(a.columns[name], b.columns[name])
    c = simulate({**doc, "seed": 8})
    assert not np.array_equal(a.columns["theta_rad"], c.columns["theta_rad"])


def test_release_free_closing_and_rigid_objects_behave() -> None:
    free = simulate({"duration_s": 6.0, "object": {"kind": "none"}, "emg": {"steps": [[0, 1]]}})
    # with nothing to grasp the hand closes to the stop, which then pushes back with alpha
    assert free.columns["theta_rad"][-1] == pytest.approx(1.6, abs=0.01)
    assert free.segments()[0].xi_true_nmm == pytest.approx(-150.0, rel=0.01)
    rigid = simulate({"duration_s": 3.0, "object": {"kind": "rigid"}, "emg": {"steps": [[0, 1]]}})
    seg = rigid.segments()[0]
    assert seg.xi_true_nmm == pytest.approx(-150.0, rel=0.01)
    assert seg.xi_hat_nmm == pytest.approx(seg.xi_true_nmm, rel=0.01)
    assert seg.theta_rad == pytest.approx(0.35 + 150.0 / 1e5, abs=1e-4)


def test_feedback_level_follows_the_estimate(paper) -> None:
    level = paper.columns["feedback_level"]
    expected = np.clip(np.abs(paper.columns["xi_hat_nmm"]) / 200.0, 0, 1)
    np.testing.assert_allclose(level, expected, atol=1e-12)


def test_an_actuation_delay_drives_the_plant_with_the_torques_of_earlier_ticks() -> None:
    # The hand's actuation_delay_ticks: the torque column computed at tick k drives the plant
    # from k + 2.5 (a firmware's or a link's delay); the same torques, replayed half a tick
    # at a time 5 halves late through the paper's plant, give the same measured angles.
    doc = {"duration_s": 2.0, "emg": {"kind": "steps", "steps": [[0.0, 1.0]]}}
    res = simulate({**doc, "hand": {"actuation_delay_ticks": 2.5}})
    plant = Scenario.model_validate(doc).plant_params()
    p, s, rng = pack_plant_params(plant), new_plant_state(plant), new_rng(0)
    plant_reset(p, s, rng, 0.0)
    halves = [0.0] * 5 + [*np.repeat(res.columns["torque_nmm"], 2)]
    replayed = [s[S_MEAS]]
    for k in range(2 * res.n_samples - 2):
        plant_advance(p, s, rng, halves[k], 0.0005)
        if k % 2 == 1:
            replayed.append(s[S_MEAS])
    np.testing.assert_allclose(res.columns["theta_rad"], replayed, rtol=0.0, atol=1e-12)
    # It is the transient that changes, not where the loop settles.
    paper = simulate(doc)
    assert np.max(np.abs(res.columns["xi_true_nmm"] - paper.columns["xi_true_nmm"])) > 5.0
    np.testing.assert_allclose(
        res.columns["xi_true_nmm"][-200:], paper.columns["xi_true_nmm"][-200:], atol=0.2
    )
    with pytest.raises(ValueError, match=r"hand\.actuation_delay_ticks"):
        load_scenario({**doc, "hand": {"actuation_delay_ticks": -1.0}})
