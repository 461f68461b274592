"""The discrete IMC controllers that run every tick (docs/design.md §5).

Symbols follow the paper: ``A_f = A + B F_eps`` (eq. 2), ``Q = (A_Q, B_Q, C_Q, D_Q)`` the
approximate inverse of ``Sigma_bar_f`` (eq. 6), ``x = C^-1 y`` the state measured through the
square, invertible output matrix (for the hand ``x = theta``).

Fig. 2 (sensorless force control), with ``v_a`` the ``v`` the actuator really received::

    observer model    x_bar' = A_f x_bar + B v_a                      y_bar = C x_bar
    estimate          mu'    = A_Q mu  + B_Q (y - C x_bar)
                      xi_hat = C_Q mu + D_Q (y - C x_bar)
    reference model   x_til' = A_f x_til + B (alpha - xi_hat)         y_til = C x_til
    force loop        eta'   = A_Q eta + B_Q (y - C x_til)
                      v_cmd = C_Q eta + D_Q (y - C x_til) - xi_hat
    plant input       u = sat(F_eps x + v_cmd),  v_a = u - F_eps x

Fig. 1 (tracking a position reference ``r``): the same observer and estimate, and
``v_cmd = Q{r} - xi_hat`` with ``Q{r}`` the state ``eta``.

Either is ONE continuous LTI system ``K`` from ``w = [y, ref, v_a]`` to ``[xi_hat, v_cmd]``
with state ``z = [x_bar, mu, x_til, eta]`` (Fig. 1: ``[x_bar, mu, eta]``). Feeding the applied
``v_a`` (not ``v_cmd``) to the observer model keeps the estimate honest when the torque
saturates.

**Sampled-data discretisation.** The actuator holds one torque ``u_k`` over the tick
``[t_k, t_k + dt)``; the plant integrates it. Holding the *sampled* torque ``u(t_k)`` of the
continuous loop is a half-tick delay: the plant then sees ``u(t) - u_k = u'(t_k) (t - t_k)``
less torque than in the continuous loop every tick, an O(dt) error (3.9 % of the step in the
lightly damped contact loop at 1 kHz). So the discrete controller is the continuous ``K``
with two exact-as-possible holds:

1. *State* (what ``K`` receives). ``u`` is truly held, so it is the zero-order-hold input;
   ``v_a = u - F_eps x`` is not (``x`` moves within the tick), so ``F_eps C^-1 y`` is taken
   with ``y`` on a first-order hold (linear between the samples ``y_k``, ``y_{k+1}``;
   scipy's causal FOH form, the discrete state is ``z - Gamma_2 y``). ``ref`` is held.
2. *Output* (what the actuator holds). ``u_k`` is the **mean over the coming tick** of the
   continuous controller's own torque ``F_eps x + v_cmd`` (its loop ``v_a = v_cmd`` closed),
   with ``y`` over the tick extrapolated from the last two samples,
   ``y(t_k + s) = y_k + (y_k - y_{k-1}) s / dt``, and ``ref`` held. This is the one constant
   that gives the plant the continuous loop's torque impulse over the tick; it is a linear map
   of ``(z_k, y_k, y_{k-1}, ref_k)`` from one matrix exponential (the state gains ``y_{k-1}``).

Why it works: for a plant ``x' = A x + B u`` the end-of-tick state under ``u(t)`` and under its
mean differ by ``int (e^{A(dt-s)} - mean) B (u(t_k+s) - u_k) ds = O(dt^3)``, and the
extrapolated ``y`` is off by ``O(dt^2 y'')`` within the tick; per tick O(dt^3), so the sampled
loop follows the continuous one to O(dt^2) (0.03 % of the step at 1 kHz, 0.0003 % at 10 kHz
for the sponge step; tests/controller/core/test_core_imc.py). Nothing assumes the plant or
the contact: it is the controller alone, for any ``m``. At an equilibrium the mean is the
value itself, so settling is unchanged; torque noise from encoder noise grows ~10 %.
``y_hold="zoh"`` takes ``y`` as held in both (no ``y_{k-1}``; an O(dt) loop).

:func:`imc_step` is the numba-jitted tick shared by the live loop and the simulator.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numba
import numpy as np
import scipy.linalg
from numpy.typing import NDArray

from controller.design.types import ImcDesign, Matrix

Structure = Literal["fig2", "fig1"]
Hold = Literal["foh", "zoh"]

ControllerArrays = tuple[Matrix, Matrix, Matrix, Matrix, Matrix, Matrix, Matrix]
"""``(Ad, Bd, Cd, Dd, F_eps, C_inv, work)`` as :func:`imc_step` takes them."""


@dataclass(frozen=True, eq=False)
class DiscreteForceController:
    """A discretised IMC controller (Fig. 2 force control or Fig. 1 tracking).

    Shapes (``n`` plant states, ``m`` inputs, ``q`` states of ``Q``): ``Ad`` (nz, nz),
    ``Bd`` (nz, 3m) for ``w = [y, ref, v_applied]``, ``Cd`` (2m, nz), ``Dd`` (2m, 3m) for the
    outputs ``[xi_hat, v_cmd]``, ``F_eps`` (m, n), ``C_inv`` (n, m). The state is
    ``[z - Gamma_2 y, y_prev]``: the continuous state ``z`` (``nc = 2n + 2q`` for Fig. 2,
    ``n + 2q`` for Fig. 1) in the causal-FOH coordinates, then the previous sample of ``y``
    (m, only with ``y_hold="foh"``); ``nz = nc + m`` (``nc`` with ``"zoh"``). All zero is the
    hand at rest at ``y = 0``. ``continuous`` holds ``(Ac, Bc, Cc, Dc)`` of ``K``.
    """

    Ad: Matrix
    Bd: Matrix
    Cd: Matrix
    Dd: Matrix
    F_eps: Matrix
    C_inv: Matrix
    dt_s: float
    structure: Structure
    y_hold: Hold
    continuous: tuple[Matrix, Matrix, Matrix, Matrix]

    @property
    def n_inputs(self) -> int:
        """``m``: torque channels (1 for the hand)."""
        return int(self.F_eps.shape[0])

    @property
    def n_states(self) -> int:
        """``nz``: controller states."""
        return int(self.Ad.shape[0])

    def initial_state(self) -> NDArray[np.float64]:
        """A zero controller state ``z`` (the hand at rest at ``theta = 0``)."""
        return np.zeros(self.n_states)

    def arrays(self) -> ControllerArrays:
        """The tuple :func:`imc_step` takes, with a fresh scratch buffer (one per loop)."""
        m = self.n_inputs
        n = int(self.F_eps.shape[1])
        work = np.zeros(6 * m + n + self.n_states)
        return (
            np.ascontiguousarray(self.Ad),
            np.ascontiguousarray(self.Bd),
            np.ascontiguousarray(self.Cd),
            np.ascontiguousarray(self.Dd),
            np.ascontiguousarray(self.F_eps),
            np.ascontiguousarray(self.C_inv),
            work,
        )


def continuous_force_controller(design: ImcDesign) -> tuple[Matrix, Matrix, Matrix, Matrix]:
    """``(Ac, Bc, Cc, Dc)`` of Fig. 2: ``w = [y, alpha, v_a]`` -> ``[xi_hat, v_cmd]``."""
    A_f, B, C = design.A_f, design.B, design.C
    AQ, BQ, CQ, DQ = design.Q.A, design.Q.B, design.Q.C, design.Q.D
    n, m, q = A_f.shape[0], B.shape[1], AQ.shape[0]
    Z = np.zeros
    # xi_hat = C_Q mu + D_Q y - D_Q C x_bar, in terms of z and w:
    xi_z = np.hstack([-DQ @ C, CQ, Z((m, n)), Z((m, q))])
    xi_w = np.hstack([DQ, Z((m, m)), Z((m, m))])
    Ac = np.block(
        [
            [A_f, Z((n, q)), Z((n, n)), Z((n, q))],
            [-BQ @ C, AQ, Z((q, n)), Z((q, q))],
            [Z((n, n + q)), A_f, Z((n, q))],
            [Z((q, n + q)), -BQ @ C, AQ],
        ]
    )
    Ac[n + q : 2 * n + q, :] -= B @ xi_z
    Bc = np.block(
        [
            [Z((n, m)), Z((n, m)), B],
            [BQ, Z((q, m)), Z((q, m))],
            [Z((n, m)), B, Z((n, m))],
            [BQ, Z((q, m)), Z((q, m))],
        ]
    )
    Bc[n + q : 2 * n + q, :] -= B @ xi_w
    # v_cmd = C_Q eta + D_Q y - D_Q C x_til - xi_hat (the D_Q y terms cancel: no feed-through)
    v_z = np.hstack([Z((m, n)), Z((m, q)), -DQ @ C, CQ]) - xi_z
    v_w = np.hstack([DQ, Z((m, m)), Z((m, m))]) - xi_w
    Cc = np.vstack([xi_z, v_z])
    Dc = np.vstack([xi_w, v_w])
    return Ac, Bc, Cc, Dc


def continuous_tracking_controller(design: ImcDesign) -> tuple[Matrix, Matrix, Matrix, Matrix]:
    """``(Ac, Bc, Cc, Dc)`` of Fig. 1: ``w = [y, r, v_a]`` -> ``[xi_hat, v_cmd]``."""
    A_f, B, C = design.A_f, design.B, design.C
    AQ, BQ, CQ, DQ = design.Q.A, design.Q.B, design.Q.C, design.Q.D
    n, m, q = A_f.shape[0], B.shape[1], AQ.shape[0]
    Z = np.zeros
    Ac = np.block(
        [
            [A_f, Z((n, q)), Z((n, q))],
            [-BQ @ C, AQ, Z((q, q))],
            [Z((q, n)), Z((q, q)), AQ],
        ]
    )
    Bc = np.block(
        [
            [Z((n, m)), Z((n, m)), B],
            [BQ, Z((q, m)), Z((q, m))],
            [Z((q, m)), BQ, Z((q, m))],
        ]
    )
    xi_z = np.hstack([-DQ @ C, CQ, Z((m, q))])
    xi_w = np.hstack([DQ, Z((m, m)), Z((m, m))])
    v_z = np.hstack([Z((m, n)), Z((m, q)), CQ]) - xi_z
    v_w = np.hstack([Z((m, m)), DQ, Z((m, m))]) - xi_w
    return Ac, Bc, np.vstack([xi_z, v_z]), np.vstack([xi_w, v_w])


def _check_dt(dt_s: float) -> float:
    if isinstance(dt_s, bool) or not isinstance(dt_s, int | float) or not math.isfinite(dt_s):
        raise ValueError(f"dt_s must be a finite number > 0, got {dt_s!r}")
    if dt_s <= 0.0:
        raise ValueError(f"dt_s must be > 0, got {dt_s!r}")
    return float(dt_s)


def _hold_integrals(M: Matrix, dt_s: float) -> tuple[Matrix, Matrix, Matrix]:
    """``(e^{M dt}, int_0^dt e^{Ms} ds, (1/dt) int_0^dt (dt - s) e^{Ms} ds)`` from one expm.

    For ``z' = M z + N w``: a held ``w`` adds ``Gamma_1 N w`` over the tick, a ramp of
    ``w`` rising by ``dw`` adds ``Gamma_2 N dw`` (the first-order-hold term).
    """
    n = M.shape[0]
    big = np.zeros((3 * n, 3 * n))
    big[:n, :n] = M * dt_s
    big[:n, n : 2 * n] = np.eye(n) * dt_s
    big[n : 2 * n, 2 * n :] = np.eye(n)
    ex = scipy.linalg.expm(big)
    return ex[:n, :n], ex[:n, n : 2 * n], ex[:n, 2 * n :]


def _discretise(
    design: ImcDesign, dt_s: float, structure: Structure, y_hold: Hold
) -> DiscreteForceController:
    dt = _check_dt(dt_s)
    if y_hold not in ("foh", "zoh"):
        raise ValueError(f"y_hold must be 'foh' or 'zoh', got {y_hold!r}")
    C = np.asarray(design.C, dtype=float)
    if C.shape[0] != C.shape[1]:
        raise ValueError(f"C must be square and invertible (x = C^-1 y), got shape {C.shape}")
    try:
        C_inv = np.linalg.inv(C)
    except np.linalg.LinAlgError as exc:
        raise ValueError("C must be invertible (x = C^-1 y)") from exc
    builder = continuous_force_controller if structure == "fig2" else continuous_tracking_controller
    Ac, Bc, Cc, Dc = builder(design)
    F = np.asarray(design.F_eps, dtype=float)
    m, nz = C.shape[0], Ac.shape[0]
    FC = F @ C_inv  # u = F_eps x + v = FC y + v
    B_y, B_r, B_v = Bc[:, :m], Bc[:, m : 2 * m], Bc[:, 2 * m :]
    C_xi, C_v = Cc[:m], Cc[m:]
    D_xi_y, D_v_y, D_v_r = Dc[:m, :m], Dc[m:, :m], Dc[m:, m : 2 * m]
    foh = y_hold == "foh"

    # 1. State: the applied torque u is what the actuator holds, v_a = u - FC y moves with y.
    #    So u is the ZOH input (exact) and FC y joins y on the (first-order) y hold.
    B_yu = B_y - B_v @ FC
    Phi, G1, G2 = _hold_integrals(Ac, dt)
    G2_y = G2 @ B_yu if foh else np.zeros((nz, m))
    # 2. Torque: the mean over the coming tick of the continuous controller's own torque
    #    (its loop v_a = v_cmd closed), with y extrapolated from the last two samples.
    #    Augmented state [z, y, dy/dt, ref], all constant but z and y.
    M = np.zeros((nz + 3 * m, nz + 3 * m))
    M[:nz, :nz] = Ac + B_v @ C_v
    M[:nz, nz : nz + m] = B_y + B_v @ D_v_y
    M[:nz, nz + 2 * m :] = B_r + B_v @ D_v_r
    M[nz : nz + m, nz + m : nz + 2 * m] = np.eye(m)
    _, G1_M, _ = _hold_integrals(M, dt)
    C_u = np.hstack([C_v, D_v_y + FC, np.zeros((m, m)), D_v_r])
    mean_u = C_u @ G1_M / dt
    K_z, K_y, K_r = mean_u[:, :nz], mean_u[:, nz : nz + m], mean_u[:, nz + 2 * m :]
    K_slope = mean_u[:, nz + m : nz + 2 * m] if foh else np.zeros((m, m))
    K_y = K_y + K_slope / dt  # dy/dt = (y_k - y_{k-1}) / dt
    K_prev = -K_slope / dt
    # 3. Realisation: state [z - G2_y y, y_prev] (the causal FOH shift; y_prev only with FOH),
    #    inputs w = [y, ref, v_a] with u = v_a + FC y, outputs [xi_hat, v_cmd = u_bar - FC y].
    n_prev = m if foh else 0
    Ad = np.zeros((nz + n_prev, nz + n_prev))
    Ad[:nz, :nz] = Phi
    Bd = np.zeros((nz + n_prev, 3 * m))
    Bd[:nz, :m] = Phi @ G2_y + G1 @ B_yu - G2_y + G1 @ B_v @ FC
    Bd[:nz, m : 2 * m] = G1 @ B_r
    Bd[:nz, 2 * m :] = G1 @ B_v
    Bd[nz:, :m] = np.eye(n_prev, m)
    Cd = np.zeros((2 * m, nz + n_prev))
    Cd[:m, :nz] = C_xi
    Cd[m:, :nz] = K_z
    Cd[m:, nz:] = K_prev[:, :n_prev]
    Dd = np.zeros((2 * m, 3 * m))
    Dd[:m, :m] = D_xi_y + C_xi @ G2_y
    Dd[m:, :m] = K_y + K_z @ G2_y - FC
    Dd[m:, m : 2 * m] = K_r
    return DiscreteForceController(
        Ad=Ad,
        Bd=Bd,
        Cd=Cd,
        Dd=Dd,
        F_eps=F,
        C_inv=C_inv,
        dt_s=dt,
        structure=structure,
        y_hold=y_hold,
        continuous=(Ac, Bc, Cc, Dc),
    )


def discretise_force_controller(
    design: ImcDesign, dt_s: float, *, y_hold: Hold = "foh"
) -> DiscreteForceController:
    """The Fig. 2 force controller of ``design`` discretised at the tick ``dt_s`` (s).

    The torque held over each tick is the continuous controller's mean torque over that tick
    (module docstring). ``y_hold="foh"`` (default) takes ``y`` as linear between samples and
    extrapolates it over the coming tick (O(dt^2) loop); ``"zoh"`` takes it as held (O(dt)).
    """
    return _discretise(design, dt_s, "fig2", y_hold)


def discretise_tracking_controller(
    design: ImcDesign, dt_s: float, *, y_hold: Hold = "foh"
) -> DiscreteForceController:
    """The Fig. 1 tracking controller (reference ``r`` = position) discretised at ``dt_s``.

    Same sampled-data discretisation as :func:`discretise_force_controller`.
    """
    return _discretise(design, dt_s, "fig1", y_hold)


@numba.njit(cache=True)
def _imc_core(
    Ad: Matrix,
    Bd: Matrix,
    Cd: Matrix,
    Dd: Matrix,
    F: Matrix,
    Cinv: Matrix,
    work: Matrix,
    z: Matrix,
    u_limit_nmm: float,
) -> None:
    # work = [y (m), ref (m), v_a (m), u (m), xi_hat (m), v_cmd (m), x (n), z_next (nz)];
    # y and ref are filled by the caller.
    m = F.shape[0]
    n = F.shape[1]
    nz = z.shape[0]
    ix = 6 * m
    iz = 6 * m + n
    for j in range(2 * m):
        if not math.isfinite(work[j]):
            # A bad measurement or set point must not poison the state: hold z, output zero
            # torque and no estimate. The caller detects the bad input itself (the loop's
            # sensor check) and restarts the controller bumplessly afterwards.
            for k in range(2 * m, 6 * m):
                work[k] = 0.0
            return
    for i in range(n):
        acc = 0.0
        for j in range(m):
            acc += Cinv[i, j] * work[j]
        work[ix + i] = acc
    # Outputs: v_cmd has no feed-through from v_a, so set v_a = 0 first, then fill it.
    for j in range(m):
        work[2 * m + j] = 0.0
    for k in range(2 * m):
        acc = 0.0
        for j in range(nz):
            acc += Cd[k, j] * z[j]
        for j in range(3 * m):
            acc += Dd[k, j] * work[j]
        work[4 * m + k] = acc  # xi_hat then v_cmd
    for i in range(m):
        fx = 0.0
        for j in range(n):
            fx += F[i, j] * work[ix + j]
        u = fx + work[5 * m + i]
        if u > u_limit_nmm:
            u = u_limit_nmm
        elif u < -u_limit_nmm:
            u = -u_limit_nmm
        work[3 * m + i] = u
        work[2 * m + i] = u - fx  # v actually applied
    for i in range(nz):
        acc = 0.0
        for j in range(nz):
            acc += Ad[i, j] * z[j]
        for j in range(3 * m):
            acc += Bd[i, j] * work[j]
        work[iz + i] = acc
    for i in range(nz):
        z[i] = work[iz + i]


@numba.njit(cache=True)
def imc_step(
    arrays: ControllerArrays, z: Matrix, y: float, ref: float, u_limit_nmm: float
) -> tuple[float, float]:
    """One tick of a single-input controller: ``(u_nmm, xi_hat_nmm)``; updates ``z`` in place.

    ``y`` is the measured output (rad), ``ref`` the force set point ``alpha`` (N·mm, Fig. 2)
    or the position reference ``r`` (rad, Fig. 1), ``u_limit_nmm`` the torque saturation.
    A non-finite ``y`` or ``ref`` returns ``(0.0, 0.0)`` and leaves ``z`` unchanged (never
    NaN in the state). Hot path: runs on the control thread, allocates nothing.
    """
    Ad, Bd, Cd, Dd, F, Cinv, work = arrays
    work[0] = y
    work[1] = ref
    _imc_core(Ad, Bd, Cd, Dd, F, Cinv, work, z, u_limit_nmm)
    return work[3], work[4]


@numba.njit(cache=True)
def imc_step_vector(
    arrays: ControllerArrays,
    z: Matrix,
    y: Matrix,
    ref: Matrix,
    u_limit_nmm: float,
    u_out: Matrix,
    xi_hat_out: Matrix,
) -> None:
    """One tick for ``m`` inputs: fills ``u_out`` and ``xi_hat_out`` (m,), updates ``z``.

    Every torque channel saturates at ``±u_limit_nmm``. Any non-finite ``y`` or ``ref`` gives
    zero torque and estimate on every channel and leaves ``z`` unchanged. Hot path, allocates
    nothing.
    """
    Ad, Bd, Cd, Dd, F, Cinv, work = arrays
    m = F.shape[0]
    for j in range(m):
        work[j] = y[j]
        work[m + j] = ref[j]
    _imc_core(Ad, Bd, Cd, Dd, F, Cinv, work, z, u_limit_nmm)
    for j in range(m):
        u_out[j] = work[3 * m + j]
        xi_hat_out[j] = work[4 * m + j]


class ImcController:
    """A discretised controller with its state, for the live loop (one per loop thread).

    Parameters
    ----------
    controller : DiscreteForceController
        From :func:`discretise_force_controller` (or the tracking variant).
    u_limit_nmm : float
        Torque saturation applied inside the step, N·mm (> 0).
    """

    def __init__(self, controller: DiscreteForceController, *, u_limit_nmm: float = 600.0) -> None:
        if controller.n_inputs != 1:
            raise ValueError("ImcController drives one torque channel; use imc_step_vector")
        if not (math.isfinite(u_limit_nmm) and u_limit_nmm > 0.0):
            raise ValueError(f"u_limit_nmm must be a finite number > 0, got {u_limit_nmm!r}")
        self.controller = controller
        self.u_limit_nmm = float(u_limit_nmm)
        self._arrays = controller.arrays()
        self._z = controller.initial_state()

    def step(self, y_rad: float, ref: float) -> tuple[float, float]:
        """``(u_nmm, xi_hat_nmm)`` for the measured angle and the set point (hot path)."""
        u, xi_hat = imc_step(self._arrays, self._z, float(y_rad), float(ref), self.u_limit_nmm)
        return float(u), float(xi_hat)

    def reset(self) -> None:
        """Zero state: the hand assumed at rest at ``theta = 0`` with no estimate."""
        self._z[:] = 0.0

    @property
    def state(self) -> NDArray[np.float64]:
        """A copy of the discrete state (see :class:`DiscreteForceController`)."""
        return self._z.copy()
