"""The page's hand-model panel in Chromium against the real server (issue 14, part 1).

The operator sets a model mismatch on the simulated hand from the page (k_scale 1.3, c_scale
0.85), takes the object out, confirms the hand is free and calibrates: the identified spring
and damping the page shows are within 3 % of the set ones (and agree with
``GET /api/model/identification``), the measured-vs-model plots are drawn, the trust badge says
``do-not-trust`` for the damping (0.85 is below the free loop's stability limit), and after
"Apply identified model" it says ``good``. Before the apply, with the sponge back in and a
grasp, the trust band on the grip chart brackets the true grip, offset from the estimate by
the bias; after it the estimate is on the true grip. The screenshot goes to
``artifacts/identification.png`` (the panel) and ``artifacts/trust-band.png`` (the charts,
before the apply) and to ``docs/`` with ``MYOHAND_UPDATE_SCREENSHOT=1``. No console or page
errors are allowed.
"""

from __future__ import annotations

import os
import re
from pathlib import Path

import pytest
from playwright.sync_api import Browser, Page, expect
from web_page_tools import ConsoleLog, get_json, number, wait_number, without_3d_view

pytestmark = [pytest.mark.browser, pytest.mark.timeout(180)]

ROOT = Path(__file__).resolve().parents[2]
K_SCALE, C_SCALE = 1.3, 0.85


def _leading(page: Page, selector: str) -> float:
    text = page.locator(selector).inner_text()
    match = re.match(r"\s*(-?[0-9.]+(?:e-?[0-9]+)?)", text)
    assert match, f"{selector}: {text!r}"
    return float(match.group(1))


def _apply_object(page: Page, kind: str) -> None:
    page.locator("#obj-kind").select_option(kind)
    page.locator("#object-form button[type=submit]").click()
    expect(page.locator("#object-msg")).to_have_text("Applied.", timeout=10_000)


def _legend_at_newest(page: Page) -> dict[str, float]:
    """The grip chart's legend values with the cursor at the newest samples."""
    page.locator("#chart-grip").scroll_into_view_if_needed()
    box = page.locator("#chart-grip .u-over").bounding_box()
    assert box is not None
    page.mouse.move(box["x"] + box["width"] - 3, box["y"] + box["height"] / 2)
    values: dict[str, float] = page.evaluate(
        """() => Object.fromEntries([...document.querySelectorAll(
            '#chart-grip .u-legend .u-series')].map((row) => [
            row.querySelector('.u-label')?.textContent,
            Number(row.querySelector('.u-value')?.textContent)]))"""
    )
    page.mouse.move(5, 5)
    return values


def _save(shot: bytes, name: str) -> None:
    paths = [ROOT / "artifacts" / name]
    if os.environ.get("MYOHAND_UPDATE_SCREENSHOT"):
        paths.append(ROOT / "docs" / name)
    for path in paths:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(shot)


def test_calibrate_apply_and_trust_band(server: str, browser: Browser) -> None:
    context = browser.new_context(viewport={"width": 1440, "height": 1000})
    # The 3D view is not this test's business: in software WebGL it starves this small
    # machine's page while this test scrolls past it, so its frame gets an empty page.
    without_3d_view(context, server)
    page = context.new_page()
    log = ConsoleLog(page)
    try:
        page.goto(server + "/")
        expect(page.locator("#conn-state")).to_have_text("connected", timeout=15_000)
        expect(page.locator("#trust-level")).to_have_text(re.compile("degraded|do-not-trust"))
        assert get_json(server, "/api/model")["trust"]["source"] == "assumed"

        # The page takes the free lease once it has loaded its state: a click before that is
        # an observer's and changes nothing.
        page.wait_for_function("() => window.myohand.operator.isOperator", timeout=15_000)
        # Open the hand (with little damping the free loop is unstable), take the object out
        # and set the mismatch, all from the page.
        page.locator("#release").click()
        wait_number(page, "#angle", "v < 0.05", timeout_ms=15_000)
        _apply_object(page, "none")
        page.locator("#plant-k").fill(str(K_SCALE))
        page.locator("#plant-c").fill(str(C_SCALE))
        page.locator("#plant-form button[type=submit]").click()
        expect(page.locator("#plant-msg")).to_have_text("Applied.", timeout=10_000)

        # Not confirmed: the page refuses without asking the server.
        page.locator("#model-identify").click()
        expect(page.locator("#model-msg")).to_contain_text("Confirm first")
        page.locator("#model-confirm-free").check()
        page.locator("#model-duration").fill("8")
        page.locator("#model-identify").click()
        expect(page.locator("#model-progress")).to_be_visible(timeout=5_000)
        expect(page.locator("#trust-reason")).to_contain_text("Calibrating", timeout=5_000)
        expect(page.locator("#model-state")).to_have_text("done", timeout=40_000)
        expect(page.locator("#model-fit")).to_be_visible()

        ident = get_json(server, "/api/model/identification")
        spring, damping = _leading(page, "#fit-spring"), _leading(page, "#fit-damping")
        assert spring == pytest.approx(6.0 * K_SCALE, rel=0.03)
        assert damping == pytest.approx(27.5 * C_SCALE, rel=0.03)
        assert spring == pytest.approx(ident["fit"]["spring_nmm_per_rad"], rel=1e-3)
        assert damping == pytest.approx(ident["fit"]["damping_nmms_per_rad"], rel=1e-3)
        expect(page.locator("#fit-quality")).to_contain_text("R²")
        expect(page.locator("#model-fit-angle .uplot")).to_have_count(1)
        expect(page.locator("#model-fit-torque .uplot")).to_have_count(1)
        expect(page.locator("#trust-level")).to_have_text("do-not-trust", timeout=5_000)
        expect(page.locator("#trust-reasons li[data-code=damping]")).to_contain_text(
            "stability limit"
        )

        # Identified, not applied: the sponge back in and a grasp (the contact makes the loop
        # stable). The band on the grip chart is where the true grip is: it brackets the
        # simulator's true grip, offset from the estimate by the bias.
        _apply_object(page, "sponge")
        page.locator("#emg-slider").focus()
        page.keyboard.press("End")
        wait_number(page, "#est-grip", "v > 150", timeout_ms=15_000)
        # With this damping the loop on the sponge rings at 4 Hz, decaying in ~1.4 s; the
        # band is quasi-static (docs/identification.md), so read it once the ringing is gone.
        page.wait_for_timeout(8000)
        values = _legend_at_newest(page)
        low, high = values["trust band low"], values["trust band high"]
        assert low - 0.5 <= values["true −xi"] <= high + 0.5, values
        assert abs(values["estimated −xi_hat"] - values["true −xi"]) > 0.5, values
        _save(page.locator(".panel-charts").screenshot(), "trust-band.png")

        page.locator("#model-apply").click()
        expect(page.locator("#model-msg")).to_contain_text("Applied", timeout=15_000)
        expect(page.locator("#model-source")).to_have_text("identified")
        expect(page.locator("#trust-level")).to_have_text("good", timeout=5_000)
        assert get_json(server, "/api/model")["trust"]["level"] == "good"
        page.wait_for_timeout(2500)
        values = _legend_at_newest(page)
        low, high = values["trust band low"], values["trust band high"]
        assert abs(values["estimated −xi_hat"] - values["true −xi"]) < 0.5, values
        assert low - 0.5 <= values["true −xi"] <= high + 0.5, values
        assert number(page, "#est-grip") > 150
        _save(page.locator(".panel-model").screenshot(), "identification.png")
        assert log.errors == []
    finally:
        context.close()
