"""Operator commands: EMG level, release / grasp, e-stop / reset, simulated object and plant.

Every body is a pydantic model with ``extra="forbid"`` and finite, bounded numbers, so a bad
request gets a 422 naming the field and never reaches the control loop. A request that does
not apply to this console (a plant change on a serial hand, a level for a device EMG source)
gets a 409 with the reason. Who may send them is the gate's business (``server.security``).
"""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter, HTTPException, Response, status
from pydantic import BaseModel, ConfigDict, Field, Strict

from controller.devices.emg.slider import MAX_LEVEL
from controller.plant.contact import ContactKind, ContactParams
from controller.runtime.port import NotSupported
from server.deps import ConsoleDep, ContextDep, jsonable, problem_responses, unprocessable

router = APIRouter(tags=["commands"], responses=problem_responses(409, 422, 503))

Number = Annotated[float, Strict(), Field(allow_inf_nan=False)]


class _Body(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class EmgLevel(_Body):
    """The slider's EMG level ``E`` (0 at rest, 1 at the calibrated maximum)."""

    level: Annotated[Number, Field(ge=0.0, le=MAX_LEVEL)]


class ObjectBody(_Body):
    """The simulated object (docs/design.md §3)."""

    kind: ContactKind = "sponge"
    contact_rad: Annotated[Number, Field(ge=0.0, le=3.2)] = 0.35
    stiffness_nmm_per_rad: Annotated[Number, Field(gt=0.0, le=1e7)] | None = None
    damping_nmms_per_rad: Annotated[Number, Field(ge=0.0, le=1e4)] = 0.2


PLANT_SCALE_MIN = 0.2
PLANT_SCALE_MAX = 5.0
"""Mismatch range of the simulated hand (the true spring / damping over the model's): from a
fifth to five times, wider than any hand the controller is meant for."""


class PlantBody(_Body):
    """True spring and damping of the simulated hand relative to the model (mismatch)."""

    k_scale: Annotated[Number, Field(ge=PLANT_SCALE_MIN, le=PLANT_SCALE_MAX)] = 1.0
    c_scale: Annotated[Number, Field(ge=PLANT_SCALE_MIN, le=PLANT_SCALE_MAX)] = 1.0


def _conflict(exc: Exception) -> HTTPException:
    return HTTPException(status.HTTP_409_CONFLICT, str(exc))


def _push(ctx: Any) -> None:
    """The command is applied: the telemetry pushes the frame that shows it (``server.ws``)."""
    hub = ctx.services.get("telemetry")
    if hub is not None:
        hub.kick_threadsafe()


@router.put("/api/emg", status_code=204, summary="Set the slider's EMG level")
def put_emg(body: EmgLevel, console: ConsoleDep, ctx: ContextDep) -> Response:
    """Set ``E``; with the default set point, level 1.0 gives ``alpha = -150`` N·mm."""
    try:
        console.set_emg_level(body.level)
    except NotSupported as exc:
        raise _conflict(exc) from exc
    except ValueError as exc:
        raise unprocessable(str(exc)) from exc
    _push(ctx)
    return Response(status_code=204)


@router.post("/api/release", summary="Open the hand")
def release(console: ConsoleDep, ctx: ContextDep) -> dict[str, Any]:
    """The set point goes to the release level (the hand opens) until a grasp."""
    console.release(wait=True)
    _push(ctx)
    return {"released": console.released}


@router.post("/api/grasp", summary="End a release")
def grasp(console: ConsoleDep, ctx: ContextDep) -> dict[str, Any]:
    """The set point follows the EMG level again."""
    console.grasp(wait=True)
    _push(ctx)
    return {"released": console.released}


@router.post("/api/estop", summary="Emergency stop (latched)")
def estop(console: ConsoleDep) -> dict[str, Any]:
    """Torque off at the next tick; stays off until ``POST /api/reset``."""
    console.estop("operator (REST)")
    return jsonable(console.safety())


@router.post("/api/reset", summary="Clear a latched trip")
def reset(console: ConsoleDep) -> dict[str, Any]:
    """Explicit recovery: the controller restarts bumplessly from zero torque."""
    console.reset(wait=True)
    return jsonable(console.safety())


@router.put("/api/object", summary="Change the simulated object")
def put_object(body: ObjectBody, console: ConsoleDep) -> dict[str, Any]:
    """409 on a serial hand."""
    try:
        contact = ContactParams(**body.model_dump())
        console.set_object(contact)
    except NotSupported as exc:
        raise _conflict(exc) from exc
    except ValueError as exc:
        raise unprocessable(str(exc)) from exc
    return body.model_dump()


@router.put("/api/plant", summary="Set the simulated hand's model mismatch")
def put_plant(body: PlantBody, console: ConsoleDep) -> dict[str, Any]:
    """409 on a serial hand."""
    try:
        console.set_plant(body.k_scale, body.c_scale)
    except NotSupported as exc:
        raise _conflict(exc) from exc
    except ValueError as exc:
        raise unprocessable(str(exc)) from exc
    return body.model_dump()
