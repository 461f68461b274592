"""The bio-feedback map: continuous level and discrete steps with hysteresis."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controller.core.feedback import FeedbackMap, FeedbackParams


def test_level_is_the_normalised_clipped_grip() -> None:
    fb = FeedbackMap()
    assert fb.step(-100.0)[0] == pytest.approx(0.5)
    assert fb.step(50.0)[0] == pytest.approx(0.25)
    assert fb.step(-1000.0)[0] == 1.0
    assert fb.step(float("nan"))[0] == 0.0


def test_steps_round_to_the_nearest_with_hysteresis() -> None:
    fb = FeedbackMap(FeedbackParams(full_scale_nmm=100.0, n_steps=4, hysteresis=0.03))
    assert fb.step(-10.0)[1] == 0  # dead zone below 0.125 + h
    assert fb.step(-16.0)[1] == 1
    assert fb.step(-100.0)[1] == 4
    assert fb.step(-60.0)[1] == 3  # 0.6 is inside the band 0.625 +- 0.03: stops at 3
    assert fb.step(-58.0)[1] == 2  # below 0.595
    assert fb.step(-64.0)[1] == 2  # inside the band around 0.625: hold
    assert fb.step(-66.0)[1] == 3  # above 0.625 + 0.03
    assert fb.step(-60.0)[1] == 3  # inside the band: hold
    assert fb.step(-59.0)[1] == 2  # below 0.625 - 0.03
    assert fb.step(0.0)[1] == 0


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"full_scale_nmm": 0.0}, "full_scale_nmm"),
        ({"n_steps": 0}, "n_steps"),
        ({"n_steps": 2.5}, "n_steps"),
        ({"hysteresis": 0.2}, "hysteresis"),
    ],
)
def test_bad_parameters_name_the_field(kwargs: dict, field: str) -> None:
    with pytest.raises(ValueError, match=field):
        FeedbackParams(**kwargs)


@settings(max_examples=150, deadline=None, derandomize=True, database=None)
@given(
    full_scale=st.floats(5e-324, 1e300),
    n_steps=st.integers(1, 100),
    xs=st.lists(st.floats(allow_nan=True, allow_infinity=True), min_size=1, max_size=100),
)
def test_any_estimate_gives_a_level_in_0_1(full_scale: float, n_steps: int, xs: list) -> None:
    # A non-finite xi_hat is level 0 (documented): a broken estimate never buzzes full scale.
    fb = FeedbackMap(FeedbackParams(full_scale_nmm=full_scale, n_steps=n_steps, hysteresis=0.0))
    for x in xs:
        level, step = fb.step(x)
        assert math.isfinite(level) and 0.0 <= level <= 1.0
        assert 0 <= step <= n_steps
        if not math.isfinite(x):
            assert level == 0.0
        else:
            assert level == min(abs(x) / full_scale, 1.0)
