"""The slycot-free minimal realisation against a hand-built non-minimal system."""

from __future__ import annotations

import control
import numpy as np

from controller.design.minreal import is_controllable, is_observable, minimal_realisation


def test_removes_uncontrollable_and_unobservable_states() -> None:
    # 1/(s+1) in state 0, an uncontrollable mode at -2, an unobservable mode at -3, then a
    # random orthogonal change of coordinates so the structure is hidden.
    A = np.diag([-1.0, -2.0, -3.0])
    B = np.array([[1.0], [0.0], [1.0]])
    C = np.array([[1.0, 1.0, 0.0]])
    D = np.array([[0.5]])
    rng = np.random.default_rng(7)
    T, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    At, Bt, Ct = T @ A @ T.T, T @ B, C @ T.T
    assert not is_controllable(At, Bt)
    assert not is_observable(At, Ct)
    q = minimal_realisation(At, Bt, Ct, D)
    assert q.A.shape == (1, 1)
    np.testing.assert_allclose(q.A, [[-1.0]], atol=1e-12)
    np.testing.assert_allclose(q.B @ q.C, [[1.0]], atol=1e-12)
    np.testing.assert_allclose(q.D, D)
    omega = np.array([0.0, 0.3, 1.0, 10.0, 100.0])
    full = control.ss(At, Bt, Ct, D)(1j * omega, squeeze=False)
    reduced = control.ss(q.A, q.B, q.C, q.D)(1j * omega, squeeze=False)
    expected = 0.5 + 1.0 / (1j * omega + 1.0)
    np.testing.assert_allclose(full[0, 0], expected, rtol=1e-12)
    np.testing.assert_allclose(reduced[0, 0], expected, rtol=1e-12)


def test_minimal_system_is_kept() -> None:
    A = np.array([[0.0, 1.0], [-4.0, -0.4]])
    B = np.array([[0.0], [1.0]])
    C = np.array([[1.0, 0.0]])
    q = minimal_realisation(A, B, C, np.zeros((1, 1)))
    assert q.A.shape == (2, 2)
    np.testing.assert_allclose(
        np.sort_complex(np.linalg.eigvals(q.A)), np.sort_complex(np.linalg.eigvals(A))
    )
