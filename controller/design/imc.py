"""Assembly of the IMC design (eqs 2-6): validate the plant, ``F_eps``, ``A_f``, ``Q``.

``design_imc`` accepts any square (m inputs, m outputs), controllable, observable,
minimum-phase ``(A, B, C)`` whose decoupling matrix is nonsingular, and refuses anything else
with a :class:`~controller.design.types.DesignError` naming the parameter and the reason.

Bounds: ``epsilon`` in ``[EPSILON_MIN, EPSILON_MAX]`` = [1e-6, 1e3] and ``rho`` in
``[RHO_MIN_S, RHO_MAX_S]`` = [1e-6, 1e3] s. Outside them the numbers of the design stop
meaning anything in float64: ``C^T C / eps^2`` overflows the Riccati equation as ``eps -> 0``,
and ``Q``'s feed-through ``~ 1 / rho^d`` and its poles ``-1 / rho`` make ``A_e`` so
ill-conditioned that its eigenvalues (the stability verdict) are noise. A failure of the
numerics inside the bounds (a Riccati or eigenvalue solver that does not converge, an overflow)
is also a ``DesignError`` naming ``epsilon`` and ``rho``, never a numpy exception.
``Q`` is the right inverse ``Sigma_bar_f Q = diag((rho s + 1)^(-d_i))``; see
:mod:`controller.design.inverse` for why (the left form of eq. 6 is only guaranteed proper
for SISO/diagonal plants, where both coincide).
"""

from __future__ import annotations

import numpy as np

from controller.design.inverse import (
    approximate_inverse,
    check_decoupling,
    invariant_zeros,
    relative_degrees,
)
from controller.design.lqr import lqr_gain
from controller.design.minreal import is_controllable, is_observable
from controller.design.types import DesignError, ImcDesign, Matrix
from controller.plant.hand import HandModel
from controller.validation import require_positive

__all__ = [
    "EPSILON_MAX",
    "EPSILON_MIN",
    "RHO_MAX_S",
    "RHO_MIN_S",
    "DesignError",
    "ImcDesign",
    "approximate_inverse",
    "as_plant_matrix",
    "design_imc",
    "hand_design",
    "lqr_gain",
    "relative_degrees",
    "validate_plant",
]

#: Accepted range of the LQR weight ``epsilon`` (eq. 5); see the module docstring.
EPSILON_MIN = 1e-6
EPSILON_MAX = 1e3
#: Accepted range of the inverse-filter time constant ``rho`` (eq. 6), s.
RHO_MIN_S = 1e-6
RHO_MAX_S = 1e3

#: What numpy/scipy raise when extreme (but accepted) numbers defeat them.
NUMERIC_ERRORS = (np.linalg.LinAlgError, ValueError, ArithmeticError)

#: Zeros with real part above ``-ZERO_MARGIN * scale`` count as closed right half-plane.
ZERO_MARGIN = 1e-9


def as_plant_matrix(name: str, value: object) -> Matrix:
    """``value`` as a finite 2-D float array, or a ``DesignError`` naming ``name``."""
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise DesignError(f"{name} must be a numeric matrix ({exc})") from exc
    if arr.ndim == 0:
        arr = arr.reshape(1, 1)
    if arr.ndim != 2 or arr.size == 0:
        raise DesignError(f"{name} must be a non-empty 2-D matrix, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise DesignError(f"{name} contains NaN or infinite entries")
    return arr


def validate_plant(A: object, B: object, C: object) -> tuple[Matrix, Matrix, Matrix]:
    """Check that ``(A, B, C)`` is a square, controllable, observable, minimum-phase plant.

    Parameters
    ----------
    A : (n, n) array_like
    B : (n, m) array_like
    C : (m, n) array_like

    Returns
    -------
    (A, B, C) as float arrays.

    Raises
    ------
    DesignError
        Naming ``A``, ``B`` or ``C`` and the reason. (The decoupling matrix is checked by
        :func:`~controller.design.inverse.approximate_inverse`, on ``A_f``.)
    """
    a = as_plant_matrix("A", A)
    b = as_plant_matrix("B", B)
    c = as_plant_matrix("C", C)
    n = a.shape[0]
    if a.shape != (n, n):
        raise DesignError(f"A must be square, got shape {a.shape}")
    if b.shape[0] != n:
        raise DesignError(f"B must have {n} rows (the states of A), got shape {b.shape}")
    if c.shape[1] != n:
        raise DesignError(f"C must have {n} columns (the states of A), got shape {c.shape}")
    if c.shape[0] != b.shape[1]:
        raise DesignError(
            f"C: the plant must be square (as many outputs as inputs), got {c.shape[0]} "
            f"outputs (rows of C) and {b.shape[1]} inputs (columns of B)"
        )
    if not is_controllable(a, b):
        raise DesignError("B: the plant (A, B) is not controllable")
    if not is_observable(a, c):
        raise DesignError("C: the plant (A, C) is not observable")
    return a, b, c


def _check_minimum_phase(A: Matrix, B: Matrix, C: Matrix) -> None:
    zeros = invariant_zeros(A, B, C)
    scale = max(float(np.linalg.norm(A, 2)), 1.0)
    bad = zeros[zeros.real > -ZERO_MARGIN * scale]
    if bad.size:
        listed = ", ".join(f"{z.real:.6g}{z.imag:+.6g}j" for z in bad)
        raise DesignError(
            f"A, B, C: the plant is non-minimum phase (zeros in the closed right half-plane: "
            f"{listed}); its inverse would be unstable"
        )


def design_imc(A: object, B: object, C: object, *, epsilon: float, rho: float) -> ImcDesign:
    """The IMC design of eqs 2-6 for a square plant ``x' = A x + B(u + xi)``, ``y = C x``.

    Parameters
    ----------
    A : (n, n) array_like
    B : (n, m) array_like
    C : (m, n) array_like
    epsilon : float
        LQR weight of eq. 5, > 0.
    rho : float
        Inverse-filter time constant of eq. 6 in s, > 0.

    Returns
    -------
    ImcDesign
        ``F_eps`` (m, n), ``A_f = A + B F_eps`` (n, n), minimal ``Q`` and the relative degrees.

    Raises
    ------
    DesignError
        For ``epsilon`` or ``rho`` not finite and > 0 or outside their bounds (module
        docstring), NaN/inf anywhere, inconsistent shapes, a non-square, uncontrollable,
        unobservable or non-minimum-phase plant, a singular decoupling matrix, or numerics that
        fail (Riccati, eigenvalues, overflow); the message names the parameter and the reason.
    """
    eps = require_positive("epsilon", epsilon, error=DesignError)
    eps = _within("epsilon", eps, EPSILON_MIN, EPSILON_MAX, "")
    rho_s = require_positive("rho", rho, error=DesignError)
    rho_s = _within("rho", rho_s, RHO_MIN_S, RHO_MAX_S, " s")
    a, b, c = validate_plant(A, B, C)
    where = f"epsilon {eps:g}, rho {rho_s:g} s"
    try:
        # Overflow/invalid are checked below as non-finite results, with a clear message.
        with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
            # Relative degrees and the decoupling matrix are invariant under state feedback,
            # so they are checked on the plant first: a singular one also makes the zero
            # computation meaningless.
            check_decoupling(a, b, c)
            _check_minimum_phase(a, b, c)
            f_eps = lqr_gain(a, b, c, eps)
            a_f = a + b @ f_eps
            degrees = relative_degrees(a_f, b, c)
            q = approximate_inverse(a_f, b, c, rho_s)
    except DesignError:
        raise
    except NUMERIC_ERRORS as exc:
        raise DesignError(f"{where}: the design cannot be computed ({exc})") from exc
    parts = {"F_eps": f_eps, "A_f": a_f, "Q.A": q.A, "Q.B": q.B, "Q.C": q.C, "Q.D": q.D}
    bad = [name for name, value in parts.items() if not np.all(np.isfinite(value))]
    if bad:
        raise DesignError(
            f"{where}: the design is numerically ill-conditioned ({', '.join(bad)} overflow); "
            "move epsilon or rho towards the paper's 0.00408 and 0.015 s"
        )
    return ImcDesign(
        A=a, B=b, C=c, epsilon=eps, rho=rho_s, F_eps=f_eps, A_f=a_f, Q=q, relative_degrees=degrees
    )


def _within(name: str, value: float, lo: float, hi: float, unit: str) -> float:
    """``value`` if ``lo <= value <= hi``, else a ``DesignError`` naming ``name`` and why."""
    if lo <= value <= hi:
        return value
    why = (
        "so small that the design is numerically ill-conditioned"
        if value < lo
        else "so large that the design is numerically meaningless"
    )
    raise DesignError(f"{name} must be in [{lo:g}, {hi:g}]{unit}, got {value!r} ({why})")


def hand_design(
    epsilon: float = 0.00408, rho: float = 0.015, hand: HandModel | None = None
) -> ImcDesign:
    """The design for the hand of eqs 33-36 (defaults: the paper's ``eps``, ``rho`` and hand).

    For the paper's values ``F_eps = -239.17`` N·mm/rad and ``A_f = -8.915`` 1/s.
    """
    model = hand if hand is not None else HandModel()
    A, B, C, _D = model.state_space()
    return design_imc(A, B, C, epsilon=epsilon, rho=rho)
