"""Minimal realisations without slycot.

python-control's ``StateSpace.minreal`` needs slycot's ``tb01pd``; this module does the same
job with scipy: an orthonormal basis of the reachable subspace is built block by block
(a Krylov staircase with re-orthogonalisation), the system is restricted to it, and the same
step on the dual system removes the unobservable part (a Kalman decomposition with
orthogonal transformations, so it is well conditioned).
"""

from __future__ import annotations

import numpy as np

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


def markov_parameters(A: Matrix, B: Matrix, C: Matrix, D: Matrix, tol: float = 1e-14) -> Matrix:
    """The impulse response ``D, C B, C A B, ...`` of a stable discrete system, (k, p, m),
    until ``A^k`` has decayed below ``tol`` (relative to its first norm, at most 100 000)."""
    A, B, C, D = (np.asarray(M, dtype=float) for M in (A, B, C, D))
    out = [D]
    x = B
    for _ in range(100_000):
        out.append(C @ x)
        x = A @ x
        if float(np.max(np.abs(x), initial=0.0)) <= tol * max(float(np.max(np.abs(B))), 1e-300):
            break
    return np.array(out)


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
    A: Matrix, B: Matrix, C: Matrix, D: Matrix, input_range: Matrix, tol: float = 1e-9
) -> StateSpaceMatrices:
    """A realisation of the same transfer matrix with few nonzero entries: minimal
    (:func:`minimal_realisation`), block diagonal (:func:`block_diagonal`), entries at the
    rounding level of the transformations set to exact zeros (a term below ``1e-12`` of its
    row's largest at the worst-case states and inputs). Checked on the impulse responses
    (:func:`markov_parameters`): for inputs within ``input_range`` (m,), each output's
    worst-case deviation from the given system's is below ``tol`` of its worst-case size.

    Raises
    ------
    ValueError
        The check fails (the realisation is not the same system to ``tol``), or ``A`` is not
        stable (the impulse response must decay).
    """
    A, B, C, D = (np.asarray(M, dtype=float) for M in (A, B, C, D))
    if A.size and not float(np.max(np.abs(np.linalg.eigvals(A)))) < 1.0:
        raise ValueError("sparse_realisation needs a stable discrete system")
    m = minimal_realisation(A, B, C, D)
    T, S = block_diagonal(m.A)
    Bs: Matrix = np.asarray(np.linalg.solve(S, m.B), dtype=float)
    Cs: Matrix = m.C @ S
    w = np.asarray(input_range, dtype=float)
    # An entry is rounding noise when its term, at the worst-case state and input, is below
    # 1e-12 of the largest term of its row: states bounded by the l1 norm of their impulse
    # responses to inputs within input_range.
    bound = np.sum(np.abs(markov_parameters(T, Bs, np.eye(len(T)), np.zeros_like(Bs))), axis=0) @ w
    weights = np.concatenate([bound, w])
    n = len(T)
    AB, CD = np.hstack([T, Bs]), np.hstack([Cs, D])
    for M in (AB, CD):
        terms = np.abs(M) * weights[None, :]
        M[terms < 1e-12 * np.max(terms, axis=1, keepdims=True, initial=0.0)] = 0.0
    T, Bs, Cs = AB[:, :n], AB[:, n:], CD[:, :n]
    out = StateSpaceMatrices(A=T, B=Bs, C=Cs, D=D.copy())
    h0, h1 = markov_parameters(A, B, C, D), markov_parameters(T, Bs, Cs, D)
    k = max(len(h0), len(h1))
    h0 = np.concatenate([h0, np.zeros((k - len(h0), *h0.shape[1:]))])
    h1 = np.concatenate([h1, np.zeros((k - len(h1), *h1.shape[1:]))])
    size = np.sum(np.abs(h0), axis=0) @ w
    error = np.sum(np.abs(h1 - h0), axis=0) @ w
    if not np.all(error <= tol * np.maximum(size, 1e-300)):
        raise ValueError(
            "the sparse realisation is not the same system (worst-case output error "
            f"{np.max(error / np.maximum(size, 1e-300)):.2e} of its size)"
        )
    return out
