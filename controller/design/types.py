"""Value types shared by the design package and its users.

Symbols follow the paper: ``F_eps`` the limiting LQR gain (eq. 4), ``A_f = A + B F_eps``
(eq. 2), ``Q`` the approximate inverse of ``Sigma_bar_f`` (eq. 6) as a minimal realisation
``(A_Q, B_Q, C_Q, D_Q)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

Matrix = NDArray[np.float64]


class DesignError(ValueError):
    """A design request that cannot be met; the message names the parameter and the reason."""


@dataclass(frozen=True, eq=False)
class StateSpaceMatrices:
    """A state-space realisation ``x' = A x + B u, y = C x + D u`` as float arrays."""

    A: Matrix
    B: Matrix
    C: Matrix
    D: Matrix

    def as_lists(self) -> dict[str, list[list[float]]]:
        """The matrices as nested lists (for JSON)."""
        return {k: np.asarray(getattr(self, k), dtype=float).tolist() for k in "ABCD"}


@dataclass(frozen=True, eq=False)
class ImcDesign:
    """A complete IMC design for the plant ``(A, B, C)``.

    Shapes: ``A`` (n, n), ``B`` (n, m), ``C`` (m, n) (square plant), ``F_eps`` (m, n),
    ``A_f`` (n, n), ``Q`` from m inputs (``y - y_bar``) to m outputs (``xi_hat``).
    """

    A: Matrix
    B: Matrix
    C: Matrix
    epsilon: float
    rho: float
    F_eps: Matrix
    A_f: Matrix
    Q: StateSpaceMatrices
    relative_degrees: tuple[int, ...]

    @property
    def n_states(self) -> int:
        return int(self.A.shape[0])

    @property
    def n_inputs(self) -> int:
        return int(self.B.shape[1])
