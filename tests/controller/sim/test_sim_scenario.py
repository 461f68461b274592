"""The scenario document: defaults, unknown fields, bad values named by field."""

from __future__ import annotations

import itertools
import json

import pytest
from pydantic import ValidationError

from controller.sim.presets import PRESETS, preset
from controller.sim.scenario import Scenario, describe_errors, load_scenario


def test_only_duration_is_required_and_defaults_are_the_papers() -> None:
    sc = load_scenario({"duration_s": 2})
    assert sc.rate_hz == 1000 and sc.n_samples == 2000
    assert sc.controller.epsilon == 0.00408 and sc.controller.rho == 0.015
    assert sc.setpoint.gain_nmm == -50 and sc.setpoint.offset_nmm == -100
    assert sc.object.kind == "sponge" and sc.hand.kind == "sim"
    assert sc.emg.steps == [(0.0, 0.0)] and sc.seed == 0 and sc.pace == "fast"
    params = sc.plant_params()
    assert params.k_scale == 1.0 and params.contact.effective_stiffness_nmm_per_rad == 300.0


def test_load_from_file_and_text(tmp_path) -> None:
    doc = {"duration_s": 1.5, "emg": {"kind": "steps", "steps": [[0, 0], [0.5, 1]]}}
    path = tmp_path / "s.json"
    path.write_text(json.dumps(doc))
    assert load_scenario(path).duration_s == 1.5
    assert load_scenario(str(path)).emg.steps[1] == (0.5, 1.0)
    assert load_scenario(json.dumps(doc)).n_samples == 1500
    with pytest.raises(ValueError, match="cannot read"):
        load_scenario(tmp_path / "missing.json")
    (tmp_path / "bad.json").write_text("{nope")
    with pytest.raises(ValueError, match="not valid JSON"):
        load_scenario(tmp_path / "bad.json")


@pytest.mark.parametrize(
    ("doc", "field"),
    [
        ({}, "duration_s"),
        ({"duration_s": 0}, "duration_s"),
        ({"duration_s": 4000}, "duration_s"),
        ({"duration_s": 1, "rate_hz": 50}, "rate_hz"),
        ({"duration_s": 1, "colour": "red"}, "colour"),
        ({"duration_s": 1, "object": {"kind": "jelly"}}, "object.kind"),
        (
            {"duration_s": 1, "object": {"stiffness_nmm_per_rad": -3}},
            "object.stiffness_nmm_per_rad",
        ),
        ({"duration_s": 1, "hand": {"k_scale": 0}}, "hand.k_scale"),
        ({"duration_s": 1, "hand": {"k_scale": 5e-324}}, "hand.k_scale"),
        ({"duration_s": 1, "hand": {"c_scale": 7}}, "hand.c_scale"),
        ({"duration_s": 1, "hand": {"noise_rad": 3}}, "hand.noise_rad"),
        ({"duration_s": 1, "hand": {"torque_limit_nmm": 1e9}}, "hand.torque_limit_nmm"),
        ({"duration_s": 1, "object": {"contact_rad": 40}}, "object.contact_rad"),
        ({"duration_s": 1, "hand": {"delay_ticks": -2}}, "hand.delay_ticks"),
        ({"duration_s": 1, "hand": {"kind": "usb"}}, "hand.kind"),
        ({"duration_s": 1, "emg": {"steps": [[1, 0], [0.5, 1]]}}, "emg.steps"),
        ({"duration_s": 1, "emg": {"steps": [[0, 3]]}}, "emg.steps"),
        ({"duration_s": 1, "emg": {"steps": [[-1, 0]]}}, "emg.steps"),
        ({"duration_s": 1, "emg": {"steps": [[0, float("nan")]]}}, "emg.steps"),
        ({"duration_s": 1, "controller": {"epsilon": 0}}, "controller.epsilon"),
        ({"duration_s": 1, "controller": {"rho": -1}}, "controller.rho"),
        ({"duration_s": 1, "setpoint": {"mode": "bang"}}, "setpoint.mode"),
        ({"duration_s": 1, "feedback": {"n_steps": 0}}, "feedback.n_steps"),
        ({"duration_s": 1, "seed": "x"}, "seed"),
        ({"duration_s": 1, "pace": "slow"}, "pace"),
    ],
)
def test_bad_fields_are_named(doc: dict, field: str) -> None:
    with pytest.raises(ValidationError) as info:
        Scenario.model_validate(doc)
    assert field in describe_errors(info.value)


def test_presets_validate_and_hold_each_segment_two_seconds() -> None:
    for name in PRESETS:
        sc = preset(name)
        times = [t for t, _ in sc.emg.steps] + [sc.duration_s]
        assert min(b - a for a, b in itertools.pairwise(times)) >= 2.0
    with pytest.raises(KeyError, match="paper-grasp"):
        preset("nope")
