"""The operator page in a real browser (Debian's Chromium via Playwright) against the real server.

One module-scoped ``myohand serve`` subprocess (simulated hand grasping the default sponge,
slider EMG) and one browser (fixtures in ``tests/web/conftest.py``). The test walks the
operator's path: the page connects and the charts fill at the loop rate, the slider sets the
level and the target and gauge follow, E-STOP takes the torque to zero (on the page and in
``GET /api/state``), Reset recovers, the controller panel re-designs and reports a refusal
inline. No console or page errors are allowed. A screenshot goes to ``artifacts/console.png``
(and to ``docs/console.png``, the README's, with ``MYOHAND_UPDATE_SCREENSHOT=1``).
"""

from __future__ import annotations

import os
import time
from typing import Any

import httpx
import pytest
from playwright.sync_api import Browser, expect
from web_page_tools import ROOT, ConsoleLog
from web_page_tools import number as _number
from web_page_tools import wait_number as _wait_number

pytestmark = [pytest.mark.browser, pytest.mark.timeout(120)]

# eq. 37 with the paper's gain -50 N·mm and offset -100 N·mm: E = 1 gives alpha = -150 N·mm.
TARGET_GRIP_AT_LEVEL_1_NMM = 150.0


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
        # The artifact every run; the README's copy only on request, so a test run leaves the
        # tracked tree untouched: MYOHAND_UPDATE_SCREENSHOT=1 make pytest.
        paths = [ROOT / "artifacts" / "console.png"]
        if os.environ.get("MYOHAND_UPDATE_SCREENSHOT"):
            paths.append(ROOT / "docs" / "console.png")
        for path in paths:
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_bytes(shot)

        assert log.errors == []
    finally:
        context.close()
