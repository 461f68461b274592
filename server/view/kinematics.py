"""Kinematics of the drawn hand: motor angle to joint rotations, finger pads, object squeeze.

Pure functions of a :class:`HandGeometry` (no viser server, no state), tested alone.
Metres, z up. Each finger is a chain of three phalanges in its own radial plane; the single
motor angle ``theta`` (rad, 0 = open, closing positive) is shared over the joints as a tendon
would: ``q = q_open + theta * flex_gain * coupling`` with coupling ``(0.45, 0.35, 0.20)``.
The object sits where the finger pads are at ``theta = contact_rad``, so the pads touch it
exactly at first contact; beyond contact it is compressed radially (the squeeze axis of
three opposed fingers) by ``1 - depth / size`` with ``depth`` the pad's travel past contact
and ``size`` its radius, and coloured from blue (no grip) to red (``grip_nmm = -xi_hat_nmm``
at full scale). Rotations are scalar-first unit quaternions ``(w, x, y, z)`` from
:class:`viser.transforms.SO3`.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray
from pydantic.dataclasses import dataclass
from viser.transforms import SO3

from controller.validation import FiniteFloat, PositiveFloat

__all__ = [
    "FINGERS",
    "HandGeometry",
    "finger_base_pose",
    "grip_color",
    "joint_wxyz",
    "squeeze_scale",
]

FINGERS = 3
"""Fingers of the drawn hand, evenly spread around its axis."""

BLUE = (40, 90, 255)
RED = (235, 40, 30)
# Radial compression is floored so a wildly over-closed sample never renders a flat disc.
MIN_SQUEEZE = 0.05


@dataclass(frozen=True)
class HandGeometry:
    """Shape of the drawn hand and the tendon coupling from motor angle to joint angles.

    Parameters
    ----------
    palm_radius_m : float
        Distance of each finger's base joint from the hand's axis, m.
    phalanx_lengths_m : tuple of 3 float
        Proximal, middle and distal phalanx lengths, m.
    phalanx_width_m : float
        Square cross-section of a phalanx, m; the pad is half of it inside the bone axis.
    coupling : tuple of 3 float
        Share of the tendon's flexion taken by each joint (proximal, middle, distal).
    flex_gain : float
        Total joint flexion per rad of motor angle; the defaults bring the pads to ~5 mm
        from the axis at ``theta_max_rad``.
    open_offset_rad : float
        Proximal joint angle at ``theta = 0`` (negative = splayed outwards).
    theta_max_rad : float
        Closing stop, rad; angles are clipped to ``[0, theta_max_rad]`` for display.

    A value out of range raises ``pydantic.ValidationError`` (a ``ValueError``) naming the
    field.
    """

    palm_radius_m: PositiveFloat = 0.05
    phalanx_lengths_m: tuple[PositiveFloat, PositiveFloat, PositiveFloat] = (0.035, 0.025, 0.020)
    phalanx_width_m: PositiveFloat = 0.012
    coupling: tuple[PositiveFloat, PositiveFloat, PositiveFloat] = (0.45, 0.35, 0.20)
    flex_gain: PositiveFloat = 1.34
    open_offset_rad: FiniteFloat = -0.6
    theta_max_rad: PositiveFloat = 1.6

    def joint_angles_rad(self, theta_rad: float) -> tuple[float, float, float]:
        """Joint flexions (proximal, middle, distal) in rad for a motor angle, clipped to range."""
        theta = min(max(theta_rad, 0.0), self.theta_max_rad)
        c1, c2, c3 = self.coupling
        g = self.flex_gain * theta
        return (self.open_offset_rad + g * c1, g * c2, g * c3)

    def pad_rz_m(self, theta_rad: float) -> tuple[float, float]:
        """Finger pad (inner face, middle of the distal phalanx) in the finger's plane.

        Returns ``(r, z)`` in m: distance from the hand's axis and height above the palm.
        """
        q1, q2, q3 = self.joint_angles_rad(theta_rad)
        l1, l2, l3 = self.phalanx_lengths_m
        p1 = q1
        p2 = p1 + q2
        p3 = p2 + q3
        # A phalanx at cumulative flexion p points along (-sin p, cos p) in (r, z).
        r = self.palm_radius_m - l1 * math.sin(p1) - l2 * math.sin(p2) - 0.5 * l3 * math.sin(p3)
        z = l1 * math.cos(p1) + l2 * math.cos(p2) + 0.5 * l3 * math.cos(p3)
        # Inner normal of the distal phalanx is (-cos p3, -sin p3).
        half_w = 0.5 * self.phalanx_width_m
        return (r - half_w * math.cos(p3), z - half_w * math.sin(p3))


def joint_wxyz(geometry: HandGeometry, theta_rad: float) -> tuple[NDArray[np.floating], ...]:
    """The (proximal, middle, distal) joint rotations for a motor angle, relative to the
    parent frame. A finger's local x points radially out, so flexion curls it towards the
    axis: a rotation of ``-q`` about local y."""
    return tuple(SO3.from_y_radians(-q).wxyz for q in geometry.joint_angles_rad(theta_rad))


def finger_base_pose(
    geometry: HandGeometry, finger: int
) -> tuple[NDArray[np.floating], tuple[float, float, float]]:
    """``(wxyz, position_m)`` of finger ``finger``'s base frame on the palm ring (local x
    radially out)."""
    azimuth = math.pi / 2 + 2.0 * math.pi * finger / FINGERS
    r = geometry.palm_radius_m
    return SO3.from_z_radians(azimuth).wxyz, (r * math.cos(azimuth), r * math.sin(azimuth), 0.0)


def squeeze_scale(geometry: HandGeometry, theta_rad: float, contact_rad: float) -> float:
    """Radial scale of the object, ``1 - depth / size``, for a motor angle past contact.

    ``size`` is the pad's distance from the axis at ``contact_rad`` and ``depth`` how much
    nearer it is at ``theta_rad``; 1 when not touching, floored at 0.05.
    """
    if not theta_rad > contact_rad:
        return 1.0
    size_m = geometry.pad_rz_m(contact_rad)[0]
    depth_m = size_m - geometry.pad_rz_m(theta_rad)[0]
    if size_m <= 0.0:
        return MIN_SQUEEZE
    return min(1.0, max(MIN_SQUEEZE, 1.0 - depth_m / size_m))


def grip_color(grip_nmm: float, full_scale_nmm: float) -> tuple[int, int, int]:
    """RGB (0-255) from blue at no grip to red at ``full_scale_nmm``; NaN counts as no grip."""
    frac = grip_nmm / full_scale_nmm if math.isfinite(grip_nmm) else 0.0
    frac = min(max(frac, 0.0), 1.0)
    return (
        round(BLUE[0] + frac * (RED[0] - BLUE[0])),
        round(BLUE[1] + frac * (RED[1] - BLUE[1])),
        round(BLUE[2] + frac * (RED[2] - BLUE[2])),
    )
