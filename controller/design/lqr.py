"""The limiting LQR gain of eqs 3-5.

``F_eps = -B^T P_eps`` where ``P_eps`` solves the Riccati equation (eq. 5)

    A^T P + P A - P B B^T P + C^T C / eps^2 = 0,

i.e. the LQR problem with weights ``Q = C^T C / eps^2`` and ``R = I``; ``u = F_eps x``.
As ``eps -> 0`` this is the "cheap control" limit that makes ``Sigma_f = C (sI - A_f)^-1 B``
(``A_f = A + B F_eps``, eq. 2) fast and nearly decoupled.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg

from controller.design.types import DesignError, Matrix
from controller.validation import require_positive


def lqr_gain(A: Matrix, B: Matrix, C: Matrix, epsilon: float) -> Matrix:
    """Limiting LQR gain ``F_eps`` (eq. 4), sign convention ``u = F_eps x``.

    Parameters
    ----------
    A : (n, n) array
        Plant dynamics matrix.
    B : (n, m) array
        Input matrix (torque in N·mm for the hand).
    C : (p, n) array
        Output matrix.
    epsilon : float
        Weight ``eps > 0`` of eq. 5 (the paper uses 0.00408).

    Returns
    -------
    (m, n) array
        ``F_eps = -B^T P_eps``; ``control.lqr`` returns ``K = -F_eps``.

    Raises
    ------
    DesignError
        If ``epsilon`` is not a finite number > 0 or the Riccati equation has no
        stabilising solution.
    """
    eps = require_positive("epsilon", epsilon, error=DesignError)
    A = np.asarray(A, dtype=float)
    B = np.asarray(B, dtype=float)
    C = np.asarray(C, dtype=float)
    q = C.T @ C / eps**2
    r = np.eye(B.shape[1])
    try:
        P = scipy.linalg.solve_continuous_are(A, B, q, r)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise DesignError(f"epsilon: the Riccati equation (eq. 5) has no solution ({exc})") from exc
    return np.asarray(-B.T @ P, dtype=float)
