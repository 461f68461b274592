"""The simulated *true* plant: the hand of eqs 31-35 plus what the paper leaves out.

Physics (massless, first order, as eq. 32)::

    (2cr^2 + c_ext) theta' = tau - 2kr^2 theta + xi_ext - f_c sign(theta')

with ``tau`` the saturated motor torque, ``xi_ext`` the external (reflection) torque of the
object (:mod:`controller.plant.contact`) and of the hard stops at ``theta_min_rad`` and
``theta_max_rad`` (stiff springs, so the observer sees them, as it would on the real hand), and
``f_c`` optional Coulomb friction. Between the regime boundaries (stops, contact angle) the
motion is linear, so each tick is integrated *exactly* with the exponential (ZOH) solution,
splitting the tick where the angle crosses a boundary and continuing in the new regime. That is
exact for free motion (an exact-model simulation reproduces the controller's internal model)
and stable for any stiffness.

Measurement: the angle goes through a delay line (``delay_ticks``), seeded Gaussian noise
(``noise_rad``) and encoder quantisation (``encoder_counts_per_rad``).

Actuation: the torque commanded at a tick reaches the hand ``actuation_delay_ticks`` later
(fractional; the controller's computation and the link's transport: a firmware's time from
the encoder's sample to the PWM, a host's round trip), so within each tick the hand is driven
by the command of ``floor(delay) + 1`` ticks ago for the first ``frac(delay)`` of the tick,
then by that of ``floor(delay)`` ticks ago, each piece integrated exactly. 0 (the default) is
the paper's loop: the torque acts from the tick at which it is computed.

The kernels are numba-jitted functions on small float64 arrays (parameters ``p``, state ``s``,
random state ``rng``) so that the fast simulator's jitted loop and the real-time
:class:`controller.devices.simulated.SimulatedHand` share one implementation.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numba
import numpy as np
from numpy.typing import NDArray

from controller.plant.contact import RIGID_STIFFNESS_NMM_PER_RAD, ContactParams
from controller.plant.hand import HandModel
from controller.validation import require_finite, require_in_range

# Parameter vector layout (float64).
P_SPRING = 0  # 2 k r^2 of the true plant, N·mm/rad
P_DAMPING = 1  # 2 c r^2 of the true plant, N·mm·s/rad
P_THETA_MIN = 2
P_THETA_MAX = 3
P_TORQUE_LIMIT = 4
P_COUNTS_PER_RAD = 5
P_COULOMB = 6
P_NOISE = 7
P_DELAY = 8
P_CONTACT_ON = 9
P_CONTACT_RAD = 10
P_K_OBJ = 11
P_C_OBJ = 12
P_K_STOP = 13
P_C_STOP = 14
P_ACT_DELAY = 15
N_PLANT_PARAMS = 16

# State vector layout (float64): then the delay line of delay_ticks + 1 angles, then (with an
# actuation delay) the torque queue: its write position and the last floor(delay) + 2 commands.
S_THETA = 0  # true angle, rad
S_THETA_DOT = 1  # true speed at the end of the last tick, rad/s
S_XI = 2  # total external torque (object + stops) at the end of the last tick, N·mm
S_TAU = 3  # torque driving the hand at the end of the last tick (after saturation), N·mm
S_MEAS = 4  # measured angle (delayed, noisy, quantised), rad
S_BUF_POS = 5  # write position in the delay line
S_BUF0 = 6
MAX_DELAY_TICKS = 10_000

STOP_STIFFNESS_NMM_PER_RAD = RIGID_STIFFNESS_NMM_PER_RAD
"""Stiffness of the hard stops, N·mm/rad (time constant 27.5/1e5 = 0.3 ms, exact anyway)."""

_MAX_SEGMENTS = 8  # regime changes handled per tick; the last segment ignores boundaries

SCALE_RANGE = (0.2, 5.0)
"""Accepted ``k_scale`` / ``c_scale``: a true plant 5x softer to 5x stiffer (or less/more
damped) than the model is already far beyond any identification error; outside it the
mismatch means nothing physical, and near 0 the massless plant has no spring or no damping
(its time constant ``c / k`` divides by zero)."""
THETA_RANGE_RAD = (-10.0, 10.0)
"""Accepted hard-stop angles, rad (a finger turns well under a revolution)."""
TORQUE_LIMIT_MAX_NMM = 1.0e5
"""Largest accepted motor torque saturation, N·mm (100 N·m, far beyond any finger motor)."""
COUNTS_PER_RAD_MAX = 1.0e9
"""Largest accepted encoder resolution, counts/rad."""
COULOMB_MAX_NMM = 1.0e4
"""Largest accepted Coulomb friction, N·mm."""
NOISE_MAX_RAD = 1.0
"""Largest accepted encoder noise standard deviation, rad."""


@dataclass(frozen=True)
class TruePlantParams:
    """Physics of the simulated hand; the defaults are the paper's exact model.

    Parameters
    ----------
    k_scale, c_scale : float
        True spring and damping relative to the model's ``HandModel`` (model mismatch),
        in ``SCALE_RANGE`` = [0.2, 5].
    theta_min_rad, theta_max_rad : float
        Open and closed hard stops, rad (0 and 1.6), ``theta_min_rad < theta_max_rad``, both
        in ``THETA_RANGE_RAD`` = [-10, 10].
    torque_limit_nmm : float
        Motor torque saturation, N·mm (0 < limit <= 1e5, 600).
    encoder_counts_per_rad : float
        Encoder resolution, counts/rad (0 .. 1e9); 0 means no quantisation.
    coulomb_nmm : float
        Coulomb friction torque, N·mm (0 .. 1e4).
    noise_rad : float
        Standard deviation of the seeded Gaussian encoder noise, rad (0 .. 1).
    delay_ticks : int
        Sensor delay in ticks (0 .. 10000).
    actuation_delay_ticks : float
        Delay from the tick a torque is commanded to the moment it drives the hand, in ticks,
        fractional (0 .. 10000).
    contact : ContactParams
        The object between the fingers (a sponge by default).
    """

    k_scale: float = 1.0
    c_scale: float = 1.0
    theta_min_rad: float = 0.0
    theta_max_rad: float = 1.6
    torque_limit_nmm: float = 600.0
    encoder_counts_per_rad: float = 0.0
    coulomb_nmm: float = 0.0
    noise_rad: float = 0.0
    delay_ticks: int = 0
    actuation_delay_ticks: float = 0.0
    contact: ContactParams = field(default_factory=ContactParams)

    def __post_init__(self) -> None:
        for name in ("k_scale", "c_scale"):
            require_in_range(name, getattr(self, name), *SCALE_RANGE)
        if require_finite("torque_limit_nmm", self.torque_limit_nmm) <= 0.0:
            raise ValueError(f"torque_limit_nmm must be > 0, got {self.torque_limit_nmm!r}")
        require_in_range(
            "torque_limit_nmm", self.torque_limit_nmm, 0.0, TORQUE_LIMIT_MAX_NMM, " N·mm"
        )
        require_in_range(
            "encoder_counts_per_rad", self.encoder_counts_per_rad, 0.0, COUNTS_PER_RAD_MAX
        )
        require_in_range("coulomb_nmm", self.coulomb_nmm, 0.0, COULOMB_MAX_NMM, " N·mm")
        require_in_range("noise_rad", self.noise_rad, 0.0, NOISE_MAX_RAD, " rad")
        lo = require_in_range("theta_min_rad", self.theta_min_rad, *THETA_RANGE_RAD, " rad")
        hi = require_in_range("theta_max_rad", self.theta_max_rad, *THETA_RANGE_RAD, " rad")
        if not lo < hi:
            raise ValueError(f"theta_max_rad ({hi}) must be > theta_min_rad ({lo})")
        d = self.delay_ticks
        if isinstance(d, bool) or not isinstance(d, int) or not 0 <= d <= MAX_DELAY_TICKS:
            raise ValueError(f"delay_ticks must be an integer in 0..{MAX_DELAY_TICKS}, got {d!r}")
        require_in_range(
            "actuation_delay_ticks", self.actuation_delay_ticks, 0.0, float(MAX_DELAY_TICKS)
        )
        if not isinstance(self.contact, ContactParams):
            raise ValueError(f"contact must be a ContactParams, got {type(self.contact).__name__}")


def pack_plant_params(
    params: TruePlantParams, hand: HandModel | None = None
) -> NDArray[np.float64]:
    """The parameter vector ``p`` (length ``N_PLANT_PARAMS``) the kernels read.

    ``hand`` is the model the scales apply to (``HandModel()`` by default).
    """
    hand = HandModel() if hand is None else hand
    c = params.contact
    p = np.zeros(N_PLANT_PARAMS)
    p[P_SPRING] = hand.spring_nmm_per_rad * params.k_scale
    p[P_DAMPING] = hand.damping_nmms_per_rad * params.c_scale
    p[P_THETA_MIN] = params.theta_min_rad
    p[P_THETA_MAX] = params.theta_max_rad
    p[P_TORQUE_LIMIT] = params.torque_limit_nmm
    p[P_COUNTS_PER_RAD] = params.encoder_counts_per_rad
    p[P_COULOMB] = params.coulomb_nmm
    p[P_NOISE] = params.noise_rad
    p[P_DELAY] = params.delay_ticks
    p[P_CONTACT_ON] = 0.0 if c.kind == "none" else 1.0
    p[P_CONTACT_RAD] = c.contact_rad
    p[P_K_OBJ] = c.effective_stiffness_nmm_per_rad
    p[P_C_OBJ] = c.damping_nmms_per_rad if c.kind != "none" else 0.0
    p[P_K_STOP] = STOP_STIFFNESS_NMM_PER_RAD
    p[P_C_STOP] = 0.0  # a massless plant cannot bounce; the stop needs no damping
    p[P_ACT_DELAY] = params.actuation_delay_ticks
    return p


def new_plant_state(params: TruePlantParams) -> NDArray[np.float64]:
    """A zeroed state vector ``s`` with room for the delay line and the torque queue; call
    :func:`plant_reset`."""
    d = params.actuation_delay_ticks
    queue = 1 + int(d) + 2 if d > 0.0 else 0
    return np.zeros(S_BUF0 + params.delay_ticks + 1 + queue)


def new_rng(seed: int) -> NDArray[np.uint64]:
    """The random state for the encoder noise (splitmix64), seeded deterministically."""
    if isinstance(seed, bool) or not isinstance(seed, int | np.integer):
        raise ValueError(f"seed must be an integer, got {seed!r}")
    return np.array([(int(seed) * 0x9E3779B97F4A7C15 + 0x2545F4914F6CDD1D) % 2**64], np.uint64)


@numba.njit(cache=True)
def _uniform(rng: NDArray[np.uint64]) -> float:
    # splitmix64: tiny, allocation-free, and its state lives with the plant (not a global).
    x = rng[0] + np.uint64(0x9E3779B97F4A7C15)
    rng[0] = x
    z = (x ^ (x >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
    z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
    z = z ^ (z >> np.uint64(31))
    return float(z >> np.uint64(11)) * (1.0 / 9007199254740992.0)


@numba.njit(cache=True)
def gaussian(rng: NDArray[np.uint64]) -> float:
    """One standard normal sample (Box-Muller) from ``rng``; hot path, allocates nothing."""
    u1 = 1.0 - _uniform(rng)  # in (0, 1]
    u2 = _uniform(rng)
    return math.sqrt(-2.0 * math.log(u1)) * math.cos(2.0 * math.pi * u2)


@numba.njit(cache=True)
def _coefficients(
    p: NDArray[np.float64], theta: float, tau: float, net_sign: float, contact_ok: bool
) -> tuple[float, float, float, bool]:
    """``(D_eff, K_eff, F_eff, contact)`` of ``D_eff theta' = F_eff - K_eff theta`` here.

    At a boundary the side is chosen by the sign of the net torque (the boundary's own spring
    is zero there, so both sides agree on the direction of motion).
    """
    tmin = p[P_THETA_MIN]
    tmax = p[P_THETA_MAX]
    tc = p[P_CONTACT_RAD]
    low = theta < tmin or (theta == tmin and net_sign < 0.0)
    high = theta > tmax or (theta == tmax and net_sign > 0.0)
    contact = (
        contact_ok and p[P_CONTACT_ON] > 0.0 and (theta > tc or (theta == tc and net_sign > 0.0))
    )
    d_eff = p[P_DAMPING]
    k_eff = p[P_SPRING]
    f_eff = tau
    if contact:
        d_eff += p[P_C_OBJ]
        k_eff += p[P_K_OBJ]
        f_eff += p[P_K_OBJ] * tc
    if low:
        d_eff += p[P_C_STOP]
        k_eff += p[P_K_STOP]
        f_eff += p[P_K_STOP] * tmin
    if high:
        d_eff += p[P_C_STOP]
        k_eff += p[P_K_STOP]
        f_eff += p[P_K_STOP] * tmax
    return d_eff, k_eff, f_eff, contact


@numba.njit(cache=True)
def external_torque(p: NDArray[np.float64], theta: float, theta_dot: float) -> float:
    """Total external (reflection) torque of the object and the stops, N·mm."""
    xi = 0.0
    if p[P_CONTACT_ON] > 0.0 and theta > p[P_CONTACT_RAD]:
        xi_obj = -(p[P_K_OBJ] * (theta - p[P_CONTACT_RAD]) + p[P_C_OBJ] * theta_dot)
        if xi_obj < 0.0:
            xi += xi_obj
    if theta < p[P_THETA_MIN]:
        xi_low = p[P_K_STOP] * (p[P_THETA_MIN] - theta) - p[P_C_STOP] * theta_dot
        if xi_low > 0.0:
            xi += xi_low
    if theta > p[P_THETA_MAX]:
        xi_high = -(p[P_K_STOP] * (theta - p[P_THETA_MAX]) + p[P_C_STOP] * theta_dot)
        if xi_high < 0.0:
            xi += xi_high
    return xi


@numba.njit(cache=True)
def _measure(p: NDArray[np.float64], s: NDArray[np.float64], rng: NDArray[np.uint64]) -> None:
    n_buf = int(p[P_DELAY]) + 1
    pos = (int(s[S_BUF_POS]) + 1) % n_buf
    s[S_BUF_POS] = pos
    s[S_BUF0 + pos] = s[S_THETA]
    y = s[S_BUF0 + (pos + 1) % n_buf]  # the oldest entry: delay_ticks ago
    if p[P_NOISE] > 0.0:
        y += p[P_NOISE] * gaussian(rng)
    if p[P_COUNTS_PER_RAD] > 0.0:
        y = np.round(y * p[P_COUNTS_PER_RAD]) / p[P_COUNTS_PER_RAD]
    s[S_MEAS] = y


@numba.njit(cache=True)
def plant_reset(
    p: NDArray[np.float64], s: NDArray[np.float64], rng: NDArray[np.uint64], theta0_rad: float
) -> None:
    """Put the plant at rest at ``theta0_rad`` with zero torque and a full delay line."""
    s[S_THETA] = theta0_rad
    s[S_THETA_DOT] = 0.0
    s[S_TAU] = 0.0
    for i in range(int(p[P_DELAY]) + 1):
        s[S_BUF0 + i] = theta0_rad
    s[S_BUF_POS] = 0.0
    if p[P_ACT_DELAY] > 0.0:  # no torque commanded before now
        q = S_BUF0 + int(p[P_DELAY]) + 1
        for i in range(int(p[P_ACT_DELAY]) + 3):
            s[q + i] = 0.0
    s[S_XI] = external_torque(p, theta0_rad, 0.0)
    _measure(p, s, rng)


@numba.njit(cache=True)
def _integrate(p: NDArray[np.float64], s: NDArray[np.float64], tau: float, h: float) -> None:
    """Move ``s[S_THETA]`` (and ``s[S_THETA_DOT]``) over ``h`` seconds under ``tau`` held."""
    theta = s[S_THETA]
    theta_dot = 0.0
    fc = p[P_COULOMB]
    for segment in range(_MAX_SEGMENTS):
        # Net torque with the boundary springs at their strict sides (zero at a boundary).
        _, k0, f0, _ = _coefficients(p, theta, tau, 0.0, True)
        net = f0 - k0 * theta
        if abs(net) <= fc:
            theta_dot = 0.0  # static friction holds; forces depend on theta only: stuck
            break
        sgn = 1.0 if net > 0.0 else -1.0
        d_eff, k_eff, f_eff, contact = _coefficients(p, theta, tau, sgn, True)
        f_eff -= fc * sgn
        if contact and sgn < 0.0:
            # Releasing faster than the object can follow: it would pull, so it lets go.
            v = (f_eff - k_eff * theta) / d_eff
            if p[P_K_OBJ] * (theta - p[P_CONTACT_RAD]) + p[P_C_OBJ] * v < 0.0:
                d_eff, k_eff, f_eff, contact = _coefficients(p, theta, tau, sgn, False)
                f_eff -= fc * sgn
        theta_eq = f_eff / k_eff
        t_const = d_eff / k_eff
        # Nearest boundary strictly between theta and theta_eq, in the direction of motion.
        b = math.nan
        if segment < _MAX_SEGMENTS - 1:
            for cand_i in range(3):
                if cand_i == 0:
                    cand = p[P_THETA_MIN]
                elif cand_i == 1:
                    if p[P_CONTACT_ON] <= 0.0:
                        continue
                    cand = p[P_CONTACT_RAD]
                else:
                    cand = p[P_THETA_MAX]
                if (cand - theta) * sgn > 0.0 and (theta_eq - cand) * sgn > 0.0:
                    if math.isnan(b) or (cand - b) * sgn < 0.0:
                        b = cand
        if not math.isnan(b):
            t_cross = t_const * math.log((theta - theta_eq) / (b - theta_eq))
            if t_cross < h:
                theta = b
                h -= t_cross
                continue
        theta = theta_eq + (theta - theta_eq) * math.exp(-h / t_const)
        theta_dot = (f_eff - k_eff * theta) / d_eff
        break
    s[S_THETA] = theta
    s[S_THETA_DOT] = theta_dot


@numba.njit(cache=True)
def plant_advance(
    p: NDArray[np.float64],
    s: NDArray[np.float64],
    rng: NDArray[np.uint64],
    torque_nmm: float,
    dt_s: float,
) -> None:
    """Advance the true plant by one tick of ``dt_s`` with ``torque_nmm`` held (ZOH).

    Saturates the torque (a non-finite one counts as 0), integrates exactly per regime, then
    updates the external torque and the measured angle. With an actuation delay the torque
    joins the queue and the tick is driven by the commands the delay brings due (module
    docstring; the calls are taken as one tick apart). Hot path: runs on the control
    thread, allocates nothing.
    """
    limit = p[P_TORQUE_LIMIT]
    tau = min(max(torque_nmm, -limit), limit) if math.isfinite(torque_nmm) else 0.0
    delay = p[P_ACT_DELAY]
    if delay > 0.0:
        m = int(delay)  # >= 0: the floor
        frac = delay - m
        n_q = m + 2
        q = S_BUF0 + int(p[P_DELAY]) + 1  # the queue's write position, then its commands
        pos = (int(s[q]) + 1) % n_q
        s[q] = pos
        s[q + 1 + pos] = tau
        early = s[q + 1 + (pos - m - 1) % n_q]  # commanded m + 1 ticks ago
        tau = s[q + 1 + (pos - m) % n_q]  # m ticks ago: drives the rest of the tick
        if frac > 0.0:
            _integrate(p, s, early, frac * dt_s)
            _integrate(p, s, tau, (1.0 - frac) * dt_s)
        else:
            _integrate(p, s, tau, dt_s)
    else:
        _integrate(p, s, tau, dt_s)
    s[S_TAU] = tau
    s[S_XI] = external_torque(p, s[S_THETA], s[S_THETA_DOT])
    _measure(p, s, rng)
