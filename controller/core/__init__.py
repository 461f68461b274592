"""The hot path: discrete IMC step, set-point map (eq. 37), bio-feedback map, EMG processing.

Pure functions of (state, input) on small float64 arrays, numba-jitted; no I/O, threads,
clocks or logging.
"""

from controller.core.feedback import FeedbackMap, FeedbackParams, feedback_step
from controller.core.imc import (
    DiscreteForceController,
    ImcController,
    discretise_force_controller,
    discretise_tracking_controller,
    imc_step,
    imc_step_vector,
)
from controller.core.setpoint import SetpointMap, SetpointParams, setpoint_step

__all__ = [
    "DiscreteForceController",
    "FeedbackMap",
    "FeedbackParams",
    "ImcController",
    "SetpointMap",
    "SetpointParams",
    "discretise_force_controller",
    "discretise_tracking_controller",
    "feedback_step",
    "imc_step",
    "imc_step_vector",
    "setpoint_step",
]
