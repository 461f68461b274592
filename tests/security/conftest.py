"""A running ``myohand serve`` (a subprocess on free loopback ports) to attack.

Every test in this directory talks to the console from outside, as a web page, a peer or a
script would: real HTTP and websocket requests, real headers. ``console`` is token-less (the
default ``make run``); ``console_token`` has ``--token``. Both write their log (access log
included) to a file the tests read, e.g. to grep for secrets.
"""

from __future__ import annotations

import os
import signal
import subprocess
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import urlsplit

import httpx
import pytest

from bench._serve import spawn_serve

TOKEN = "lab-token-7f3a9c"
"""The token ``console_token`` is started with."""


@dataclass
class Console:
    """One running console: its base URL, port, 3D-view port, log and process."""

    base: str
    proc: subprocess.Popen[bytes]
    log: Path
    data_dir: Path
    token: str | None = None

    @property
    def port(self) -> int:
        return int(urlsplit(self.base).port or 0)

    @property
    def ws(self) -> str:
        return f"ws://127.0.0.1:{self.port}/ws/telemetry"

    @property
    def viser_port(self) -> int:
        headers = {"Authorization": f"Bearer {self.token}"} if self.token else {}
        health = httpx.get(self.base + "/api/health", headers=headers).json()
        return int(health["scene"]["port"])

    def log_text(self) -> str:
        return self.log.read_text(errors="replace")


HANDOVER_TIMEOUT_S = 2.0
"""How long these consoles wait for a hand-over answer (and a refused peer before asking again)."""
RATE_PER_S = 20
RATE_BURST = 60
"""Command rate of these consoles: low enough that a flood meets 429 on a slow machine too."""


def _start(tmp: Path, *args: str, token: str | None = None) -> Iterator[Console]:
    data = tmp / "data"
    log = tmp / "serve.log"
    extra = [*args, *(["--token", token] if token else [])]
    env = {
        **os.environ,
        "PYTHONUNBUFFERED": "1",  # the access log reaches the file at once
        "MYOHAND_COMMANDS_PER_S": str(RATE_PER_S),
        "MYOHAND_COMMANDS_BURST": str(RATE_BURST),
        "MYOHAND_HANDOVER_TIMEOUT_S": str(HANDOVER_TIMEOUT_S),
    }
    proc, base = spawn_serve(
        data,
        log,
        viser=True,
        new_session=True,
        args=extra,
        log_level="info",
        env=env,
        timeout_s=120.0,
    )
    try:
        yield Console(base=base, proc=proc, log=log, data_dir=data, token=token)
    finally:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(20.0)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(10.0)


# Package scope: test_console_gate and test_view_gate attack the same two consoles (a start
# with the 3D view is ~8 s on CI). Each test leaves its console as it found it (no lease
# held, hand reset: ``test_console_gate.released``) or measures deltas.
@pytest.fixture(scope="package")
def console(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Console]:
    """A default console (loopback, no token, simulated hand, 3D view on)."""
    yield from _start(tmp_path_factory.mktemp("console"))


@pytest.fixture(scope="package")
def console_token(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Console]:
    """A console started with ``--token TOKEN``."""
    yield from _start(tmp_path_factory.mktemp("console-token"), token=TOKEN)
