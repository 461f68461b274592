"""Contact models of the grasped object (docs/design.md §3).

An object touching the fingers beyond the contact angle ``theta_c`` pushes back with the
reflection torque

    xi_obj = -(k_o (theta - theta_c) + c_o theta_dot)    for theta > theta_c, clipped to <= 0,

zero when not touching; it never pulls. ``sponge`` uses the given stiffness, ``rigid`` the
same law with a very large stiffness (``RIGID_STIFFNESS_NMM_PER_RAD`` unless one is given),
``none`` is free closing to the stop.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, get_args

from controller.validation import require_bounded

ContactKind = Literal["none", "sponge", "rigid"]
CONTACT_KINDS: tuple[str, ...] = get_args(ContactKind)
"""The object kinds (``none``: free closing to the stop)."""

SPONGE_STIFFNESS_NMM_PER_RAD = 300.0
"""Default stiffness of the sponge, N·mm/rad."""

RIGID_STIFFNESS_NMM_PER_RAD = 1.0e5
"""Stiffness of a rigid object (and of the hard stops) when none is given, N·mm/rad."""


CONTACT_RAD_RANGE = (-10.0, 10.0)
"""Accepted contact angles, rad (the same range as the hard stops)."""
STIFFNESS_MAX_NMM_PER_RAD = 1.0e8
"""Largest accepted object stiffness, N·mm/rad (1000 x a rigid object)."""
DAMPING_MAX_NMMS_PER_RAD = 1.0e5
"""Largest accepted object damping, N·mm·s/rad."""


@dataclass(frozen=True)
class ContactParams:
    """The object between the fingers.

    Parameters
    ----------
    kind : {"none", "sponge", "rigid"}
        Contact model.
    contact_rad : float
        Angle ``theta_c`` at which the fingers touch the object, rad (-10 .. 10, 0.35).
    stiffness_nmm_per_rad : float or None
        Object stiffness ``k_o``, N·mm/rad (0 < k_o <= 1e8). ``None``: 300 for a sponge, 1e5
        for a rigid object.
    damping_nmms_per_rad : float
        Object damping ``c_o``, N·mm·s/rad (0 .. 1e5, 0.2).
    """

    kind: ContactKind = "sponge"
    contact_rad: float = 0.35
    stiffness_nmm_per_rad: float | None = None
    damping_nmms_per_rad: float = 0.2

    def __post_init__(self) -> None:
        if self.kind not in CONTACT_KINDS:
            raise ValueError(f"kind must be one of {', '.join(CONTACT_KINDS)}, got {self.kind!r}")
        lo, hi = CONTACT_RAD_RANGE
        require_bounded("contact_rad", self.contact_rad, minimum=lo, strict=False, maximum=hi)
        if self.stiffness_nmm_per_rad is not None:
            require_bounded(
                "stiffness_nmm_per_rad",
                self.stiffness_nmm_per_rad,
                minimum=0.0,
                strict=True,
                maximum=STIFFNESS_MAX_NMM_PER_RAD,
            )
        require_bounded(
            "damping_nmms_per_rad",
            self.damping_nmms_per_rad,
            minimum=0.0,
            strict=False,
            maximum=DAMPING_MAX_NMMS_PER_RAD,
        )

    @property
    def effective_stiffness_nmm_per_rad(self) -> float:
        """``k_o`` in N·mm/rad as the simulator uses it (0 for ``none``)."""
        if self.kind == "none":
            return 0.0
        if self.stiffness_nmm_per_rad is not None:
            return float(self.stiffness_nmm_per_rad)
        if self.kind == "rigid":
            return RIGID_STIFFNESS_NMM_PER_RAD
        return SPONGE_STIFFNESS_NMM_PER_RAD

    def reflection_nmm(self, theta_rad: float, theta_dot_rad_s: float = 0.0) -> float:
        """The object's reflection torque ``xi_obj`` in N·mm (<= 0) at an angle and speed."""
        if self.kind == "none" or theta_rad <= self.contact_rad:
            return 0.0
        k_o = self.effective_stiffness_nmm_per_rad
        xi = -(k_o * (theta_rad - self.contact_rad) + self.damping_nmms_per_rad * theta_dot_rad_s)
        return min(xi, 0.0)

    def settled_angle_rad(self, alpha_nmm: float) -> float:
        """Angle at which the object pushes back with ``alpha_nmm`` (< 0) at rest, rad."""
        k_o = self.effective_stiffness_nmm_per_rad
        if self.kind == "none" or k_o == 0.0:
            return math.nan
        return self.contact_rad + abs(min(alpha_nmm, 0.0)) / k_o
