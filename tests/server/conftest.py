"""A real uvicorn server on a free loopback port, in a thread, for the server tests."""

from __future__ import annotations

import contextlib
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import pytest
import uvicorn
from fastapi import FastAPI
from websockets.asyncio.client import connect

from bench._serve import free_port
from server.app import create_app
from server.commands.serve import WS_MAX_SIZE_BYTES, WS_PER_MESSAGE_DEFLATE
from server.settings import Settings


@dataclass
class LiveServer:
    app: FastAPI
    settings: Settings
    port: int

    @property
    def base(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    @property
    def ws_url(self) -> str:
        return f"ws://127.0.0.1:{self.port}/ws/telemetry"

    @property
    def console(self) -> Any:
        return self.app.state.ctx.console

    def ticks(self) -> int:
        return int(httpx.get(self.base + "/api/health").json()["loop"]["ticks"])


@contextlib.contextmanager
def running_server(settings: Settings, **create_kwargs: Any) -> Iterator[LiveServer]:
    """Serve ``create_app(settings)`` on ``settings.port`` until the block ends."""
    app = create_app(settings, **create_kwargs)
    config = uvicorn.Config(
        app,
        host="127.0.0.1",
        port=settings.port,
        log_level="warning",
        ws_max_size=WS_MAX_SIZE_BYTES,
        ws_per_message_deflate=WS_PER_MESSAGE_DEFLATE,
        lifespan="on",
        proxy_headers=False,  # as myohand serve
    )
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, name="test-uvicorn", daemon=True)
    thread.start()
    deadline = time.monotonic() + 30.0
    while not server.started:
        if not thread.is_alive() or time.monotonic() > deadline:
            server.should_exit = True
            thread.join(10)
            raise RuntimeError("test server did not start")
        time.sleep(0.02)
    try:
        yield LiveServer(app=app, settings=settings, port=settings.port)
    finally:
        server.should_exit = True
        thread.join(15)
        assert not thread.is_alive(), "uvicorn did not shut down"


def ws_connect(uri: str, **kwargs: Any) -> connect:
    """``websockets.asyncio.client.connect`` with an unbounded receive queue.

    With the default queue (16 frames) a client that stops reading for a moment (sleeps
    between sends, leaves error frames unread) also stops reading its socket, and its close
    handshake then waits out the full ``close_timeout`` (10 s) behind the unread frames.
    """
    return connect(uri, **{"max_queue": None, **kwargs})


def wait_for(predicate: Callable[[], bool], timeout_s: float = 10.0) -> bool:
    """Poll until ``predicate`` holds (a bound on a loaded machine, not a measurement)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.02)
    return predicate()


def make_settings(tmp_path: Path, **overrides: Any) -> Settings:
    """Settings for a test: free port, no 3D view, data under ``tmp_path``, lax watchdog.

    The console is the default one, the loop in its own process; a test that needs to see
    the thread-mode console's objects asks for ``loop_process=False`` (both modes meet one
    contract suite: tests/controller/runtime/test_console_contract.py).
    """
    values: dict[str, Any] = {
        "port": free_port(),
        "viser_port": 0,
        "data_dir": tmp_path / "data",
        "web_dir": tmp_path / "no-web",
        # A shared, loaded test machine can stall any thread for 50 ms; the watchdog itself
        # is tested in tests/controller/runtime.
        "watchdog_s": 2.0,
        # Starlette's TestClient sends "Host: testserver" (tests/security checks the real
        # allow-list against a running myohand serve).
        "allowed_hosts": ("testserver",),
    }
    values.update(overrides)
    return Settings(**values)


@pytest.fixture
def server() -> Any:
    """``server(settings, **create_app_kwargs)``: a context manager around a live server."""
    return running_server


@pytest.fixture
def settings_for(tmp_path: Path) -> Any:
    """``settings_for(**overrides)``: test settings (free port, no 3D view, data in tmp)."""
    return lambda **overrides: make_settings(tmp_path, **overrides)


@pytest.fixture(scope="module")
def live(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    """One simulated console per test module (sponge, slider, 1 kHz)."""
    with running_server(make_settings(tmp_path_factory.mktemp("live"))) as srv:
        yield srv


@pytest.fixture
def fresh(live: LiveServer) -> Iterator[LiveServer]:
    """The module's server, put back to a known state after the test."""
    yield live
    httpx.post(live.base + "/api/reset")
    httpx.post(live.base + "/api/grasp")
    httpx.put(live.base + "/api/emg", json={"level": 0.0})
