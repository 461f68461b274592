"""Stability classification of the closed loops (eqs 26-30 and beyond).

The Fig. 2 loop with the reflection torque ``xi`` as an external input has ``m`` eigenvalues
at exactly 0: ``A_e11`` closes ``Sigma_bar_f Q = diag((rho s + 1)^(-d_i))`` in positive
feedback, and ``(rho s + 1)^(d_i) - 1`` has a root at 0 for every output. That integrator is
what drives the true reflection torque to ``alpha``; it is Lyapunov stable (the zero
eigenvalues are semisimple) but not asymptotically stable, and a contact ``xi = -K y`` with
``K > 0`` makes the loop asymptotically stable. :func:`classify` makes that distinction.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import control
import numpy as np
import scipy.linalg

from controller.design.structures import with_contact
from controller.design.types import DesignError, Matrix

#: An eigenvalue with ``|lambda| <= ZERO_TOL * max(1, max |lambda|)`` counts as 0.
ZERO_TOL = 1e-8


@dataclass(frozen=True)
class StabilityClass:
    """Eigenvalue-based verdict on ``x' = A x``.

    ``stable``: no eigenvalue with positive real part, and the eigenvalues on the imaginary
    axis are exactly ``expected_integrators`` semisimple zeros (the IMC integrator);
    ``asymptotically_stable``: every real part < 0; ``max_real``: the largest real part
    other than the counted zeros; ``n_zero``: how many eigenvalues were at 0.
    """

    stable: bool
    asymptotically_stable: bool
    n_zero: int
    max_real: float


def classify(A: Matrix, expected_integrators: int = 0) -> StabilityClass:
    """Classify ``A`` (N, N), allowing ``expected_integrators`` semisimple zero eigenvalues.

    ``A`` is balanced first (a diagonal similarity, ``scipy.linalg.matrix_balance``): the
    eigenvalues and the rank are those of ``A``, but a small ``rho`` scales the blocks of
    ``A_e`` by up to ``1 / rho^2``, and unbalanced the rank test at ``ZERO_TOL`` would count
    genuine small singular values as zero (a stable loop reported as not semisimple).

    Raises
    ------
    DesignError
        If ``A`` has non-finite entries or the eigenvalue solver fails.
    """
    A = np.asarray(A, dtype=float)
    if not np.all(np.isfinite(A)):
        raise DesignError("the closed-loop matrix has NaN or infinite entries (ill-conditioned)")
    try:
        if A.size:
            A, _scale = scipy.linalg.matrix_balance(A, permute=False)
        eig = np.linalg.eigvals(A)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise DesignError(f"the closed-loop eigenvalues cannot be computed ({exc})") from exc
    scale = max(1.0, float(np.max(np.abs(eig)))) if eig.size else 1.0
    at_zero = np.abs(eig) <= ZERO_TOL * scale
    n_zero = int(np.sum(at_zero))
    rest = eig[~at_zero]
    max_real = float(np.max(rest.real)) if rest.size else -np.inf
    rest_ok = bool(np.all(rest.real < -ZERO_TOL * scale))
    # Geometric multiplicity of 0 = N - rank(A); semisimple when it equals n_zero.
    semisimple = n_zero == 0 or (A.shape[0] - _rank(A, scale)) == n_zero
    stable = rest_ok and semisimple and n_zero <= expected_integrators
    return StabilityClass(
        stable=stable,
        asymptotically_stable=rest_ok and n_zero == 0,
        n_zero=n_zero,
        max_real=max_real,
    )


def _rank(A: Matrix, scale: float) -> int:
    s = np.linalg.svd(A, compute_uv=False)
    return int(np.sum(s > ZERO_TOL * max(scale, float(s[0]) if s.size else 1.0)))


def contact_sweep(
    sys: control.StateSpace, stiffnesses_nmm_per_rad: Sequence[float]
) -> list[dict[str, float | bool]]:
    """Eigenvalue check of a loop closed with a linear contact ``xi = -K y`` for each ``K``.

    Parameters
    ----------
    sys : control.StateSpace
        A Fig. 1 or Fig. 2 closed loop (continuous).
    stiffnesses_nmm_per_rad : sequence of float
        Contact stiffnesses ``K`` in N·mm/rad.

    Returns
    -------
    list of dict
        ``{"stiffness_nmm_per_rad", "max_real_eigenvalue", "stable"}`` per stiffness
        (``stable`` means asymptotically stable).
    """
    out: list[dict[str, float | bool]] = []
    for k in stiffnesses_nmm_per_rad:
        closed = with_contact(sys, float(k))
        verdict = classify(closed.A)
        out.append(
            {
                "stiffness_nmm_per_rad": float(k),
                "max_real_eigenvalue": float(np.max(np.linalg.eigvals(closed.A).real)),
                "stable": verdict.asymptotically_stable,
            }
        )
    return out
