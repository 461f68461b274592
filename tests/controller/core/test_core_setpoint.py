"""The set-point map: eq. 37, the integrating mode, release, slew limit."""

from __future__ import annotations

import pytest

from controller.core.setpoint import SetpointMap, SetpointParams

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
