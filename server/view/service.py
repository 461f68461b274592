"""The 3D view as one service of the app: the internal viser scene, its feeder and its gate.

``make_scene`` is the ``scene`` component's factory (``server.app.COMPONENTS``). The service
starts, in order, the viser scene on 127.0.0.1 at a browser-blocked port
(:class:`server.view.scene.HandScene`), the gate on the public 3D-view port
(:class:`server.view.gate.ViewGate`, with the console's Host/Origin policy and, when a
token is configured, view sessions from tickets), then the feeder; it stops them in
reverse and frees both ports.

The view's tickets (``GET /api/scene/ticket``) come from :attr:`SceneService.tickets`, the
app's ``Security.view_tickets``.
"""

from __future__ import annotations

import importlib
import logging
from typing import Any

from server.deps import AppContext
from server.security import Security, SecurityPolicy
from server.security.hosts import HostPolicy
from server.security.tickets import ViewTickets
from server.view import routes as scene_routes

__all__ = ["SceneService", "make_scene"]

logger = logging.getLogger(__name__)

INTERNAL_HOST = "127.0.0.1"
"""Where viser listens: this machine only (and a browser-blocked port)."""


def make_scene(ctx: AppContext) -> SceneService | None:
    """The viser 3D view fed from the latest sample, or ``None`` if disabled (port 0)."""
    if ctx.settings.viser_port == 0:
        return None
    try:
        # Imported here: viser is needed only with a 3D view.
        scene_mod = importlib.import_module("server.view.scene")
        feeder_mod = importlib.import_module("server.view.feeder")
        gate_mod = importlib.import_module("server.view.gate")
    except ModuleNotFoundError as exc:
        if exc.name != "viser" and not (exc.name or "").startswith("server.view."):
            raise
        logger.warning("%s is missing: no 3D view", exc.name)
        return None
    return SceneService(scene_mod, feeder_mod, gate_mod, ctx)


class SceneService:
    """``HandScene`` + ``ViewGate`` + ``SceneFeeder``; the feeder reads the app's
    ``SceneSource`` (live ring or replayed trial, :mod:`server.view.routes`)."""

    def __init__(self, scene_mod: Any, feeder_mod: Any, gate_mod: Any, ctx: AppContext) -> None:
        console = ctx.console
        settings = ctx.settings
        self._gate_mod = gate_mod
        self._settings = settings
        # The app's gate (create_app always installs one); an app assembled without it gets
        # the same policy from the settings, so the view is never less guarded than the API.
        security = ctx.security or Security(SecurityPolicy.from_settings(settings))
        self._security = security
        self.scene = scene_mod.HandScene(
            INTERNAL_HOST, None, full_scale_grip_nmm=console.config.feedback.full_scale_nmm
        )
        self.tickets: ViewTickets = security.view_tickets
        self.hosts: HostPolicy = security.hosts
        extra = tuple(o for o in self.hosts.extra_origins if o != "*")
        self.frame_ancestors = tuple(
            dict.fromkeys((*self.hosts.origins_for_port(settings.port), *extra))
        )
        self.gate: Any = None

        # The one switch between the live hand and a replayed trial (PUT /api/scene/replay);
        # an app assembled without the scene_source component shows the live hand only.
        source = ctx.services.get("scene_source")
        if not isinstance(source, scene_routes.SceneSource):
            source = scene_routes.SceneSource.for_console(console)
        self.source = source
        self.feeder = feeder_mod.SceneFeeder(self.scene, source.latest, source.object_info)

    def token_required(self) -> bool:
        """Whether the view needs a session: the console has a token."""
        return self._security.policy.token_required

    def start(self) -> None:
        self.scene.start()
        try:
            app = self._gate_mod.ViewGateApp(
                upstream_port=self.scene.port,
                hosts=self.hosts,
                frame_ancestors=self.frame_ancestors,
                token_required=self.token_required,
                tickets=self.tickets,
            )
            self.gate = self._gate_mod.ViewGate(app, self._settings.host, self._settings.viser_port)
            self.gate.start()
        except BaseException:
            self.gate = None
            self.scene.stop()
            raise
        self.feeder.start()

    def stop(self) -> None:
        self.feeder.stop()
        gate, self.gate = self.gate, None
        if gate is not None:
            gate.stop()
        self.scene.stop()

    @property
    def running(self) -> bool:
        """Whether the scene and its gate are up."""
        return bool(self.scene.running and self.gate is not None and self.gate.running)

    @property
    def port(self) -> int | None:
        """The public 3D-view port (the gate's) while running, else ``None``."""
        gate = self.gate
        return int(gate.port) if gate is not None and self.running else None

    def stats(self) -> dict[str, object]:
        gate = self.gate
        return {
            "running": self.running,
            **self.feeder.stats(),
            "port": self.port,
            "internal_port": self.scene.port if self.scene.running else None,
            "token_required": self.token_required(),
            "gate": gate.stats() if gate is not None else None,
        }
