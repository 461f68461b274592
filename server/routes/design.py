"""``GET /api/design`` and ``PUT /api/controller``: the design report and a checked re-design."""

from __future__ import annotations

from typing import Annotated, Any

from fastapi import APIRouter
from pydantic import BaseModel, ConfigDict, Field, Strict

from controller.design.types import DesignError
from server.deps import ConsoleDep, jsonable, problem_responses, unprocessable

router = APIRouter(tags=["controller"], responses=problem_responses(503))

Number = Annotated[float, Strict(), Field(allow_inf_nan=False, gt=0.0)]


class ControllerBody(BaseModel):
    """Design parameters: ``epsilon`` of the limiting LQR (eq. 4), ``rho`` of ``Q`` (eq. 6)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    epsilon: Annotated[Number, Field(le=10.0)]
    rho: Annotated[Number, Field(le=10.0)]


@router.get("/api/design", summary="Design report of the controller in use")
def get_design(console: ConsoleDep) -> dict[str, Any]:
    """The JSON of ``myohand design --json`` for the running controller."""
    return jsonable(console.design_report)


@router.put(
    "/api/controller",
    summary="Re-design and swap the controller",
    responses=problem_responses(422),
)
def put_controller(body: ControllerBody, console: ConsoleDep) -> dict[str, Any]:
    """Design, check stability, then swap bumplessly; 422 with the reason if refused.

    The design runs on a worker thread (this handler is synchronous), never on the loop.
    """
    try:
        report = console.redesign(body.epsilon, body.rho)
    except DesignError as exc:
        message = str(exc)
        # DesignError messages start with the parameter they refuse ("rho must be ...").
        first = message.replace(":", " ").split(maxsplit=1)
        field = first[0] if first and first[0] in ("epsilon", "rho") else None
        raise unprocessable(message, field) from exc
    return jsonable(report)
