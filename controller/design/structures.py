"""The closed loops of Fig. 1 and Fig. 2 as LTI systems (``control.StateSpace``).

Symbols: the model ``(A, B, C)`` with ``A_f = A + B F_eps``, the approximate inverse
``Q = (A_Q, B_Q, C_Q, D_Q)``, and a *true* plant ``x' = A_t x + B_t (u + xi)``, ``y = C_t x``
(default: the model) with the same number of states, so that ``u = F_eps x + v`` applies.

**Fig. 1** (IMC with state feedback, eqs 2-8): model ``x_bar' = A_f x_bar + B v``,
``y_bar = C x_bar``; estimate ``xi_hat = Q{y - y_bar}`` (state ``mu``); ``v = Q{r} - xi_hat``
(state ``q_r``). States ``(x, x_bar, mu, q_r)``, inputs ``(r, xi)``, outputs ``(y, xi_hat)``.

**Fig. 2** (sensorless force control, eqs 9-17 as read in docs/design.md §5): observer model as in
Fig. 1, ``xi_hat = Q{y - y_bar}`` (``mu``); reference model
``x_til' = A_f x_til + B (alpha - xi_hat)``, ``y_til = C x_til``; ``v = Q{y - y_til} - xi_hat``
(``eta``). States ``(x, x_bar, mu, x_til, eta)``, inputs ``(alpha, xi)``, outputs
``(y, xi_hat, u)``.

Discrete time: pass ``dt_s`` (zero-order hold) or call ``.sample(dt_s, 'zoh')``.
"""

from __future__ import annotations

from dataclasses import dataclass

import control
import numpy as np
from numpy.typing import ArrayLike

from controller.design.imc import as_plant_matrix
from controller.design.types import DesignError, ImcDesign, Matrix


@dataclass(frozen=True)
class _Affine:
    """A signal ``z_part @ z + w_part @ w`` of the closed-loop state ``z`` and input ``w``."""

    z: Matrix
    w: Matrix

    # Make ``ndarray @ _Affine`` defer to ``__rmatmul__`` instead of broadcasting.
    __array_ufunc__ = None

    def __add__(self, other: _Affine) -> _Affine:
        return _Affine(self.z + other.z, self.w + other.w)

    def __sub__(self, other: _Affine) -> _Affine:
        return _Affine(self.z - other.z, self.w - other.w)

    def __rmatmul__(self, matrix: Matrix) -> _Affine:
        return _Affine(matrix @ self.z, matrix @ self.w)


class _Layout:
    """Named blocks of the closed-loop state and input vectors."""

    def __init__(self, states: list[tuple[str, int]], inputs: list[tuple[str, int]]) -> None:
        self.n_z = sum(size for _, size in states)
        self.n_w = sum(size for _, size in inputs)
        self._z = self._offsets(states)
        self._w = self._offsets(inputs)
        self.state_names = [f"{name}[{i}]" for name, size in states for i in range(size)]
        self.input_names = [f"{name}[{i}]" for name, size in inputs for i in range(size)]

    @staticmethod
    def _offsets(blocks: list[tuple[str, int]]) -> dict[str, slice]:
        out, start = {}, 0
        for name, size in blocks:
            out[name] = slice(start, start + size)
            start += size
        return out

    def state(self, name: str) -> _Affine:
        sel = np.eye(self.n_z)[self._z[name]]
        return _Affine(sel, np.zeros((sel.shape[0], self.n_w)))

    def input(self, name: str) -> _Affine:
        sel = np.eye(self.n_w)[self._w[name]]
        return _Affine(np.zeros((sel.shape[0], self.n_z)), sel)

    def system(
        self,
        derivatives: dict[str, _Affine],
        outputs: list[tuple[str, _Affine]],
        dt_s: float | None,
    ) -> control.StateSpace:
        A = np.zeros((self.n_z, self.n_z))
        B = np.zeros((self.n_z, self.n_w))
        for name, rate in derivatives.items():
            A[self._z[name]] = rate.z
            B[self._z[name]] = rate.w
        C = np.vstack([sig.z for _, sig in outputs])
        D = np.vstack([sig.w for _, sig in outputs])
        output_names = [f"{name}[{i}]" for name, sig in outputs for i in range(sig.z.shape[0])]
        sys = control.ss(
            A, B, C, D, inputs=self.input_names, outputs=output_names, states=self.state_names
        )
        if dt_s is None:
            return sys
        if not (np.isfinite(dt_s) and dt_s > 0):
            raise DesignError(f"dt_s must be a finite number > 0, got {dt_s!r}")
        return sys.sample(dt_s, "zoh")


def true_plant_matrices(
    design: ImcDesign,
    A_true: ArrayLike | None = None,
    B_true: ArrayLike | None = None,
    C_true: ArrayLike | None = None,
) -> tuple[Matrix, Matrix, Matrix]:
    """The true plant, each matrix defaulting to the model's; shapes must match the model's."""
    out = []
    for name, given, model in (
        ("A_true", A_true, design.A),
        ("B_true", B_true, design.B),
        ("C_true", C_true, design.C),
    ):
        arr = model if given is None else as_plant_matrix(name, given)
        if arr.shape != model.shape:
            raise DesignError(f"{name} must have the model's shape {model.shape}, got {arr.shape}")
        out.append(arr)
    return out[0], out[1], out[2]


def fig1_closed_loop(
    design: ImcDesign,
    A_true: ArrayLike | None = None,
    B_true: ArrayLike | None = None,
    C_true: ArrayLike | None = None,
    *,
    dt_s: float | None = None,
) -> control.StateSpace:
    """The Fig. 1 loop: inputs ``(r, xi)`` (2m), outputs ``(y, xi_hat)`` (2m).

    Parameters
    ----------
    design : ImcDesign
    A_true, B_true, C_true : arrays, optional
        The true plant (default: the model).
    dt_s : float, optional
        Sample time in s for a ZOH-discretised system; continuous when omitted.
    """
    A_t, B_t, C_t = true_plant_matrices(design, A_true, B_true, C_true)
    n, m, q = design.n_states, design.n_inputs, design.Q
    n_q = q.A.shape[0]
    lay = _Layout([("x", n), ("x_bar", n), ("mu", n_q), ("q_r", n_q)], [("r", m), ("xi", m)])
    x, x_bar, mu, q_r = (lay.state(s) for s in ("x", "x_bar", "mu", "q_r"))
    r, xi = lay.input("r"), lay.input("xi")
    y = C_t @ x
    e_bar = y - design.C @ x_bar
    xi_hat = q.C @ mu + q.D @ e_bar
    v = q.C @ q_r + q.D @ r - xi_hat
    u = design.F_eps @ x + v
    derivatives = {
        "x": A_t @ x + B_t @ (u + xi),
        "x_bar": design.A_f @ x_bar + design.B @ v,
        "mu": q.A @ mu + q.B @ e_bar,
        "q_r": q.A @ q_r + q.B @ r,
    }
    return lay.system(derivatives, [("y", y), ("xi_hat", xi_hat)], dt_s)


def fig2_closed_loop(
    design: ImcDesign,
    A_true: ArrayLike | None = None,
    B_true: ArrayLike | None = None,
    C_true: ArrayLike | None = None,
    *,
    dt_s: float | None = None,
) -> control.StateSpace:
    """The Fig. 2 loop: inputs ``(alpha, xi)`` (2m), outputs ``(y, xi_hat, u)`` (3m).

    With ``xi`` an external input the loop has ``m`` eigenvalues at 0 (the IMC integrator:
    a free hand keeps closing until something pushes back with ``alpha``); closing
    ``xi = -K y`` with a contact stiffness ``K > 0`` makes it asymptotically stable.

    Parameters
    ----------
    design : ImcDesign
    A_true, B_true, C_true : arrays, optional
        The true plant (default: the model).
    dt_s : float, optional
        Sample time in s for a ZOH-discretised system; continuous when omitted.
    """
    A_t, B_t, C_t = true_plant_matrices(design, A_true, B_true, C_true)
    n, m, q = design.n_states, design.n_inputs, design.Q
    n_q = q.A.shape[0]
    lay = _Layout(
        [("x", n), ("x_bar", n), ("mu", n_q), ("x_til", n), ("eta", n_q)],
        [("alpha", m), ("xi", m)],
    )
    x, x_bar, mu, x_til, eta = (lay.state(s) for s in ("x", "x_bar", "mu", "x_til", "eta"))
    alpha, xi = lay.input("alpha"), lay.input("xi")
    y = C_t @ x
    e_bar = y - design.C @ x_bar
    e_til = y - design.C @ x_til
    xi_hat = q.C @ mu + q.D @ e_bar
    v = q.C @ eta + q.D @ e_til - xi_hat
    u = design.F_eps @ x + v
    derivatives = {
        "x": A_t @ x + B_t @ (u + xi),
        "x_bar": design.A_f @ x_bar + design.B @ v,
        "mu": q.A @ mu + q.B @ e_bar,
        "x_til": design.A_f @ x_til + design.B @ (alpha - xi_hat),
        "eta": q.A @ eta + q.B @ e_til,
    }
    return lay.system(derivatives, [("y", y), ("xi_hat", xi_hat), ("u", u)], dt_s)


def with_contact(sys: control.StateSpace, stiffness: float) -> control.StateSpace:
    """Close ``xi = -stiffness * y`` around a Fig. 1 or Fig. 2 loop (a linear object).

    Parameters
    ----------
    sys : control.StateSpace
        From :func:`fig1_closed_loop` or :func:`fig2_closed_loop` (continuous).
    stiffness : float
        Contact stiffness in N·mm/rad (per output), >= 0.

    Returns
    -------
    control.StateSpace
        Inputs: the first m inputs of ``sys`` (``r`` or ``alpha``); outputs as ``sys``.
    """
    if not (np.isfinite(stiffness) and stiffness >= 0):
        raise DesignError(f"stiffness must be a finite number >= 0, got {stiffness!r}")
    m = sys.ninputs // 2
    B_ref, B_xi = sys.B[:, :m], sys.B[:, m:]
    C_y = sys.C[:m]
    D_ref = sys.D[:, :m]
    # y has no feed-through in either loop, so the closed loop is explicit.
    A = sys.A - stiffness * B_xi @ C_y
    C = sys.C - stiffness * sys.D[:, m:] @ C_y
    return control.ss(A, B_ref, C, D_ref, inputs=sys.input_labels[:m], outputs=sys.output_labels)
