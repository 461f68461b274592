"""Named scenarios for ``myohand simulate --preset NAME``."""

from __future__ import annotations

from typing import Any

from controller.sim.scenario import Scenario

PRESETS: dict[str, dict[str, Any]] = {
    # The paper's Fig. 6: a sponge grasped while the operator's EMG is "gained" then "lost".
    # Each segment is held >= 2 s so the true grip settles to the target (1 % in ~1 s).
    "paper-grasp": {
        "name": "paper-grasp",
        "duration_s": 10.0,
        "rate_hz": 1000,
        "object": {
            "kind": "sponge",
            "contact_rad": 0.35,
            "stiffness_nmm_per_rad": 300.0,
            "damping_nmms_per_rad": 0.2,
        },
        "emg": {"kind": "steps", "steps": [[0.0, 0.0], [2.0, 0.6], [5.0, 1.0], [8.0, 0.2]]},
        "controller": {"epsilon": 0.00408, "rho": 0.015},
        "setpoint": {"gain_nmm": -50.0, "offset_nmm": -100.0},
    },
}


def preset(name: str) -> Scenario:
    """The named preset as a validated :class:`Scenario`.

    Raises
    ------
    KeyError
        Unknown name (the message lists the known ones).
    """
    try:
        doc = PRESETS[name]
    except KeyError:
        raise KeyError(f"unknown preset {name!r}; known: {', '.join(sorted(PRESETS))}") from None
    return Scenario.model_validate(doc)
