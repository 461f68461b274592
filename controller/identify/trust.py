"""How far to trust the estimate: the bias band around ``-xi_hat`` and the trust verdict.

With the model's ``K_m = 2kr^2``, ``D_m = 2cr^2`` and the hand's true ``K``, ``D``, ``f_c``,
in any motion ``xi = D theta' + K theta + f_c sign(theta') - tau`` while the estimate reads the
model's ``xi_hat = D_m theta' + K_m theta - tau`` (low-passed by ``H_xihat_xi``), so

    true grip - shown grip = (-xi) - (-xi_hat)
                           = (K_m - K) theta + (D_m - D) theta' - f_c sign(theta')

The *band* is that bias at the current angle and speed, plus twice the standard errors of the
belief (``2 (se_K |theta| + se_D |theta'|)``, and the whole ``f_c`` when the finger is still:
a stuck finger's friction is anything within ``±f_c``), plus the estimator's lag
``rho |xi_hat'|`` while the grip changes (:func:`band`).

The belief (:class:`ModelBelief`) comes from an identification, or when there is none it is
the model itself with the assumed uncertainty :data:`ASSUMED_SPRING_SD` and
:data:`ASSUMED_DAMPING_SD` (relative standard deviations of a hand never calibrated).

The verdict (:func:`assess`) is ``good``, ``degraded`` or ``do-not-trust`` with every reason
that applies (:class:`TrustRules` holds the thresholds):

- **bias**: ``|bias| + band`` above ``bias_degraded`` (``bias_untrusted``) of the target
  ``max(|alpha|, reference_grip_nmm)``;
- **damping**: the Fig. 2 loop in free motion is unstable when the true damping ratio
  ``D / D_m`` is below the critical one (:func:`critical_damping_ratio`, 0.87 for the paper's
  design and hand, computed by bisection on the eigenvalues); ``do-not-trust`` when the
  estimated ratio is at or below it, ``degraded`` when its lower 2-sigma bound is within
  ``damping_margin`` of it;
- **free-motion residual**: the RMS of the estimate in free motion (the true reflection is 0
  there, so it reads model error directly) above ``residual_degraded`` (``residual_untrusted``)
  of ``reference_grip_nmm``;
- **not identified**: with the assumed belief the verdict is at best ``degraded``.
"""

from __future__ import annotations

import functools
import math
from dataclasses import asdict, dataclass
from typing import Any

from controller.design import hand_design
from controller.design.stability import classify
from controller.design.structures import fig2_closed_loop
from controller.plant.hand import HandModel

ASSUMED_SPRING_SD = 0.15
"""Relative standard deviation of the spring of a hand never identified (tendon springs vary
by lot and wear; ±30 % at 2 sigma)."""
ASSUMED_DAMPING_SD = 0.10
"""Relative standard deviation of the damping of a hand never identified."""
STILL_SPEED_RAD_S = 0.02
"""Below this speed the finger counts as still (friction anywhere within ``±f_c``)."""

LEVELS = ("good", "degraded", "do-not-trust")
NOMINAL = HandModel()
"""The paper's hand (the model when none is identified)."""


@dataclass(frozen=True)
class TrustRules:
    """Thresholds of the trust verdict (fractions of the target or of ``reference_grip_nmm``)."""

    bias_degraded: float = 0.10
    bias_untrusted: float = 0.25
    damping_margin: float = 0.05
    residual_degraded: float = 0.05
    residual_untrusted: float = 0.15
    reference_grip_nmm: float = 100.0


@dataclass(frozen=True)
class ModelBelief:
    """What is believed about the true hand: ``K``, ``D``, ``f_c`` and standard errors."""

    spring_nmm_per_rad: float
    damping_nmms_per_rad: float
    coulomb_nmm: float
    spring_se: float
    damping_se: float
    coulomb_se: float
    source: str  # "identified" | "assumed"
    free_residual_rms_nmm: float | None = None
    """RMS of ``xi_hat`` in free motion with the model in use (None: never measured)."""

    @staticmethod
    def assumed(model: HandModel) -> ModelBelief:
        k, d = model.spring_nmm_per_rad, model.damping_nmms_per_rad
        return ModelBelief(k, d, 0.0, ASSUMED_SPRING_SD * k, ASSUMED_DAMPING_SD * d, 0.0, "assumed")

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


@functools.lru_cache(maxsize=64)
def critical_damping_ratio(
    epsilon: float, rho: float, model: HandModel = NOMINAL, spring_ratio: float = 1.0
) -> float:
    """The true-over-model damping ratio below which the free Fig. 2 loop is unstable.

    Bisection on ``D / D_m`` in [0.05, 1] with the true spring ``spring_ratio * K_m``, the
    verdict of :func:`controller.design.stability.classify` (one IMC integrator allowed).
    Returns 0.05 if the loop is stable down to it, 1.0 if it is unstable with the model's.
    """
    design = hand_design(epsilon=epsilon, rho=rho, hand=model)

    def stable(ratio: float) -> bool:
        true = HandModel(model.k_n_per_mm * spring_ratio, model.r_mm, model.c_ns_per_mm * ratio)
        A, B, C, _ = true.state_space()
        return classify(fig2_closed_loop(design, A, B, C).A, expected_integrators=1).stable

    lo, hi = 0.05, 1.0
    if stable(lo):
        return lo
    if not stable(hi):
        return hi
    for _ in range(40):
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if stable(mid) else (mid, hi)
    return hi


def band(
    belief: ModelBelief,
    model: HandModel,
    theta_rad: float,
    theta_dot_rad_s: float,
    xi_hat_rate_nmm_s: float = 0.0,
    lag_s: float = 0.0,
) -> tuple[float, float]:
    """``(bias, half_width)`` of the true grip relative to the shown grip ``-xi_hat``, N·mm.

    ``lag_s`` (the design's ``rho``) and the estimate's rate add the estimator's lag to the
    half-width: with ``H_xihat_xi = 1/(rho s + 1)``, ``xi - xi_hat = rho xi_hat'`` exactly
    for an exact model, so while the grip changes the band widens by ``rho |xi_hat'|``.
    """
    still = abs(theta_dot_rad_s) < STILL_SPEED_RAD_S
    bias = (model.spring_nmm_per_rad - belief.spring_nmm_per_rad) * theta_rad + (
        model.damping_nmms_per_rad - belief.damping_nmms_per_rad
    ) * theta_dot_rad_s
    if not still:
        bias -= math.copysign(belief.coulomb_nmm, theta_dot_rad_s)
    half = 2.0 * (belief.spring_se * abs(theta_rad) + belief.damping_se * abs(theta_dot_rad_s))
    half += belief.coulomb_nmm if still else 2.0 * belief.coulomb_se
    half += lag_s * abs(xi_hat_rate_nmm_s)
    return float(bias), float(half)


def assess(
    belief: ModelBelief,
    model: HandModel,
    *,
    epsilon: float,
    rho: float,
    theta_rad: float,
    theta_dot_rad_s: float,
    xi_hat_nmm: float,
    alpha_nmm: float,
    xi_hat_rate_nmm_s: float = 0.0,
    rules: TrustRules | None = None,
) -> dict[str, Any]:
    """The trust verdict and the band now (JSON-safe dict; see the module docstring)."""
    rules = TrustRules() if rules is None else rules
    bias, half = band(belief, model, theta_rad, theta_dot_rad_s, xi_hat_rate_nmm_s, rho)
    grip = -xi_hat_nmm
    target = max(abs(alpha_nmm), rules.reference_grip_nmm)
    worst = abs(bias) + half
    k_ratio = belief.spring_nmm_per_rad / model.spring_nmm_per_rad
    d_ratio = belief.damping_nmms_per_rad / model.damping_nmms_per_rad
    d_low = (belief.damping_nmms_per_rad - 2.0 * belief.damping_se) / model.damping_nmms_per_rad
    critical = critical_damping_ratio(float(epsilon), float(rho), model, round(k_ratio, 3))
    reasons: list[dict[str, str]] = []

    def add(level: str, code: str, text: str) -> None:
        reasons.append({"level": level, "code": code, "text": text})

    pct = 100.0 * worst / target
    if worst > rules.bias_untrusted * target:
        add("do-not-trust", "bias", f"bias up to {worst:.1f} N·mm is {pct:.0f} % of the target")
    elif worst > rules.bias_degraded * target:
        add("degraded", "bias", f"bias up to {worst:.1f} N·mm is {pct:.0f} % of the target")
    if d_ratio <= critical:
        add(
            "do-not-trust",
            "damping",
            f"true damping {d_ratio:.2f} of the model's is at or below the stability limit "
            f"{critical:.2f}: the loop is unstable in free motion",
        )
    elif d_low <= critical + rules.damping_margin:
        add(
            "degraded",
            "damping",
            f"true damping {d_ratio:.2f} (2-sigma low {d_low:.2f}) of the model's is within "
            f"{rules.damping_margin:.2f} of the stability limit {critical:.2f}",
        )
    residual = belief.free_residual_rms_nmm
    if residual is not None:
        frac = residual / rules.reference_grip_nmm
        text = (
            f"free-motion residual {residual:.1f} N·mm RMS "
            f"({100 * frac:.0f} % of {rules.reference_grip_nmm:g} N·mm)"
        )
        if frac > rules.residual_untrusted:
            add("do-not-trust", "residual", text)
        elif frac > rules.residual_degraded:
            add("degraded", "residual", text)
    if belief.source != "identified":
        add(
            "degraded",
            "not_identified",
            f"the model is not identified on this hand (assumed ±{100 * ASSUMED_SPRING_SD:.0f} % "
            f"spring, ±{100 * ASSUMED_DAMPING_SD:.0f} % damping, 1 sigma)",
        )
    level = "good"
    for r in reasons:
        if LEVELS.index(r["level"]) > LEVELS.index(level):
            level = r["level"]
    return {
        "level": level,
        "reasons": reasons,
        "reason": "; ".join(r["text"] for r in reasons) if reasons else "model matches the hand",
        "source": belief.source,
        "grip_nmm": grip,
        "bias_nmm": bias,
        "band_halfwidth_nmm": half,
        "band_low_nmm": grip + bias - half,
        "band_high_nmm": grip + bias + half,
        "bias_fraction": worst / target,
        "spring_ratio": k_ratio,
        "damping_ratio": d_ratio,
        "damping_ratio_low": d_low,
        "critical_damping_ratio": critical,
        "free_residual_rms_nmm": residual,
        # The band's terms, so a client can draw it at every sample (the page does):
        # bias = spring_delta theta + damping_delta theta' - coulomb sign(theta') (moving).
        "spring_delta_nmm_per_rad": model.spring_nmm_per_rad - belief.spring_nmm_per_rad,
        "damping_delta_nmms_per_rad": model.damping_nmms_per_rad - belief.damping_nmms_per_rad,
        "coulomb_nmm": belief.coulomb_nmm,
        "spring_se": belief.spring_se,
        "damping_se": belief.damping_se,
        "coulomb_se": belief.coulomb_se,
        "still_speed_rad_s": STILL_SPEED_RAD_S,
        "lag_s": rho,
    }
