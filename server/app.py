"""The FastAPI application factory: ``create_app(settings)`` assembles, the lifespan runs.

The app is a list of :class:`Component` s — a router and/or a service with a lifecycle.
The lifespan builds the console (:mod:`server.consoles`: a
:class:`~controller.runtime.port.ConsolePort` with hand, the EMG manager and control loop),
starts each service in order, then opens the devices and starts the loop; shutdown stops the
services in reverse, then the loop and the devices.
Adding a feature is one line in :data:`COMPONENTS` (or the ``components`` argument)::

    Component("trials", trials.router, service=trials.make_service)

A service factory takes the :class:`~server.deps.AppContext` and returns an object with
``start()`` and ``stop()`` (plain or ``async``; optionally ``stats()`` for ``/api/health``), or
``None`` to stay out; routes reach it with ``server.deps.get_service(ctx, name)``.

Every app gets, whatever its components, ``/metrics`` (:func:`server.metrics.install_metrics`)
and the one access gate (:func:`server.security.install_security`: token, operator lease,
Origin, body-size and rate limits, the ``/api/operator`` routes); CORS only when
``allowed_origins`` is set; the operator page last, at ``/`` (a mount there would shadow any
route included after it).
"""

from __future__ import annotations

import gc
import inspect
import logging
import sys
from collections.abc import AsyncIterator, Callable, Sequence
from contextlib import asynccontextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from fastapi import APIRouter, FastAPI, Request
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.middleware.cors import CORSMiddleware
from fastapi.responses import HTMLResponse, JSONResponse
from fastapi.staticfiles import StaticFiles

import controller
from controller.runtime.process import LoopProcessError, plan_loop_cpu
from server import ws
from server.consoles import ConsoleFactory, select_console_factory
from server.deps import AppContext, jsonable
from server.metrics import install_metrics
from server.routes import commands, design, emg, health, model, state, studies, trials
from server.security import LEASE_HEADER, install_security
from server.settings import Settings
from server.view import routes as scene_routes
from server.view.service import make_scene
from server.webdist import web_dist

logger = logging.getLogger(__name__)

WEB_DIST = web_dist()

ServiceFactory = Callable[[AppContext], Any]


@dataclass(frozen=True)
class Component:
    """A router and/or a service (see the module docstring)."""

    name: str
    router: APIRouter | None = None
    service: ServiceFactory | None = None


def make_lsl_outlet(ctx: AppContext) -> Any:
    """The LSL outlet of grip, target, angle and feedback (``settings.lsl_outlet``), or
    ``None`` when it is off. It reads the telemetry ring on its own thread."""
    if not ctx.settings.lsl_outlet:
        return None
    from controller.devices.lsl_outlet import LslOutlet

    return LslOutlet(
        ctx.console.ring, rate_hz=ctx.settings.rate_hz, name=ctx.settings.lsl_outlet_name
    )


COMPONENTS: tuple[Component, ...] = (
    Component("health", health.router),
    Component("state", state.router),
    Component("commands", commands.router),
    Component("controller", design.router),
    Component("emg", emg.router),
    Component("model", model.router),
    Component("telemetry", ws.router, service=ws.make_hub),
    Component("trials", trials.router, service=trials.make_service),
    Component("studies", studies.router, service=studies.make_service),
    Component("lsl_outlet", service=make_lsl_outlet),
    Component("scene_source", scene_routes.router, service=scene_routes.make_source),
    Component("scene", service=make_scene),
)


async def _maybe_await(result: Any) -> None:
    if inspect.isawaitable(result):
        await result


def create_app(
    settings: Settings,
    *,
    components: Sequence[Component] = COMPONENTS,
    console_factory: ConsoleFactory | None = None,
) -> FastAPI:
    """The console's FastAPI app. Nothing starts until the lifespan runs.

    Parameters
    ----------
    settings : Settings
        Server settings.
    components : sequence of Component
        Routers and services, in start order.
    console_factory : callable, optional
        Builds the console at start-up (tests inject fakes); default
        :func:`select_console_factory` ``(settings)``.

    Raises
    ------
    ValueError
        The settings ask for a CPU placement this process may not use (``loop_cpu``).
    """
    make_console = (
        console_factory if console_factory is not None else select_console_factory(settings)
    )
    if settings.loop_process and console_factory is None:
        plan_loop_cpu(settings.loop_cpu)  # a CPU this process may not use: refused now

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        try:
            console = make_console(settings)
        except Exception as exc:
            app.state.startup_error = str(exc)
            raise
        previous_switch = sys.getswitchinterval()
        # The loop thread needs the GIL every tick: a short switch interval bounds how long
        # the event loop can hold it (CPython's default is 5 ms, five ticks).
        sys.setswitchinterval(settings.gil_switch_interval_s)
        ctx = AppContext(settings=settings, console=console, security=app.state.security)
        # The EMG service: the manager itself, or its remote face when the loop runs in its
        # own process; a console with a fixed source has none (the EMG routes answer 503).
        manager = console.emg_manager
        # Count every safety trip from the start, not from the first scrape of /metrics.
        app.state.metrics_collector.trips.attach(console.events)
        started: list[tuple[str, Any]] = []
        try:
            # Services first, then the devices and the loop together: starting a service
            # (viser builds its scene) can hold the GIL for tens of ms, which would trip the
            # loop's watchdog, and a serial hand switches itself off when no torque arrives
            # within its own watchdog (100 ms) after the handshake.
            for component in components:
                if component.service is None:
                    continue
                service = component.service(ctx)
                if service is None:
                    continue
                await _maybe_await(service.start())
                started.append((component.name, service))
                ctx.services[component.name] = service
            # A full collection of the ~200k start-up objects (numba, scipy, viser) holds the
            # GIL for 50-800 ms: a loop stall. Freezing them leaves the collector only the
            # objects made while serving.
            gc.collect()
            gc.freeze()
            try:
                console.start()
            except Exception as exc:
                app.state.startup_error = str(exc)  # e.g. a serial hand that does not answer
                raise
            app.state.emg_manager = manager
            app.state.ctx = ctx
            logger.info(
                "console on http://%s:%d (hand %s, emg %s)",
                settings.host,
                settings.port,
                settings.hand,
                settings.emg,
            )
            yield
        finally:
            app.state.ctx = None
            app.state.emg_manager = None
            for name, service in reversed(started):
                try:
                    await _maybe_await(service.stop())
                except Exception:
                    logger.exception("stopping %s failed", name)
            console.stop()
            app.state.metrics_collector.trips.detach()
            gc.unfreeze()
            sys.setswitchinterval(previous_switch)

    app = FastAPI(
        title="myohand",
        summary="Bio-feedback console for a myoelectric hand with sensorless force control",
        version=controller.__version__,
        lifespan=lifespan,
    )
    app.state.ctx = None
    app.state.emg_manager = None
    app.state.settings = settings
    app.state.startup_error = None
    for component in components:
        if component.router is not None:
            app.include_router(component.router)
    install_metrics(app)
    # The one gate for every state change (REST and websocket commands) and every body.
    install_security(app, settings)
    if settings.allowed_origins:
        # Added after the gate, so outermost: preflights and refusals carry CORS headers.
        app.add_middleware(
            CORSMiddleware,
            allow_origins=list(settings.allowed_origins),
            allow_methods=["GET", "PUT", "POST", "DELETE"],
            allow_headers=["Authorization", "Content-Type", LEASE_HEADER],
        )
    app.add_exception_handler(RequestValidationError, _validation_error)
    app.add_exception_handler(TimeoutError, _command_timeout)
    app.add_exception_handler(LoopProcessError, _command_timeout)
    # Last: the page's mount at "/" would shadow every route included after it.
    _mount_web(app, settings.web_dir or WEB_DIST)
    return app


async def _validation_error(request: Request, exc: Exception) -> JSONResponse:
    """422 with FastAPI's usual body, made JSON-safe (a NaN input is echoed as null)."""
    errors = exc.errors() if isinstance(exc, RequestValidationError) else [str(exc)]
    return JSONResponse({"detail": jsonable(jsonable_encoder(errors))}, status_code=422)


async def _command_timeout(request: Request, exc: Exception) -> JSONResponse:
    """503 when the control loop did not apply a command in time (it is stalled or stopping),
    or its process is gone."""
    return JSONResponse({"detail": str(exc) or "the control loop did not answer"}, status_code=503)


def _mount_web(app: FastAPI, web_dir: Path) -> None:
    if (web_dir / "index.html").is_file():
        app.mount("/", StaticFiles(directory=web_dir, html=True), name="web")
        return

    @app.get("/", include_in_schema=False)
    def web_missing() -> HTMLResponse:
        return HTMLResponse(
            "<!doctype html><html><head><title>myohand</title></head><body>"
            "<h1>myohand: the operator page is not built</h1>"
            f"<p>No <code>{web_dir}/index.html</code>. Run <code>make web</code> (npm) and "
            "restart <code>myohand serve</code>. The API is up: "
            '<a href="/docs">/docs</a>, <a href="/api/health">/api/health</a>.</p>'
            "</body></html>",
            status_code=503,
        )
