"""Bumpless (re)start of a discrete force controller (a controller swap, or a reset).

The controller is one discrete LTI system ``z+ = Ad z + Bd w``, ``[xi_hat, v_cmd] = Cd z + Dd w``
with ``w = [y, alpha, v_applied]`` (:mod:`controller.core.imc`). Its realisation (the ZOH/FOH
state coordinates) is the core's business, so the start state is found from the discrete
matrices alone: the controller is put at its **equilibrium** for constant inputs
``w* = [y, alpha*, v_a*]``, ``z = (I - Ad)^-1 Bd w*``, with ``alpha*`` and ``v_a*`` chosen so the
outputs of the first tick, ``Cd z + Dd [y, alpha, 0]`` with this tick's real ``alpha``, are
exactly the estimate ``xi_hat`` and the command ``v = u - F_eps x`` the motor has now. So on
the first tick after the start

- ``xi_hat`` continues (and, being an equilibrium of the observer for that disturbance, keeps
  tracking the true one without a transient), and
- the torque ``u = F_eps x + v_cmd`` continues;

the reference model then moves from ``alpha*`` toward the real ``alpha`` at the new design's
speed. ``(I - Ad)`` is invertible because the controller is stable (``ActiveController``
checks it). The work is a few small solves once per swap.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from controller.core.imc import DiscreteForceController


def bumpless_state(
    controller: DiscreteForceController,
    y: NDArray[np.float64],
    xi_hat_nmm: NDArray[np.float64],
    u_nmm: NDArray[np.float64],
    alpha_nmm: NDArray[np.float64],
) -> NDArray[np.float64]:
    """The state ``z`` (nz,) at which ``controller`` continues ``xi_hat`` and ``u``.

    Parameters
    ----------
    controller : DiscreteForceController
        The (stable) controller being started.
    y : ndarray, shape (m,)
        Measured output, rad.
    xi_hat_nmm : ndarray, shape (m,)
        Estimate to continue, N·mm.
    u_nmm : ndarray, shape (m,)
        Torque to continue, N·mm.
    alpha_nmm : ndarray, shape (m,)
        Set point of the first tick, N·mm.
    """
    m = controller.n_inputs
    y = np.atleast_1d(np.asarray(y, dtype=float))
    xi_hat = np.atleast_1d(np.asarray(xi_hat_nmm, dtype=float))
    u = np.atleast_1d(np.asarray(u_nmm, dtype=float))
    alpha = np.atleast_1d(np.asarray(alpha_nmm, dtype=float))
    Ad, Bd, Cd, Dd = controller.Ad, controller.Bd, controller.Cd, controller.Dd
    to_state = np.linalg.solve(np.eye(Ad.shape[0]) - Ad, Bd)  # z_eq = to_state @ w
    from_state = Cd @ to_state  # outputs through the state, per unit w*, (2m, 3m)
    x = controller.C_inv @ y
    v_target = u - controller.F_eps @ x
    # Unknowns [alpha*, v_a*]; the tick's own y and alpha feed through Dd (v_a does not: the
    # step computes its outputs before it knows the applied v).
    lhs = from_state[:, m:]
    rhs = (
        np.concatenate([xi_hat, v_target])
        - (from_state[:, :m] + Dd[:, :m]) @ y
        - Dd[:, m : 2 * m] @ alpha
    )
    unknowns, *_ = np.linalg.lstsq(lhs, rhs, rcond=None)
    w = np.concatenate([y, unknowns])
    return np.asarray(to_state @ w, dtype=float)
