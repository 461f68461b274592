"""The console's hand model: calibration on the hand (identify, apply) and the estimate's trust.

:class:`ModelService` belongs to a :class:`~controller.runtime.console.Console` (it runs next
to the loop, in the control process by default) and answers the port's ``start_identification``,
``identification``, ``cancel_identification``, ``apply_identification`` and ``trust``:

- a calibration is an :class:`~controller.identify.ExcitationRun` posted to the loop
  (``Excite``): the loop drives its torque through the safety supervisor (torque bounds, joint
  tapers, e-stop, watchdog) and ends it on a trip, a cancel or the angle leaving the window,
  then restarts the controller bumplessly;
- the fit runs here, off the control thread, once the run is done;
- *apply* designs the controller for the identified :class:`HandModel` (``build_controller``
  checks stability as for any re-design, and refuses with the reason) and swaps it in
  bumplessly; later re-designs keep that model;
- *trust* (:func:`controller.identify.assess`) reads the newest samples of the ring.
"""

from __future__ import annotations

import dataclasses
import logging
import math
from typing import TYPE_CHECKING, Any

import numpy as np

from controller.identify import (
    ExcitationParams,
    ExcitationRun,
    IdentificationSession,
    ModelBelief,
    assess,
)
from controller.jsonsafe import json_safe
from controller.plant.hand import HandModel
from controller.runtime.mailbox import Excite, StopExcitation, SwapController

if TYPE_CHECKING:
    from controller.runtime.console import Console

logger = logging.getLogger(__name__)

SPEED_WINDOW = 41
"""Samples (ticks) over which the speed for the band is a least-squares slope."""


class ModelService:
    """Calibration and trust for one console (see the module docstring)."""

    def __init__(self, console: Console) -> None:
        self._console = console
        self.model = HandModel()
        """The model the controller in use was designed for."""
        self.session: IdentificationSession | None = None
        self._identified: IdentificationSession | None = None
        """The last calibration that identified the hand (a later failed one keeps it)."""

    # ------------------------------------------------------------------ calibration
    def start(self, confirm_free: bool = False, duration_s: float | None = None) -> dict[str, Any]:
        """Start a calibration run; the operator confirms the hand holds no object.

        Raises ``ValueError`` with the reason (not confirmed, an object in the simulated hand,
        tripped, onboard mode, a run already going, a bad duration).
        """
        console = self._console
        if confirm_free is not True:
            raise ValueError(
                "confirm that the hand is free (no object between the fingers): confirm_free"
            )
        if console.simulated and console.plant.contact.kind != "none":
            raise ValueError(
                f"the simulated hand holds a {console.plant.contact.kind} object: take it out "
                "first (PUT /api/object with kind none)"
            )
        if self.running:
            raise ValueError("a calibration is already running")
        params = (
            ExcitationParams() if duration_s is None else ExcitationParams(duration_s=duration_s)
        )
        limits = console.supervisor.limits
        run = ExcitationRun(
            params,
            console.config.dt_s,
            self.model.spring_nmm_per_rad,
            self.model.damping_nmms_per_rad,
            limits.theta_min_rad,
            limits.theta_max_rad,
            limits.torque_limit_nmm,
        )
        session = IdentificationSession(run, self.model, real_time=not console.simulated)
        console._post(Excite(run=run), wait=True)
        if self.session is not None and self.session.state == "done":
            self._identified = self.session
        self.session = session
        return session.status(plot=False)

    @property
    def running(self) -> bool:
        return self.session is not None and self.session.state == "running"

    def status(self) -> dict[str, Any]:
        """The last calibration (``state`` ``none`` before any), with the fit and its plot."""
        if self.session is None:
            return {"state": "none", "progress": 0.0}
        return self.session.status()

    def cancel(self) -> dict[str, Any]:
        """End the running calibration now (no-op when none runs)."""
        if self.running:
            self._console._post(StopExcitation(reason="cancelled by the operator"), wait=True)
        return self.status()

    def apply(self, wait: bool = True) -> dict[str, Any]:
        """Re-design the controller for the identified model and swap it in bumplessly.

        Raises ``ValueError`` without a finished identification, ``DesignError`` with the
        reason if the design for the identified model is refused (the loop keeps its own).
        """
        from controller.runtime.console import build_controller

        session = self.session
        if session is None or session.state != "done":
            state = "none" if session is None else session.state
            raise ValueError(f"no identified model to apply (the last calibration is {state})")
        model = session.identified_model()
        console = self._console
        design = console.loop.active.design
        active, report = build_controller(design.epsilon, design.rho, console.config.dt_s, model)
        console._post(SwapController(active=active), wait)
        console._report = report
        self.model = model
        session.applied = True
        return json_safe({"model": self.model_info(), "design": report})

    def model_info(self) -> dict[str, Any]:
        """The model in use (``HandModel`` fields, ``2kr^2`` and ``2cr^2``) and its source."""
        m = self.model
        return {
            **dataclasses.asdict(m),
            "spring_nmm_per_rad": m.spring_nmm_per_rad,
            "damping_nmms_per_rad": m.damping_nmms_per_rad,
            "source": "identified" if m != HandModel() else "nominal",
        }

    # ------------------------------------------------------------------ trust
    def belief(self) -> ModelBelief:
        """The belief about the true hand: the last identification, else the assumed one."""
        for session in (self.session, self._identified):
            if session is not None and session.state == "done":
                belief = session.belief(self.model)
                if belief is not None:
                    return belief
        return ModelBelief.assumed(self.model)

    def trust(self) -> dict[str, Any]:
        """The trust verdict and the bias band at the newest sample (``level`` ``unknown``
        before the first tick)."""
        console = self._console
        ring = console.ring
        head = ring.next_seq
        if head == 0:
            return {"level": "unknown", "reason": "no sample yet", "reasons": []}
        _, cols, _ = ring.read_since(max(0, head - SPEED_WINDOW))
        theta = cols["theta_rad"]
        theta_dot = _slope(cols["t_s"], theta)
        xi_rate = _slope(cols["t_s"], cols["xi_hat_nmm"])
        design = console.loop.active.design
        out = assess(
            self.belief(),
            self.model,
            epsilon=design.epsilon,
            rho=design.rho,
            theta_rad=float(theta[-1]),
            theta_dot_rad_s=theta_dot,
            xi_hat_nmm=float(cols["xi_hat_nmm"][-1]),
            alpha_nmm=float(cols["alpha_nmm"][-1]),
            xi_hat_rate_nmm_s=xi_rate,
        )
        out["t_s"] = float(cols["t_s"][-1])
        out["theta_dot_rad_s"] = theta_dot
        out["calibrating"] = self.running
        if self.running:
            out["reason"] = "calibrating (the controller is off the hand); " + out["reason"]
        return dict(json_safe(out))


def _slope(t: np.ndarray, y: np.ndarray) -> float:
    ok = np.isfinite(t) & np.isfinite(y)
    if np.count_nonzero(ok) < 3:
        return 0.0
    t, y = t[ok], y[ok]
    tc = t - t.mean()
    den = float(tc @ tc)
    slope = float(tc @ (y - y.mean()) / den) if den > 0 else 0.0
    return slope if math.isfinite(slope) else 0.0
