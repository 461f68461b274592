"""The drawn hand's kinematics alone (no viser server): joint rotations from the tendon
coupling, finger bases on the palm ring, the object's squeeze and colour."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from server.view.kinematics import (
    HandGeometry,
    finger_base_pose,
    grip_color,
    joint_wxyz,
    squeeze_scale,
)


def test_joint_rotations_turn_by_minus_q_about_y() -> None:
    geo = HandGeometry()
    q = geo.joint_angles_rad(1.0)
    assert q == pytest.approx((-0.6 + 1.34 * 0.45, 1.34 * 0.35, 1.34 * 0.20))
    for wxyz, qk in zip(joint_wxyz(geo, 1.0), q, strict=True):
        x, y, z, w = Rotation.from_euler("y", -qk).as_quat()
        np.testing.assert_allclose(wxyz, [w, x, y, z], atol=1e-12)
    # Clipped to [0, theta_max]: beyond the stop the pose does not change.
    np.testing.assert_allclose(joint_wxyz(geo, 5.0), joint_wxyz(geo, geo.theta_max_rad))


def test_finger_bases_sit_on_the_palm_ring_120_degrees_apart() -> None:
    geo = HandGeometry(palm_radius_m=0.04)
    positions = [np.asarray(finger_base_pose(geo, i)[1]) for i in range(3)]
    for i, p in enumerate(positions):
        assert np.linalg.norm(p) == pytest.approx(0.04)
        # Local x of the base frame points radially out.
        x_world = Rotation.from_quat(np.roll(finger_base_pose(geo, i)[0], -1)).apply([1, 0, 0])
        np.testing.assert_allclose(x_world, p / 0.04, atol=1e-12)
    assert math.degrees(math.atan2(positions[0][1], positions[0][0])) == pytest.approx(90.0)


def test_squeeze_and_colour() -> None:
    geo = HandGeometry()
    assert squeeze_scale(geo, 0.5, 0.8) == 1.0  # not touching
    size = geo.pad_rz_m(0.8)[0]
    expected = 1.0 - (size - geo.pad_rz_m(1.0)[0]) / size
    assert squeeze_scale(geo, 1.0, 0.8) == pytest.approx(expected)
    assert 0.05 <= squeeze_scale(geo, 1.6, 0.1) < expected
    assert grip_color(0.0, 200.0) == (40, 90, 255)
    assert grip_color(400.0, 200.0) == (235, 40, 30)
    assert grip_color(math.nan, 200.0) == (40, 90, 255)


def test_geometry_is_validated_by_field() -> None:
    with pytest.raises(ValueError, match="theta_max_rad"):
        HandGeometry(theta_max_rad=math.inf)
    with pytest.raises(ValueError, match="open_offset_rad"):
        HandGeometry(open_offset_rad=math.nan)
