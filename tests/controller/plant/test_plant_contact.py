"""Contact models: the reflection law of docs/design.md §3 and parameter validation."""

from __future__ import annotations

import math

import pytest

from controller.plant import ContactParams


def test_sponge_reflection_is_spring_plus_damper_beyond_contact() -> None:
    c = ContactParams(kind="sponge", contact_rad=0.35, stiffness_nmm_per_rad=300.0)
    assert c.reflection_nmm(0.30, 1.0) == 0.0
    assert c.reflection_nmm(0.45, 0.0) == pytest.approx(-30.0)
    assert c.reflection_nmm(0.45, 5.0) == pytest.approx(-31.0)  # 0.2 N·mm·s/rad damping


def test_object_never_pulls() -> None:
    c = ContactParams(kind="sponge", damping_nmms_per_rad=10.0)
    assert c.reflection_nmm(0.36, -50.0) == 0.0


def test_rigid_defaults_to_a_very_large_stiffness_and_none_to_zero() -> None:
    assert ContactParams(kind="rigid").effective_stiffness_nmm_per_rad == 1e5
    assert (
        ContactParams(kind="rigid", stiffness_nmm_per_rad=2e4).effective_stiffness_nmm_per_rad
        == 2e4
    )
    assert ContactParams(kind="sponge").effective_stiffness_nmm_per_rad == 300.0
    assert ContactParams(kind="none").effective_stiffness_nmm_per_rad == 0.0
    assert ContactParams(kind="none").reflection_nmm(1.0) == 0.0


def test_settled_angle_is_contact_plus_alpha_over_stiffness() -> None:
    c = ContactParams()
    assert c.settled_angle_rad(-150.0) == pytest.approx(0.35 + 150.0 / 300.0)
    assert math.isnan(ContactParams(kind="none").settled_angle_rad(-150.0))


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"kind": "jelly"}, "kind"),
        ({"stiffness_nmm_per_rad": 0.0}, "stiffness_nmm_per_rad"),
        ({"damping_nmms_per_rad": -1.0}, "damping_nmms_per_rad"),
        ({"contact_rad": float("nan")}, "contact_rad"),
    ],
)
def test_bad_contact_names_the_field(kwargs: dict, field: str) -> None:
    with pytest.raises(ValueError, match=field):
        ContactParams(**kwargs)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"stiffness_nmm_per_rad": 1e300}, "stiffness_nmm_per_rad"),
        ({"damping_nmms_per_rad": 1e300}, "damping_nmms_per_rad"),
        ({"contact_rad": 1e300}, "contact_rad"),
        ({"contact_rad": -11.0}, "contact_rad"),
    ],
)
def test_contact_values_beyond_the_physical_range_are_refused(kwargs: dict, field: str) -> None:
    with pytest.raises(ValueError, match=rf"^{field} must be"):
        ContactParams(**kwargs)
