"""controller.identify against the simulator's known parameters and independent fits.

- the excitation stays within its torque bound and its angle window on any hand in the
  accepted mismatch range, and aborts when the angle leaves the window;
- the equation-error fit (``scipy.linalg.lstsq`` on Savitzky-Golay derivatives) recovers the
  simulated true plant's ``2kr^2``, ``2cr^2`` and Coulomb friction, agrees with
  ``numpy.linalg.lstsq`` on the same regressors and with an *output-error* fit
  (``scipy.optimize.least_squares`` on the simulated angle), a different method;
- the trust rules: the damping margin from the eigenvalues, the band's bias against the
  simulator's true reflection.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.optimize import least_squares

from controller.identify import (
    ExcitationParams,
    ExcitationRun,
    ModelBelief,
    assess,
    band,
    critical_damping_ratio,
    fit_plant,
    simulate_angle,
)
from controller.identify.fit import regression_data
from controller.plant import HandModel, TruePlantParams
from controller.plant.contact import ContactParams
from controller.plant.true_plant import (
    S_MEAS,
    S_XI,
    new_plant_state,
    new_rng,
    pack_plant_params,
    plant_advance,
    plant_reset,
)

DT = 1e-3
MODEL = HandModel()


def _excite(plant: TruePlantParams, params: ExcitationParams | None = None) -> ExcitationRun:
    """Drive the simulator's plant kernel with a run, the way the loop does."""
    p, s, rng = pack_plant_params(plant), new_plant_state(plant), new_rng(3)
    plant_reset(p, s, rng, 0.0)
    run = ExcitationRun(
        params or ExcitationParams(duration_s=8.0),
        DT,
        MODEL.spring_nmm_per_rad,
        MODEL.damping_nmms_per_rad,
        plant.theta_min_rad,
        plant.theta_max_rad,
        400.0,
    )
    run.start(float(s[S_MEAS]))
    while not run.finished:
        theta = float(s[S_MEAS])
        u = run.command(theta)
        run.record(theta, u, 0.0)
        plant_advance(p, s, rng, u, DT)
    return run


def _free(**kw: float) -> TruePlantParams:
    return TruePlantParams(contact=ContactParams(kind="none"), **kw)  # type: ignore[arg-type]


def _fit(run: ExcitationRun, **kw: str) -> object:
    return fit_plant(
        run.theta_rad,
        run.torque_nmm,
        DT,
        window_rad=run.window_rad,
        skip_ticks=run.move_ticks,
        **kw,
    )


@pytest.mark.parametrize(("k_scale", "c_scale"), [(1.0, 1.0), (1.3, 0.85), (0.5, 2.0), (3.0, 0.5)])
def test_excitation_is_bounded_and_the_fit_recovers_the_true_plant(
    k_scale: float, c_scale: float
) -> None:
    run = _excite(_free(k_scale=k_scale, c_scale=c_scale))
    assert run.state == "done"
    assert np.nanmax(np.abs(run.torque_nmm)) <= run.torque_max_nmm
    after = run.theta_rad[run.move_ticks :]
    lo, hi = run.window_rad
    assert lo <= after.min() and after.max() <= hi
    fit = _fit(run)
    assert fit.spring_nmm_per_rad == pytest.approx(6.0 * k_scale, rel=0.01)
    assert fit.damping_nmms_per_rad == pytest.approx(27.5 * c_scale, rel=0.01)
    assert fit.r2 > 0.999
    assert not fit.coulomb_used


@pytest.mark.parametrize("delay_ticks", [0.5, 1.091, 2.3])
def test_the_fit_finds_the_plant_s_actuation_delay(delay_ticks: float) -> None:
    fit = _fit(_excite(_free(k_scale=1.3, c_scale=0.85, actuation_delay_ticks=delay_ticks)))
    assert fit.delay_ticks == pytest.approx(delay_ticks, abs=0.01)
    assert fit.spring_nmm_per_rad == pytest.approx(7.8, rel=0.001)
    assert fit.damping_nmms_per_rad == pytest.approx(23.375, rel=0.001)


def test_coulomb_friction_is_found_when_present_and_left_out_when_not() -> None:
    run = _excite(_free(k_scale=1.3, c_scale=0.85, coulomb_nmm=3.0))
    fit = _fit(run)
    assert fit.coulomb_used
    assert fit.coulomb_nmm == pytest.approx(3.0, rel=0.05)
    assert fit.spring_nmm_per_rad == pytest.approx(7.8, rel=0.02)
    assert fit.damping_nmms_per_rad == pytest.approx(23.375, rel=0.02)
    assert fit.residual_rms_nmm < fit.residual_rms_without_coulomb_nmm
    # Forcing it out costs accuracy: the friction shows up as a biased damping.
    without = _fit(run, coulomb="no")
    assert abs(without.damping_nmms_per_rad - 23.375) > abs(fit.damping_nmms_per_rad - 23.375)


def test_noisy_quantised_encoder_still_within_three_percent() -> None:
    run = _excite(_free(k_scale=1.3, c_scale=0.85, noise_rad=1e-3, encoder_counts_per_rad=650.0))
    fit = _fit(run)
    assert fit.spring_nmm_per_rad == pytest.approx(7.8, rel=0.03)
    assert fit.damping_nmms_per_rad == pytest.approx(23.375, rel=0.03)
    # The standard errors are honest: the true values within 4 of them.
    assert abs(fit.spring_nmm_per_rad - 7.8) < 4 * fit.spring_se
    assert abs(fit.damping_nmms_per_rad - 23.375) < 4 * fit.damping_se


def test_same_regressors_numpy_lstsq_agrees() -> None:
    run = _excite(_free(k_scale=1.3, c_scale=0.85, coulomb_nmm=2.0))
    fit = _fit(run, coulomb="yes")
    th, dth, tau = regression_data(
        run.theta_rad,
        run.torque_nmm,
        DT,
        window_rad=run.window_rad,
        window_ticks=fit.window_ticks,
        skip_ticks=run.move_ticks,
    )
    beta, *_ = np.linalg.lstsq(np.column_stack([th, dth, np.sign(dth)]), tau, rcond=None)
    assert beta == pytest.approx(
        [fit.spring_nmm_per_rad, fit.damping_nmms_per_rad, fit.coulomb_nmm], rel=1e-9
    )


def test_output_error_fit_with_scipy_least_squares_agrees() -> None:
    """A different method: simulate the angle from the applied torque and fit K, D to it."""
    run = _excite(_free(k_scale=1.3, c_scale=0.85))
    fit = _fit(run)
    start = run.move_ticks
    theta, tau = run.theta_rad, run.torque_nmm

    def residual(x: np.ndarray) -> np.ndarray:
        sim = simulate_angle(theta[start], tau[start:-1], DT, x[0], x[1])
        return sim - theta[start:]

    ls = least_squares(residual, x0=[6.0, 27.5], x_scale=[1.0, 5.0])
    assert ls.success
    assert ls.x[0] == pytest.approx(fit.spring_nmm_per_rad, rel=0.005)
    assert ls.x[1] == pytest.approx(fit.damping_nmms_per_rad, rel=0.005)
    assert ls.x == pytest.approx([7.8, 23.375], rel=0.005)


def test_run_aborts_when_the_angle_leaves_the_window() -> None:
    # A hand far softer than the model with no tracking: the feed-forward overshoots.
    params = ExcitationParams(
        duration_s=8.0, kp_nmm_per_rad=0.0, amplitude_rad=0.55, center_rad=0.8
    )
    run = _excite(_free(k_scale=0.2, c_scale=1.0), params)
    assert run.state == "aborted"
    assert "left the excitation window" in (run.reason or "")
    assert run.index < run.n


def test_excitation_that_does_not_fit_the_joint_range_is_refused() -> None:
    with pytest.raises(ValueError, match="does not fit"):
        ExcitationRun(ExcitationParams(center_rad=1.4), DT, 6.0, 27.5, 0.0, 1.6, 400.0)
    with pytest.raises(ValueError, match="duration_s"):
        ExcitationParams(duration_s=1.0)


def test_critical_damping_from_the_eigenvalues() -> None:
    crit = critical_damping_ratio(0.00408, 0.015)
    assert 0.8 < crit < 0.9
    from controller.design import hand_design
    from controller.design.stability import classify
    from controller.design.structures import fig2_closed_loop

    design = hand_design()
    for ratio, stable in ((crit + 0.01, True), (crit - 0.01, False)):
        A, B, C, _ = MODEL.scaled(1.0, ratio).state_space()
        verdict = classify(fig2_closed_loop(design, A, B, C).A, expected_integrators=1)
        assert verdict.stable is stable


def test_band_bias_matches_the_simulators_true_reflection() -> None:
    """Grasping a sponge with a stiffer true spring: true grip = shown grip + bias."""
    plant = TruePlantParams(k_scale=1.6, c_scale=1.0)
    p, s, rng = pack_plant_params(plant), new_plant_state(plant), new_rng(1)
    plant_reset(p, s, rng, 0.8)
    theta = float(s[S_MEAS])
    # At rest with torque tau: the model reads xi_hat = K_m theta - tau, the truth xi.
    tau = 6.0 * 1.6 * theta - float(s[S_XI])
    for _ in range(20_000):
        plant_advance(p, s, rng, tau + 40.0, DT)
    theta = float(s[S_MEAS])
    xi_true = float(s[S_XI])
    xi_hat = MODEL.spring_nmm_per_rad * theta - (tau + 40.0)
    belief = ModelBelief(9.6, 27.5, 0.0, 0.01, 0.01, 0.0, "identified")
    bias, _half = band(belief, MODEL, theta, 0.0)
    assert -xi_hat + bias == pytest.approx(-xi_true, abs=1e-6)
    verdict = assess(
        belief,
        MODEL,
        epsilon=0.00408,
        rho=0.015,
        theta_rad=theta,
        theta_dot_rad_s=0.0,
        xi_hat_nmm=xi_hat,
        alpha_nmm=-100.0,
    )
    assert verdict["band_low_nmm"] <= -xi_true <= verdict["band_high_nmm"]
    assert math.isclose(verdict["bias_nmm"], bias)


def test_trust_levels_and_reasons() -> None:
    kw = dict(epsilon=0.00408, rho=0.015, theta_dot_rad_s=0.0, xi_hat_nmm=-100.0, alpha_nmm=-100.0)
    exact = ModelBelief(6.0, 27.5, 0.0, 0.01, 0.01, 0.0, "identified", 0.5)
    assert assess(exact, MODEL, theta_rad=1.0, **kw)["level"] == "good"
    assumed = assess(ModelBelief.assumed(MODEL), MODEL, theta_rad=1.0, **kw)
    assert assumed["level"] == "degraded"
    assert "not_identified" in {r["code"] for r in assumed["reasons"]}
    stiff = ModelBelief(6.0 * 3.0, 27.5, 0.0, 0.01, 0.01, 0.0, "identified", 0.5)
    v = assess(stiff, MODEL, theta_rad=1.5, **kw)  # bias 18 N·mm: 18 % of 100
    assert v["level"] == "degraded" and v["reasons"][0]["code"] == "bias"
    v = assess(stiff, MODEL, theta_rad=1.5, **{**kw, "alpha_nmm": -50.0})
    assert v["level"] == "degraded"  # the target floor is 100 N·mm
    soft_damping = ModelBelief(6.0, 27.5 * 0.8, 0.0, 0.01, 0.01, 0.0, "identified", 0.5)
    v = assess(soft_damping, MODEL, theta_rad=1.0, **kw)
    assert v["level"] == "do-not-trust" and v["reasons"][0]["code"] == "damping"
    near = ModelBelief(6.0, 27.5 * 0.9, 0.0, 0.01, 0.01, 0.0, "identified", 0.5)
    assert assess(near, MODEL, theta_rad=1.0, **kw)["level"] == "degraded"
    residual = ModelBelief(6.0, 27.5, 0.0, 0.01, 0.01, 0.0, "identified", 20.0)
    v = assess(residual, MODEL, theta_rad=1.0, **kw)
    assert v["level"] == "do-not-trust" and v["reasons"][0]["code"] == "residual"


def test_a_real_hand_with_uneven_ticks_is_fitted_on_its_clock() -> None:
    """Ticks 0.5-3 ms apart (a loaded host) while the hand's physics runs on the clock: the
    fit on the tick count is wrong, on the clock (``resample_on_clock``) right."""
    from controller.identify.fit import resample_on_clock

    K, D = 7.8, 33.0
    gen = np.random.default_rng(5)
    run = ExcitationRun(ExcitationParams(duration_s=8.0), DT, 6.0, 27.5, 0.0, 1.6, 400.0)
    run.start(0.0)
    theta, clock = 0.0, 0.0
    while not run.finished:
        u = run.command(theta)
        run.record(theta, u, 0.0, clock)
        step = float(gen.choice([0.5e-3, 1e-3, 1e-3, 3e-3]))
        target = u / K
        theta = target + (theta - target) * math.exp(-K / D * step)
        clock += step
    assert run.timing_problem() is not None
    naive = _fit(run)
    assert (
        abs(naive.spring_nmm_per_rad / K - 1) > 0.1 or abs(naive.damping_nmms_per_rad / D - 1) > 0.1
    )
    grid, th, tau = resample_on_clock(run.clock_s, run.theta_rad, run.torque_nmm, DT)
    skip = int(np.searchsorted(grid, run.clock_s[run.move_ticks]))
    fit = fit_plant(th, tau, DT, window_rad=run.window_rad, skip_ticks=skip)
    assert fit.spring_nmm_per_rad == pytest.approx(K, rel=0.02)
    assert fit.damping_nmms_per_rad == pytest.approx(D, rel=0.02)


def test_trial_trust_block_checks_the_band_against_the_true_grip() -> None:
    from controller.identify.trial import trust_metrics
    from controller.sim import Scenario, simulate

    doc = {
        "duration_s": 6.0,
        "hand": {"kind": "sim", "k_scale": 1.6},
        "emg": {"kind": "steps", "steps": [[0, 0.0], [3, 1.0]]},
    }
    cols = simulate(Scenario.model_validate(doc)).columns
    # No calibration: the assumed ±15 % spring does not cover a 60 % stiffer hand.
    assumed = trust_metrics(cols, None, doc)
    assert assumed["source"] == "assumed" and assumed["level"] == "degraded"
    assert assumed["band_coverage"] < 0.5
    # The console's belief after an identification of this hand: the band covers the truth.
    known = ModelBelief(9.6, 27.5, 0.0, 0.01, 0.05, 0.0, "identified", 0.1).as_dict()
    snap = {"model_belief": known, "design": {"epsilon": 0.00408, "rho": 0.015}}
    identified = trust_metrics(cols, snap, doc)
    assert identified["source"] == "identified"
    assert identified["band_coverage"] > 0.9
    assert identified["max_bias_nmm"] > 1.0  # the model in use is still the nominal one
