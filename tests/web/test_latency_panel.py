"""The latency budget on the page (issue 14, part 2), in Chromium against the real server.

The page answers the clock exchange and reports when frames arrived and were drawn; the
stacked bar then shows every stage with live figures, the page's own stages included, and
``/api/health`` has them too. A screenshot of the panel goes to ``artifacts/latency.png``
(and ``docs/latency.png`` with ``MYOHAND_UPDATE_SCREENSHOT=1``).
No timing is asserted: the figures only have to be there (timing targets are ``make bench``).
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import pytest
from playwright.sync_api import Browser, expect
from web_page_tools import ROOT, console_page, get_json

from controller.runtime.latency import STAGES

pytestmark = [pytest.mark.browser, pytest.mark.timeout(120)]


def test_the_stacked_bar_shows_live_figures(server: str, browser: Browser) -> None:
    with console_page(browser, server) as (page, log):
        # The page operates (it took the free lease): slider moves are commands, whose
        # "command" and "source" stages then have values.
        expect(page.locator("#operator-state")).to_have_text("operator (you)", timeout=15_000)
        slider = page.locator("#emg-slider")
        slider.focus()
        for _ in range(6):
            page.keyboard.press("PageUp")
            page.wait_for_timeout(150)
        # Every stage in the table, in order; the page's stages get values from its reports.
        page.wait_for_function(
            """() => {
                const rows = [...document.querySelectorAll('#latency-rows tr')];
                const row = (s) => rows.find((r) => r.dataset.stage === s);
                const n = (s) => Number(row(s)?.children[3].textContent);
                return rows.length === 7 && n('network') > 0 && n('draw') > 0 && n('command') > 0;
            }""",
            timeout=30_000,
        )
        rows = page.locator("#latency-rows tr")
        assert [rows.nth(i).get_attribute("data-stage") for i in range(7)] == list(STAGES)
        segments = page.locator("#latency-bar .latency-seg")
        assert segments.count() >= 5
        for i in range(segments.count()):
            p50 = float(segments.nth(i).get_attribute("data-p50") or "nan")
            assert math.isfinite(p50) and p50 >= 0
        bar = page.locator("#latency-bar").bounding_box()
        assert bar is not None and bar["width"] > 100
        expect(page.locator("#latency-clock")).to_contain_text("clock offset")
        expect(page.locator("#latency-total")).to_contain_text("ms")

        budget = get_json(server, "/api/health")["latency"]
        by_stage = {s["stage"]: s for s in budget["stages"]}
        assert [s["stage"] for s in budget["stages"]] == list(STAGES)
        for stage in ("network", "draw", "publish", "tick"):
            assert by_stage[stage]["n"] > 0 and math.isfinite(by_stage[stage]["p50_ms"])
        assert budget["clock"]["rtt_ms"] is not None and budget["clock"]["rtt_ms"] >= 0

        page.locator(".latency").scroll_into_view_if_needed()
        # The artifact every run; the docs' copy only on request (a test run leaves the
        # tracked tree untouched): MYOHAND_UPDATE_SCREENSHOT=1.
        shot = page.locator(".latency").screenshot()
        assert len(shot) > 1000
        paths = [Path(ROOT) / "artifacts" / "latency.png"]
        if os.environ.get("MYOHAND_UPDATE_SCREENSHOT"):
            paths.append(Path(ROOT) / "docs" / "latency.png")
        for path in paths:
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_bytes(shot)
        assert log.errors == []
