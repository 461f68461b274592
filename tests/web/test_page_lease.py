"""The operator page and the operator lease, in a real browser against the real server.

A page is never the implicit operator (server.security): it takes the free lease when it
loads. The test walks two operators' path: page A takes the lease and its slider sets alpha
to -150 N·mm (eq. 37, E = 1); page B, opened next, is an observer ("held by ...") whose slider
is refused; B asks for control, A's page shows who asks (client id and address), A keeps it —
B is told it was refused; B asks again, A hands over — B is the operator, A's slider is now
refused; E-STOP from the observer A still zeroes the torque, and its Reset is refused. A
screenshot of the hand-over request goes to artifacts/handover.png (docs/ with
MYOHAND_UPDATE_SCREENSHOT=1). No console or page errors
are allowed.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from playwright.sync_api import Browser, Page, expect
from web_page_tools import ConsoleLog, running_server, without_3d_view
from web_page_tools import wait_number as _wait_number

pytestmark = [pytest.mark.browser, pytest.mark.timeout(120)]

# eq. 37 with the paper's gain -50 N·mm and offset -100 N·mm: E = 0 gives alpha = -100 N·mm,
# E = 1 gives alpha = -150 N·mm.
ALPHA_AT_LEVEL_0_NMM = -100.0
ALPHA_AT_LEVEL_1_NMM = -150.0
ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def lease_server(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """Base URL of a default ``myohand serve`` (lease mode ``remote``)."""
    with running_server(tmp_path_factory.mktemp("lease-data")) as base:
        yield base


def _sample(base: str) -> dict[str, Any]:
    r = httpx.get(f"{base}/api/state", timeout=5.0)
    r.raise_for_status()
    sample: dict[str, Any] = r.json()["sample"]
    return sample


def _open(browser: Browser, base: str) -> tuple[Any, Page, ConsoleLog]:
    context = browser.new_context(viewport={"width": 1440, "height": 1000})
    without_3d_view(context, base)
    page = context.new_page()
    log = ConsoleLog(page)
    page.goto(base + "/")
    expect(page.locator("#conn-state")).to_have_text("connected", timeout=15_000)
    return context, page, log


def _slide_to(page: Page, key: str, presses: int = 1) -> None:
    slider = page.locator("#emg-slider")
    slider.focus()
    for _ in range(presses):
        page.keyboard.press(key)


def test_two_pages_hand_the_lease_over(lease_server: str, browser: Browser) -> None:
    base = lease_server
    ctx_a, a, log_a = _open(browser, base)
    ctx_b: Any = None
    try:
        # A, the first page, takes the free lease by itself and drives alpha.
        expect(a.locator("#operator-state")).to_have_text("operator (you)", timeout=10_000)
        holder = httpx.get(f"{base}/api/operator", timeout=5.0).json()["client_id"]
        assert holder.startswith("page-")
        _slide_to(a, "Home")
        _slide_to(a, "PageUp", 5)
        expect(a.locator("#emg-value")).to_have_text("1.00")
        _wait_number(a, "#target-grip", f"Math.abs(v - {-ALPHA_AT_LEVEL_1_NMM}) < 0.05")
        assert _sample(base)["alpha_nmm"] == pytest.approx(ALPHA_AT_LEVEL_1_NMM, abs=0.05)

        # B, opened next, is an observer; its slider is refused, alpha stays.
        ctx_b, b, log_b = _open(browser, base)
        expect(b.locator("#operator-state")).to_have_text(f"held by {holder}", timeout=10_000)
        _slide_to(b, "Home")
        expect(b.locator("#operator-msg")).to_contain_text(f"held by '{holder}'")
        assert _sample(base)["emg"] == pytest.approx(1.0)
        b_id = b.evaluate("sessionStorage.getItem('myohand.client_id')")

        # B asks; A's page shows who asks and from where; A keeps control.
        b.locator("#operator-take").click()
        expect(b.locator("#operator-msg")).to_contain_text(f"Asking {holder}")
        dialog = a.locator("#handover")
        expect(dialog).to_be_visible(timeout=5_000)
        expect(a.locator("#handover-text")).to_have_text(
            f"{b_id} (127.0.0.1) asks to take control of the hand."
        )
        expect(a.locator("#handover-left")).to_contain_text("Refused automatically in")
        shot = a.screenshot(clip={"x": 0, "y": 0, "width": 1440, "height": 260})
        # The artifact every run; docs/handover.png only with MYOHAND_UPDATE_SCREENSHOT=1.
        paths = [ROOT / "artifacts" / "handover.png"]
        if os.environ.get("MYOHAND_UPDATE_SCREENSHOT"):
            paths.append(ROOT / "docs" / "handover.png")
        for path in paths:
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_bytes(shot)
        # The request takes no focus: Space (with no control focused) is still the e-stop.
        a.evaluate("document.activeElement && document.activeElement.blur()")
        assert a.evaluate("document.activeElement === document.body")
        a.keyboard.press("Space")
        _wait_number(a, "#torque", "v === 0")
        assert httpx.get(f"{base}/api/state", timeout=5.0).json()["safety"]["tripped"] is True
        a.locator("#handover-refuse").click()
        expect(dialog).to_be_hidden()
        expect(b.locator("#operator-msg")).to_contain_text("refused to hand the lease over")
        expect(a.locator("#operator-state")).to_have_text("operator (you)")
        expect(b.locator("#operator-state")).to_have_text(f"held by {holder}")
        a.locator("#reset").click()  # the operator clears the Space e-stop
        expect(a.locator("#safety-state")).not_to_contain_text("E-STOP", timeout=10_000)
        # B was refused: it waits before asking again (the holder is not asked in a loop).
        b.locator("#operator-take").click()
        expect(b.locator("#operator-msg")).to_contain_text("ask again in")
        expect(dialog).to_be_hidden()
        b.wait_for_timeout(5_500)  # handover_timeout_s

        # B asks again; A hands over: B operates, A is an observer.
        b.locator("#operator-take").click()
        expect(dialog).to_be_visible(timeout=5_000)
        a.locator("#handover-accept").click()
        expect(b.locator("#operator-state")).to_have_text("operator (you)", timeout=10_000)
        expect(a.locator("#operator-state")).to_have_text(f"held by {b_id}", timeout=10_000)
        assert httpx.get(f"{base}/api/operator", timeout=5.0).json()["client_id"] == b_id
        _slide_to(b, "Home")
        expect(b.locator("#emg-value")).to_have_text("0.00")
        _wait_number(b, "#target-grip", f"Math.abs(v - {-ALPHA_AT_LEVEL_0_NMM}) < 0.05")
        _slide_to(a, "PageUp")
        expect(a.locator("#operator-msg")).to_contain_text(f"held by '{b_id}'")
        assert _sample(base)["emg"] == 0.0

        # E-STOP needs no lease; Reset does.
        a.locator("#estop").click()
        _wait_number(a, "#torque", "v === 0")
        state = httpx.get(f"{base}/api/state", timeout=5.0).json()
        assert state["sample"]["torque_nmm"] == 0.0 and state["safety"]["tripped"] is True
        a.locator("#reset").click()
        expect(a.locator("#operator-msg")).to_contain_text(f"held by '{b_id}'")
        assert httpx.get(f"{base}/api/state", timeout=5.0).json()["safety"]["tripped"] is True
        b.locator("#reset").click()
        expect(b.locator("#safety-state")).not_to_contain_text("E-STOP", timeout=10_000)

        # Refused commands are logged by Chromium as failed requests (409, 429); nothing else.
        for log in (log_a, log_b):
            log.take_expected("409")
            log.take_expected("429")
        assert log_a.errors == [] and log_b.errors == []
    finally:
        ctx_a.close()
        if ctx_b is not None:
            ctx_b.close()
