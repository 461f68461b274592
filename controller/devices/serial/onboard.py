"""The controller block sent to the hand for onboard mode (``docs/serial-protocol.md``).

The hand runs the same discrete Fig. 2 controller as the console (``controller/core/imc.py``)
in **fixed point** (``firmware/onboard.c``: int32 operands, int16 coefficient mantissas, the
AVR's hardware multiplier; one float32 step cost ~11 000 of the AVR's 16 000 cycles per 1 ms
tick, ``firmware/README.md``). Every number comes from here, computed once per design:

- a scale per controller state (a power of two from the state's worst-case bound, the
  l1 norm of its impulse response for the largest inputs the hand accepts, so a state at
  its bound is still 2 bits below the firmware's saturation), ``y`` in ``rad * 2**Y_Q``,
  ``alpha``, ``v_a``, ``u`` and ``xi_hat`` in mN·mm;
- the rows ``xi_hat``, ``v_cmd``, ``F x`` and the state *increments* ``dz = (Ad - I) z + Bd w``
  (delta form: the poles near 1 keep their precision), each entry quantised to
  ``m 2**-e`` (``m`` int16, ``e`` 0..15) times the row's power-of-two shift;
- the bumpless restart (``T``, ``P``) in the same arithmetic;

all of it for the controller's sparse minimal realisation (:func:`onboard_realisation`: the
same controller, 18 terms a step instead of the console realisation's 33).

Each row is evaluated Horner-fashion over its terms by falling exponent in a 40-bit sum
(``docs/serial-protocol.md``, "The controller block"), so the AVR shifts once per row.
:class:`FixedPointController` is that arithmetic, exactly (the firmware's results are
bit-identical: the C on the host, ``tests/devices/serial/test_onboard.py``, and the AVR's
assembly in simavr, ``test_onboard_cycles.py``). :func:`onboard_block` refuses a
design the console's stability check rejects, a quantised realisation that is unstable
(the eigenvalues of the quantised ``I + dz`` matrix). Overflow is handled on the hand: every
row saturates (never wraps), states, ``y`` and ``alpha`` saturate at fixed bounds, and the
torque is clamped after the sum, so no state, however wrong, drives beyond the limit.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from controller.core.feedback import FeedbackParams
from controller.core.imc import DiscreteForceController
from controller.design.minreal import sparse_realisation
from controller.design.types import DesignError
from controller.devices.serial.protocol import CTRL_DATA_MAX_FLOATS, CtrlData, crc16_ccitt_false

NZ_MAX = 6
"""Largest controller order the firmware holds (``ONBOARD_NZ_MAX`` in firmware/onboard.h)."""


def block_rows(nz: int) -> int:
    """Rows of the fixed-point program: ``xi_hat, v_cmd, F x, dz (nz), P (2), T (nz)``."""
    return nz + 3 + 2 + nz


def block_floats(nz: int) -> int:
    """Length of the block of a controller of order ``nz``, float32 words."""
    return 1 + (nz + 3) ** 2 + 8 + 3 * nz + block_rows(nz) + 7


Y_Q = 27
"""``y`` on the hand: ``rad * 2**Y_Q`` (int32; the firmware saturates it at ``V_MAX``)."""
Z_MAX = 2**29
"""A state saturates here (``ONBOARD_Z_MAX``); scales put its bound at most at ``2**27``."""
V_MAX = 2**30
"""``y`` saturates here (``ONBOARD_V_MAX``)."""
ALPHA_MAX_MNMM = 2_000_000
"""The set point saturates here, mN·mm (``ONBOARD_ALPHA_MAX``)."""
U_MAX_MNMM = 600_000
"""The largest torque limit, mN·mm (``ONBOARD_U_MAX``, the hardware's)."""
W_MAX = 2**22
"""The bumpless restart's ``alpha*`` and ``v*`` saturate here, mN·mm (``ONBOARD_W_MAX``)."""
SHIFT_MIN, SHIFT_MAX = -31, 15


TICK_S = 0.001
"""The hand's control tick (``TICK_RATE_HZ`` in firmware/main_avr.c), s."""
MAX_TICKS_PER_STEP = 10


@dataclass(frozen=True)
class LinkLossParams:
    """What the hand does when the host's set points stop (onboard mode).

    Parameters
    ----------
    hold_s : float
        Hold the last set point this long after the watchdog notices the silence, s (>= 0).
    ramp_nmm_per_s : float
        Then move the set point to ``release_nmm`` at this rate, N·mm/s (> 0); when it
        arrives the hand's watchdog disables the driver.
    release_nmm : float
        The releasing set point, N·mm (> 0 opens the hand).
    """

    hold_s: float = 0.5
    ramp_nmm_per_s: float = 200.0
    release_nmm: float = 50.0

    def __post_init__(self) -> None:
        for name, lo in (("hold_s", 0.0), ("ramp_nmm_per_s", 1e-9)):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value >= lo):
                raise ValueError(f"{name} must be a finite number >= {lo:g}, got {value!r}")
        if not (math.isfinite(self.release_nmm) and abs(self.release_nmm) <= 1e4):
            raise ValueError(f"release_nmm must be in [-1e4, 1e4], got {self.release_nmm!r}")


def check_stable(controller: DiscreteForceController) -> None:
    """The console's check (``ActiveController``): finite matrices, spectral radius < 1.

    Raises
    ------
    DesignError
        Names the offending matrix or the spectral radius.
    """
    for name in ("Ad", "Bd", "Cd", "Dd"):
        if not np.all(np.isfinite(getattr(controller, name))):
            raise DesignError(f"the discrete controller has non-finite entries in {name}")
    radius = float(np.max(np.abs(np.linalg.eigvals(controller.Ad))))
    if not radius < 1.0:
        raise DesignError(
            f"the discrete controller is unstable (spectral radius {radius:.6f} >= 1): "
            "not sent to the hand"
        )


def _quantise(k: float) -> float:
    """``k`` as ``m 2**-e`` (``|m| <= 32767``, ``0 <= e <= 15``), nearest; 0 if it rounds away."""
    if k == 0.0:
        return 0.0
    e = 15
    while e > 0 and abs(round(k * 2.0**e)) > 32767:
        e -= 1
    m = round(k * 2.0**e)
    if abs(m) > 32767:
        raise ValueError(f"coefficient {k!r} does not fit its row's shift")  # pragma: no cover
    return float(m) * 2.0**-e


def _row(k_row: NDArray[np.float64]) -> tuple[NDArray[np.float64], int]:
    """A row of integer-domain coefficients: its quantised block entries and its shift."""
    kmax = float(np.max(np.abs(k_row)))
    if kmax == 0.0:
        return np.zeros_like(k_row), 0
    shift = max(SHIFT_MIN, math.ceil(math.log2(kmax * 2.0**16 / 32767.0)))
    if shift > SHIFT_MAX:
        raise ValueError(f"a controller coefficient is too large for the hand ({kmax:g})")
    entries = np.array([_quantise(float(k) * 2.0 ** (16 - shift)) for k in k_row])
    return entries, shift


I32 = 2**31 - 1


def _sat(v: int) -> int:
    return max(-I32, min(I32, v))


def _mantissa(c: float) -> tuple[int, int]:
    e = 0
    while c * 2.0**e != round(c * 2.0**e):
        e += 1
    return round(c * 2.0**e), e


@dataclass(frozen=True)
class FixedPointController:
    """The hand's fixed-point controller (``firmware/onboard.c``), exactly.

    ``S`` (nz+3, nz+3) rows ``xi_hat, v_cmd, F x, dz`` over ``[z, y, alpha, v_a]``; ``P``
    (2, 4) over ``[xi_hat, u - F x, y, alpha]``; ``T`` (nz, 3) over ``[y, alpha*, v*]``;
    ``shifts`` per row; ``state_q``: state ``i`` is ``z_i * 2**-state_q[i]`` in the float
    controller's units.
    """

    S: NDArray[np.float64]
    P: NDArray[np.float64]
    T: NDArray[np.float64]
    shifts: NDArray[np.int64]
    state_q: NDArray[np.int64]

    @property
    def nz(self) -> int:
        return int(self.T.shape[0])

    def _eval(self, row: NDArray[np.float64], shift: int, v: list[int]) -> int:
        """One row as the firmware evaluates it (``rows_raw``, ``row_post``): Horner-fashion
        over its terms by falling exponent (equal exponents by operand), each term
        ``floor(v m / 2**16)``, the running sum shifted right (floor) by the exponent step
        before each term, exact (the firmware's sum has 40 bits: no overflow); then saturated
        at +-(2**31 - 1) and shifted by ``shift - e_last`` (left saturating, right floor)."""
        terms = sorted(
            ((e, j, m) for j, c in enumerate(row) if c != 0.0 for m, e in [_mantissa(float(c))]),
            key=lambda t: (-t[0], t[1]),
        )
        acc, prev = 0, None
        for e, j, m in terms:
            if prev is not None:
                acc >>= prev - e
            acc += (int(v[j]) * m) >> 16
            prev = e
        post = shift - (prev or 0)
        if post < 0:
            return _sat(acc >> -post)
        acc = _sat(acc)
        lim = I32 >> post
        return I32 if acc > lim else -I32 if acc < -lim else acc << post

    def y_units(self, y_rad: float) -> int:
        """``y`` (rad) as the hand holds it (saturated)."""
        y = y_rad * 2.0**Y_Q
        return int(max(-V_MAX, min(V_MAX, round(y))))

    def step(self, z: list[int], y: int, alpha_mnmm: int, u_limit_mnmm: int) -> tuple[int, int]:
        """``(u, xi_hat)`` in mN·mm; updates ``z`` (ints) in place."""
        nz = self.nz
        v = [*z, y, alpha_mnmm, 0]
        xi = self._eval(self.S[0], int(self.shifts[0]), v)
        v_cmd = self._eval(self.S[1], int(self.shifts[1]), v)
        fx = self._eval(self.S[2], int(self.shifts[2]), v)
        u = max(-u_limit_mnmm, min(u_limit_mnmm, _sat(fx + v_cmd)))
        v[nz + 2] = _sat(u - fx)
        dz = [self._eval(self.S[3 + i], int(self.shifts[3 + i]), v) for i in range(nz)]
        for i in range(nz):
            z[i] = max(-Z_MAX, min(Z_MAX, _sat(z[i] + dz[i])))
        return u, xi

    def bumpless(self, y: int, xi: int, u: int, alpha: int) -> list[int]:
        """The state the hand restarts from (``onboard_bumpless``)."""
        nz = self.nz
        fx = self._eval(self.S[2], int(self.shifts[2]), [0] * nz + [y, 0, 0])
        xi = max(-ALPHA_MAX_MNMM, min(ALPHA_MAX_MNMM, xi))
        w4 = [xi, _sat(max(-U_MAX_MNMM, min(U_MAX_MNMM, u)) - fx), y, alpha]
        a_star = self._eval(self.P[0], int(self.shifts[nz + 3]), w4)
        v_star = self._eval(self.P[1], int(self.shifts[nz + 4]), w4)
        w3 = [y, max(-W_MAX, min(W_MAX, a_star)), max(-W_MAX, min(W_MAX, v_star))]
        return [
            max(-Z_MAX, min(Z_MAX, self._eval(self.T[i], int(self.shifts[nz + 5 + i]), w3)))
            for i in range(nz)
        ]

    def realised(self) -> NDArray[np.float64]:
        """The quantised state matrix in the float controller's units (``Ad`` as realised)."""
        nz = self.nz
        scale = 2.0 ** (self.shifts[3 : 3 + nz, None].astype(float) - 16)
        k = self.S[3:, :nz] * scale  # integer-domain dz per z (the floor aside)
        q = self.state_q.astype(float)
        return np.eye(nz) + k * 2.0 ** (q[None, :] - q[:, None])


def _input_range(controller: DiscreteForceController) -> NDArray[np.float64]:
    """The largest ``w = [y, alpha, v_a]`` the hand accepts (rad, N·mm, N·mm)."""
    fc = float(controller.F_eps[0, 0] * controller.C_inv[0, 0])
    y_max = V_MAX * 2.0**-Y_Q
    return np.array([y_max, ALPHA_MAX_MNMM * 1e-3, U_MAX_MNMM * 1e-3 + abs(fc) * y_max])


def onboard_realisation(controller: DiscreteForceController) -> DiscreteForceController:
    """The realisation the hand runs: the same controller (the same transfer from ``[y,
    alpha, v_a]`` to ``[xi_hat, v_cmd]``) with the fewest terms per step.

    The console's realisation keeps the structure of its derivation (``docs/design.md``);
    some of its states never reach the outputs (the paper design's 5 states are 3 as a
    minimal realisation) and its matrices are triangular but full. The hand's cycle budget is
    its terms (each a 32 x 16 multiply-add, ``firmware/README.md``), so the hand gets
    :func:`controller.design.minreal.sparse_realisation`: minimal, block diagonal by
    eigenvalue cluster, checked against this one's frequency responses to ``1e-6`` of the
    worst-case output for inputs the hand accepts. (The paper design at 1 kHz: 33 terms
    become 18.) If that check fails the controller goes as given.
    """
    w = _input_range(controller)
    try:
        r = sparse_realisation(controller.Ad, controller.Bd, controller.Cd, controller.Dd, w)
    except (ValueError, np.linalg.LinAlgError):
        return controller
    if r.A.shape[0] == 0:  # no dynamics at all: the hand runs at least one state
        return controller
    return dataclasses.replace(controller, Ad=r.A, Bd=r.B, Cd=r.C, Dd=r.D)


def _l1_bound(
    A: NDArray[np.float64], B: NDArray[np.float64], w: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Each state's worst case for inputs within ``w``: the l1 norm of its impulse response,
    summed to convergence (a term below 1e-12 of the sum), 64 steps a batch (a re-tune is
    computed on the console's loop thread: one step a Python iteration took ~30 ms)."""
    n, k = A.shape[0], 64
    powers = np.empty((k, n, n))
    powers[0] = np.eye(n)
    for i in range(1, k):
        powers[i] = powers[i - 1] @ A
    step = powers[-1] @ A
    bound, x = np.zeros(n), np.asarray(B, dtype=float)
    for _ in range(200_000 // k):
        terms = np.abs(powers @ x) @ w  # (k, n): A^(j) x for j < k
        bound += terms.sum(axis=0)
        x = step @ x
        if float(np.max(terms[-1])) < 1e-12 * max(float(np.max(bound)), 1e-300):
            break
    return bound


def fixed_point(controller: DiscreteForceController) -> FixedPointController:
    """Scales and quantised rows (module docstring).

    Raises
    ------
    ValueError
        A coefficient too large for the row format.
    """
    Ad, Bd, Cd, Dd = controller.Ad, controller.Bd, controller.Cd, controller.Dd
    nz = controller.n_states
    fc = float(controller.F_eps[0, 0] * controller.C_inv[0, 0])
    w_max = _input_range(controller)
    bound = _l1_bound(Ad, Bd, w_max)
    q = np.floor(np.log2(2.0**27 / np.maximum(bound, 1e-30))).astype(np.int64)
    q = np.minimum(q, 60)
    s_state = 2.0 ** -q.astype(float)
    s_op = np.concatenate([s_state, [2.0**-Y_Q, 1e-3, 1e-3]])
    real = np.zeros((nz + 3, nz + 3))
    real[0, :nz], real[0, nz : nz + 2] = Cd[0], Dd[0, :2]
    real[1, :nz], real[1, nz : nz + 2] = Cd[1], Dd[1, :2]
    real[2, nz] = fc
    real[3:, :nz] = Ad - np.eye(nz)
    real[3:, nz:] = Bd
    s_out = np.concatenate([[1e-3, 1e-3, 1e-3], s_state])
    T, P = bumpless_maps(controller)
    k_s = real * s_op[None, :] / s_out[:, None]
    k_p = P * np.array([1.0, 1.0, 2.0**-Y_Q * 1e3, 1.0])[None, :]  # mN.mm out
    k_t = T * np.array([2.0**-Y_Q, 1e-3, 1e-3])[None, :] / s_state[:, None]
    rows = [_row(k) for k in (*k_s, *k_p, *k_t)]
    entries = np.array([r[0] for r in rows[: nz + 3]])
    shifts = np.array([r[1] for r in rows], dtype=np.int64)
    fp = FixedPointController(
        S=entries,
        P=np.array([r[0] for r in rows[nz + 3 : nz + 5]]),
        T=np.array([r[0] for r in rows[nz + 5 :]]),
        shifts=shifts,
        state_q=q,
    )
    return fp


def check_quantised_stable(fp: FixedPointController) -> None:
    """The quantised realisation's spectral radius < 1 (``DesignError`` otherwise)."""
    radius = float(np.max(np.abs(np.linalg.eigvals(fp.realised()))))
    if not radius < 1.0:
        raise DesignError(
            f"the fixed-point controller is unstable (quantised spectral radius {radius:.6f}"
            " >= 1): not sent to the hand"
        )


def bumpless_maps(
    controller: DiscreteForceController,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``(T, P)``: the bumpless restart as two matrices (see the module docstring).

    Same equations as :func:`controller.runtime.bumpless.bumpless_state` for ``m = 1``.
    """
    Ad, Bd, Cd, Dd = controller.Ad, controller.Bd, controller.Cd, controller.Dd
    T = np.asarray(np.linalg.solve(np.eye(Ad.shape[0]) - Ad, Bd), dtype=float)  # z_eq = T w
    S = Cd @ T  # outputs per unit w, (2, 3)
    L_inv = np.linalg.inv(S[:, 1:3])
    # unknowns = L_inv ([xi_hat, v_t] - (S[:, 0] + Dd[:, 0]) y - Dd[:, 1] alpha)
    P = np.hstack([L_inv, -(L_inv @ (S[:, 0] + Dd[:, 0]))[:, None], -(L_inv @ Dd[:, 1])[:, None]])
    return T, P


def onboard_block(
    controller: DiscreteForceController,
    feedback: FeedbackParams,
    link_loss: LinkLossParams,
) -> NDArray[np.float32]:
    """The block (float32 words) for ``controller`` (one torque channel), in the realisation
    the hand runs (:func:`onboard_realisation`, order ``nz <= 6``; :func:`block_nz`).

    Raises
    ------
    ValueError
        Not a single-input Fig. 2 controller with a scalar ``x = C^-1 y``, too large for the
        hand, or unstable as designed or as quantised (``DesignError``, a ``ValueError``).
    """
    if (
        controller.structure != "fig2"
        or controller.n_inputs != 1
        or controller.F_eps.shape != (1, 1)
    ):
        raise ValueError(
            "onboard mode runs a single-input Fig. 2 controller with x = C^-1 y scalar"
        )
    ticks = round(controller.dt_s / TICK_S)
    if not (1 <= ticks <= MAX_TICKS_PER_STEP and abs(ticks * TICK_S - controller.dt_s) < 1e-12):
        raise ValueError(
            f"the hand steps its controller every 1..{MAX_TICKS_PER_STEP} ticks of "
            f"{TICK_S * 1e3:g} ms; a controller discretised at {controller.dt_s:g} s does not fit"
        )
    check_stable(controller)
    realised = onboard_realisation(controller)
    nz = realised.n_states
    if nz > NZ_MAX:
        raise ValueError(
            f"the hand holds controllers of order <= {NZ_MAX}, this one has {nz} "
            f"(minimal; {controller.n_states} as designed)"
        )
    fp = fixed_point(realised)
    check_quantised_stable(fp)
    parts = [
        [2.0**Y_Q],
        fp.S.ravel(),
        fp.P.ravel(),
        fp.T.ravel(),
        fp.shifts.astype(float),
        [
            feedback.full_scale_nmm,
            float(feedback.n_steps),
            feedback.hysteresis,
            link_loss.release_nmm,
            link_loss.ramp_nmm_per_s,
            link_loss.hold_s,
            float(ticks),
        ],
    ]
    block = np.concatenate([np.asarray(p, dtype=float) for p in parts]).astype(np.float32)
    if block.size != block_floats(nz):
        raise AssertionError("block layout")  # pragma: no cover - a bug here, not user input
    if not np.all(np.isfinite(block)) or not np.array_equal(
        block[1:-7], np.concatenate([np.asarray(p, dtype=float) for p in parts[1:5]])
    ):
        raise ValueError("the controller does not fit the block (entries not exact in float32)")
    return block


def block_nz(block: NDArray[np.float32]) -> int:
    """The controller order of ``block`` (its CTRL_COMMIT ``nz``), from its length.

    Raises
    ------
    ValueError
        No order has that length.
    """
    for nz in range(1, NZ_MAX + 1):
        if block_floats(nz) == len(block):
            return nz
    raise ValueError(f"no controller block has {len(block)} words")


def block_frames(block: NDArray[np.float32]) -> list[CtrlData]:
    """The CTRL_DATA messages that carry ``block`` (7 floats each)."""
    values = [float(v) for v in block]
    step = CTRL_DATA_MAX_FLOATS
    return [CtrlData(i, tuple(values[i : i + step])) for i in range(0, len(values), step)]


def block_crc(block: NDArray[np.float32]) -> int:
    """CRC-16/CCITT-FALSE of the block's little-endian float32 bytes (CTRL_COMMIT)."""
    return crc16_ccitt_false(np.ascontiguousarray(block, dtype="<f4").tobytes())
