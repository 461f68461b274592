"""FastAPI dependencies: the running console, settings and services; the error bodies.

Routes get everything through these (``Depends(get_console)``), never from globals, so a test
can build an app around any console. Who may change state is decided in one place, the gate
of :mod:`server.security` (``install_security`` in ``create_app``): no route checks a token
or a lease itself.

Error bodies have two shapes, each declared in the OpenAPI document: :class:`Problem`
(``{"detail": "the reason"}``, every 4xx but 422) and FastAPI's validation shape for 422
(``{"detail": [{"loc", "msg", "type"}]}``, also for a request refused after validation,
via :func:`unprocessable`).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Annotated, Any

from fastapi import Depends, HTTPException, Request, WebSocket, status
from pydantic import BaseModel

from controller.jsonsafe import json_safe
from controller.runtime.port import ConsolePort
from server.settings import Settings


@dataclass
class AppContext:
    """What the lifespan built: settings, the console, the started services by name, and the
    app's gate (``server.security.Security``, ``None`` in an app assembled without it)."""

    settings: Settings
    console: ConsolePort
    """The loop as a thread of the server, or in its own process (the one console type)."""
    services: dict[str, Any] = field(default_factory=dict)
    security: Any = None


def get_context(request: Request) -> AppContext:
    ctx: AppContext | None = getattr(request.app.state, "ctx", None)
    if ctx is None:
        raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE, "the console is not running")
    return ctx


def get_console(ctx: Annotated[AppContext, Depends(get_context)]) -> ConsolePort:
    return ctx.console


def get_settings(ctx: Annotated[AppContext, Depends(get_context)]) -> Settings:
    return ctx.settings


def websocket_context(websocket: WebSocket) -> AppContext | None:
    """The context for a websocket route (``None`` while the app is starting or stopping)."""
    return getattr(websocket.app.state, "ctx", None)


def get_service(ctx: AppContext, name: str) -> Any:
    """A started service by name; 503 if it is not part of this app."""
    try:
        return ctx.services[name]
    except KeyError:
        raise HTTPException(
            status.HTTP_503_SERVICE_UNAVAILABLE, f"service {name!r} is not running"
        ) from None


class Problem(BaseModel):
    """An error answer: ``{"detail": "the reason"}`` (the gate adds a short ``code``)."""

    detail: str
    code: str | None = None


class FieldError(BaseModel):
    """One entry of a 422: where (``loc``, e.g. ``["body", "level"]``), why, and its kind."""

    loc: list[str | int]
    msg: str
    type: str


class Unprocessable(BaseModel):
    """A 422 answer, FastAPI's validation shape: ``{"detail": [FieldError, ...]}``."""

    detail: list[FieldError]


_PROBLEMS: dict[int, str] = {
    404: "no such resource",
    409: "the request does not apply to this console now (e.g. a simulated-hand change on "
    "hardware, a device EMG source, a running trial)",
    422: "invalid or refused request; the entries name the field",
    503: "the console (or this service) is not running",
}


def problem_responses(*codes: int) -> dict[int | str, dict[str, Any]]:
    """OpenAPI ``responses`` documenting the given error statuses with their body models.

    422 is :class:`Unprocessable`, every other code :class:`Problem`. The gate's refusals
    (401, 403, 409, 413, 429) are added to every state-changing operation by
    ``server.security.document_security_responses``.
    """
    return {
        code: {"model": Unprocessable if code == 422 else Problem, "description": _PROBLEMS[code]}
        for code in codes
    }


def unprocessable(message: str, field: str | None = None) -> HTTPException:
    """A 422 in FastAPI's own validation shape, so every 422 body looks the same."""
    loc: list[str] = ["body", field] if field else ["body"]
    return HTTPException(
        422,
        detail=[{"loc": loc, "msg": message, "type": "value_error"}],
    )


jsonable = json_safe
"""JSON-safe conversion for responses (:func:`controller.jsonsafe.json_safe`)."""


ConsoleDep = Annotated[ConsolePort, Depends(get_console)]
ContextDep = Annotated[AppContext, Depends(get_context)]
