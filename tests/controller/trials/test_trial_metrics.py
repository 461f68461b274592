"""Trial metrics on synthetic signals with known answers."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy import signal

from controller.trials.metrics import (
    Segment,
    format_metrics,
    protocol_segments,
    segment_metrics,
    segments_from_alpha,
    segments_from_steps,
    settling_time,
    trial_metrics,
)

DT = 1e-3


def _cols(t: np.ndarray, alpha: np.ndarray, xi_true: np.ndarray, xi_hat: np.ndarray) -> dict:
    n = len(t)
    return {
        "t_s": t,
        "emg": np.zeros(n),
        "alpha_nmm": alpha,
        "xi_hat_nmm": xi_hat,
        "xi_true_nmm": xi_true,
        "theta_rad": np.zeros(n),
        "torque_nmm": np.zeros(n),
        "feedback_level": np.zeros(n),
    }


def _first_order_trial(tau_s: float, offset_nmm: float = 0.0, bias_nmm: float = 0.0) -> dict:
    """Grip 0 -> 150 N·mm at t = 1 s with time constant tau; 150 -> 100 at t = 4 s."""
    t = np.arange(0, 7.0, DT)
    target = np.where(t < 1.0, 0.0, np.where(t < 4.0, 150.0, 100.0))
    grip = np.zeros_like(t)
    on = (t >= 1.0) & (t < 4.0)
    grip[on] = 150.0 * (1 - np.exp(-(t[on] - 1.0) / tau_s))
    g4 = 150.0 * (1 - math.exp(-3.0 / tau_s))
    late = t >= 4.0
    grip[late] = 100.0 + (g4 - 100.0) * np.exp(-(t[late] - 4.0) / tau_s)
    grip = grip + offset_nmm * (t >= 1.0)
    xi_true = -grip
    return _cols(t, -target, xi_true, xi_true + bias_nmm)


def test_first_order_settles_in_tau_ln20_without_overshoot() -> None:
    tau = 0.2
    cols = _first_order_trial(tau, offset_nmm=1.5, bias_nmm=-2.0)
    segs = segments_from_steps([[0, 0.0], [1.0, 1.0], [4.0, 0.0]], 7.0)
    m = trial_metrics(cols, segs)
    s1, s2 = m["segments"][1], m["segments"][2]
    expected = tau * math.log(20.0)  # |e| = |step| exp(-t/tau) < 5 % |step|
    assert s1["settling_time_s"] == pytest.approx(expected, abs=1.5 * DT)
    assert s2["settling_time_s"] == pytest.approx(expected, abs=1.5 * DT)
    # The settled mean sits a hair below the asymptote (exp(-12) of the step): ~0 %.
    assert s1["overshoot_pct"] == pytest.approx(0.0, abs=1e-3)
    assert s1["target_grip_nmm"] == pytest.approx(150.0)
    assert s1["steady_state_error_nmm"] == pytest.approx(1.5, abs=1e-3)
    # xi_hat = xi_true - 2  ->  estimation error xi_hat - xi_true = -2, grip estimate +2.
    assert s1["estimation_error_nmm"] == pytest.approx(-2.0)
    assert s1["settled_grip_est_nmm"] == pytest.approx(s1["settled_grip_true_nmm"] + 2.0)
    assert s1["grip_std_nmm"] == pytest.approx(0.0, abs=1e-3)
    assert s1["error_source"] == "true"
    assert s2["step_nmm"] == pytest.approx(-50.0 + 1.5 - 1.5, abs=0.01)
    summary = m["summary"]
    assert summary["worst_settling_time_s"] == pytest.approx(expected, abs=1.5 * DT)
    assert summary["max_abs_estimation_error_nmm"] == pytest.approx(2.0)
    assert summary["max_abs_steady_state_error_nmm"] == pytest.approx(1.5, abs=1e-3)
    assert summary["unsettled_segments"] == 0
    # The first segment has no step: nothing to settle, no overshoot.
    assert m["segments"][0]["settling_time_s"] is None
    assert m["segments"][0]["overshoot_pct"] is None


def test_second_order_overshoot_matches_the_analytic_value() -> None:
    zeta, wn = 0.4, 20.0
    t = np.arange(0, 3.0, DT)
    _, y = signal.step(([wn**2], [1, 2 * zeta * wn, wn**2]), T=t)
    grip = 80.0 * y
    cols = _cols(t, np.full_like(t, -80.0), -grip, -grip)
    m = segment_metrics(cols, Segment(0, 0.0, 3.0, 1.0))
    assert m is not None
    analytic = 100.0 * math.exp(-zeta * math.pi / math.sqrt(1 - zeta**2))
    assert m.overshoot_pct == pytest.approx(analytic, rel=2e-3)
    # The envelope bound exp(-zeta wn t)/sqrt(1-zeta^2) = 5 % gives an upper bound.
    bound = -math.log(0.05 * math.sqrt(1 - zeta**2)) / (zeta * wn)
    assert m.settling_time_s is not None and 0.5 * bound < m.settling_time_s <= bound


def test_hardware_uses_the_estimate_and_says_so() -> None:
    cols = _first_order_trial(0.1)
    cols["xi_true_nmm"] = np.full_like(cols["t_s"], math.nan)
    m = trial_metrics(cols, segments_from_steps([[0, 0.0], [1.0, 1.0]], 4.0))
    seg = m["segments"][1]
    assert seg["error_source"] == "estimate"
    assert seg["estimation_error_nmm"] is None and seg["settled_grip_true_nmm"] is None
    assert seg["settling_time_s"] == pytest.approx(0.1 * math.log(20), abs=1.5 * DT)
    assert m["summary"]["error_source"] == "estimate"
    assert m["summary"]["max_abs_estimation_error_nmm"] is None


def test_a_response_still_moving_at_the_end_is_unsettled() -> None:
    t = np.arange(0, 1.0, DT)
    grip = 100.0 * t + 20.0 * np.sin(40 * t) * (t > 0.8)
    cols = _cols(t, np.full_like(t, -100.0), -grip, -grip)
    m = segment_metrics(cols, Segment(0, 0.0, 1.0))
    assert m is not None and m.settled is False and m.settling_time_s is None
    assert trial_metrics(cols, [Segment(0, 0.0, 1.0)])["summary"]["unsettled_segments"] == 1


def test_variability_is_the_std_over_the_last_fifth() -> None:
    t = np.arange(0, 2.0, DT)
    rng = np.random.default_rng(1)
    noise = rng.normal(scale=3.0, size=t.size)
    grip = 50.0 + noise
    cols = _cols(t, np.full_like(t, -50.0), -grip, -grip)
    m = segment_metrics(cols, Segment(0, 0.0, 2.0))
    assert m is not None
    assert m.grip_std_nmm == pytest.approx(float(np.std(noise[t >= 1.6])))
    assert m.n_samples == t.size


def test_segments_from_steps_and_from_alpha() -> None:
    segs = segments_from_steps([[2.0, 0.6], [0.5, 0.2], [9.0, 1.0]], 5.0)
    assert [(s.t_start_s, s.t_end_s, s.emg) for s in segs] == [
        (0.0, 0.5, 0.0),
        (0.5, 2.0, 0.2),
        (2.0, 5.0, 0.6),
    ]
    t = np.arange(0, 3.0, DT)
    alpha = np.where(t < 1.0, -100.0, np.where(t < 1.2, -110.0, -130.0))
    found = segments_from_alpha(t, alpha, min_duration_s=0.5)
    assert [(round(s.t_start_s, 6), round(s.t_end_s, 6)) for s in found] == [
        (0.0, 1.0),
        (1.2, 3.0),
    ]
    cols = _cols(t, alpha, -alpha, -alpha)
    assert len(protocol_segments({"kind": "recording"}, cols)) == 2
    doc = {"duration_s": 3.0, "emg": {"kind": "steps", "steps": [[0, 0], [1, 1]]}}
    assert len(protocol_segments(doc, cols)) == 2


def test_segments_without_samples_are_left_out_and_the_table_prints() -> None:
    cols = _first_order_trial(0.1)
    m = trial_metrics(cols, segments_from_steps([[0, 0.0], [1.0, 1.0], [50.0, 0.0]], 60.0))
    assert len(m["segments"]) == 2
    text = format_metrics(m)
    assert "settle_s" in text and "worst_settling_time_s" in text
    assert settling_time(np.arange(3.0), np.zeros(3), 0.0, 1.0) == 0.0
