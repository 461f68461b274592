"""Identification of the hand's model on the hand, and the trust in the estimate.

Pure (no loop, no server): :mod:`.excitation` (the bounded calibration excitation and its
per-tick run), :mod:`.fit` (least squares for spring, damping, Coulomb friction),
:mod:`.session` (one calibration: run, fit, plot, belief), :mod:`.trust` (the bias band, the
stability margin and the trust verdict). The method: docs/identification.md.
"""

from controller.identify.excitation import ExcitationParams, ExcitationRun
from controller.identify.fit import FitResult, fit_plant, simulate_angle
from controller.identify.session import IdentificationSession
from controller.identify.trust import ModelBelief, TrustRules, assess, band, critical_damping_ratio

__all__ = [
    "ExcitationParams",
    "ExcitationRun",
    "FitResult",
    "IdentificationSession",
    "ModelBelief",
    "TrustRules",
    "assess",
    "band",
    "critical_damping_ratio",
    "fit_plant",
    "simulate_angle",
]
