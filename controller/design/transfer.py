"""Transfer functions of eq. 7 / eq. 23 and the loop gain of eq. 30.

``H_yr`` (r -> y), ``H_y_xi`` (xi -> y) and ``H_xihat_xi`` (xi -> xi_hat) are read off the
Fig. 1 closed loop (:func:`~controller.design.structures.fig1_closed_loop`) for an exact or a
mismatched true plant; each channel is reduced to a minimal realisation first, so numerator
and denominator are coprime; denominators are monic. For an exact model
``H_xihat_xi = Q Sigma_bar_f = diag((rho s + 1)^(-d_i))`` (eq. 23).

The small-gain figure of eq. 30, ``||C (sI - A_f)^-1 B Q||_inf``, uses ``control.norm`` with
its scipy (Hamiltonian bisection) method, so slycot is not needed. It is exactly 1, attained
at DC, because ``Sigma_bar_f Q = diag((rho s + 1)^(-d_i))``.
"""

from __future__ import annotations

import control
import numpy as np
import scipy.optimize
import scipy.signal
from numpy.typing import ArrayLike

from controller.design.minreal import minimal_realisation
from controller.design.structures import fig1_closed_loop
from controller.design.types import ImcDesign, Matrix

#: Leading numerator coefficients below this fraction of the largest are dropped.
_TRIM = 1e-12


def tf_from_ss(sys: control.StateSpace) -> control.TransferFunction:
    """Coprime, monic-denominator transfer matrix of a continuous ``StateSpace``."""
    num: list[list[list[float]]] = []
    den: list[list[list[float]]] = []
    for i in range(sys.noutputs):
        num.append([])
        den.append([])
        for j in range(sys.ninputs):
            channel = minimal_realisation(
                sys.A, sys.B[:, j : j + 1], sys.C[i : i + 1], sys.D[i : i + 1, j : j + 1]
            )
            if channel.A.shape[0] == 0:
                n_ij, d_ij = np.array([channel.D[0, 0]]), np.array([1.0])
            else:
                n2, d_ij = scipy.signal.ss2tf(channel.A, channel.B, channel.C, channel.D)
                n_ij = np.asarray(n2[0], dtype=float)
                n_ij, d_ij = n_ij / d_ij[0], d_ij / d_ij[0]
            num[i].append(_trim(n_ij).tolist())
            den[i].append(np.asarray(d_ij, dtype=float).tolist())
    return control.tf(num, den)


def _trim(coeffs: np.ndarray) -> np.ndarray:
    """Drop leading coefficients that are rounding noise (keeps at least one)."""
    scale = float(np.max(np.abs(coeffs))) if coeffs.size else 0.0
    k = 0
    while k < coeffs.size - 1 and abs(coeffs[k]) <= _TRIM * scale:
        k += 1
    return coeffs[k:]


def model_sigma_f(design: ImcDesign) -> control.StateSpace:
    """``Sigma_bar_f = C (sI - A_f)^-1 B`` (eq. 2), from ``v`` to ``y_bar``."""
    return control.ss(design.A_f, design.B, design.C, np.zeros((design.n_inputs,) * 2))


def q_system(design: ImcDesign) -> control.StateSpace:
    """The approximate inverse ``Q`` as ``control.StateSpace``."""
    q = design.Q
    return control.ss(q.A, q.B, q.C, q.D)


def loop_gain(design: ImcDesign) -> control.StateSpace:
    """``C (sI - A_f)^-1 B Q`` of eq. 30 (equal to ``diag((rho s + 1)^(-d_i))``)."""
    return control.series(q_system(design), model_sigma_f(design))


def loop_gain_hinf(design: ImcDesign) -> float:
    """H-infinity norm of the eq. 30 loop gain, to ~1e-12.

    The largest singular value on a grid of 0 and 400 log-spaced frequencies (1e-3 .. 1e3 x
    the fastest pole), refined by a bounded scalar search around the best grid point.
    ``control.norm(..., 'inf', method='scipy')`` (Hamiltonian bisection, no slycot) agrees
    only to ~1e-6 here, because the peak sits at DC; see :func:`loop_gain_hinf_control`.
    """
    sys = loop_gain(design)
    fastest = max(float(np.max(np.abs(np.linalg.eigvals(sys.A)))), 1e-6)
    log_omega = np.linspace(-3.0, 3.0, 400) + np.log10(fastest)

    def gain(omega: float) -> float:
        return float(np.linalg.norm(sys(1j * omega, squeeze=False), 2))

    values = [gain(10.0**lw) for lw in log_omega]
    best = int(np.argmax(values))
    peak = max(gain(0.0), values[best])
    lo, hi = log_omega[max(best - 1, 0)], log_omega[min(best + 1, len(log_omega) - 1)]
    refined = scipy.optimize.minimize_scalar(
        lambda lw: -gain(10.0**lw), bounds=(lo, hi), method="bounded", options={"xatol": 1e-10}
    )
    return max(peak, -float(refined.fun))


def loop_gain_hinf_control(design: ImcDesign) -> float:
    """The same norm from ``control.norm(..., 'inf', method='scipy')`` (a cross-check)."""
    return float(control.norm(loop_gain(design), "inf", method="scipy"))


def H_yr(
    design: ImcDesign,
    A_true: ArrayLike | None = None,
    B_true: ArrayLike | None = None,
    C_true: ArrayLike | None = None,
) -> control.TransferFunction:
    """Eq. 7 ``H_yr``: set point ``r`` to output ``y`` of Fig. 1 (true plant default: model)."""
    sys, m = fig1_closed_loop(design, A_true, B_true, C_true), design.n_inputs
    return tf_from_ss(sys[:m, :m])


def H_y_xi(
    design: ImcDesign,
    A_true: ArrayLike | None = None,
    B_true: ArrayLike | None = None,
    C_true: ArrayLike | None = None,
) -> control.TransferFunction:
    """Eq. 7 ``H_y_xi``: disturbance ``xi`` to output ``y`` of Fig. 1."""
    sys, m = fig1_closed_loop(design, A_true, B_true, C_true), design.n_inputs
    return tf_from_ss(sys[:m, m:])


def H_xihat_xi(
    design: ImcDesign,
    A_true: ArrayLike | None = None,
    B_true: ArrayLike | None = None,
    C_true: ArrayLike | None = None,
) -> control.TransferFunction:
    """Eq. 7 / eq. 23 ``H_xihat_xi``: disturbance ``xi`` to estimate ``xi_hat`` of Fig. 1."""
    sys, m = fig1_closed_loop(design, A_true, B_true, C_true), design.n_inputs
    return tf_from_ss(sys[m:, m:])


def dc_gain(sys: control.StateSpace) -> Matrix:
    """``-C A^-1 B + D`` as a (p, m) real matrix (``inf`` where ``A`` is singular)."""
    return np.real(sys(0.0, squeeze=False))
