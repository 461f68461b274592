"""Trial snapshots: every parameter a trial ran with, stored beside its samples.

A fast trial's snapshot comes from its scenario (:func:`scenario_snapshot`); a live trial's
from the running console (:meth:`controller.trials.live.LiveLink.snapshot`), which uses the
helpers here for the design report and the parameter objects.
"""

from __future__ import annotations

import dataclasses
import logging
from typing import Any

import numpy as np

import controller
from controller.jsonsafe import json_safe

log = logging.getLogger(__name__)


def design_snapshot(design: Any) -> dict[str, Any]:
    """The design report of ``controller.design`` when it exists, else the design's matrices."""
    import controller.design as cd

    report_fn = getattr(cd, "design_report", None)
    if report_fn is not None:
        try:
            return dict(json_safe(report_fn(design)))
        except Exception:
            log.exception("design_report failed; storing the raw design")
    return {
        "epsilon": float(design.epsilon),
        "rho": float(design.rho),
        "F_eps": np.asarray(design.F_eps).tolist(),
        "A_f": np.asarray(design.A_f).tolist(),
        "Q": design.Q.as_lists(),
        "relative_degrees": list(design.relative_degrees),
    }


def scenario_snapshot(scenario: Any) -> dict[str, Any]:
    """Snapshot of a fast trial: software version, seed, hand, plant, object, design, maps."""
    from controller.design import hand_design
    from controller.plant.hand import HandModel

    design = hand_design(epsilon=scenario.controller.epsilon, rho=scenario.controller.rho)
    return json_safe(
        {
            "software_version": controller.__version__,
            "seed": scenario.seed,
            "hand_kind": "sim",
            "rate_hz": scenario.rate_hz,
            "model": dataclasses.asdict(HandModel()),
            "plant": dataclasses.asdict(scenario.plant_params()),
            "object": scenario.object.model_dump(),
            "controller": scenario.controller.model_dump(),
            "setpoint": scenario.setpoint.model_dump(),
            "feedback": scenario.feedback.model_dump(),
            "design": design_snapshot(design),
        }
    )


def params_snapshot(value: Any) -> Any:
    """A parameter object as a dict (a dataclass or a pydantic model), ``None`` as ``None``."""
    if value is None:
        return None
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return dataclasses.asdict(value)
    dump = getattr(value, "model_dump", None)
    return dump() if callable(dump) else repr(value)
