"""The estimate's trust over a recorded trial (the ``trust`` block of the trial metrics).

The belief about the true hand is the one the console had when the trial started (its
snapshot's ``model_belief``, the model in use ``hand_model`` and the design); a fast
(simulated) trial has no console, so its belief is the assumed one of the nominal model
(``ModelBelief.assumed``). Per sample: the band of :func:`controller.identify.trust.band`
(``theta'`` from a Savitzky-Golay derivative), the bias fraction of the target; with the
simulator's true reflection, the fraction of samples whose true grip lies in the band (how
honest the band was). The verdict is :func:`~controller.identify.trust.assess` at the sample
at the 95th percentile of the bias fraction.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
from numpy.typing import NDArray

from controller.identify.fit import smooth_derivative
from controller.identify.trust import STILL_SPEED_RAD_S, ModelBelief, TrustRules, assess
from controller.jsonsafe import json_safe
from controller.plant.hand import HandModel

DERIVATIVE_WINDOW_S = 0.051


def _belief(snapshot: Mapping[str, Any]) -> tuple[ModelBelief, HandModel]:
    model_doc = snapshot.get("hand_model") if isinstance(snapshot, Mapping) else None
    model = HandModel()
    if isinstance(model_doc, Mapping):
        try:
            model = HandModel(
                float(model_doc["k_n_per_mm"]),
                float(model_doc["r_mm"]),
                float(model_doc["c_ns_per_mm"]),
            )
        except (KeyError, TypeError, ValueError):
            model = HandModel()
    doc = snapshot.get("model_belief") if isinstance(snapshot, Mapping) else None
    if isinstance(doc, Mapping):
        try:
            return ModelBelief(
                **{k: doc[k] for k in ModelBelief.__dataclass_fields__ if k in doc}
            ), model
        except TypeError:
            pass
    return ModelBelief.assumed(model), model


def trial_trust(
    columns: Mapping[str, NDArray[np.float64]],
    snapshot: Mapping[str, Any],
    *,
    epsilon: float,
    rho: float,
    dt_s: float,
    rules: TrustRules | None = None,
) -> dict[str, Any]:
    """The ``trust`` block of a trial's metrics (JSON-safe); ``{}`` without samples."""
    rules = TrustRules() if rules is None else rules
    theta = np.asarray(columns["theta_rad"], dtype=float)
    if theta.size < 8:
        return {}
    belief, model = _belief(snapshot)
    xi_hat = np.asarray(columns["xi_hat_nmm"], dtype=float)
    alpha = np.asarray(columns["alpha_nmm"], dtype=float)
    window = max(5, round(DERIVATIVE_WINDOW_S / dt_s) | 1)
    if theta.size > window:
        _, speed = smooth_derivative(theta, dt_s, window)
    else:
        speed = np.gradient(theta, dt_s)
    still = np.abs(speed) < STILL_SPEED_RAD_S
    bias = (model.spring_nmm_per_rad - belief.spring_nmm_per_rad) * theta + (
        model.damping_nmms_per_rad - belief.damping_nmms_per_rad
    ) * speed
    bias = bias - np.where(still, 0.0, np.sign(speed) * belief.coulomb_nmm)
    half = 2.0 * (belief.spring_se * np.abs(theta) + belief.damping_se * np.abs(speed))
    half = half + np.where(still, belief.coulomb_nmm, 2.0 * belief.coulomb_se)
    if xi_hat.size > window:
        _, xi_rate = smooth_derivative(xi_hat, dt_s, window)
    else:
        xi_rate = np.gradient(xi_hat, dt_s)
    half = half + rho * np.abs(xi_rate)
    target = np.maximum(np.abs(alpha), rules.reference_grip_nmm)
    fraction = (np.abs(bias) + half) / target
    # The verdict at the 95th-percentile moment: a fast approach to the object moves the
    # band for a few ms; a trial is judged by what holds for nearly all of it.
    p95 = float(np.nanpercentile(fraction, 95))
    worst = int(np.nanargmin(np.abs(fraction - p95)))
    verdict = assess(
        belief,
        model,
        epsilon=epsilon,
        rho=rho,
        theta_rad=float(theta[worst]),
        theta_dot_rad_s=float(speed[worst]),
        xi_hat_nmm=float(xi_hat[worst]),
        alpha_nmm=float(alpha[worst]),
        xi_hat_rate_nmm_s=float(xi_rate[worst]),
        rules=rules,
    )
    out: dict[str, Any] = {
        "level": verdict["level"],
        "reason": verdict["reason"],
        "source": belief.source,
        "max_bias_nmm": float(np.nanmax(np.abs(bias))),
        "max_bias_fraction": float(np.nanmax(fraction)),
        "p95_bias_fraction": p95,
        "mean_band_halfwidth_nmm": float(np.nanmean(half)),
        "fraction_bias_degraded": float(np.mean(fraction > rules.bias_degraded)),
        "fraction_bias_untrusted": float(np.mean(fraction > rules.bias_untrusted)),
        "damping_ratio": verdict["damping_ratio"],
        "critical_damping_ratio": verdict["critical_damping_ratio"],
        "band_coverage": None,
    }
    xi_true = np.asarray(columns.get("xi_true_nmm", np.full(theta.size, np.nan)), dtype=float)
    known = np.isfinite(xi_true)
    if known.any():
        grip_true, grip = -xi_true[known], -xi_hat[known]
        lo = grip + bias[known] - half[known]
        hi = grip + bias[known] + half[known]
        out["band_coverage"] = float(np.mean((grip_true >= lo - 0.5) & (grip_true <= hi + 0.5)))
    return dict(json_safe(out))


def trust_metrics(
    columns: Mapping[str, NDArray[np.float64]],
    snapshot: Mapping[str, Any] | None,
    document: Mapping[str, Any],
) -> dict[str, Any]:
    """:func:`trial_trust` with the design and rate of the trial: the console's snapshot
    when there is one (a live trial), else the trial document's (a fast trial)."""
    snap = snapshot if isinstance(snapshot, Mapping) else {}
    design, ctl = snap.get("design"), document.get("controller")
    source: Mapping[str, Any] = (
        design if isinstance(design, Mapping) else ctl if isinstance(ctl, Mapping) else {}
    )
    epsilon = float(source.get("epsilon", 0.00408))
    rho = float(source.get("rho", 0.015))
    rate = float(snap.get("rate_hz") or document.get("rate_hz") or 1000.0)
    return trial_trust(columns, snap, epsilon=epsilon, rho=rho, dt_s=1.0 / rate)
