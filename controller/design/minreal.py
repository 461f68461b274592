"""Minimal realisations without slycot.

python-control's ``StateSpace.minreal`` needs slycot's ``tb01pd``; this module does the same
job with scipy: an orthonormal basis of the reachable subspace is built block by block
(a Krylov staircase with re-orthogonalisation), the system is restricted to it, and the same
step on the dual system removes the unobservable part (a Kalman decomposition with
orthogonal transformations, so it is well conditioned).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from controller.design.types import Matrix, StateSpaceMatrices

#: Relative rank tolerance: a new Krylov direction counts when its norm exceeds this times
#: ``max(||A||, ||B||)``.
DEFAULT_TOL = 1e-9


def reachable_basis(A: Matrix, B: Matrix, tol: float = DEFAULT_TOL) -> Matrix:
    """Orthonormal basis of the reachable subspace of ``(A, B)``.

    Parameters
    ----------
    A : (n, n) array
    B : (n, m) array
    tol : float
        Relative rank tolerance.

    Returns
    -------
    (n, r) array
        ``V`` with ``V^T V = I`` spanning ``range [B, AB, ..., A^(n-1) B]``; ``r = n``
        exactly when ``(A, B)`` is controllable.
    """
    A = np.asarray(A, dtype=float)
    B = np.asarray(B, dtype=float)
    n = A.shape[0]
    scale = max(float(np.linalg.norm(A, 2)) if n else 0.0, float(np.linalg.norm(B, 2)), 1e-300)
    threshold = tol * scale
    basis = np.zeros((n, 0))
    block = B
    while basis.shape[1] < n and block.shape[1] > 0:
        # Project out the span found so far twice (classical Gram-Schmidt twice is enough).
        for _ in range(2):
            block = block - basis @ (basis.T @ block)
        u, s, _vt = np.linalg.svd(block, full_matrices=False)
        rank = int(np.sum(s > threshold))
        if rank == 0:
            break
        new = u[:, :rank]
        basis = np.hstack([basis, new])
        block = A @ new
    return basis


def minimal_realisation(
    A: Matrix, B: Matrix, C: Matrix, D: Matrix, tol: float = DEFAULT_TOL
) -> StateSpaceMatrices:
    """Remove the uncontrollable and unobservable states of ``(A, B, C, D)``.

    Parameters
    ----------
    A, B, C, D : arrays of shapes (n, n), (n, m), (p, n), (p, m)
    tol : float
        Relative rank tolerance (see :func:`reachable_basis`).

    Returns
    -------
    StateSpaceMatrices
        A minimal realisation with the same transfer matrix; ``D`` is unchanged.
    """
    A = np.asarray(A, dtype=float)
    B = np.asarray(B, dtype=float)
    C = np.asarray(C, dtype=float)
    D = np.asarray(D, dtype=float)
    V = reachable_basis(A, B, tol)
    Ac, Bc, Cc = V.T @ A @ V, V.T @ B, C @ V
    W = reachable_basis(Ac.T, Cc.T, tol)
    return StateSpaceMatrices(A=W.T @ Ac @ W, B=W.T @ Bc, C=Cc @ W, D=D.copy())


def is_controllable(A: Matrix, B: Matrix, tol: float = DEFAULT_TOL) -> bool:
    """Whether ``(A, B)`` is controllable (reachable subspace of full dimension)."""
    return reachable_basis(A, B, tol).shape[1] == np.asarray(A).shape[0]


def is_observable(A: Matrix, C: Matrix, tol: float = DEFAULT_TOL) -> bool:
    """Whether ``(C, A)`` is observable (the dual pair is controllable)."""
    return is_controllable(np.asarray(A, dtype=float).T, np.asarray(C, dtype=float).T, tol)


def frequency_response(
    A: Matrix, B: Matrix, C: Matrix, D: Matrix, n_points: int = 256
) -> NDArray[np.complex128]:
    """``C (zI - A)^-1 B + D`` of a discrete system at ``n_points`` frequencies from 0 to
    Nyquist on the unit circle (``z = exp(j w)``), (n_points, p, m)."""
    A, B, C, D = (np.asarray(M, dtype=float) for M in (A, B, C, D))
    z = np.exp(1j * np.linspace(0.0, np.pi, n_points))
    if A.shape[0] == 0:
        return np.broadcast_to(D.astype(complex), (n_points, *D.shape)).copy()
    X = np.linalg.solve(z[:, None, None] * np.eye(A.shape[0]) - A, B.astype(complex))
    return np.asarray(C @ X + D, dtype=np.complex128)


def block_diagonal(A: Matrix, sep: float = 1e-3, condmax: float = 1e4) -> tuple[Matrix, Matrix]:
    """``(T, S)`` with ``T = S^-1 A S`` block diagonal: one block per cluster of eigenvalues
    (within ``sep`` of each other), each block in real Schur form (upper quasi-triangular).

    The Bavely-Stewart method: an ordered real Schur form (``scipy.linalg.schur``) puts a
    cluster first, a Sylvester equation (``scipy.linalg.solve_sylvester``) decouples it from
    the rest; a cluster whose decoupling would amplify by more than ``condmax`` (eigenvalues
    too close for a well-conditioned split) stays coupled to the rest.
    """
    import scipy.linalg

    T = np.array(A, dtype=float)
    n = T.shape[0]
    S = np.eye(n)
    start = 0
    while start < n:
        rest = T[start:, start:]
        lam0 = complex(np.linalg.eigvals(rest)[0])

        def near(re: float, im: float, lam0: complex = lam0) -> bool:
            return abs(complex(re, im) - lam0) <= sep or abs(complex(re, -im) - lam0) <= sep

        _t, Z, k = scipy.linalg.schur(rest, output="real", sort=near)
        Q = np.eye(n)
        Q[start:, start:] = Z
        T, S = Q.T @ T @ Q, S @ Q
        k = max(int(k), 1)
        end = start + k
        if end < n:
            X = scipy.linalg.solve_sylvester(
                T[start:end, start:end], -T[end:, end:], -T[start:end, end:]
            )
            if float(np.max(np.abs(X))) <= condmax:
                M, M_inv = np.eye(n), np.eye(n)
                M[start:end, end:], M_inv[start:end, end:] = X, -X
                T, S = M_inv @ T @ M, S @ M
                T[start:end, end:] = 0.0  # exactly, not to rounding
            else:
                end = n
        start = end
    return T, S


def sparse_realisation(
    A: Matrix,
    B: Matrix,
    C: Matrix,
    D: Matrix,
    input_range: Matrix,
    tol: float = 1e-6,
    noise: float = 1e-7,
) -> StateSpaceMatrices:
    """A realisation of the same transfer matrix with few nonzero entries: minimal
    (:func:`minimal_realisation`), block diagonal (:func:`block_diagonal`), entries at the
    rounding level of the transformations set to exact zeros (a term below ``noise`` of its
    row's largest at the worst-case states and inputs: an entry zero in exact arithmetic comes
    out near ``sqrt(eps)``, 1e-8, next to a repeated eigenvalue, a Jordan block's). Checked on
    the frequency responses (:func:`frequency_response`): for inputs within ``input_range``
    (m,), each output's
    worst deviation from the given system's is below ``tol`` of its size (the default 1e-6 is
    30 times below a 15-bit mantissa's rounding, the hand's fixed point).

    Raises
    ------
    ValueError
        The check fails (the realisation is not the same system to ``tol``), or ``A`` is not
        stable.
    """
    A, B, C, D = (np.asarray(M, dtype=float) for M in (A, B, C, D))
    if A.size and not float(np.max(np.abs(np.linalg.eigvals(A)))) < 1.0:
        raise ValueError("sparse_realisation needs a stable discrete system")
    w = np.asarray(input_range, dtype=float)
    # The rank decisions on the system with its inputs in their ranges and its outputs in
    # comparable units (B's columns times the ranges, C's rows over their norms): otherwise
    # a state the outputs see through a large C entry but a small B one (the paper design's
    # alpha and v_a enter ~1e-5 of y) can fall under the tolerance.
    c_scale = np.maximum(np.linalg.norm(C, axis=1), 1e-300)
    m = minimal_realisation(A, B * w[None, :], C / c_scale[:, None], D)
    T, S = block_diagonal(m.A)
    Bs: Matrix = np.asarray(np.linalg.solve(S, m.B), dtype=float) / w[None, :]
    Cs: Matrix = (m.C @ S) * c_scale[:, None]
    # An entry is rounding noise when its term, at the worst-case state and input, is below
    # `noise` of the largest term of its row: each state's size its peak gain (over frequency)
    # from inputs within input_range.
    n = len(T)
    gains = np.abs(frequency_response(T, Bs, np.eye(n), np.zeros((n, len(w)))))
    bound = np.max(gains @ w, axis=0, initial=0.0)
    weights = np.concatenate([bound, w])
    AB, CD = np.hstack([T, Bs]), np.hstack([Cs, D])
    for M in (AB, CD):
        terms = np.abs(M) * weights[None, :]
        M[terms < noise * np.max(terms, axis=1, keepdims=True, initial=0.0)] = 0.0
    T, Bs, Cs = AB[:, :n], AB[:, n:], CD[:, :n]
    out = StateSpaceMatrices(A=T, B=Bs, C=Cs, D=D.copy())
    # The same system: each output's worst deviation over frequency (inputs within
    # input_range) below tol of its size. Two transfer functions of order <= 2 nz that agree
    # at 256 frequencies to that are the same function to that.
    h0, h1 = frequency_response(A, B, C, D), frequency_response(T, Bs, Cs, D)
    size = np.max(np.abs(h0) @ w, axis=0, initial=0.0)
    error = np.max(np.abs(h1 - h0) @ w, axis=0, initial=0.0)
    if not np.all(error <= tol * np.maximum(size, 1e-300)):
        raise ValueError(
            "the sparse realisation is not the same system (worst-case output error "
            f"{np.max(error / np.maximum(size, 1e-300)):.2e} of its size)"
        )
    return out
