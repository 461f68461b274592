"""Helpers the browser tests share (imported by name: ``tests/web/conftest.py`` puts this
directory on ``sys.path``, since the suite runs with ``--import-mode=importlib``).

The real server runs as a ``myohand serve`` subprocess; the page runs in Debian's Chromium
driven by Playwright's sync API (never a downloaded browser).
"""

from __future__ import annotations

import os
import subprocess
import sys
import time
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import httpx
import pytest
from playwright.sync_api import Browser, BrowserContext, ConsoleMessage, Page, expect

from bench._serve import free_port

ROOT = Path(__file__).resolve().parents[2]
DIST = ROOT / "web" / "dist"
CHROMIUM = os.environ.get("MYOHAND_CHROMIUM", "/usr/bin/chromium")
CHROMIUM_ARGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--no-first-run",
    "--disable-sync",
]
SERVER_START_TIMEOUT_S = 60.0
CSV_HEADER = "t_s,emg,alpha_nmm,xi_hat_nmm,xi_true_nmm,theta_rad,torque_nmm,feedback_level"
"""The sample columns of ``myohand simulate --out`` and ``GET /api/trials/{id}/samples``."""


def _myohand() -> list[str]:
    exe = Path(sys.executable).with_name("myohand")
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "server.cli"]


@contextmanager
def running_server(data_dir: Path, env: Mapping[str, str] | None = None) -> Iterator[str]:
    """Run ``myohand serve`` on free ports with ``data_dir``; yield its base URL.

    The process is terminated (killed after 10 s) and reaped on exit; its log is
    ``data_dir / "server.log"`` and is shown when it fails to start.
    """
    if not (DIST / "index.html").exists():
        pytest.fail(f"{DIST} is not built: run `make web` (cd web && npm ci && npm run build)")
    port, viser_port = free_port(), free_port()
    log_path = data_dir / "server.log"
    # The loop watchdog (50 ms by default) guards a real hand; on a shared 2-core CI machine a
    # browser rendering the viser view in software can starve the loop that long, and a trip
    # would end the grasp these tests are about. The trip itself is tested with the supervisor.
    full_env = {**os.environ, "MYOHAND_WATCHDOG_S": "0.5", **(env or {})}
    cmd = [
        *_myohand(),
        "serve",
        "--host",
        "127.0.0.1",
        "--port",
        str(port),
        "--viser-port",
        str(viser_port),
        "--data-dir",
        str(data_dir),
    ]
    with log_path.open("wb") as log:
        proc = subprocess.Popen(cmd, cwd=ROOT, env=full_env, stdout=log, stderr=subprocess.STDOUT)
    base = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + SERVER_START_TIMEOUT_S
        while True:
            if proc.poll() is not None:
                pytest.fail(f"myohand serve exited with {proc.returncode}:\n{log_path.read_text()}")
            try:
                if httpx.get(f"{base}/api/health", timeout=1.0).status_code == 200:
                    break
            except httpx.HTTPError:
                pass
            if time.monotonic() > deadline:
                pytest.fail(f"myohand serve not healthy in time:\n{log_path.read_text()}")
            time.sleep(0.2)
        yield base
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)


class ConsoleLog:
    """Console errors and uncaught page errors of a page (and its frames)."""

    def __init__(self, page: Page) -> None:
        self.errors: list[str] = []
        page.on("console", self._on_console)
        page.on("pageerror", lambda exc: self.errors.append(f"pageerror: {exc}"))

    def _on_console(self, msg: ConsoleMessage) -> None:
        if msg.type == "error":
            self.errors.append(f"console.error: {msg.text} ({msg.location.get('url', '')})")

    def take_expected(self, fragment: str) -> list[str]:
        """Remove and return the errors containing ``fragment`` (provoked on purpose)."""
        taken = [e for e in self.errors if fragment in e]
        self.errors = [e for e in self.errors if fragment not in e]
        return taken


def number(page: Page, selector: str) -> float:
    """The number an element shows (NaN for an empty or "–" readout)."""
    text = page.locator(selector).inner_text().strip()
    return float(text) if text not in ("", "–") else float("nan")


def wait_number(page: Page, selector: str, predicate: str, timeout_ms: float = 10_000) -> None:
    """Wait until ``predicate`` (JS, with ``v`` the element's number) holds."""
    page.wait_for_function(
        f"""() => {{
            const t = document.querySelector({selector!r}).textContent.trim();
            const v = Number(t);
            return t !== '' && t !== '–' && Number.isFinite(v) && ({predicate});
        }}""",
        timeout=timeout_ms,
    )


def get_json(base: str, path: str) -> Any:
    """``GET base + path`` as JSON (raises on an HTTP error)."""
    r = httpx.get(f"{base}{path}", timeout=10.0)
    r.raise_for_status()
    return r.json()


def without_3d_view(context: BrowserContext, base: str) -> None:
    """Give the embedded 3D view's frame an empty page in ``context`` (for the tests of the
    other panels).

    Chromium draws viser's scene in software WebGL here, which takes about half of a 2-core
    machine and slows every step of a test that is not about it (the trials, replay and
    studies panels: 64 s with it, 34 s without). The server, its 3D view and the page are as
    always (the frame's src still comes from ``/api/health``); ``test_page`` checks that the
    view renders in the page, ``tests/security/test_view_gate`` that it renders through its
    gate.
    """
    viser_port = get_json(base, "/api/health")["scene"]["port"]
    context.route(
        f"http://127.0.0.1:{viser_port}/**",
        lambda route: route.fulfill(body="<html><body></body></html>", content_type="text/html"),
    )


@contextmanager
def console_page(browser: Browser, base: str) -> Iterator[tuple[Page, ConsoleLog]]:
    """The operator page at ``base`` in a new 1440x1000 context (without the 3D view's
    rendering: :func:`without_3d_view`), connected to the telemetry socket; yields the page
    and its console log; the context is closed afterwards."""
    context = browser.new_context(viewport={"width": 1440, "height": 1000})
    try:
        without_3d_view(context, base)
        page = context.new_page()
        log = ConsoleLog(page)
        page.goto(base + "/")
        expect(page.locator("#conn-state")).to_have_text("connected", timeout=15_000)
        yield page, log
    finally:
        context.close()
