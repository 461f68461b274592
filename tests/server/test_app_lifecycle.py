"""create_app's lifespan: the loop, the telemetry hub and the viser view start and stop cleanly."""

from __future__ import annotations

import socket
import threading
from typing import Any

import httpx

from bench._serve import free_port
from server.app import COMPONENTS, Component, create_app


def _port_free(port: int) -> bool:
    with socket.socket() as s:
        # As a server would rebind it: connections of the test may linger in TIME_WAIT.
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(("127.0.0.1", port))
        except OSError:
            return False
        return True


def test_viser_serves_while_running_and_every_port_is_freed(server: Any, settings_for: Any) -> None:
    viser_port = free_port()
    # Thread mode: the loop's own thread is then one of this process's.
    settings = settings_for(viser_port=viser_port, loop_process=False)
    with server(settings) as srv:
        assert httpx.get(f"http://127.0.0.1:{viser_port}/", timeout=10).status_code == 200
        health = httpx.get(srv.base + "/api/health").json()
        assert health["scene"]["port"] == viser_port
        loop_threads = [t for t in threading.enumerate() if t.name == "myohand-loop"]
        assert len(loop_threads) == 1
    assert _port_free(settings.port)
    assert _port_free(viser_port)
    assert not any(
        t.name in ("myohand-loop", "myohand-watchdog", "myohand-events", "myohand-scene-feeder")
        for t in threading.enumerate()
    )


def test_a_component_with_a_service_is_one_line(server: Any, settings_for: Any) -> None:
    calls: list[str] = []

    class Service:
        def __init__(self, ctx: Any) -> None:
            self.console = ctx.console

        async def start(self) -> None:
            # Services start before the loop (a slow start must not stall it)...
            calls.append(f"start, loop running: {self.console.loop_stats()['running']}")

        def stop(self) -> None:
            # ...and stop while it still runs.
            calls.append(f"stop, loop running: {self.console.loop_stats()['running']}")

        def stats(self) -> dict[str, object]:
            return {"alive": True}

    extra = Component("extra", service=Service)
    with server(settings_for(), components=(*COMPONENTS, extra)) as srv:
        assert httpx.get(srv.base + "/api/health").json()["extra"] == {"alive": True}
        assert srv.app.state.ctx.services["extra"].console is srv.console
    assert calls == ["start, loop running: False", "stop, loop running: True"]


def test_create_app_starts_nothing(settings_for: Any) -> None:
    def ours() -> set[str]:
        return {t.name for t in threading.enumerate() if t.name.startswith("myohand-")}

    before = ours()
    app = create_app(settings_for())
    assert app.state.ctx is None
    assert ours() <= before  # nothing new (a previous test's threads may still be ending)
