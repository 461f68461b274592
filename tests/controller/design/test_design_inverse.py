"""The approximate inverse Q (eq. 6, eq. 36), relative degrees and invariant zeros."""

from __future__ import annotations

import math

import control
import numpy as np
import pytest

from controller.design import (
    DesignError,
    approximate_inverse,
    design_imc,
    hand_design,
    relative_degrees,
)
from controller.design.inverse import invariant_zeros
from controller.design.transfer import tf_from_ss
from controller.plant.hand import HandModel

RHO = 0.015


def sigma_f(A_f: np.ndarray, B: np.ndarray, C: np.ndarray, s: complex) -> np.ndarray:
    """C (sI - A_f)^-1 B, evaluated directly (independent of the package)."""
    return C @ np.linalg.solve(s * np.eye(A_f.shape[0]) - A_f, B)


def q_of(q, s: complex) -> np.ndarray:  # type: ignore[no-untyped-def]
    return q.D + q.C @ np.linalg.solve(s * np.eye(q.A.shape[0]) - q.A, q.B)


# A coupled 3-state, 2x2 plant with relative degrees (1, 2).
A2 = np.array([[-1.0, 0.0, 0.0], [0.0, -2.0, 1.0], [0.5, 0.0, -3.0]])
B2 = np.array([[1.0, 0.0], [0.0, 0.0], [0.0, 1.0]])
C2 = np.array([[1.0, 1.0, 0.0], [0.0, 1.0, 0.0]])


def test_hand_inverse_is_eq36_with_corrected_feedthrough() -> None:
    hand = HandModel()
    design = hand_design(epsilon=0.00408, rho=RHO)
    F = design.F_eps[0, 0]
    q = design.Q
    assert design.relative_degrees == (1,)
    assert q.A.shape == (1, 1)
    np.testing.assert_allclose(q.A, [[-1.0 / RHO]], rtol=1e-12)
    np.testing.assert_allclose(q.B, [[1.0]], rtol=1e-12)
    gamma_coeff = (hand.spring_nmm_per_rad - F) / RHO - hand.damping_nmms_per_rad / RHO**2
    np.testing.assert_allclose(q.C, [[gamma_coeff]], rtol=1e-10)
    np.testing.assert_allclose(q.D, [[hand.damping_nmms_per_rad / RHO]], rtol=1e-12)
    assert q.D[0, 0] == pytest.approx(1833.333, abs=1e-3)
    assert hand.spring_nmm_per_rad - F == pytest.approx(245.17, abs=0.01)


def test_hand_q_sigma_is_first_order_filter_in_coefficients() -> None:
    design = hand_design(rho=RHO)
    product = control.series(
        control.ss(design.A_f, design.B, design.C, 0.0),
        control.ss(design.Q.A, design.Q.B, design.Q.C, design.Q.D),
    )
    tf = tf_from_ss(product)
    num, den = np.asarray(tf.num[0][0]), np.asarray(tf.den[0][0])
    np.testing.assert_allclose(num, [1.0 / RHO], rtol=1e-9)
    np.testing.assert_allclose(den, [1.0, 1.0 / RHO], rtol=1e-9)


def test_mimo_relative_degrees_one_and_two() -> None:
    design = design_imc(A2, B2, C2, epsilon=0.01, rho=0.02)
    assert design.relative_degrees == (1, 2)
    assert relative_degrees(A2, B2, C2) == (1, 2)


@pytest.mark.parametrize("omega", [0.0, 0.1, 1.0, 7.0, 50.0, 300.0, 5000.0])
def test_mimo_right_inverse_gives_the_diagonal_filters(omega: float) -> None:
    rho = 0.02
    design = design_imc(A2, B2, C2, epsilon=0.01, rho=rho)
    s = 1j * omega
    product = sigma_f(design.A_f, design.B, design.C, s) @ q_of(design.Q, s)
    expected = np.diag([1.0 / (rho * s + 1.0), 1.0 / (rho * s + 1.0) ** 2])
    scale = np.abs(np.diag(expected)).max()
    np.testing.assert_allclose(product, expected, rtol=1e-9, atol=1e-9 * scale)


def test_mimo_product_coefficients() -> None:
    rho = 0.02
    design = design_imc(A2, B2, C2, epsilon=0.01, rho=rho)
    product = control.series(
        control.ss(design.Q.A, design.Q.B, design.Q.C, design.Q.D),
        control.ss(design.A_f, design.B, design.C, np.zeros((2, 2))),
    )
    tf = tf_from_ss(product)
    np.testing.assert_allclose(tf.num[0][0], [1 / rho], rtol=1e-9)
    np.testing.assert_allclose(tf.den[0][0], [1, 1 / rho], rtol=1e-9)
    np.testing.assert_allclose(tf.num[1][1], [1 / rho**2], rtol=1e-9)
    np.testing.assert_allclose(tf.den[1][1], [1, 2 / rho, 1 / rho**2], rtol=1e-9)
    for i, j in ((0, 1), (1, 0)):
        assert np.max(np.abs(tf.num[i][j])) < 1e-9


def test_diagonal_plant_left_and_right_forms_coincide() -> None:
    rho = 0.03
    A = np.array([[-1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -2.0, -3.0]])
    B = np.array([[2.0, 0.0], [0.0, 0.0], [0.0, 1.0]])
    C = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    design = design_imc(A, B, C, epsilon=0.05, rho=rho)
    assert design.relative_degrees == (1, 2)
    for omega in (0.0, 0.5, 20.0, 400.0):
        s = 1j * omega
        sig, q = sigma_f(design.A_f, design.B, design.C, s), q_of(design.Q, s)
        expected = np.diag([1 / (rho * s + 1), 1 / (rho * s + 1) ** 2])
        np.testing.assert_allclose(sig @ q, expected, rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(q @ sig, expected, rtol=1e-9, atol=1e-12)


def test_coupled_example_left_form_is_improper_right_form_is_proper() -> None:
    # Sigma = [[1/s, 1/s], [0, 1/s^2]] (row relative degrees 1, 2).
    A_f = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, 0.0]])
    B = np.array([[1.0, 1.0], [0.0, 0.0], [0.0, 1.0]])
    C = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    rho = 0.1
    assert relative_degrees(A_f, B, C) == (1, 2)
    q = approximate_inverse(A_f, B, C, rho)
    growth = []
    for omega in (1e2, 1e3, 1e4):
        s = 1j * omega
        sig = sigma_f(A_f, B, C, s)
        np.testing.assert_allclose(sig, [[1 / s, 1 / s], [0, 1 / s**2]], rtol=1e-12)
        filt = np.diag([1 / (rho * s + 1), 1 / (rho * s + 1) ** 2])
        np.testing.assert_allclose(sig @ q_of(q, s), filt, rtol=1e-9, atol=1e-12)
        # Q is proper: bounded by its feed-through at high frequency.
        assert np.abs(q_of(q, s)).max() < 2 * np.abs(q.D).max() + 1.0
        growth.append(abs((filt @ np.linalg.inv(sig))[0, 1]))
    # The left form diag(1/p) Sigma^-1 grows like omega: improper.
    assert growth[1] / growth[0] == pytest.approx(10.0, rel=0.01)
    assert growth[2] / growth[1] == pytest.approx(10.0, rel=0.01)


def test_relative_degree_of_an_integrator_chain() -> None:
    A = np.diag([1.0, 1.0], k=1)  # x1' = x2, x2' = x3, x3' = u
    B = np.array([[0.0], [0.0], [1.0]])
    assert relative_degrees(A, B, np.array([[1.0, 0.0, 0.0]])) == (3,)
    assert relative_degrees(A, B, np.array([[0.0, 1.0, 0.0]])) == (2,)
    assert relative_degrees(A, B, np.array([[0.0, 0.0, 1.0]])) == (1,)


def test_third_order_plant_has_third_order_filter() -> None:
    A = np.array([[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [-1.0, -2.0, -2.0]])
    B = np.array([[0.0], [0.0], [1.0]])
    C = np.array([[1.0, 0.0, 0.0]])
    rho = 0.05
    design = design_imc(A, B, C, epsilon=0.1, rho=rho)
    assert design.relative_degrees == (3,)
    assert design.Q.A.shape == (3, 3)
    for omega in (0.0, 1.0, 30.0):
        s = 1j * omega
        value = (sigma_f(design.A_f, B, C, s) @ q_of(design.Q, s))[0, 0]
        assert value == pytest.approx(1 / (rho * s + 1) ** 3, rel=1e-9)


def test_invariant_zeros_of_known_plants() -> None:
    # (s + 2) / ((s + 1)(s + 3)) and (s - 2) / ((s + 1)(s + 3)).
    A = np.diag([-1.0, -3.0])
    B = np.array([[1.0], [1.0]])
    zeros = invariant_zeros(A, B, np.array([[0.5, 0.5]]))
    np.testing.assert_allclose(zeros, [-2.0], atol=1e-12)
    zeros = invariant_zeros(A, B, np.array([[-1.5, 2.5]]))
    np.testing.assert_allclose(zeros, [2.0], atol=1e-12)
    assert invariant_zeros(*HandModel().state_space()[:3]).size == 0


def test_minimum_phase_plant_with_a_zero_is_accepted() -> None:
    A = np.diag([-1.0, -3.0])
    B = np.array([[1.0], [1.0]])
    C = np.array([[0.5, 0.5]])
    rho = 0.01
    design = design_imc(A, B, C, epsilon=0.01, rho=rho)
    assert design.relative_degrees == (1,)
    # The zero at -2 becomes a pole of Q: order (n - d) zero dynamics + d filter = 2.
    assert design.Q.A.shape == (2, 2)
    assert np.max(np.linalg.eigvals(design.Q.A).real) < 0
    poles = np.sort(np.linalg.eigvals(design.Q.A).real)
    np.testing.assert_allclose(poles, [-1 / rho, -2.0], rtol=1e-9)
    for omega in (0.0, 3.0, 200.0):
        s = 1j * omega
        value = (sigma_f(design.A_f, B, C, s) @ q_of(design.Q, s))[0, 0]
        assert value == pytest.approx(1 / (rho * s + 1), rel=1e-9)
    assert math.isfinite(float(design.Q.D[0, 0]))


def test_random_square_plants_get_the_exact_filters() -> None:
    # Seeded random plants up to 5 states and 3 inputs; every accepted design must satisfy
    # Sigma_bar_f Q = diag((rho s + 1)^-d_i), have a stable Q and a minimal Q of order n.
    rng = np.random.default_rng(1)
    accepted = 0
    for _ in range(120):
        n = int(rng.integers(1, 6))
        m = int(rng.integers(1, min(n, 3) + 1))
        A, B, C = rng.normal(size=(n, n)), rng.normal(size=(n, m)), rng.normal(size=(m, n))
        if rng.random() < 0.5:
            B = B * (rng.random((n, 1)) < 0.6)  # zero rows give higher relative degrees
        try:
            design = design_imc(A, B, C, epsilon=0.05, rho=0.02)
        except DesignError:
            continue
        accepted += 1
        q = design.Q
        assert q.A.shape == (n, n)
        assert np.max(np.linalg.eigvals(q.A).real) < 0
        for omega in (0.0, 1.0, 100.0):
            s = 1j * omega
            filt = np.diag([(0.02 * s + 1.0) ** -d for d in design.relative_degrees])
            product = sigma_f(design.A_f, design.B, design.C, s) @ q_of(q, s)
            np.testing.assert_allclose(product, filt, atol=1e-8)
    assert accepted >= 30
