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
