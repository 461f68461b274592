"""The operator page in a real browser (Debian's Chromium via Playwright) against the real server.

One module-scoped ``myohand serve`` subprocess (simulated hand grasping the default sponge,
slider EMG) and one browser. The test walks the operator's path: the page connects and the
charts fill at the loop rate, the slider sets the level and the target and gauge follow, E-STOP
takes the torque to zero (on the page and in ``GET /api/state``), Reset recovers, the
controller panel re-designs and reports a refusal inline. No console or page errors are
allowed. A screenshot goes to ``artifacts/console.png`` and ``docs/console.png`` (README).
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from playwright.sync_api import Browser, ConsoleMessage, Page, expect, sync_playwright

pytestmark = [pytest.mark.browser, pytest.mark.timeout(120)]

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
# eq. 37 with the paper's gain -50 N·mm and offset -100 N·mm: E = 1 gives alpha = -150 N·mm.
TARGET_GRIP_AT_LEVEL_1_NMM = 150.0


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _myohand() -> list[str]:
    exe = Path(sys.executable).with_name("myohand")
    return [str(exe)] if exe.exists() else [sys.executable, "-m", "server.cli"]


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """Base URL of a running ``myohand serve`` (killed and reaped afterwards)."""
    if not (DIST / "index.html").exists():
        pytest.fail(f"{DIST} is not built: run `make web` (cd web && npm ci && npm run build)")
    port, viser_port = _free_port(), _free_port()
    data_dir = tmp_path_factory.mktemp("data")
    log_path = data_dir / "server.log"
    # The loop watchdog (50 ms by default) guards a real hand; on a shared 2-core CI machine a
    # browser rendering the viser view in software can starve the loop that long, and a trip
    # would end the grasp this test is about. The trip itself is tested with the supervisor.
    env = {**os.environ, "MYOHAND_WATCHDOG_S": "0.5"}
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
        proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT)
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


@pytest.fixture(scope="module")
def browser() -> Iterator[Browser]:
    if not Path(CHROMIUM).exists():
        pytest.fail(f"Chromium not found at {CHROMIUM} (set MYOHAND_CHROMIUM or `make chromium`)")
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            yield b
        finally:
            b.close()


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


def _number(page: Page, selector: str) -> float:
    text = page.locator(selector).inner_text().strip()
    return float(text) if text not in ("", "–") else float("nan")


def _wait_number(page: Page, selector: str, predicate: str, timeout_ms: float = 10_000) -> None:
    """Wait until ``predicate`` (JS, with ``v`` the element's number) holds."""
    page.wait_for_function(
        f"""() => {{
            const t = document.querySelector({selector!r}).textContent.trim();
            const v = Number(t);
            return t !== '' && t !== '–' && Number.isFinite(v) && ({predicate});
        }}""",
        timeout=timeout_ms,
    )


def _state(base: str) -> dict[str, Any]:
    r = httpx.get(f"{base}/api/state", timeout=5.0)
    r.raise_for_status()
    body: dict[str, Any] = r.json()
    return body


def test_operator_page(server: str, browser: Browser) -> None:
    context = browser.new_context(viewport={"width": 1440, "height": 1000})
    page = context.new_page()
    log = ConsoleLog(page)
    try:
        page.goto(server + "/")
        expect(page.locator("#conn-state")).to_have_text("connected", timeout=15_000)

        # Telemetry: at 1 kHz a second of frames carries ~1000 samples; the charts fill.
        _wait_number(page, "#sample-count", "v > 500")
        first = _number(page, "#sample-count")
        _wait_number(page, "#sample-count", f"v > {first} + 500")
        page.wait_for_function(
            "() => Number(document.getElementById('chart-grip').dataset.points) > 100"
        )
        expect(page.locator("#loop-rate")).not_to_have_text("–")

        # The slider from the keyboard: Home, five PageUp steps of 0.2 (a tenth of the range),
        # then the arrow keys (0.01 each way) leave E = 1.00.
        slider = page.locator("#emg-slider")
        slider.focus()
        page.keyboard.press("Home")
        expect(page.locator("#emg-value")).to_have_text("0.00")
        for _ in range(5):
            page.keyboard.press("PageUp")
        expect(page.locator("#emg-value")).to_have_text("1.00")
        page.keyboard.press("ArrowRight")
        expect(page.locator("#emg-value")).to_have_text("1.01")
        page.keyboard.press("ArrowLeft")
        expect(page.locator("#emg-value")).to_have_text("1.00")
        expect(slider).to_have_attribute("aria-valuetext", "E = 1.00")
        # target grip = -alpha follows eq. 37 in the telemetry the page shows
        _wait_number(page, "#target-grip", f"Math.abs(v - {TARGET_GRIP_AT_LEVEL_1_NMM}) < 0.05")
        state = _state(server)
        assert state["sample"]["emg"] == pytest.approx(1.0)
        assert state["sample"]["alpha_nmm"] == pytest.approx(-TARGET_GRIP_AT_LEVEL_1_NMM, abs=0.05)
        # the hand closes on the sponge: the estimated grip and the gauge rise
        _wait_number(page, "#est-grip", "v > 100", timeout_ms=15_000)
        page.wait_for_function(
            "() => Number(document.getElementById('gauge').dataset.step) >= 1", timeout=10_000
        )
        level = float(page.locator("#gauge").get_attribute("aria-valuenow") or "nan")
        assert 0.3 < level <= 1.0
        # the optional tone is off until switched on, and switches off again
        tone = page.locator("#tone-toggle")
        expect(tone).to_have_attribute("aria-pressed", "false")
        tone.click()
        expect(tone).to_have_attribute("aria-pressed", "true")
        assert page.evaluate("window.myohand.tone.ctx !== null")
        tone.click()
        expect(tone).to_have_attribute("aria-pressed", "false")

        # E-STOP: the torque goes to zero on the page and in the server's state, latched.
        page.locator("#estop").click()
        _wait_number(page, "#torque", "v === 0")
        expect(page.locator("#safety-state")).to_contain_text("E-STOP")
        state = _state(server)
        assert state["sample"]["torque_nmm"] == 0.0
        assert state["safety"]["tripped"] is True
        time.sleep(0.3)
        assert _state(server)["sample"]["torque_nmm"] == 0.0  # latched, not a one-tick blip

        # Reset clears the latch; with E still 1 the hand grips again.
        page.locator("#reset").click()
        expect(page.locator("#safety-state")).to_have_text("ok", timeout=5_000)
        _wait_number(page, "#torque", "Math.abs(v) > 0")
        assert _state(server)["safety"]["tripped"] is False

        # Escape is the E-STOP shortcut from anywhere on the page.
        page.locator("body").click(position={"x": 5, "y": 5})
        page.keyboard.press("Escape")
        _wait_number(page, "#torque", "v === 0")
        assert _state(server)["safety"]["tripped"] is True
        page.locator("#reset").click()
        expect(page.locator("#safety-state")).to_have_text("ok", timeout=5_000)

        # Controller panel: the design report, the Bode plot, and a re-design.
        expect(page.locator("#design-report")).to_have_attribute("data-stable", "true")
        page.wait_for_function(
            "() => Number(document.querySelector('#chart-bode-mag .uplot')?.dataset.points) > 10"
        )
        page.locator("#ctl-rho").fill("0.02")
        page.locator("#controller-form button[type=submit]").click()
        expect(page.locator("#controller-msg")).to_contain_text("Applied", timeout=10_000)
        design = httpx.get(f"{server}/api/design", timeout=5.0).json()
        assert design["rho"] == pytest.approx(0.02)
        # a refused design (epsilon beyond the server's bound) shows the server's 422 reason
        # inline and keeps the controller in use
        page.locator("#ctl-epsilon").fill("20")
        page.locator("#controller-form button[type=submit]").click()
        expect(page.locator("#controller-msg")).to_contain_text("Refused: epsilon")
        assert httpx.get(f"{server}/api/design", timeout=5.0).json()["rho"] == pytest.approx(0.02)
        # Chromium logs every 4xx response as a console error: this one was provoked.
        assert len(log.take_expected("status of 422")) == 1
        page.locator("#ctl-epsilon").fill("0.00408")
        page.locator("#ctl-rho").fill("0.015")
        page.locator("#controller-form button[type=submit]").click()
        expect(page.locator("#controller-msg")).to_contain_text("Applied", timeout=10_000)

        # The viser 3D view is embedded from the viser port on the same host name (it loads
        # lazily, when scrolled into view) and draws its canvas.
        health = httpx.get(f"{server}/api/health", timeout=5.0).json()
        viser_port = health["scene"]["port"]
        expect(page.locator("#viser-frame")).to_have_attribute(
            "src", f"http://127.0.0.1:{viser_port}/"
        )
        page.locator("#viser-frame").scroll_into_view_if_needed()
        page.frame_locator("#viser-frame").locator("canvas").first.wait_for(timeout=30_000)

        # Let the grip settle on the sponge for the screenshot.
        _wait_number(page, "#est-grip", "v > 140", timeout_ms=15_000)
        page.wait_for_timeout(2000)
        shot = page.screenshot(full_page=True)
        for path in (ROOT / "artifacts" / "console.png", ROOT / "docs" / "console.png"):
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_bytes(shot)

        assert log.errors == []
    finally:
        context.close()
