"""Least-squares identification of the hand's spring, damping and Coulomb friction.

In free motion (no object, no stop) the hand obeys (docs/design.md §3)

    tau = K theta + D theta' + f_c sign(theta'),      K = 2 k r^2,  D = 2 c r^2.

The torque ``tau_k`` is held over the tick ``[t_k, t_k+1]`` and the angle is read at the tick
ends, so each tick gives one equation at the tick's middle: ``theta`` and ``theta'`` there are
the means of their Savitzky-Golay estimates (``scipy.signal.savgol_filter``, smoothing and
derivative in one) at the two ends. The linear least squares (``scipy.linalg.lstsq``) uses the
ticks inside the excitation window, away from the filter's edges and — because a stuck
finger's friction is anything within ``±f_c`` — with ``|theta'|`` above ``min_speed_rad_s``.

Coulomb friction is kept when it improves the fit: its estimate positive and significant
(``f_c > 3`` standard errors) and the residual RMS at least ``COULOMB_GAIN`` smaller.

Uncertainty: the equation errors are correlated over about one filter window, so the standard
errors use ``n_eff = n / window`` samples instead of ``n`` (the textbook ``sigma^2 (X^T X)^-1``
with ``n`` would be several times too optimistic).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import scipy.linalg
from numpy.typing import NDArray
from scipy.optimize import minimize_scalar
from scipy.signal import savgol_filter

COULOMB_GAIN = 0.05
"""Relative residual reduction Coulomb friction must bring to be kept in the model."""
MAX_DELAY_TICKS = 20
"""Longest command-to-motor delay searched, ticks (20 ms at 1 kHz)."""


@dataclass(frozen=True)
class FitResult:
    """An identified hand: the parameters, their standard errors and the fit's quality."""

    spring_nmm_per_rad: float
    damping_nmms_per_rad: float
    coulomb_nmm: float
    spring_se: float
    damping_se: float
    coulomb_se: float
    coulomb_used: bool
    r2: float
    residual_rms_nmm: float
    residual_rms_without_coulomb_nmm: float
    n_samples: int
    n_effective: float
    window_ticks: int
    delay_ticks: float
    """Estimated delay from the torque command to the motor, ticks (0 on the simulator)."""

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def smooth_derivative(
    theta_rad: NDArray[np.float64], dt_s: float, window_ticks: int, polyorder: int = 3
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Savitzky-Golay estimates of ``theta`` and ``theta'`` (rad, rad/s) at every tick."""
    w = int(window_ticks) | 1  # odd
    theta_s = savgol_filter(theta_rad, w, polyorder, deriv=0, mode="interp")
    dtheta = savgol_filter(theta_rad, w, polyorder, deriv=1, delta=dt_s, mode="interp")
    return np.asarray(theta_s, dtype=float), np.asarray(dtheta, dtype=float)


def regression_data(
    theta_rad: NDArray[np.float64],
    torque_nmm: NDArray[np.float64],
    dt_s: float,
    *,
    window_rad: tuple[float, float],
    window_ticks: int,
    skip_ticks: int = 0,
    min_speed_rad_s: float = 0.02,
    delay_ticks: float = 0.0,
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """``(theta_mid, theta_dot_mid, tau)`` of the usable ticks (see the module docstring);
    ``delay_ticks`` (>= 0, fractional) pairs each tick's motion with the torque commanded that
    many ticks earlier (a link or driver delay between the command and the motor)."""
    theta = np.asarray(theta_rad, dtype=float)
    tau = np.asarray(torque_nmm, dtype=float)
    n = int(np.count_nonzero(np.isfinite(theta) & np.isfinite(tau)))
    theta, tau = theta[:n], tau[:n]
    if n < 4 * window_ticks:
        raise ValueError(f"too few samples to identify the hand ({n})")
    theta_s, dtheta = smooth_derivative(theta, dt_s, window_ticks)
    th_mid = 0.5 * (theta_s[:-1] + theta_s[1:])
    dth_mid = 0.5 * (dtheta[:-1] + dtheta[1:])
    idx = np.arange(n - 1)
    tau_k = np.interp(idx - delay_ticks, np.arange(n), tau) if delay_ticks else tau[:-1]
    lo, hi = window_rad
    half = window_ticks // 2 + 1
    keep = (
        (idx >= max(skip_ticks, half) + math.ceil(delay_ticks))
        & (idx < n - 1 - half)
        & (theta[:-1] >= lo)
        & (theta[:-1] <= hi)
        & (np.abs(dth_mid) > min_speed_rad_s)
    )
    return th_mid[keep], dth_mid[keep], tau_k[keep]


def _solve(X: NDArray[np.float64], y: NDArray[np.float64]) -> tuple[NDArray[np.float64], float]:
    beta, *_ = scipy.linalg.lstsq(X, y)
    resid = y - X @ beta
    return np.asarray(beta, dtype=float), float(np.sqrt(np.mean(resid**2)))


def fit_plant(
    theta_rad: NDArray[np.float64],
    torque_nmm: NDArray[np.float64],
    dt_s: float,
    *,
    window_rad: tuple[float, float],
    skip_ticks: int = 0,
    window_s: float = 0.051,
    min_speed_rad_s: float = 0.02,
    coulomb: str = "auto",
    delay_ticks: float | str = "auto",
) -> FitResult:
    """Identify ``K``, ``D`` (and ``f_c``) from a free-motion record.

    Parameters
    ----------
    theta_rad, torque_nmm : ndarray
        The angle read at each tick and the torque applied from it (trailing NaN ignored).
    dt_s : float
        Tick, s.
    window_rad : (float, float)
        Angles to use (away from the stops), rad.
    skip_ticks : int
        Ticks at the start to leave out (the move to the centre).
    window_s : float
        Savitzky-Golay window, s.
    min_speed_rad_s : float
        Slower ticks are left out (stuck friction), rad/s.
    coulomb : {"auto", "yes", "no"}
        Whether to fit Coulomb friction; ``auto`` keeps it when it improves the fit.
    delay_ticks : float or "auto"
        Delay from the torque command to the motor, ticks; ``auto`` finds the one with the
        smallest residual in ``0..MAX_DELAY_TICKS`` (an ignored delay ``d`` biases the spring
        by about ``D d w^2`` at the excitation's frequencies ``w``).

    Raises
    ------
    ValueError
        Too few usable samples, or a degenerate record (no motion).
    """
    if coulomb not in ("auto", "yes", "no"):
        raise ValueError(f"coulomb must be auto, yes or no, got {coulomb!r}")
    window_ticks = max(5, round(window_s / dt_s) | 1)

    def data(d: float) -> tuple[NDArray[np.float64], ...]:
        return regression_data(
            theta_rad,
            torque_nmm,
            dt_s,
            window_rad=window_rad,
            window_ticks=window_ticks,
            skip_ticks=skip_ticks,
            min_speed_rad_s=min_speed_rad_s,
            delay_ticks=d,
        )

    if delay_ticks == "auto":
        delay = _delay(data)
    else:
        delay = float(delay_ticks)
        if not 0.0 <= delay <= MAX_DELAY_TICKS:
            raise ValueError(f"delay_ticks must be in 0..{MAX_DELAY_TICKS}, got {delay_ticks!r}")
    th, dth, tau = data(delay)
    n = tau.size
    if n < 200:
        raise ValueError(
            f"only {n} usable samples (the hand did not move enough inside the window)"
        )
    X2 = np.column_stack([th, dth])
    X3 = np.column_stack([th, dth, np.sign(dth)])
    beta2, rms2 = _solve(X2, tau)
    beta3, rms3 = _solve(X3, tau)
    n_eff = max(n / window_ticks, 4.0)

    def errors(X: NDArray[np.float64], rms: float) -> NDArray[np.float64]:
        p = X.shape[1]
        sigma2 = rms**2 * n / max(n - p, 1)
        cov = sigma2 * np.linalg.inv(X.T @ X) * (n / n_eff)
        return np.sqrt(np.clip(np.diag(cov), 0.0, None))

    se3 = errors(X3, rms3)
    significant = beta3[2] > 0 and beta3[2] > 3.0 * se3[2]
    use = coulomb == "yes" or (
        coulomb == "auto" and significant and rms3 < (1.0 - COULOMB_GAIN) * rms2
    )
    if use:
        beta, rms, se = beta3, rms3, se3
    else:
        beta, rms = np.append(beta2, 0.0), rms2
        se = np.append(errors(X2, rms2), 0.0)
    if not (beta[0] > 0 and beta[1] > 0):
        raise ValueError(
            f"the fit is not physical (spring {beta[0]:.3g}, damping {beta[1]:.3g}): "
            "was the hand free?"
        )
    ss_tot = float(np.sum((tau - tau.mean()) ** 2))
    r2 = 1.0 - (rms**2 * n) / ss_tot if ss_tot > 0 else math.nan
    return FitResult(
        spring_nmm_per_rad=float(beta[0]),
        damping_nmms_per_rad=float(beta[1]),
        coulomb_nmm=float(beta[2]),
        spring_se=float(se[0]),
        damping_se=float(se[1]),
        coulomb_se=float(se[2]),
        coulomb_used=bool(use),
        r2=float(r2),
        residual_rms_nmm=rms,
        residual_rms_without_coulomb_nmm=rms2,
        n_samples=int(n),
        n_effective=float(n_eff),
        window_ticks=window_ticks,
        delay_ticks=delay,
    )


def _delay(data: Any) -> float:
    """The delay (ticks, fractional) whose fit with friction has the smallest residual: the
    best integer, then a bounded scalar search within a tick of it."""

    def rms(d: float) -> float:
        th, dth, tau = data(d)
        if tau.size < 200:
            return math.inf
        return _solve(np.column_stack([th, dth, np.sign(dth)]), tau)[1]

    grid = [rms(float(d)) for d in range(MAX_DELAY_TICKS + 1)]
    best = int(np.argmin(grid))
    lo, hi = max(0.0, best - 1.0), min(float(MAX_DELAY_TICKS), best + 1.0)
    found = minimize_scalar(rms, bounds=(lo, hi), method="bounded", options={"xatol": 0.01})
    d = float(found.x) if found.success and found.fun <= grid[best] else float(best)
    return round(d, 3) if d > 0.01 else 0.0


def resample_on_clock(
    clock_s: NDArray[np.float64],
    theta_rad: NDArray[np.float64],
    torque_nmm: NDArray[np.float64],
    dt_s: float,
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """A record of a real hand on an even grid of its clock: ``(t, theta, torque)``.

    A real hand's physics runs on the clock, so ticks that came late (a loaded machine)
    stretch time under a fit that counts ticks. The angle is interpolated linearly, the
    torque held from the tick that wrote it (what a motor driver does).
    """
    ok = np.isfinite(clock_s) & np.isfinite(theta_rad) & np.isfinite(torque_nmm)
    t, th, tau = clock_s[ok], theta_rad[ok], torque_nmm[ok]
    grid = t[0] + np.arange(int((t[-1] - t[0]) / dt_s) + 1) * dt_s
    held = np.clip(np.searchsorted(t, grid, side="right") - 1, 0, t.size - 1)
    return grid, np.interp(grid, t, th), tau[held]


def simulate_angle(
    theta0_rad: float,
    torque_nmm: NDArray[np.float64],
    dt_s: float,
    spring_nmm_per_rad: float,
    damping_nmms_per_rad: float,
    coulomb_nmm: float = 0.0,
) -> NDArray[np.float64]:
    """The angle a free first-order hand with these parameters has under ``torque_nmm``.

    Exact per tick (ZOH torque); friction stops the finger when the net torque is within
    ``±f_c`` and otherwise opposes the direction the net torque drives (enough for a plot).
    """
    tau = np.asarray(torque_nmm, dtype=float)
    out = np.empty(tau.size + 1)
    out[0] = theta = float(theta0_rad)
    decay = math.exp(-spring_nmm_per_rad / damping_nmms_per_rad * dt_s)
    for i, u in enumerate(tau):
        net = u - spring_nmm_per_rad * theta
        if abs(net) > coulomb_nmm:
            target = (u - math.copysign(coulomb_nmm, net)) / spring_nmm_per_rad
            theta = target + (theta - target) * decay
        out[i + 1] = theta
    return out
