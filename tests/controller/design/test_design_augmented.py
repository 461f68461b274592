"""Eqs 12-29: the augmented system, the permutation T and its blocks."""

from __future__ import annotations

import numpy as np
import pytest

from controller.design import augmented_system, design_imc, hand_design
from controller.design.stability import classify

A2 = np.array([[-1.0, 0.0, 0.0], [0.0, -2.0, 1.0], [0.5, 0.0, -3.0]])
B2 = np.array([[1.0, 0.0], [0.0, 0.0], [0.0, 1.0]])
C2 = np.array([[1.0, 1.0, 0.0], [0.0, 1.0, 0.0]])


def _eq20(design) -> np.ndarray:  # type: ignore[no-untyped-def]
    """Eq. 20 written out from the design's matrices."""
    A_f, B, C, q = design.A_f, design.B, design.C, design.Q
    n, n_q = A_f.shape[0], q.A.shape[0]
    Z = np.zeros
    BDC, BCq, BqC = B @ q.D @ C, B @ q.C, q.B @ C
    return np.block(
        [
            [A_f + BDC, BCq, -BDC, -BDC, -BCq],
            [BqC, q.A, Z((n_q, n)), -BqC, Z((n_q, n_q))],
            [Z((n, n)), Z((n, n_q)), A_f, Z((n, n)), Z((n, n_q))],
            [Z((n, n)), Z((n, n_q)), -BDC, A_f, -BCq],
            [Z((n_q, n)), Z((n_q, n_q)), BqC, Z((n_q, n)), q.A],
        ]
    )


@pytest.mark.parametrize(
    "design",
    [hand_design(), design_imc(A2, B2, C2, epsilon=0.05, rho=0.02)],
    ids=["hand", "mimo"],
)
def test_transformed_system_is_eq20_to_22(design) -> None:  # type: ignore[no-untyped-def]
    aug = augmented_system(design)
    n, n_q, m = design.n_states, design.Q.A.shape[0], design.n_inputs
    np.testing.assert_allclose(aug.T @ aug.T.T, np.eye(aug.T.shape[0]))
    np.testing.assert_allclose(aug.A_e_bar, _eq20(design), atol=1e-12 * np.abs(aug.A_e).max())
    assert np.all(aug.A_e21 == 0.0)  # eq. 28
    # Eq. 21: B_e_xi_bar = (B, 0, B, 0, 0) in the order (x, eta, e, x_til, mu).
    expected_b = np.vstack([design.B, np.zeros((n_q, m)), design.B, np.zeros((n + n_q, m))])
    np.testing.assert_allclose(aug.B_e_xi_bar, expected_b)
    # Eq. 22 with the permutation applied: xi_hat = D_Q C e + C_Q mu.
    expected_c = np.hstack(
        [np.zeros((m, n + n_q)), design.Q.D @ design.C, np.zeros((m, n)), design.Q.C]
    )
    np.testing.assert_allclose(aug.C_e_xihat_bar, expected_c)
    k = n + n_q
    assert aug.A_e11.shape == (k, k) and aug.A_e22.shape == (2 * n + n_q, 2 * n + n_q)


def test_hand_block_eigenvalues() -> None:
    design = hand_design()
    aug = augmented_system(design)
    a_f, rho = design.A_f[0, 0], design.rho
    # A_e11 closes Sigma_bar_f Q = 1/(rho s + 1) in positive feedback: char. polynomial
    # (s - a_f)(rho s + 1 - 1) -> eigenvalues {0, a_f}.
    np.testing.assert_allclose(np.sort(np.linalg.eigvals(aug.A_e11).real), [a_f, 0.0], atol=1e-9)
    np.testing.assert_allclose(
        np.sort(np.linalg.eigvals(aug.A_e22).real), [-1 / rho, a_f, a_f], rtol=1e-7
    )


def test_augmented_is_lyapunov_stable_with_one_integrator_per_channel() -> None:
    for design in (hand_design(), design_imc(A2, B2, C2, epsilon=0.05, rho=0.02)):
        verdict = classify(augmented_system(design).A_e, expected_integrators=design.n_inputs)
        assert verdict.stable
        assert not verdict.asymptotically_stable
        assert verdict.n_zero == design.n_inputs
        assert verdict.max_real < -1.0


def test_eq23_xi_to_xi_hat_of_the_augmented_system() -> None:
    design = hand_design()
    sys = augmented_system(design).statespace()
    rho = design.rho
    for omega in (0.1, 1.0, 66.0, 1000.0):  # s = 0 is an eigenvalue of A_e
        s = 1j * omega
        h = (sys.C[1:2] @ np.linalg.solve(s * np.eye(sys.nstates) - sys.A, sys.B[:, 0:1]))[0, 0]
        assert h == pytest.approx(1 / (rho * s + 1), rel=1e-9)


def test_classify_flags_an_unstable_matrix() -> None:
    verdict = classify(np.array([[0.5, 0.0], [0.0, -1.0]]))
    assert not verdict.stable and verdict.max_real == pytest.approx(0.5)
    # A Jordan block at 0 is not semisimple: not stable even if one integrator is allowed.
    assert not classify(np.array([[0.0, 1.0], [0.0, 0.0]]), expected_integrators=2).stable
