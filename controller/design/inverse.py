"""The approximate inverse ``Q = Sigma_bar_f_rho^{-1}`` of eq. 6, for square MIMO plants.

``Sigma_bar_f = C (sI - A_f)^{-1} B`` is the model with state feedback (eq. 2). Output ``i``
has relative degree ``d_i``, the smallest ``d`` with ``C_i A_f^(d-1) B != 0``. With the
decoupling matrix ``D*`` (rows ``C_i A_f^(d_i-1) B``) nonsingular, this module builds

    Q = Sigma_bar_f^{-1} diag(1 / p_i(s)),      p_i(s) = (rho s + 1)^(d_i),

so that ``Sigma_bar_f Q = diag((rho s + 1)^(-d_i))`` exactly. That *right* inverse is what is
proper for **row** (output) relative degrees. Eq. 6 writes the *left* form
``Q Sigma_bar_f = diag(...)``; it coincides with the right form for SISO plants and for
diagonal ``Sigma_bar_f`` (where the paper's claims are made), but for a coupled MIMO plant
``diag(1/p) Sigma_bar_f^{-1}`` can be improper (e.g. ``Sigma = [[1/s, 1/s], [0, 1/s^2]]``),
so the left form of eq. 6 is only guaranteed proper for SISO/diagonal cases. A consequence
for coupled plants: the estimate's transfer ``H_xihat_xi = Q Sigma_bar_f`` (eq. 23) is
``Sigma_bar_f^{-1} diag(1/p_i) Sigma_bar_f`` -- proper, stable, equal to ``I`` at DC and
``-> I`` as ``rho -> 0``, but not diagonal. The loop gain of eq. 30, ``Sigma_bar_f Q``, is
exactly ``diag(1/p_i)``.

Realisation: the filters ``1/p_i`` driven by ``w`` give ``f_i`` and its derivatives up to
``f_i^(d_i)``; the model ``x' = A_f x + B v`` with
``v = D*^{-1} (f^(d) - C* x)`` (rows of ``C*``: ``C_i A_f^(d_i)``) makes
``y_i^(d_i) = f_i^(d_i)``, i.e. ``Sigma_bar_f v = f``. The output is ``sigma = v``; the
realisation is then reduced to a minimal one and, when it has as many states as inputs,
put in the coordinates of eq. 36 (``B_Q = I``).

For the hand (``d = 1``): ``Q(s) = 2cr^2 (s - a_f) / (rho s + 1)``, i.e.
``gamma' = -gamma/rho + w``, ``sigma = ((2kr^2 - F)/rho - 2cr^2/rho^2) gamma + (2cr^2/rho) w``.
Eq. 36 prints the feed-through as ``2cr^2/rho^2``, a typo; the correct one is ``2cr^2/rho``.
"""

from __future__ import annotations

import math

import numpy as np
import scipy.linalg

from controller.design.minreal import minimal_realisation
from controller.design.types import DesignError, Matrix, StateSpaceMatrices

#: Relative tolerance for "``C_i A_f^k B`` is zero" (relative degree).
RELATIVE_DEGREE_TOL = 1e-9
#: Largest condition number accepted for the decoupling matrix.
MAX_DECOUPLING_COND = 1e12


def relative_degrees(A_f: Matrix, B: Matrix, C: Matrix) -> tuple[int, ...]:
    """Relative degree of each output of ``C (sI - A_f)^{-1} B``.

    Parameters
    ----------
    A_f : (n, n) array
        Closed-loop model dynamics ``A + B F_eps``.
    B : (n, m) array
    C : (p, n) array

    Returns
    -------
    tuple of int
        ``d_i`` = smallest ``d`` with ``C_i A_f^(d-1) B != 0`` (``1 <= d_i <= n``); "non-zero"
        means a norm above ``RELATIVE_DEGREE_TOL * ||C_i|| ||A_f||^(d-1) ||B||``.

    Raises
    ------
    DesignError
        If an output is not influenced by any input (``C_i A_f^k B = 0`` for all ``k < n``).
    """
    A_f = np.asarray(A_f, dtype=float)
    B = np.asarray(B, dtype=float)
    C = np.asarray(C, dtype=float)
    n = A_f.shape[0]
    norm_a = max(float(np.linalg.norm(A_f, 2)), 1.0)
    norm_b = float(np.linalg.norm(B, 2))
    degrees = []
    for i, row in enumerate(C):
        scale = float(np.linalg.norm(row)) * norm_b
        term = row
        for d in range(1, n + 1):
            markov = term @ B
            if float(np.linalg.norm(markov)) > RELATIVE_DEGREE_TOL * scale * norm_a ** (d - 1):
                degrees.append(d)
                break
            term = term @ A_f
        else:
            raise DesignError(
                f"C: output {i} is not affected by any input (infinite relative degree)"
            )
    return tuple(degrees)


def decoupling_matrix(A_f: Matrix, B: Matrix, C: Matrix, degrees: tuple[int, ...]) -> Matrix:
    """The decoupling matrix ``D*`` (m, m) with rows ``C_i A_f^(d_i - 1) B``."""
    A_f = np.asarray(A_f, dtype=float)
    return np.vstack(
        [
            np.asarray(C[i], dtype=float) @ np.linalg.matrix_power(A_f, d - 1) @ B
            for i, d in enumerate(degrees)
        ]
    )


def check_decoupling(A: Matrix, B: Matrix, C: Matrix) -> tuple[tuple[int, ...], Matrix]:
    """Relative degrees and the decoupling matrix ``D*``; a ``DesignError`` if ``D*`` is singular.

    Both are invariant under state feedback, so ``A`` may be the plant's or ``A_f``.
    """
    degrees = relative_degrees(A, B, C)
    d_star = decoupling_matrix(A, B, C, degrees)
    cond = float(np.linalg.cond(d_star))
    if not cond <= MAX_DECOUPLING_COND:
        raise DesignError(
            "B, C: the decoupling matrix (rows C_i A^(d_i-1) B) is singular "
            f"(condition number {cond:.3g}); no proper inverse exists"
        )
    return degrees, d_star


def invariant_zeros(A: Matrix, B: Matrix, C: Matrix) -> np.ndarray:
    """Finite invariant zeros of the square plant ``(A, B, C, 0)``.

    They are the finite generalised eigenvalues of the Rosenbrock pencil
    ``[[A, B], [C, 0]] - s [[I, 0], [0, 0]]``; state feedback does not move them, so the zeros
    of ``(A_f, B, C)`` are those of ``(A, B, C)``.

    Returns
    -------
    (k,) complex array
        The zeros (``k = n - sum(d_i)`` for a plant with nonsingular decoupling matrix).
    """
    A = np.asarray(A, dtype=float)
    B = np.asarray(B, dtype=float)
    C = np.asarray(C, dtype=float)
    n, m = B.shape
    p = C.shape[0]
    pencil_a = np.block([[A, B], [C, np.zeros((p, m))]])
    pencil_b = np.zeros_like(pencil_a)
    pencil_b[:n, :n] = np.eye(n)
    alpha, beta = scipy.linalg.eig(pencil_a, pencil_b, right=False, homogeneous_eigvals=True)
    scale = max(float(np.linalg.norm(pencil_a, 2)), 1.0)
    # Infinite eigenvalues have beta ~ 0; anything beyond 1e8 x the matrix scale is one.
    finite = np.abs(beta) * 1e8 * scale > np.abs(alpha)
    return np.asarray(alpha[finite] / beta[finite], dtype=complex)


def approximate_inverse(A_f: Matrix, B: Matrix, C: Matrix, rho: float) -> StateSpaceMatrices:
    """Minimal realisation of ``Q = Sigma_bar_f^{-1} diag((rho s + 1)^(-d_i))``.

    Parameters
    ----------
    A_f : (n, n) array
        Closed-loop model dynamics ``A + B F_eps`` (eq. 2).
    B : (n, m) array
    C : (m, n) array
        Square plant: as many outputs as inputs.
    rho : float
        Filter time constant ``rho > 0`` in s (the paper uses 0.015).

    Returns
    -------
    StateSpaceMatrices
        ``(A_Q, B_Q, C_Q, D_Q)`` from ``w`` (m) to ``sigma`` (m) with
        ``Sigma_bar_f Q = diag((rho s + 1)^(-d_i))``; minimal; ``B_Q = I`` when it has m states.

    Raises
    ------
    DesignError
        If ``rho`` is not a finite number > 0, the plant is not square, an output has no
        relative degree, or the decoupling matrix is singular.
    """
    if isinstance(rho, bool) or not isinstance(rho, int | float | np.floating | np.integer):
        raise DesignError(f"rho must be a finite number > 0, got {rho!r}")
    rho_s = float(rho)
    if not (math.isfinite(rho_s) and rho_s > 0.0):
        raise DesignError(f"rho must be a finite number > 0, got {rho!r}")
    A_f = np.asarray(A_f, dtype=float)
    B = np.asarray(B, dtype=float)
    C = np.asarray(C, dtype=float)
    n, m = B.shape
    if C.shape[0] != m:
        raise DesignError(f"C: the plant must be square, got {C.shape[0]} outputs and {m} inputs")
    degrees, d_star = check_decoupling(A_f, B, C)
    c_star = np.vstack([C[i] @ np.linalg.matrix_power(A_f, d) for i, d in enumerate(degrees)])

    # Filter chains: z_i = (f_i, f_i', ..., f_i^(d_i-1)), p_i(s) f_i = w_i.
    n_z = sum(degrees)
    A_z = np.zeros((n_z, n_z))
    B_z = np.zeros((n_z, m))
    # f^(d) = top_z z + top_w w (row i gives f_i^(d_i)).
    top_z = np.zeros((m, n_z))
    top_w = np.zeros((m, m))
    start = 0
    for i, d in enumerate(degrees):
        coeffs = [math.comb(d, k) * rho_s**k for k in range(d + 1)]  # p_i(s) = sum c_k s^k
        block = slice(start, start + d)
        A_z[block, block] = np.eye(d, k=1)
        top_z[i, block] = -np.asarray(coeffs[:d]) / coeffs[d]
        top_w[i, i] = 1.0 / coeffs[d]
        A_z[start + d - 1, block] = top_z[i, block]
        B_z[start + d - 1, i] = top_w[i, i]
        start += d

    d_inv = np.linalg.inv(d_star)
    # sigma = v = D*^-1 (f^(d) - C* x)
    C_full = np.hstack([-d_inv @ c_star, d_inv @ top_z])
    D_full = d_inv @ top_w
    A_full = np.block([[A_f + B @ C_full[:, :n], B @ C_full[:, n:]], [np.zeros((n_z, n)), A_z]])
    B_full = np.vstack([B @ D_full, B_z])
    q = minimal_realisation(A_full, B_full, C_full, D_full)
    return _unit_input_coordinates(q)


def _unit_input_coordinates(q: StateSpaceMatrices) -> StateSpaceMatrices:
    """Change coordinates so that ``B_Q = I`` when ``B_Q`` is square and well conditioned.

    That is the form of eq. 36 (``gamma' = A_Q gamma + w``) and makes the realisation
    unique, so reports and tests compare numbers, not similarity classes.
    """
    b = q.B
    if b.shape[0] != b.shape[1] or b.shape[0] == 0 or np.linalg.cond(b) > 1e10:
        return q
    t = np.linalg.inv(b)  # new state = T old state
    return StateSpaceMatrices(A=t @ q.A @ b, B=np.eye(b.shape[0]), C=q.C @ b, D=q.D)
