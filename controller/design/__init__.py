"""Offline IMC design (the paper's eqs 2-36); see docs/architecture.md.

Modules: ``lqr`` (eqs 3-5), ``inverse`` (eq. 6, relative degrees, zeros), ``minreal``
(slycot-free minimal realisations), ``imc`` (validation and assembly), ``structures``
(Fig. 1 / Fig. 2 closed loops), ``augmented`` (eqs 12-29), ``transfer`` (eqs 7, 23, 30),
``stability``, ``report`` (the design report).
"""

from controller.design.augmented import AugmentedSystem, augmented_system
from controller.design.imc import (
    approximate_inverse,
    design_imc,
    hand_design,
    lqr_gain,
    relative_degrees,
)
from controller.design.report import design_report, format_report
from controller.design.structures import fig1_closed_loop, fig2_closed_loop, with_contact
from controller.design.transfer import H_xihat_xi, H_y_xi, H_yr, loop_gain, loop_gain_hinf
from controller.design.types import DesignError, ImcDesign, StateSpaceMatrices

__all__ = [
    "AugmentedSystem",
    "DesignError",
    "H_xihat_xi",
    "H_y_xi",
    "H_yr",
    "ImcDesign",
    "StateSpaceMatrices",
    "approximate_inverse",
    "augmented_system",
    "design_imc",
    "design_report",
    "fig1_closed_loop",
    "fig2_closed_loop",
    "format_report",
    "hand_design",
    "loop_gain",
    "loop_gain_hinf",
    "lqr_gain",
    "relative_degrees",
    "with_contact",
]
