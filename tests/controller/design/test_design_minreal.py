"""The slycot-free minimal realisation against a hand-built non-minimal system."""

from __future__ import annotations

import control
import numpy as np
import pytest
import scipy.signal

from controller.design.minreal import (
    block_diagonal,
    is_controllable,
    is_observable,
    minimal_realisation,
    sparse_realisation,
)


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


def _hidden(A: np.ndarray, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """``A`` in random (well-conditioned) coordinates, and the change of basis."""
    rng = np.random.default_rng(seed)
    T = np.linalg.qr(rng.normal(size=A.shape))[0] @ np.diag(rng.uniform(0.5, 2.0, len(A)))
    return T @ A @ np.linalg.inv(T), T


def test_block_diagonal_separates_eigenvalue_clusters() -> None:
    # a Jordan block at 0.9 (defective: no eigenvector basis), a complex pair, a real pole, 0
    A = np.zeros((6, 6))
    A[0:2, 0:2] = [[0.9, 1.0], [0.0, 0.9]]
    A[2:4, 2:4] = [[0.5, 0.3], [-0.3, 0.5]]
    A[4, 4] = -0.4
    Ah, _ = _hidden(A, 3)
    T, S = block_diagonal(Ah)
    np.testing.assert_allclose(np.linalg.solve(S, Ah @ S), T, atol=1e-9)
    # blocks of sizes 2, 2, 1, 1 in some order, nothing outside them
    mask = np.abs(T) > 1e-9
    sizes, i = [], 0
    while i < 6:
        k = 2 if i + 1 < 6 and (mask[i + 1, i] or mask[i, i + 1]) else 1
        assert not mask[i : i + k, i + k :].any() and not mask[i + k :, i : i + k].any()
        sizes.append(k)
        i += k
    assert sorted(sizes) == [1, 1, 2, 2]
    np.testing.assert_allclose(
        np.sort_complex(np.linalg.eigvals(T)), np.sort_complex(np.linalg.eigvals(A)), atol=1e-6
    )


def test_sparse_realisation_is_the_same_system_in_fewer_entries() -> None:
    # a minimal 3-state system (Jordan block and a delay) padded with an unobservable mode,
    # hidden by a change of coordinates: every matrix is full
    A = np.zeros((4, 4))
    A[0:2, 0:2] = [[0.93, 0.05], [0.0, 0.93]]
    A[3, 3] = 0.99  # unobservable
    B = np.array([[1.0, 0.0], [0.5, 0.2], [1.0, 0.0], [0.3, 0.1]])
    C = np.array([[0.0, 2.0, 0.0, 0.0], [1.0, 0.0, 3.0, 0.0]])
    D = np.array([[0.1, 0.0], [0.0, 0.0]])
    Ah, T = _hidden(A, 5)
    Bh, Ch = T @ B, C @ np.linalg.inv(T)
    assert np.count_nonzero(np.abs(Ah) > 1e-12) == 16
    r = sparse_realisation(Ah, Bh, Ch, D, input_range=[1.0, 1.0])
    assert r.A.shape == (3, 3)
    assert np.count_nonzero(r.A) == 3  # the Jordan block (2 poles, 1 coupling), the delay 0
    # the same outputs, computed independently (scipy's dlsim) on random inputs
    u = np.random.default_rng(1).normal(size=(500, 2))
    _, y0, _ = scipy.signal.dlsim((Ah, Bh, Ch, D, 1.0), u)
    _, y1, _ = scipy.signal.dlsim((r.A, r.B, r.C, r.D, 1.0), u)
    # (to the check's 1e-6 of the worst case: the Jordan block's entries come out ~1e-8 noisy)
    np.testing.assert_allclose(y1, y0, rtol=0, atol=1e-5 * np.max(np.abs(y0)))
    with pytest.raises(ValueError, match="stable"):
        sparse_realisation(Ah * 1.2, Bh, Ch, D, input_range=[1.0, 1.0])
