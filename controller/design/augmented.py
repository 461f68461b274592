"""The augmented system of eqs 12-17, the permutation of eq. 18 and the blocks of eqs 20-29.

State ``x_e = (x, e, x_til, mu, eta)`` with ``e = x - x_bar`` (exact model), inputs ``xi`` and
``alpha``, outputs ``y`` and ``xi_hat``::

    A_e = [[A_f + B D_Q C, -B D_Q C, -B D_Q C, -B C_Q,  B C_Q],
           [0,              A_f,      0,        0,      0    ],
           [0,             -B D_Q C,  A_f,     -B C_Q,  0    ],
           [0,              B_Q C,    0,        A_Q,    0    ],
           [B_Q C,          0,       -B_Q C,    0,      A_Q  ]]          (eq. 13)

``T`` reorders ``x_e`` to ``(x, eta, e, x_til, mu)`` (eq. 18), so ``A_e_bar = T A_e T^-1``
(eq. 20) is block upper-triangular with ``A_e21 = 0`` (eq. 28): the eigenvalues of ``A_e`` are
those of ``A_e11`` (the ``(x, eta)`` loop, eq. 26) and ``A_e22`` (eq. 29). ``A_e11`` has the
loop gain ``Sigma_bar_f Q = diag((rho s + 1)^(-d_i))`` in positive feedback, whose DC gain is
exactly 1: it has ``m`` eigenvalues at 0 (the IMC integrator), so the small-gain bound of
eq. 30 is 1, not < 1, and proves nothing by itself. Eq. 22 prints ``C_e_xihat`` without the
permutation; the transformed output is ``(0, 0, D_Q C, 0, C_Q)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import control
import numpy as np

from controller.design.types import ImcDesign, Matrix


@dataclass(frozen=True, eq=False)
class AugmentedSystem:
    """Matrices of eqs 12-29 (shapes: ``N = 3n + 2 n_Q`` states, ``m`` inputs/outputs each).

    ``A_e`` (N, N), ``B_e_xi`` / ``B_e_alpha`` (N, m), ``C_ey`` / ``C_e_xihat`` (m, N);
    ``T`` (N, N) the permutation of eq. 18; the barred matrices are the transformed ones of
    eq. 19; ``A_e11`` (n + n_Q), ``A_e12``, ``A_e21``, ``A_e22`` (2n + n_Q) the blocks of
    eqs 26-29.
    """

    A_e: Matrix
    B_e_xi: Matrix
    B_e_alpha: Matrix
    C_ey: Matrix
    C_e_xihat: Matrix
    T: Matrix
    A_e_bar: Matrix
    B_e_xi_bar: Matrix
    B_e_alpha_bar: Matrix
    C_ey_bar: Matrix
    C_e_xihat_bar: Matrix
    A_e11: Matrix
    A_e12: Matrix
    A_e21: Matrix
    A_e22: Matrix

    def statespace(self) -> control.StateSpace:
        """Eq. 12 as ``control.StateSpace``: inputs ``(xi, alpha)``, outputs ``(y, xi_hat)``."""
        m = self.B_e_xi.shape[1]
        return control.ss(
            self.A_e,
            np.hstack([self.B_e_xi, self.B_e_alpha]),
            np.vstack([self.C_ey, self.C_e_xihat]),
            np.zeros((2 * m, 2 * m)),
            inputs=[f"xi[{i}]" for i in range(m)] + [f"alpha[{i}]" for i in range(m)],
            outputs=[f"y[{i}]" for i in range(m)] + [f"xi_hat[{i}]" for i in range(m)],
        )


def augmented_system(design: ImcDesign) -> AugmentedSystem:
    """Build eqs 13-22 and 26-29 for ``design`` (the exact-model analysis of the paper)."""
    A_f, B, C = design.A_f, design.B, design.C
    q = design.Q
    n, m, n_q = design.n_states, design.n_inputs, q.A.shape[0]
    sizes = [n, n, n, n_q, n_q]  # x, e, x_til, mu, eta

    def z(rows: int, cols: int) -> Matrix:
        return np.zeros((rows, cols))

    BDC, BCq, BqC = B @ q.D @ C, B @ q.C, q.B @ C
    A_e = np.block(
        [
            [A_f + BDC, -BDC, -BDC, -BCq, BCq],
            [z(n, n), A_f, z(n, n), z(n, n_q), z(n, n_q)],
            [z(n, n), -BDC, A_f, -BCq, z(n, n_q)],
            [z(n_q, n), BqC, z(n_q, n), q.A, z(n_q, n_q)],
            [BqC, z(n_q, n), -BqC, z(n_q, n_q), q.A],
        ]
    )
    B_e_xi = np.vstack([B, B, z(n, m), z(n_q, m), z(n_q, m)])
    B_e_alpha = np.vstack([z(n, m), z(n, m), B, z(n_q, m), z(n_q, m)])
    C_ey = np.hstack([C, z(m, n), z(m, n), z(m, n_q), z(m, n_q)])
    C_e_xihat = np.hstack([z(m, n), q.D @ C, z(m, n), q.C, z(m, n_q)])

    # Eq. 18: new order (x, eta, e, x_til, mu) = blocks (0, 4, 1, 2, 3) of x_e.
    starts = np.cumsum([0, *sizes])
    order = np.concatenate([np.arange(starts[b], starts[b + 1]) for b in (0, 4, 1, 2, 3)])
    T = np.eye(A_e.shape[0])[order]
    T_inv = T.T  # a permutation
    A_e_bar = T @ A_e @ T_inv
    k = n + n_q
    return AugmentedSystem(
        A_e=A_e,
        B_e_xi=B_e_xi,
        B_e_alpha=B_e_alpha,
        C_ey=C_ey,
        C_e_xihat=C_e_xihat,
        T=T,
        A_e_bar=A_e_bar,
        B_e_xi_bar=T @ B_e_xi,
        B_e_alpha_bar=T @ B_e_alpha,
        C_ey_bar=C_ey @ T_inv,
        C_e_xihat_bar=C_e_xihat @ T_inv,
        A_e11=A_e_bar[:k, :k],
        A_e12=A_e_bar[:k, k:],
        A_e21=A_e_bar[k:, :k],
        A_e22=A_e_bar[k:, k:],
    )
