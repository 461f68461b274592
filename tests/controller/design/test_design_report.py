"""The design report: docs/design.md §7 keys, the paper's numbers, eq. 36 flag, JSON cleanliness."""

from __future__ import annotations

import json
import math
from typing import Any

import numpy as np
import pytest

from controller.design import (
    design_imc,
    design_report,
    fig2_closed_loop,
    format_report,
    hand_design,
)
from controller.plant.hand import HandModel

RHO = 0.015


def _plain(obj: object) -> None:
    """Only JSON-native Python types, no NaN/inf."""
    if isinstance(obj, dict):
        for k, v in obj.items():
            assert type(k) is str
            _plain(v)
    elif isinstance(obj, list):
        for v in obj:
            _plain(v)
    elif isinstance(obj, float):
        assert math.isfinite(obj)
    else:
        assert obj is None or type(obj) in (int, bool, str), type(obj)


@pytest.fixture(scope="module")
def report() -> dict:
    return design_report(hand_design(epsilon=0.00408, rho=RHO))


@pytest.fixture(scope="module")
def mismatched() -> dict:
    return design_report(hand_design(), true_plant=HandModel().scaled(1.3, 0.8))


def test_contract_keys_and_json(report: dict) -> None:
    for key in (
        "F_eps",
        "A_f",
        "Q",
        "eq36_printed_D",
        "eq36_corrected_D",
        "H_xihat_xi",
        "eigenvalues_Ae",
        "stable",
        "loop_gain_hinf",
        "epsilon",
        "rho",
        "relative_degrees",
        "eigenvalues_Ae11",
        "eigenvalues_Ae22",
        "eq36_note",
        "poles",
        "bode",
    ):
        assert key in report, key
    assert set(report["Q"]) == {"A", "B", "C", "D"}
    _plain(report)
    assert json.loads(json.dumps(report, allow_nan=False)) == report


def test_paper_numbers(report: dict) -> None:
    hand = HandModel()
    assert report["F_eps"][0][0] == pytest.approx(-239.17, abs=0.05)
    assert report["A_f"][0][0] == pytest.approx(-8.915, abs=5e-4)
    assert report["Q"]["D"][0][0] == pytest.approx(hand.damping_nmms_per_rad / RHO, rel=1e-12)
    assert report["eq36_printed_D"] == pytest.approx(122222.2, abs=0.1)
    assert report["eq36_corrected_D"] == pytest.approx(1833.333, abs=1e-3)
    assert report["relative_degrees"] == [1]
    np.testing.assert_allclose(report["H_xihat_xi"]["num"], [1 / RHO], rtol=1e-9)
    np.testing.assert_allclose(report["H_xihat_xi"]["den"], [1.0, 1 / RHO], rtol=1e-9)
    assert report["loop_gain_hinf"] == pytest.approx(1.0, abs=1e-9)


def test_printed_eq36_dc_gain_is_computed(report: dict) -> None:
    # Independent: Q_printed(0) Sigma_bar_f(0) with Q_printed = C36 / (s + 1/rho) + 2cr^2/rho^2.
    hand = HandModel()
    F = report["F_eps"][0][0]
    a_f = hand.a + hand.b * F
    c36 = (hand.spring_nmm_per_rad - F) / RHO - hand.damping_nmms_per_rad / RHO**2
    q0 = c36 * RHO + hand.damping_nmms_per_rad / RHO**2
    expected = q0 * hand.b / -a_f
    assert report["eq36_printed_dc_gain"] == pytest.approx(expected, rel=1e-9)
    assert 491.0 < report["eq36_printed_dc_gain"] < 493.0
    assert report["eq36_C"] == pytest.approx(c36, rel=1e-12)
    note = report["eq36_note"]
    assert "typo" in note and "492.0" in note and "1833.33" in note


def test_stability_section(report: dict) -> None:
    eig = np.array([complex(re, im) for re, im in report["eigenvalues_Ae"]])
    assert eig.size == 5
    assert report["stable"] is True
    assert report["asymptotically_stable"] is False
    assert report["integrator_modes"] == 1
    assert np.sum(np.abs(eig) < 1e-9) == 1
    assert np.all(eig[np.abs(eig) >= 1e-9].real < -8.0)
    eig11 = sorted(re for re, _ in report["eigenvalues_Ae11"])
    assert eig11 == pytest.approx([report["A_f"][0][0], 0.0], abs=1e-9)
    assert all(c["stable"] for c in report["contact_stability"])


def test_bode_block(report: dict) -> None:
    bode = report["bode"]
    omega = np.array(bode["frequency_rad_s"])
    assert omega.size == 100
    assert omega[0] == pytest.approx(0.1) and omega[-1] == pytest.approx(1e4)
    np.testing.assert_allclose(
        bode["magnitude_db"], -10 * np.log10(1 + (RHO * omega) ** 2), atol=1e-9
    )
    np.testing.assert_allclose(bode["phase_deg"], -np.degrees(np.arctan(RHO * omega)), atol=1e-7)


def test_estimation_bias_with_mismatch(mismatched: dict) -> None:
    bias = mismatched["estimation_bias"]
    assert abs(bias["dc_gain_minus_1"]) < 1e-9
    hand = HandModel()
    # xi_hat - xi = 2 r^2 (k_model - k_true) theta.
    expected = 2 * hand.r_mm**2 * (hand.k_n_per_mm - 1.3 * hand.k_n_per_mm)
    assert bias["steady_state_bias_per_output"] == pytest.approx(expected, rel=1e-9)
    assert "-1.8" in bias["text"]
    true_plant = mismatched["true_plant"]
    assert true_plant["fig1_stable"] is True
    assert true_plant["fig2_free_stable"] is False
    assert true_plant["stable_contact_above_nmm_per_rad"] == pytest.approx(398.1, rel=1e-3)
    assert "magnitude_db_true_plant" in mismatched["bode"]
    _plain(mismatched)


def test_mimo_report() -> None:
    A = np.array([[-1.0, 0.0, 0.0], [0.0, -2.0, 1.0], [0.5, 0.0, -3.0]])
    B = np.array([[1.0, 0.0], [0.0, 0.0], [0.0, 1.0]])
    C = np.array([[1.0, 1.0, 0.0], [0.0, 1.0, 0.0]])
    report: dict[str, Any] = design_report(design_imc(A, B, C, epsilon=0.05, rho=0.02))
    _plain(report)
    assert report["relative_degrees"] == [1, 2]
    assert report["eq36_printed_D"] is None
    assert report["stable"] is True and report["integrator_modes"] == 2
    # H_xihat_xi = Q Sigma_bar_f is not diagonal for a coupled plant, but it is I at DC.
    num, den = report["H_xihat_xi"]["num"], report["H_xihat_xi"]["den"]
    dc = np.array([[num[i][j][-1] / den[i][j][-1] for j in range(2)] for i in range(2)])
    np.testing.assert_allclose(dc, np.eye(2), atol=1e-9)
    assert len(report["bode"]["magnitude_db"]) == 2
    text = format_report(report)
    assert "not applicable" in text


def test_format_report(report: dict, mismatched: dict) -> None:
    text = format_report(report)
    for needle in ("-239.171", "122222.2", "1833.33", "492.0", "typo", "stable", "1.000000"):
        assert needle in text, needle
    text = format_report(mismatched)
    assert "mismatched true plant" in text and "UNSTABLE" in text


@pytest.mark.parametrize("rho", [1e-3, 1e-4, 1e-6])
def test_a_fast_inverse_filter_is_still_reported_stable(rho: float) -> None:
    # Regression: A_e's blocks scale like 1/rho^2, and the unbalanced rank test counted a
    # genuine small singular value as zero, so rho <= 1e-3 s was reported "not semisimple".
    # Independent check: python-control's poles of the Fig. 2 loop with xi as an input.
    design = hand_design(rho=rho)
    report = design_report(design)
    poles = np.sort_complex(np.asarray(fig2_closed_loop(design).poles()))
    scale = float(np.max(np.abs(poles)))
    at_zero = np.abs(poles) <= 1e-8 * scale
    assert int(at_zero.sum()) == 1  # the IMC integrator
    assert np.all(poles[~at_zero].real < 0.0)
    assert report["stable"] is True
    assert report["integrator_modes"] == 1


def test_report_numerics_failing_is_a_design_error(monkeypatch: pytest.MonkeyPatch) -> None:
    import controller.design.report as report_module
    from controller.design import DesignError

    def fail(*_args: object, **_kwargs: object) -> object:
        raise np.linalg.LinAlgError("Array must not contain infs or NaNs")

    monkeypatch.setattr(report_module, "augmented_system", fail)
    with pytest.raises(DesignError, match=r"^epsilon 0.00408, rho 0.015 s: .*ill-conditioned"):
        design_report(hand_design())
