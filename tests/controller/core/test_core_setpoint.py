"""The set-point map: eq. 37, the integrating mode, release, slew limit."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controller.core.setpoint import (
    MAX_LEVEL,
    MAX_RATE_PER_S,
    MAX_SLEW_NMM_PER_S,
    MAX_TORQUE_NMM,
    SetpointMap,
    SetpointParams,
)

DT = 0.001


def test_proportional_is_eq_37() -> None:
    sp = SetpointMap()
    assert sp.step(0.0) == -100.0
    assert sp.step(1.0) == -150.0
    assert sp.step(0.6) == pytest.approx(-130.0)
    assert sp.step(5.0) == -200.0  # E clamped to e_max = 2
    assert sp.step(float("nan")) == -100.0


def test_integrating_ramps_up_holds_and_ramps_down() -> None:
    sp = SetpointMap(SetpointParams(mode="integrating", rise_per_s=0.5, fall_per_s=0.25))
    for _ in range(1000):  # 1 s above threshold_on: E = 0.5
        alpha = sp.step(0.8)
    assert sp.e_level == pytest.approx(0.5, abs=1e-9)
    assert alpha == pytest.approx(-125.0)
    for _ in range(1000):  # inside the hysteresis band (0.05 .. 0.1): hold
        sp.step(0.07)
    assert sp.e_level == pytest.approx(0.5, abs=1e-9)
    for _ in range(1000):  # below threshold_off: down at 0.25/s
        sp.step(0.0)
    assert sp.e_level == pytest.approx(0.25, abs=1e-9)
    for _ in range(5000):
        sp.step(0.0)
    assert sp.e_level == 0.0  # clamped at 0


def test_release_opens_until_a_fresh_contraction() -> None:
    sp = SetpointMap()
    assert sp.step(1.0) == -150.0
    sp.release()
    assert sp.step(1.0) == 50.0  # still contracting: stays released
    assert sp.step(0.0) == 50.0  # relaxing arms the re-grasp
    assert sp.released
    assert sp.step(0.5) == pytest.approx(-125.0)
    assert not sp.released


def test_explicit_grasp_ends_a_release() -> None:
    sp = SetpointMap(SetpointParams(regrasp_on_emg=False))
    sp.release()
    sp.step(0.0)
    assert sp.step(1.0) == 50.0
    sp.grasp()
    assert sp.step(1.0) == -150.0


def test_slew_limit_bounds_the_rate_of_alpha() -> None:
    sp = SetpointMap(SetpointParams(max_slew_nmm_per_s=100.0))
    assert sp.step(0.0) == -100.0  # first tick: no history to slew from
    values = [sp.step(2.0) for _ in range(2000)]
    assert values[0] == pytest.approx(-100.1)
    assert values[999] == pytest.approx(-200.0)  # 100 N·mm at 100 N·mm/s takes 1 s
    assert values[-1] == -200.0


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"gain_nmm": float("nan")}, "gain_nmm"),
        ({"rise_per_s": 0.0}, "rise_per_s"),
        ({"mode": "bang"}, "mode"),
        ({"threshold_on": 0.1, "threshold_off": 0.2}, "threshold_off"),
        ({"max_slew_nmm_per_s": -1.0}, "max_slew_nmm_per_s"),
    ],
)
def test_bad_parameters_name_the_field(kwargs: dict, field: str) -> None:
    with pytest.raises(ValueError, match=field):
        SetpointParams(**kwargs)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"gain_nmm": -1e308}, "gain_nmm"),  # was accepted: alpha = -inf at E = 2
        ({"offset_nmm": 1e5}, "offset_nmm"),
        ({"release_nmm": 1e300}, "release_nmm"),
        ({"e_max": 1e306}, "e_max"),
        ({"rise_per_s": 1e300}, "rise_per_s"),
        ({"threshold_on": 1e9}, "threshold_on"),
        ({"max_slew_nmm_per_s": 1e300}, "max_slew_nmm_per_s"),
    ],
)
def test_magnitudes_that_overflow_are_refused(kwargs: dict, field: str) -> None:
    with pytest.raises(ValueError, match=rf"^{field} must be"):
        SetpointParams(**kwargs)


BOUNDED = st.builds(
    SetpointParams,
    gain_nmm=st.floats(-MAX_TORQUE_NMM, MAX_TORQUE_NMM),
    offset_nmm=st.floats(-MAX_TORQUE_NMM, MAX_TORQUE_NMM),
    mode=st.sampled_from(["proportional", "integrating"]),
    rise_per_s=st.floats(1e-3, MAX_RATE_PER_S),
    fall_per_s=st.floats(1e-3, MAX_RATE_PER_S),
    threshold_on=st.just(MAX_LEVEL),
    threshold_off=st.floats(-MAX_LEVEL, MAX_LEVEL),
    e_max=st.floats(1e-3, MAX_LEVEL),
    release_nmm=st.floats(-MAX_TORQUE_NMM, MAX_TORQUE_NMM),
    max_slew_nmm_per_s=st.floats(1e-3, MAX_SLEW_NMM_PER_S),
    regrasp_on_emg=st.booleans(),
)


@settings(max_examples=150, deadline=None, derandomize=True, database=None)
@given(
    params=BOUNDED,
    levels=st.lists(st.floats(allow_nan=True, allow_infinity=True), min_size=1, max_size=100),
)
def test_any_accepted_parameters_and_any_level_give_a_finite_target(
    params: SetpointParams, levels: list[float]
) -> None:
    # Non-finite levels count as 0 (rest, documented in setpoint_step); extremes of every
    # accepted parameter keep alpha finite and within the reach of eq. 37 and the release.
    sp = SetpointMap(params, dt_s=0.001)
    ends = (params.offset_nmm, params.offset_nmm + params.gain_nmm * params.e_max)
    lo, hi = min(*ends, params.release_nmm), max(*ends, params.release_nmm)
    for k, level in enumerate(levels):
        if k == len(levels) // 2:
            sp.release()
        alpha = sp.step(level)
        assert math.isfinite(alpha), (level, alpha)
        assert lo - 1e-9 * (1 + abs(lo)) <= alpha <= hi + 1e-9 * (1 + abs(hi))
        assert 0.0 <= sp.e_level <= params.e_max


def test_a_non_finite_level_is_rest() -> None:
    sp = SetpointMap(SetpointParams())
    assert sp.step(1.0) == pytest.approx(-150.0)
    sp2 = SetpointMap(SetpointParams())
    assert [sp2.step(x) for x in (math.nan, math.inf, -math.inf)] == [-100.0, -100.0, -100.0]
