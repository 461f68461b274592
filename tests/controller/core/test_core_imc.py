"""The discrete IMC controllers against independent continuous closed loops (python-control)."""

from __future__ import annotations

import dataclasses

import control
import numpy as np
import pytest
import scipy.integrate
import scipy.linalg

from controller.core.imc import (
    DiscreteForceController,
    ImcController,
    discretise_force_controller,
    discretise_tracking_controller,
    imc_step,
    imc_step_vector,
)
from controller.design.imc import design_imc, hand_design
from controller.design.structures import fig1_closed_loop, fig2_closed_loop, with_contact
from controller.plant import (
    ContactParams,
    TruePlantParams,
    new_plant_state,
    new_rng,
    pack_plant_params,
    plant_advance,
    plant_reset,
)
from controller.plant.true_plant import S_MEAS, S_XI

DT = 0.001
K_SPRING = 300.0  # a linear spring from theta = 0: xi = -300 theta


def _closed_loop(step, params: TruePlantParams, ref: float, n: int, *, tracking: bool = False):
    design = hand_design()
    ctrl = (discretise_tracking_controller if tracking else discretise_force_controller)(design, DT)
    arrays, z = ctrl.arrays(), ctrl.initial_state()
    p, s, rng = pack_plant_params(params), new_plant_state(params), new_rng(0)
    plant_reset(p, s, rng, 0.0)
    out = np.empty((n, 4))
    for k in range(n):
        y = s[S_MEAS]
        u, xi_hat = step(arrays, z, y, ref, params.torque_limit_nmm)
        out[k] = (y, s[S_XI], xi_hat, u)
        plant_advance(p, s, rng, u, DT)
    return out


LINEAR_SPRING = TruePlantParams(
    theta_min_rad=-1.0,
    contact=ContactParams(
        kind="sponge", contact_rad=0.0, stiffness_nmm_per_rad=K_SPRING, damping_nmms_per_rad=0.0
    ),
)


def _force_step_response(dt_s: float, n: int, alpha: float) -> np.ndarray:
    ctrl = discretise_force_controller(hand_design(), dt_s)
    arrays, z = ctrl.arrays(), ctrl.initial_state()
    p, s, rng = pack_plant_params(LINEAR_SPRING), new_plant_state(LINEAR_SPRING), new_rng(0)
    plant_reset(p, s, rng, 0.0)
    out = np.empty((n, 4))
    for k in range(n):
        u, xi_hat = imc_step(arrays, z, s[S_MEAS], alpha, 600.0)
        out[k] = (s[S_MEAS], s[S_XI], xi_hat, u)
        plant_advance(p, s, rng, u, dt_s)
    return out


def test_discrete_force_control_matches_the_continuous_closed_loop() -> None:
    alpha = -100.0
    n = 3000
    sim = _force_step_response(DT, n, alpha)
    assert np.all(sim[:, 0] >= 0.0)  # stayed in contact: the spring was linear throughout
    assert np.max(np.abs(sim[:, 3])) < 600.0  # and the torque never saturated
    # independent continuous loop: design.structures' Fig. 2 with xi = -300 y closed
    cl = with_contact(fig2_closed_loop(hand_design()), K_SPRING)
    t = DT * np.arange(n)
    resp = control.forced_response(cl, T=t, U=np.full((1, n), alpha))
    y_c, xi_hat_c = resp.outputs[0], resp.outputs[1]
    xi_c = -K_SPRING * y_c
    step_size = abs(alpha)
    # Settled (last second): the same to 0.1 % of the step.
    late = t >= 2.0
    assert np.max(np.abs(sim[late, 1] - xi_c[late])) < 1e-3 * step_size
    assert np.max(np.abs(sim[late, 2] - xi_hat_c[late])) < 1e-3 * step_size
    assert sim[-1, 1] == pytest.approx(alpha, rel=1e-3)
    # Transient (issue 2: within 1 % of the step at 1 kHz). The held torque is the mean of the
    # continuous controller's torque over the tick, so the sampled loop is second order in dt:
    # ten times faster sampling gives ~100 times less (a sampled torque would give 10 times).
    err_1k = np.max(np.abs(sim[:, 1] - xi_c))
    assert err_1k < 0.01 * step_size
    assert np.max(np.abs(sim[:, 2] - xi_hat_c)) < 0.01 * step_size
    fine = _force_step_response(DT / 10, 10 * n, alpha)[::10]
    err_10k = np.max(np.abs(fine[:, 1] - xi_c))
    assert err_10k < 0.02 * err_1k
    assert np.max(np.abs(fine[:, 2] - xi_hat_c)) < 1e-4 * step_size


def test_first_order_hold_on_y_is_closer_than_zero_order_hold() -> None:
    cl = with_contact(fig2_closed_loop(hand_design()), K_SPRING)
    n = 1500
    t = DT * np.arange(n)
    xi_c = -K_SPRING * control.forced_response(cl, T=t, U=np.full((1, n), -100.0)).outputs[0]
    errors = {}
    for hold in ("foh", "zoh"):
        ctrl = discretise_force_controller(hand_design(), DT, y_hold=hold)
        arrays, z = ctrl.arrays(), ctrl.initial_state()
        p, s, rng = pack_plant_params(LINEAR_SPRING), new_plant_state(LINEAR_SPRING), new_rng(0)
        plant_reset(p, s, rng, 0.0)
        xi = np.empty(n)
        for k in range(n):
            u, _ = imc_step(arrays, z, s[S_MEAS], -100.0, 600.0)
            xi[k] = s[S_XI]
            plant_advance(p, s, rng, u, DT)
        errors[hold] = np.max(np.abs(xi - xi_c))
    # foh: O(dt^2) loop (y extrapolated over the tick); zoh: O(dt) (y taken as held)
    assert errors["foh"] < 0.1 * errors["zoh"]


def test_estimate_stays_honest_when_the_torque_saturates() -> None:
    params = TruePlantParams(torque_limit_nmm=60.0)  # far below the 155 N·mm alpha=-150 needs
    sim = _closed_loop(imc_step, params, -150.0, 6000)
    assert np.max(np.abs(sim[:, 3])) == pytest.approx(60.0)
    theta_eq = (60.0 + 300.0 * 0.35) / (6.0 + 300.0)
    assert sim[-1, 0] == pytest.approx(theta_eq, rel=1e-4)
    xi_true = sim[-1000:, 1].mean()
    assert xi_true == pytest.approx(-(60.0 - 6.0 * theta_eq), rel=1e-3)
    # the target is out of reach, but the estimate still tells the truth
    assert sim[-1000:, 2].mean() == pytest.approx(xi_true, rel=0.01)


def test_tracking_step_matches_the_continuous_fig1_loop_and_estimates_the_contact() -> None:
    r = 0.3
    n = 3000
    sim = _closed_loop(imc_step, LINEAR_SPRING, r, n, tracking=True)
    cl = with_contact(fig1_closed_loop(hand_design()), K_SPRING)
    t = DT * np.arange(n)
    resp = control.forced_response(cl, T=t, U=np.full((1, n), r))
    # 1 % (0.24 % measured): the reference feed-through D_Q r (1833 N·mm/rad) makes the first
    # ticks very fast; the held mean torque follows them (a sampled torque is off by 1.8 %).
    assert np.max(np.abs(sim[:, 0] - resp.outputs[0])) < 0.01 * r
    assert np.max(np.abs(sim[:, 2] - resp.outputs[1])) < 0.01 * K_SPRING * r
    assert sim[-1, 0] == pytest.approx(r, rel=1e-3)  # H_yr(0) = 1
    assert sim[-1, 2] == pytest.approx(-K_SPRING * r, rel=1e-3)  # H_xihat_xi(0) = 1


def test_vector_step_tracks_and_estimates_a_two_input_plant() -> None:
    A = np.array([[-1.0, 0.5], [0.0, -2.0]])
    B = np.eye(2)
    C = np.array([[1.0, 0.0], [0.5, 1.0]])
    design = design_imc(A, B, C, epsilon=0.05, rho=0.02)
    ctrl = discretise_tracking_controller(design, DT)
    arrays, z = ctrl.arrays(), ctrl.initial_state()
    # the true plant, exactly discretised here with scipy (u + xi held over the tick)
    big = np.zeros((4, 4))
    big[:2, :2], big[:2, 2:] = A * DT, B * DT
    ez = scipy.linalg.expm(big)
    Ad, Bd = ez[:2, :2], ez[:2, 2:]
    xi = np.array([1.0, -2.0])
    r = np.array([0.4, -0.3])
    x = np.zeros(2)
    u, xi_hat = np.zeros(2), np.zeros(2)
    for _ in range(4000):
        imc_step_vector(arrays, z, C @ x, r, 1e6, u, xi_hat)
        x = Ad @ x + Bd @ (u + xi)
    np.testing.assert_allclose(C @ x, r, atol=1e-4)
    np.testing.assert_allclose(xi_hat, xi, atol=1e-3)


def test_live_wrapper_equals_the_kernel_and_resets() -> None:
    ctrl = discretise_force_controller(hand_design(), DT)
    live = ImcController(ctrl, u_limit_nmm=600.0)
    arrays, z = ctrl.arrays(), ctrl.initial_state()
    for k in range(50):
        y = 0.01 * k
        assert live.step(y, -120.0) == imc_step(arrays, z, y, -120.0, 600.0)
    np.testing.assert_array_equal(live.state, z)
    live.reset()
    assert np.all(live.state == 0.0)


def _sampled_torque_controller(dt_s: float) -> DiscreteForceController:
    """The textbook form: the continuous controller sampled (python-control), torque as sampled.

    ZOH for ``alpha`` and ``v_applied``, FOH for ``y``; outputs read at the sample.
    """
    ctrl = discretise_force_controller(hand_design(), dt_s)
    sys = control.ss(*ctrl.continuous)
    held = control.sample_system(sys[:, 1:], dt_s, method="zoh")
    ramp = control.sample_system(sys[:, 0], dt_s, method="foh")
    return dataclasses.replace(
        ctrl,
        Ad=held.A,
        Bd=np.hstack([ramp.B, held.B]),
        Cd=held.C,
        Dd=np.hstack([ramp.D, held.D]),
    )


def _run_linear_spring(ctrl: DiscreteForceController, params: TruePlantParams, n: int):
    arrays, z = ctrl.arrays(), ctrl.initial_state()
    p, s, rng = pack_plant_params(params), new_plant_state(params), new_rng(3)
    plant_reset(p, s, rng, 0.0)
    out = np.empty((n, 2))
    for k in range(n):
        u, _ = imc_step(arrays, z, s[S_MEAS], -100.0, 600.0)
        out[k] = (s[S_XI], u)
        plant_advance(p, s, rng, u, ctrl.dt_s)
    return out


def test_mean_torque_beats_the_sampled_torque_and_keeps_the_noise() -> None:
    n = 3000
    t = DT * np.arange(n)
    cl = with_contact(fig2_closed_loop(hand_design()), K_SPRING)
    xi_c = -K_SPRING * control.forced_response(cl, T=t, U=np.full((1, n), -100.0)).outputs[0]
    new, old = discretise_force_controller(hand_design(), DT), _sampled_torque_controller(DT)
    err_new = np.max(np.abs(_run_linear_spring(new, LINEAR_SPRING, n)[:, 0] - xi_c))
    err_old = np.max(np.abs(_run_linear_spring(old, LINEAR_SPRING, n)[:, 0] - xi_c))
    assert err_old > 3.0  # the half-tick delay of a sampled torque: 3.9 % of the step
    assert err_new < 0.05 * err_old
    # Encoder noise (1e-4 rad): the torque's spread, settled, stays within 2x the sampled form's.
    noisy = dataclasses.replace(LINEAR_SPRING, noise_rad=1e-4)
    std_new = np.std(_run_linear_spring(new, noisy, n)[2000:, 1])
    std_old = np.std(_run_linear_spring(old, noisy, n)[2000:, 1])
    assert 0.0 < std_new < 2.0 * std_old


def test_held_torque_is_the_continuous_mean_over_the_tick() -> None:
    """From rest (z = 0) with y a ramp through 0 at t = 0, the first held torque is the mean
    over [0, dt] of the continuous controller's torque F_eps y + v_cmd, its loop v_a = v_cmd
    closed, as python-control integrates it."""
    design = hand_design()
    ctrl = discretise_force_controller(design, DT)
    slope, alpha = 2.0, -80.0  # rad/s, N·mm
    z = ctrl.initial_state()
    z[-1] = -slope * DT  # y_prev: the ramp one tick ago (y_0 = 0, so the FOH shift is 0)
    u_held, _ = imc_step(ctrl.arrays(), z, 0.0, alpha, 1e6)
    sys = control.ss(*ctrl.continuous)  # inputs [y, alpha, v_a], outputs [xi_hat, v_cmd]
    closed = control.feedback(sys, np.array([[0.0, 0.0], [0.0, 0.0], [0.0, 1.0]]), sign=1)
    ts = np.linspace(0.0, DT, 2001)
    y = slope * ts
    u_in = np.vstack([y, np.full_like(ts, alpha), np.zeros_like(ts)])  # v_a: fed back only
    resp = control.forced_response(closed, T=ts, U=u_in)
    u_cont = float(design.F_eps[0, 0]) * y + resp.outputs[1]
    mean = scipy.integrate.trapezoid(u_cont, ts) / DT
    assert abs(u_cont[-1] - u_cont[0]) > 1.0  # the torque really moves within the tick
    assert u_held == pytest.approx(mean, abs=1e-6)
    assert abs(u_held - u_cont[0]) > 0.4  # and the mean is not the sample


def test_discrete_state_is_the_exact_sampled_controller_state() -> None:
    ctrl = discretise_force_controller(hand_design(), DT)
    Ac, Bc, Cc, Dc = ctrl.continuous
    nc = Ac.shape[0]
    sysd = control.sample_system(control.ss(Ac, Bc, Cc, Dc), DT, method="zoh")
    np.testing.assert_allclose(ctrl.Ad[:nc, :nc], sysd.A, atol=1e-12)
    # v_applied = u - F_eps x: the held u enters exactly as a ZOH input
    np.testing.assert_allclose(ctrl.Bd[:nc, 2], sysd.B[:, 2], atol=1e-12)
    np.testing.assert_array_equal(ctrl.Ad[nc:], 0.0)  # y_prev <- y
    np.testing.assert_array_equal(ctrl.Bd[nc:], [[1.0, 0.0, 0.0]])
    # free of algebraic loops: no output depends on v_applied
    assert np.all(ctrl.Dd[:, 2] == 0.0)
    assert np.all(Dc[1] == 0.0)  # continuous v_cmd: no feed-through at all
    np.testing.assert_allclose(Dc[0, 0], 27.5 / 0.015)  # xi_hat = D_Q y + ...


@pytest.mark.parametrize("dt", [0.0, -0.001, float("nan"), float("inf")])
def test_bad_tick_names_dt(dt: float) -> None:
    with pytest.raises(ValueError, match="dt_s"):
        discretise_force_controller(hand_design(), dt)


def test_live_wrapper_refuses_a_bad_limit() -> None:
    with pytest.raises(ValueError, match="u_limit_nmm"):
        ImcController(discretise_force_controller(hand_design(), DT), u_limit_nmm=0.0)


# --------------------------------------------------------------- bad inputs (issue 6)
@pytest.mark.parametrize("bad", [float("nan"), float("inf"), -float("inf")])
@pytest.mark.parametrize("which", ["y", "ref"])
def test_a_non_finite_input_leaves_the_state_untouched(which: str, bad: float) -> None:
    # Regression: a NaN angle used to return NaN and leave z NaN until a reset.
    ctrl = discretise_force_controller(hand_design(), DT)
    arrays, z = ctrl.arrays(), ctrl.initial_state()
    for _ in range(200):
        imc_step(arrays, z, 0.3, -150.0, 600.0)
    before = z.copy()
    y, ref = (bad, -150.0) if which == "y" else (0.3, bad)
    u, xi_hat = imc_step(arrays, z, y, ref, 600.0)
    assert (u, xi_hat) == (0.0, 0.0)
    assert np.array_equal(z, before)
    # The next good tick is the one the controller would have computed without the bad one.
    z_ref = before.copy()
    expected = imc_step(ctrl.arrays(), z_ref, 0.3, -150.0, 600.0)
    assert imc_step(arrays, z, 0.3, -150.0, 600.0) == expected
    assert np.array_equal(z, z_ref)


def test_vector_step_with_a_non_finite_channel_holds_every_channel() -> None:
    A = np.diag([-1.0, -2.0])
    design = design_imc(A, np.eye(2), np.eye(2), epsilon=0.05, rho=0.02)
    ctrl = discretise_force_controller(design, DT)
    arrays, z = ctrl.arrays(), ctrl.initial_state()
    u, xi = np.zeros(2), np.zeros(2)
    imc_step_vector(arrays, z, np.array([0.1, 0.2]), np.array([-1.0, -2.0]), 50.0, u, xi)
    before = z.copy()
    imc_step_vector(arrays, z, np.array([0.1, np.nan]), np.array([-1.0, -2.0]), 50.0, u, xi)
    assert np.array_equal(z, before)
    assert np.array_equal(u, [0.0, 0.0]) and np.array_equal(xi, [0.0, 0.0])
