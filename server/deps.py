"""FastAPI dependencies: the running console, settings, services, and the operator token.

Routes get everything through these (``Depends(get_console)``), never from globals, so a test
can build an app around any console.
"""

from __future__ import annotations

import hmac
import math
from dataclasses import dataclass, field
from typing import Annotated, Any

from fastapi import Depends, HTTPException, Request, WebSocket, status
from pydantic import BaseModel

from controller.runtime.console import Console
from server.settings import Settings


@dataclass
class AppContext:
    """What the lifespan built: settings, the console, and the started services by name."""

    settings: Settings
    console: Console
    services: dict[str, Any] = field(default_factory=dict)


def get_context(request: Request) -> AppContext:
    ctx: AppContext | None = getattr(request.app.state, "ctx", None)
    if ctx is None:
        raise HTTPException(status.HTTP_503_SERVICE_UNAVAILABLE, "the console is not running")
    return ctx


def get_console(ctx: Annotated[AppContext, Depends(get_context)]) -> Console:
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


def token_ok(settings: Settings, presented: str | None) -> bool:
    """Whether ``presented`` (a bearer token, or None) authorises a state change."""
    if not settings.token:
        return True
    return presented is not None and hmac.compare_digest(presented, settings.token)


def bearer(value: str | None) -> str | None:
    """The token of an ``Authorization: Bearer TOKEN`` header value."""
    if value is None:
        return None
    scheme, _, token = value.partition(" ")
    return token.strip() if scheme.lower() == "bearer" and token.strip() else None


def require_operator(request: Request, ctx: Annotated[AppContext, Depends(get_context)]) -> None:
    """Refuse a state change without the configured token (401); open when no token is set."""
    if not token_ok(ctx.settings, bearer(request.headers.get("authorization"))):
        raise HTTPException(
            status.HTTP_401_UNAUTHORIZED,
            "this request changes state: send 'Authorization: Bearer <token>'",
            headers={"WWW-Authenticate": "Bearer"},
        )


class Problem(BaseModel):
    """An error answer: ``{"detail": "the reason"}``."""

    detail: str


_PROBLEMS: dict[int, str] = {
    401: "a state change without the operator token",
    409: "the request does not apply to this console (e.g. a simulated-hand change on hardware)",
    413: "request body too large",
    503: "the console is not running",
}


def problem_responses(*codes: int) -> dict[int | str, dict[str, Any]]:
    """OpenAPI ``responses`` documenting the given error statuses (a :class:`Problem` body)."""
    return {code: {"model": Problem, "description": _PROBLEMS[code]} for code in codes}


def unprocessable(message: str, field: str | None = None) -> HTTPException:
    """A 422 in FastAPI's own validation shape, so every 422 body looks the same."""
    loc: list[str] = ["body", field] if field else ["body"]
    return HTTPException(
        status.HTTP_422_UNPROCESSABLE_ENTITY,
        detail=[{"loc": loc, "msg": message, "type": "value_error"}],
    )


def jsonable(value: Any) -> Any:
    """``value`` with every non-finite float replaced by ``None`` (JSON has no NaN)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {str(k): jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [jsonable(v) for v in value]
    if hasattr(value, "item") and callable(value.item):  # numpy scalars
        return jsonable(value.item())
    return value


ConsoleDep = Annotated[Console, Depends(get_console)]
ContextDep = Annotated[AppContext, Depends(get_context)]
OperatorDep = Depends(require_operator)
