"""A live console in its own process (``serve_app.py`` on a free loopback port) for the
fuzz tests; the fixture checks at the end that the process never died.
"""

from __future__ import annotations

import importlib.util
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import pytest

from bench._serve import free_port

ROOT = Path(__file__).resolve().parents[2]
SERVE = Path(__file__).resolve().parent / "serve_app.py"


def _serve_app() -> Any:
    spec = importlib.util.spec_from_file_location("reliability_serve_app", SERVE)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="session")
def build_console_app() -> Callable[..., Any]:
    """``serve_app.build_app(data_dir, **settings)``: the console app with the gate and metrics."""
    build: Callable[..., Any] = _serve_app().build_app
    return build


@dataclass
class LiveServer:
    base: str
    ws_base: str
    process: subprocess.Popen[bytes]
    log_path: Path

    def health(self) -> dict[str, Any]:
        body: dict[str, Any] = httpx.get(f"{self.base}/api/health", timeout=5.0).json()
        return body

    def ticks(self) -> int:
        return int(self.health()["loop"]["ticks"])

    @property
    def alive(self) -> bool:
        return self.process.poll() is None

    def log_tail(self, n: int = 20) -> str:
        return "\n".join(self.log_path.read_text(errors="replace").splitlines()[-n:])


# Package scope: the fuzz (test_reliability_openapi) and the websocket attacks
# (test_reliability_ws) share one console; it must survive them all (checked at the end).
@pytest.fixture(scope="package")
def live_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    tmp = tmp_path_factory.mktemp("console")
    port = free_port()
    log_path = tmp / "serve.log"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    with log_path.open("wb") as log:
        process = subprocess.Popen(
            [sys.executable, str(SERVE), str(port), str(tmp / "data")],
            cwd=ROOT,
            env=env,
            stdout=log,
            stderr=subprocess.STDOUT,
        )
    live = LiveServer(f"http://127.0.0.1:{port}", f"ws://127.0.0.1:{port}", process, log_path)
    try:
        deadline = time.monotonic() + 60.0
        while True:
            try:
                if httpx.get(f"{live.base}/api/health", timeout=1.0).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if not live.alive or time.monotonic() > deadline:
                raise RuntimeError(f"the console did not start:\n{live.log_tail()}")
            time.sleep(0.1)
        yield live
        assert live.alive, f"the console process died:\n{live.log_tail()}"
    finally:
        if process.poll() is None:
            process.send_signal(signal.SIGINT)
            try:
                process.wait(20.0)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait(5.0)
