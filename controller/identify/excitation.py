"""The calibration excitation: a bounded, tracked multisine the loop drives the free hand with.

The hand is first order (``D theta' + K theta = tau``, docs/design.md §3) with a time constant
``D / K`` of about 4.6 s, so an open-loop torque chirp would wander over the whole joint range
for an unknown ``K``. The excitation instead *tracks* a reference angle: a smooth move from
where the hand is to ``center_rad``, then a Schroeder-phased multisine of peak
``amplitude_rad`` between ``f_min_hz`` and ``f_max_hz`` (faded in and out), held at the centre
for the last ``hold_s``. The torque is the model's feed-forward plus a proportional correction,

    tau = K_m theta_ref + D_m theta_ref' + kp (theta_ref - theta),

clipped to ``torque_max_nmm`` (and, in the loop, by the safety supervisor). What the fit needs
is the *applied* torque and the angle, whatever made them, so the feedback does not bias it.

Safety (:class:`ExcitationRun`): after the move to the centre the angle must stay inside
``[theta_min + window_margin_rad, theta_max - window_margin_rad]``, else the run aborts at once
(the loop then restarts the controller bumplessly); a trip or a cancel aborts it too.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from controller.validation import require_in_range

STATES = ("running", "done", "aborted")
TIMING_TOLERANCE = 0.01
"""Fraction of a run's ticks that may be off their period by more than half a tick (a real
hand only: its physics runs on the clock, not on the tick count)."""


@dataclass(frozen=True)
class ExcitationParams:
    """The excitation's shape and bounds (defaults: 12 s on the paper's hand).

    Parameters
    ----------
    duration_s : float
        Whole run, s (4 .. 60).
    move_s : float
        Smooth move from the start angle to ``center_rad``, s.
    hold_s : float
        Rest at the centre at the end, s.
    center_rad, amplitude_rad : float
        Centre and peak deviation of the reference, rad.
    f_min_hz, f_max_hz : float
        Lowest and highest tone of the multisine, Hz.
    n_tones : int
        Tones, log-spaced.
    kp_nmm_per_rad : float
        Tracking gain, N·mm/rad.
    torque_max_nmm : float
        Largest torque the excitation asks for, N·mm (the supervisor's limit applies too).
    window_margin_rad : float
        Distance the angle keeps from each joint limit after the move, rad.
    """

    duration_s: float = 12.0
    move_s: float = 1.5
    hold_s: float = 0.5
    center_rad: float = 0.6
    amplitude_rad: float = 0.3
    f_min_hz: float = 0.1
    f_max_hz: float = 1.5
    n_tones: int = 6
    kp_nmm_per_rad: float = 40.0
    torque_max_nmm: float = 150.0
    window_margin_rad: float = 0.1

    def __post_init__(self) -> None:
        require_in_range("duration_s", self.duration_s, 4.0, 60.0, " s")
        require_in_range("move_s", self.move_s, 0.1, 5.0, " s")
        require_in_range("hold_s", self.hold_s, 0.0, 5.0, " s")
        if self.move_s + self.hold_s + 2.0 > self.duration_s:
            raise ValueError("duration_s must leave at least 2 s of multisine after move and hold")
        require_in_range("center_rad", self.center_rad, -10.0, 10.0, " rad")
        require_in_range("amplitude_rad", self.amplitude_rad, 0.01, 2.0, " rad")
        require_in_range("f_min_hz", self.f_min_hz, 0.01, 10.0, " Hz")
        require_in_range("f_max_hz", self.f_max_hz, self.f_min_hz, 20.0, " Hz")
        if isinstance(self.n_tones, bool) or not isinstance(self.n_tones, int):
            raise ValueError(f"n_tones must be an integer, got {self.n_tones!r}")
        require_in_range("n_tones", self.n_tones, 1, 32)
        require_in_range("kp_nmm_per_rad", self.kp_nmm_per_rad, 0.0, 1e4, " N·mm/rad")
        require_in_range("torque_max_nmm", self.torque_max_nmm, 1.0, 1e4, " N·mm")
        require_in_range("window_margin_rad", self.window_margin_rad, 0.0, 1.0, " rad")

    def window(self, theta_min_rad: float, theta_max_rad: float) -> tuple[float, float]:
        """The angles the run must stay within after the move, rad; ``ValueError`` if the
        reference does not fit inside them."""
        lo = theta_min_rad + self.window_margin_rad
        hi = theta_max_rad - self.window_margin_rad
        if not (
            lo < self.center_rad - self.amplitude_rad and self.center_rad + self.amplitude_rad < hi
        ):
            raise ValueError(
                f"the excitation ({self.center_rad:g} ± {self.amplitude_rad:g} rad) does not fit "
                f"inside the joint range less its margin [{lo:g}, {hi:g}] rad"
            )
        return lo, hi


def profile(
    params: ExcitationParams, dt_s: float
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """The reference's two parts per tick, independent of where the hand starts:
    ``(shape, shape_dot, wave, wave_dot)``. ``theta_ref = theta0 + (center - theta0) shape +
    wave``: ``shape`` a raised cosine from 0 to 1 over ``move_s``, ``wave`` the faded
    multisine (rad, rad/s)."""
    n = round(params.duration_s / dt_s)
    t = np.arange(n) * dt_s
    move, hold = params.move_s, params.hold_s
    s = np.clip(t / move, 0.0, 1.0)
    shape = 0.5 * (1.0 - np.cos(math.pi * s))
    dshape = np.where(t < move, 0.5 * math.pi / move * np.sin(math.pi * s), 0.0)
    # Schroeder-phased multisine over [move, duration - hold], faded in and out.
    freqs = np.geomspace(params.f_min_hz, params.f_max_hz, params.n_tones)
    k = np.arange(1, params.n_tones + 1)
    phases = -math.pi * k * (k - 1) / params.n_tones
    tau = t - move
    span = params.duration_s - move - hold
    active = (tau >= 0.0) & (tau <= span)
    fade_s = min(1.0, span / 4.0)
    fade_arg = np.clip(np.minimum(tau, span - tau) / fade_s, 0.0, 1.0)
    fade = 0.5 * (1.0 - np.cos(math.pi * fade_arg))
    slope = 0.5 * math.pi / fade_s * np.sin(math.pi * fade_arg)
    rising = (tau > 0) & (tau < fade_s)
    falling = (tau > span - fade_s) & (tau < span)
    dfade = np.where(rising, slope, np.where(falling, -slope, 0.0))
    w = 2.0 * math.pi * freqs
    arg = np.outer(tau, w) + phases
    ms = np.sin(arg).sum(axis=1)
    dms = (np.cos(arg) * w).sum(axis=1)
    # Scale on a fine grid so the peak is the amplitude.
    grid = np.linspace(0.0, span, 20_001)
    peak = float(np.max(np.abs(np.sin(np.outer(grid, w) + phases).sum(axis=1))))
    gain = params.amplitude_rad / peak
    wave = np.where(active, gain * fade * ms, 0.0)
    dwave = np.where(active, gain * (fade * dms + dfade * ms), 0.0)
    return shape, dshape, wave, dwave


def reference(
    params: ExcitationParams, dt_s: float, theta0_rad: float
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The reference angle and its derivative per tick, ``(theta_ref, theta_ref_dot)``."""
    shape, dshape, wave, dwave = profile(params, dt_s)
    span = params.center_rad - theta0_rad
    return theta0_rad + span * shape + wave, span * dshape + dwave


class ExcitationRun:
    """One calibration run: the loop asks it for a torque every tick and records what happened.

    Single writer (the control thread calls :meth:`command` and :meth:`record`); any thread
    reads :attr:`state`, :meth:`progress` and, once the state is not ``running``, the records.
    Allocation happens here, before the run is posted to the loop; the per-tick methods
    allocate nothing.

    Parameters
    ----------
    params : ExcitationParams
    dt_s : float
        The loop's tick, s.
    spring_nmm_per_rad, damping_nmms_per_rad : float
        The model's ``2kr^2`` and ``2cr^2`` (feed-forward only).
    theta_min_rad, theta_max_rad : float
        Joint limits, rad.
    torque_limit_nmm : float
        The supervisor's torque limit, N·mm (the run asks for at most the smaller of it and
        ``params.torque_max_nmm``).
    """

    def __init__(
        self,
        params: ExcitationParams,
        dt_s: float,
        spring_nmm_per_rad: float,
        damping_nmms_per_rad: float,
        theta_min_rad: float,
        theta_max_rad: float,
        torque_limit_nmm: float,
    ) -> None:
        self.params = params
        self.dt_s = float(dt_s)
        self.window_rad = params.window(theta_min_rad, theta_max_rad)
        self.n = round(params.duration_s / dt_s)
        self.move_ticks = round(params.move_s / dt_s)
        self.torque_max_nmm = float(min(params.torque_max_nmm, torque_limit_nmm))
        self._k = float(spring_nmm_per_rad)
        self._d = float(damping_nmms_per_rad)
        self.theta_rad = np.full(self.n, math.nan)
        self.torque_nmm = np.full(self.n, math.nan)
        self.xi_hat_nmm = np.full(self.n, math.nan)
        self.theta_ref_rad = np.full(self.n, math.nan)
        self.clock_s = np.full(self.n, math.nan)
        """The loop's clock at each tick (a real hand's physics runs on it)."""
        # Built here, off the control thread; start() only notes the start angle.
        self._shape, self._dshape, self._wave, self._dwave = profile(params, dt_s)
        self._theta0: float | None = None
        self.index = 0
        self.state = "running"
        self.reason: str | None = None

    def start(self, theta0_rad: float) -> None:
        """Start the move to the centre from the angle the hand has now (control thread;
        cheap: the profile is built in the constructor)."""
        self._theta0 = float(theta0_rad)

    def _reference(self, i: int) -> tuple[float, float]:
        theta0 = self._theta0 if self._theta0 is not None else self.params.center_rad
        span = self.params.center_rad - theta0
        ref = theta0 + span * self._shape[i] + self._wave[i]
        return ref, span * self._dshape[i] + self._dwave[i]

    def command(self, theta_rad: float) -> float:
        """The torque to ask for this tick, N·mm (hot path). Aborts when out of the window."""
        if self._theta0 is None:
            self.start(theta_rad)
        i = min(self.index, self.n - 1)
        lo, hi = self.window_rad
        if i >= self.move_ticks and not lo <= theta_rad <= hi:
            self.abort(
                f"the angle {theta_rad:.3f} rad left the excitation window [{lo:g}, {hi:g}] rad"
            )
            return 0.0
        ref, dref = self._reference(i)
        tau = self._k * ref + self._d * dref + self.params.kp_nmm_per_rad * (ref - theta_rad)
        lim = self.torque_max_nmm
        return min(lim, max(-lim, tau))

    def record(
        self, theta_rad: float, torque_nmm: float, xi_hat_nmm: float, clock_s: float = math.nan
    ) -> None:
        """Store this tick's angle, applied torque, estimate and clock time; ends the run
        after the last tick."""
        if self.state != "running":
            return
        i = self.index
        self.theta_rad[i] = theta_rad
        self.torque_nmm[i] = torque_nmm
        self.xi_hat_nmm[i] = xi_hat_nmm
        self.clock_s[i] = clock_s
        self.theta_ref_rad[i] = self._reference(i)[0]
        self.index = i + 1
        if self.index >= self.n:
            self.state = "done"

    def abort(self, reason: str) -> None:
        """End the run now (a trip, a cancel, the angle out of the window)."""
        if self.state == "running":
            self.reason = reason
            self.state = "aborted"

    @property
    def finished(self) -> bool:
        return self.state != "running"

    def timing_problem(self) -> str | None:
        """Why the recorded clock says the ticks were not evenly spaced (the fit assumes
        ``dt_s``; on a real hand the physics runs on the clock), or ``None``."""
        t = self.clock_s[: self.index]
        t = t[np.isfinite(t)]
        if t.size < 10:
            return None
        period = np.diff(t)
        off = int(np.count_nonzero(np.abs(period - self.dt_s) > 0.5 * self.dt_s))
        mean = float(period.mean())
        if off > TIMING_TOLERANCE * period.size or abs(mean - self.dt_s) > 0.01 * self.dt_s:
            return (
                f"the loop's timing was irregular during the run ({off} of {period.size} ticks "
                f"off by more than half a tick, mean period {mean * 1e3:.3f} ms for "
                f"{self.dt_s * 1e3:g} ms): the fit assumes a steady rate; run it again on a "
                "less loaded machine"
            )
        return None

    def progress(self) -> float:
        """Fraction of the run done, 0..1."""
        return self.index / self.n if self.n else 1.0
