"""The tendon-driven hand's model, eqs 31-35 of the paper.

Tension ``f = 2 k x + 2 c xdot`` with ``x = r theta`` and ``tau = f r`` gives

    theta_dot = -(k / c) theta + tau / (2 c r^2),    y = theta          (eq. 33)

with theta in rad (closing positive) and tau in N·mm.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray


@dataclass(frozen=True)
class HandModel:
    """Identified parameters of the hand (paper, section 4).

    Parameters
    ----------
    k_n_per_mm : float
        Return-spring stiffness k, N/mm (0.12).
    r_mm : float
        Pulley radius r, mm (5).
    c_ns_per_mm : float
        Viscous damping c, N·s/mm (0.55).
    """

    k_n_per_mm: float = 0.12
    r_mm: float = 5.0
    c_ns_per_mm: float = 0.55

    def __post_init__(self) -> None:
        for name in ("k_n_per_mm", "r_mm", "c_ns_per_mm"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {value!r}")

    @property
    def spring_nmm_per_rad(self) -> float:
        """Rotational stiffness ``2 k r^2`` in N·mm/rad (6.0 for the paper's hand)."""
        return 2.0 * self.k_n_per_mm * self.r_mm**2

    @property
    def damping_nmms_per_rad(self) -> float:
        """Rotational damping ``2 c r^2`` in N·mm·s/rad (27.5 for the paper's hand)."""
        return 2.0 * self.c_ns_per_mm * self.r_mm**2

    @property
    def a(self) -> float:
        """``a = -k / c`` in 1/s (-0.21818)."""
        return -self.k_n_per_mm / self.c_ns_per_mm

    @property
    def b(self) -> float:
        """``b = 1 / (2 c r^2)`` in rad/(N·mm·s) (1/27.5)."""
        return 1.0 / self.damping_nmms_per_rad

    def state_space(self) -> tuple[NDArray[np.float64], ...]:
        """Return ``(A, B, C, D)`` of eq. 33 as 1x1 float arrays."""
        return (
            np.array([[self.a]]),
            np.array([[self.b]]),
            np.array([[1.0]]),
            np.array([[0.0]]),
        )

    def scaled(self, k_scale: float = 1.0, c_scale: float = 1.0) -> HandModel:
        """A hand whose stiffness and damping differ by the given factors (model mismatch)."""
        return HandModel(self.k_n_per_mm * k_scale, self.r_mm, self.c_ns_per_mm * c_scale)
