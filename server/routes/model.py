"""``/api/model``: the hand model identified on the hand, and the estimate's trust.

- ``POST /api/model/identify`` ``{"confirm_free": true, "duration_s": 10}``: start the
  calibration run (the hand must hold no object; the operator confirms it); 422 with the reason
  if refused (not confirmed, an object in the simulated hand, tripped, onboard mode, already
  running);
- ``GET /api/model/identification``: state, progress and, once done, the fit (``spring``,
  ``damping``, ``coulomb``, their standard errors, ``r2``, residual) and the plot series;
- ``DELETE /api/model/identification``: cancel the running calibration;
- ``POST /api/model/apply``: re-design for the identified model (stability checked; 422 with
  the reason if refused) and swap it in bumplessly;
- ``GET /api/model``: the model in use and the trust verdict now.

State changes pass the app's gate (token, lease, rate) like every other POST/DELETE.
The method and the trust rules: docs/identification.md.
"""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter
from pydantic import BaseModel, ConfigDict, Field, Strict

from controller.design.types import DesignError
from server.deps import ConsoleDep, jsonable, problem_responses, unprocessable

router = APIRouter(prefix="/api/model", tags=["model"], responses=problem_responses(503))


class IdentifyBody(BaseModel):
    """Start a calibration: ``confirm_free`` must be true (no object between the fingers)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    confirm_free: Annotated[bool, Strict()]
    duration_s: Annotated[float, Strict(), Field(ge=4.0, le=60.0, allow_inf_nan=False)] = 10.0


@router.get("", summary="The hand model in use and the estimate's trust")
def get_model(console: ConsoleDep) -> dict[str, Any]:
    """``{"model": {...}, "trust": {...}, "identification": {"state", "progress"}}``."""
    ident = console.identification()
    return jsonable(
        {
            "model": console.hand_model(),
            "trust": console.trust(),
            "identification": {"state": ident.get("state"), "progress": ident.get("progress")},
        }
    )


@router.post("/identify", summary="Start the calibration run", responses=problem_responses(422))
def identify(body: IdentifyBody, console: ConsoleDep) -> dict[str, Any]:
    """The hand is driven by a bounded excitation (within the torque limit and the joint
    range, through the safety supervisor) for ``duration_s``; poll the identification."""
    try:
        return jsonable(console.start_identification(body.confirm_free, body.duration_s))
    except ValueError as exc:
        raise unprocessable(str(exc)) from exc


@router.get("/identification", summary="The last calibration: progress, fit and plot")
def identification(console: ConsoleDep) -> dict[str, Any]:
    """``state`` is ``none``, ``running``, ``done``, ``failed`` or ``aborted`` (with ``reason``)."""
    return jsonable(console.identification())


@router.delete("/identification", summary="Cancel the running calibration")
def cancel(console: ConsoleDep) -> dict[str, Any]:
    """The excitation stops at the next tick; the controller restarts bumplessly."""
    return jsonable(console.cancel_identification())


@router.post(
    "/apply",
    summary="Re-design the controller for the identified model",
    responses=problem_responses(422),
)
def apply(console: ConsoleDep) -> dict[str, Any]:
    """``{"model": {...}, "design": {...}}``; 422 without an identification or if the design
    for the identified model is refused (the loop keeps its controller)."""
    try:
        return jsonable(console.apply_identification())
    except (ValueError, DesignError) as exc:
        raise unprocessable(str(exc)) from exc
