"""The operator page and the operator lease, in a real browser against the real server.

The server runs with ``MYOHAND_LEASE_MODE=always`` (``server.security``): even the page on
loopback is an observer until it takes the lease. The test walks the operator's path: the
header shows "observer" and a slider command is refused (the reason on the page, alpha
unchanged in ``GET /api/state``); Take control makes the page the operator and the slider sets
alpha to -150 N·mm (eq. 37, E = 1); a second client takes the lease over, the page shows
"held by ..." and its next slider command is refused; E-STOP from the page still zeroes the
torque (stopping is never gated by the lease). No console or page errors are allowed.
"""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import httpx
import pytest
from playwright.sync_api import Browser, expect
from web_page_tools import ConsoleLog, running_server
from web_page_tools import wait_number as _wait_number

pytestmark = [pytest.mark.browser, pytest.mark.timeout(90)]

# eq. 37 with the paper's gain -50 N·mm and offset -100 N·mm: E = 0 gives alpha = -100 N·mm,
# E = 1 gives alpha = -150 N·mm.
ALPHA_AT_LEVEL_0_NMM = -100.0
ALPHA_AT_LEVEL_1_NMM = -150.0
SECOND_CLIENT = "bench-2"


@pytest.fixture(scope="module")
def lease_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """Base URL of a ``myohand serve`` whose every client needs the lease to change state."""
    with running_server(
        tmp_path_factory.mktemp("lease-data"), env={"MYOHAND_LEASE_MODE": "always"}
    ) as base:
        yield base


def _sample(base: str) -> dict[str, Any]:
    r = httpx.get(f"{base}/api/state", timeout=5.0)
    r.raise_for_status()
    sample: dict[str, Any] = r.json()["sample"]
    return sample


def test_page_takes_and_loses_the_operator_lease(lease_server: str, browser: Browser) -> None:
    base = lease_server
    context = browser.new_context(viewport={"width": 1440, "height": 1000})
    page = context.new_page()
    log = ConsoleLog(page)
    operator_state = page.locator("#operator-state")
    operator_msg = page.locator("#operator-msg")
    slider = page.locator("#emg-slider")
    try:
        page.goto(base + "/")
        expect(page.locator("#conn-state")).to_have_text("connected", timeout=15_000)
        expect(operator_state).to_have_text("observer")
        assert httpx.get(f"{base}/api/operator", timeout=5.0).json()["held"] is False

        # Observer: the slider command is refused with the server's reason, E stays 0.
        _wait_number(page, "#target-grip", f"Math.abs(v - {-ALPHA_AT_LEVEL_0_NMM}) < 0.05")
        slider.focus()
        page.keyboard.press("PageUp")
        expect(operator_msg).to_contain_text("observers cannot change state")
        expect(page.locator("#emg-value")).to_have_text("0.00")  # the handle goes back
        sample = _sample(base)
        assert sample["emg"] == 0.0
        assert sample["alpha_nmm"] == pytest.approx(ALPHA_AT_LEVEL_0_NMM, abs=0.05)

        # Take control: the page holds the lease and the slider drives alpha.
        page.locator("#operator-take").click()
        expect(operator_state).to_have_text("operator (you)")
        expect(page.locator("#operator-take")).to_have_text("Release control")
        operator = httpx.get(f"{base}/api/operator", timeout=5.0).json()
        assert operator["held"] is True
        page_client = operator["client_id"]
        assert page_client.startswith("page-")
        slider.focus()
        page.keyboard.press("Home")
        for _ in range(5):
            page.keyboard.press("PageUp")
        expect(page.locator("#emg-value")).to_have_text("1.00")
        _wait_number(page, "#target-grip", f"Math.abs(v - {-ALPHA_AT_LEVEL_1_NMM}) < 0.05")
        sample = _sample(base)
        assert sample["emg"] == pytest.approx(1.0)
        assert sample["alpha_nmm"] == pytest.approx(ALPHA_AT_LEVEL_1_NMM, abs=0.05)

        # A second client takes over: the page learns it from the `lease` event.
        r = httpx.post(
            f"{base}/api/operator/takeover", json={"client_id": SECOND_CLIENT}, timeout=5.0
        )
        r.raise_for_status()
        assert r.json()["previous_client_id"] == page_client
        expect(operator_state).to_have_text(f"held by {SECOND_CLIENT}")
        expect(operator_msg).to_contain_text(f"{SECOND_CLIENT} took over")
        expect(page.locator("#operator-take")).to_have_text("Take control")

        # Its next slider command is refused: E and alpha stay where the page left them.
        slider.focus()
        page.keyboard.press("Home")
        expect(operator_msg).to_contain_text(f"taken over by '{SECOND_CLIENT}'")
        expect(page.locator("#emg-value")).to_have_text("1.00")
        sample = _sample(base)
        assert sample["emg"] == pytest.approx(1.0)
        assert sample["alpha_nmm"] == pytest.approx(ALPHA_AT_LEVEL_1_NMM, abs=0.05)

        # E-STOP needs no lease: the torque goes to zero on the page and in the server.
        page.locator("#estop").click()
        _wait_number(page, "#torque", "v === 0")
        state = httpx.get(f"{base}/api/state", timeout=5.0).json()
        assert state["sample"]["torque_nmm"] == 0.0
        assert state["safety"]["tripped"] is True
        assert httpx.get(f"{base}/api/operator", timeout=5.0).json()["client_id"] == SECOND_CLIENT

        # A renewal racing the take-over may be refused (Chromium logs that 409); nothing else.
        log.take_expected("/api/operator/lease)")
        assert log.errors == []
    finally:
        context.close()
