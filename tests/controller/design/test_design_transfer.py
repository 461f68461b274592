"""Eq. 7 / eq. 23 transfer functions and the eq. 30 loop gain."""

from __future__ import annotations

import numpy as np
import pytest

from controller.design import (
    H_xihat_xi,
    H_y_xi,
    H_yr,
    design_imc,
    hand_design,
    loop_gain_hinf,
)
from controller.design.transfer import loop_gain_hinf_control
from controller.plant.hand import HandModel


def _eval(M_ss, s: complex) -> np.ndarray:  # type: ignore[no-untyped-def]
    A, B, C, D = M_ss
    return D + C @ np.linalg.solve(s * np.eye(A.shape[0]) - A, B)


def _tf_eval(tf, s: complex) -> np.ndarray:  # type: ignore[no-untyped-def]
    return np.array(
        [
            [np.polyval(tf.num[i][j], s) / np.polyval(tf.den[i][j], s) for j in range(tf.ninputs)]
            for i in range(tf.noutputs)
        ]
    )


def _eq7(design, A_t, B_t, C_t, s: complex) -> tuple[np.ndarray, np.ndarray, np.ndarray]:  # type: ignore[no-untyped-def]
    """Eq. 7 evaluated at s from Sigma_f (true), Sigma_bar_f (model) and Q."""
    m = design.n_inputs
    I = np.eye(m)
    zero = np.zeros((m, m))
    sf = _eval((A_t + B_t @ design.F_eps, B_t, C_t, zero), s)
    sbf = _eval((design.A_f, design.B, design.C, zero), s)
    q = _eval((design.Q.A, design.Q.B, design.Q.C, design.Q.D), s)
    h_yr = sf @ np.linalg.inv(q @ sf + (I - q @ sbf)) @ q
    inner = np.linalg.inv(I + q @ (sf - sbf))
    return h_yr, sf @ inner @ (I - q @ sbf), inner @ q @ sf


def test_exact_model_estimate_is_first_order_filter() -> None:
    rho = 0.015
    tf = H_xihat_xi(hand_design(rho=rho))
    np.testing.assert_allclose(tf.num[0][0], [1 / rho], rtol=1e-9)
    np.testing.assert_allclose(tf.den[0][0], [1.0, 1 / rho], rtol=1e-9)


def test_exact_model_tracking_and_rejection() -> None:
    design = hand_design()
    rho, b, a_f = design.rho, HandModel().b, design.A_f[0, 0]
    np.testing.assert_allclose(H_yr(design).num[0][0], [1 / rho], rtol=1e-9)
    np.testing.assert_allclose(H_yr(design).den[0][0], [1.0, 1 / rho], rtol=1e-9)
    # H_y_xi = Sigma_f (1 - Q Sigma_f) = b s / ((s - a_f)(s + 1/rho)).
    h = H_y_xi(design)
    np.testing.assert_allclose(h.num[0][0], [b, 0.0], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(h.den[0][0], [1.0, 1 / rho - a_f, -a_f / rho], rtol=1e-9)


@pytest.mark.parametrize("omega", [0.0, 0.5, 5.0, 60.0, 900.0])
def test_mismatched_hand_matches_eq7(omega: float) -> None:
    design = hand_design()
    A_t, B_t, C_t, _ = HandModel().scaled(1.3, 0.8).state_space()
    s = 1j * omega
    expected = _eq7(design, A_t, B_t, C_t, s)
    got = [_tf_eval(f(design, A_t, B_t, C_t), s) for f in (H_yr, H_y_xi, H_xihat_xi)]
    for g, e in zip(got, expected, strict=True):
        np.testing.assert_allclose(g, e, rtol=1e-8, atol=1e-12)


def test_mismatched_mimo_matches_eq7() -> None:
    A = np.array([[-1.0, 0.0, 0.0], [0.0, -2.0, 1.0], [0.5, 0.0, -3.0]])
    B = np.array([[1.0, 0.0], [0.0, 0.0], [0.0, 1.0]])
    C = np.array([[1.0, 1.0, 0.0], [0.0, 1.0, 0.0]])
    design = design_imc(A, B, C, epsilon=0.05, rho=0.02)
    A_t = A + np.array([[0.2, 0.0, 0.0], [0.0, -0.3, 0.0], [0.0, 0.1, 0.2]])
    for omega in (0.0, 2.0, 40.0):
        s = 1j * omega
        expected = _eq7(design, A_t, B, C, s)
        got = [_tf_eval(f(design, A_t, B, C), s) for f in (H_yr, H_y_xi, H_xihat_xi)]
        for g, e in zip(got, expected, strict=True):
            np.testing.assert_allclose(g, e, rtol=1e-7, atol=1e-9)


@pytest.mark.parametrize("scales", [(1.0, 1.0), (1.3, 0.8)])
def test_eq8_limits_as_rho_shrinks(scales: tuple[float, float]) -> None:
    A_t, B_t, C_t, _ = HandModel().scaled(*scales).state_space()
    s = 1j * 3.0
    errors = []
    for rho in (0.1, 0.01, 0.001):
        design = hand_design(rho=rho)
        h_yr, h_yxi, h_est = (
            _tf_eval(f(design, A_t, B_t, C_t), s)[0, 0] for f in (H_yr, H_y_xi, H_xihat_xi)
        )
        errors.append((abs(h_yr - 1), abs(h_yxi), abs(h_est - 1)))
    for k in range(3):
        assert errors[0][k] > errors[1][k] > errors[2][k]
    assert max(errors[2]) < 0.01


def test_loop_gain_norm_is_exactly_one() -> None:
    design = hand_design()
    assert loop_gain_hinf(design) == pytest.approx(1.0, abs=1e-9)
    # control.norm's scipy method (no slycot) agrees to its own accuracy.
    assert loop_gain_hinf_control(design) == pytest.approx(1.0, abs=1e-5)
    A = np.array([[-1.0, 0.0, 0.0], [0.0, -2.0, 1.0], [0.5, 0.0, -3.0]])
    B = np.array([[1.0, 0.0], [0.0, 0.0], [0.0, 1.0]])
    C = np.array([[1.0, 1.0, 0.0], [0.0, 1.0, 0.0]])
    assert loop_gain_hinf(design_imc(A, B, C, epsilon=0.05, rho=0.02)) == pytest.approx(
        1.0, abs=1e-9
    )


def test_coupled_mimo_estimate_is_similar_to_the_filters() -> None:
    # With the right inverse, H_xihat_xi = Q Sigma = Sigma^-1 diag(1/p) Sigma (eq. 23): not
    # diagonal for a coupled plant, but proper, equal to I at DC and -> I as rho -> 0.
    A = np.array([[-1.0, 0.0, 0.0], [0.0, -2.0, 1.0], [0.5, 0.0, -3.0]])
    B = np.array([[1.0, 0.0], [0.0, 0.0], [0.0, 1.0]])
    C = np.array([[1.0, 1.0, 0.0], [0.0, 1.0, 0.0]])
    rho = 0.02
    design = design_imc(A, B, C, epsilon=0.05, rho=rho)
    tf = H_xihat_xi(design)
    for omega in (0.0, 1.0, 30.0, 500.0):
        s = 1j * omega
        sig = _eval((design.A_f, B, C, np.zeros((2, 2))), s)
        filt = np.diag([1 / (rho * s + 1), 1 / (rho * s + 1) ** 2])
        np.testing.assert_allclose(
            _tf_eval(tf, s), np.linalg.solve(sig, filt @ sig), rtol=1e-8, atol=1e-10
        )
    np.testing.assert_allclose(_tf_eval(tf, 0.0), np.eye(2), atol=1e-10)
