"""The page's studies panel in Chromium against the real server (issue 15, the page part).

The operator starts a grid study from the page; it is listed with progress from the
websocket's ``study`` frames and ends ``done``; Show draws the heat map of a metric over two
chosen parameters, each cell the worst value over the other parameters, checked against the
stored runs; Replay on the worst run runs its document as a fast trial and opens it in the
trials panel. No console or page errors are allowed. A screenshot of the panel goes to
``artifacts/studies.png`` (and ``docs/studies.png`` with ``MYOHAND_UPDATE_SCREENSHOT=1``).
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest
from playwright.sync_api import Browser, expect
from web_page_tools import ROOT, ConsoleLog, get_json, without_3d_view

pytestmark = [pytest.mark.browser, pytest.mark.timeout(420)]


def test_start_show_heat_map_and_replay_the_worst(server: str, browser: Browser) -> None:
    context = browser.new_context(viewport={"width": 1440, "height": 1000})
    without_3d_view(context, server)
    page = context.new_page()
    # Generous: the machine these run on is shared, and Chromium's software WebGL (the 3D
    # view) can starve the page's main thread for tens of seconds under load.
    page.set_default_timeout(90_000)
    log = ConsoleLog(page)
    try:
        page.goto(server + "/")
        expect(page.locator("#conn-state")).to_have_text("connected", timeout=15_000)
        panel = page.locator(".panel-studies")
        expect(panel).to_be_visible(timeout=10_000)
        panel.scroll_into_view_if_needed()
        for field, value in (("name", "page study"), ("duration", "2"),
                             ("grid-epsilon", "0.004,0.008"), ("grid-stiffness", "100,300"),
                             ("grid-k_scale", "1,1.3")):  # fmt: skip
            # Set in the page: on a loaded 2-core machine the 3D view's software WebGL can
            # starve Playwright's actionability checks of a typed fill for 30 s.
            box = page.locator(f"#study-{field}")
            box.evaluate("(e, v) => { e.value = v; e.dispatchEvent(new Event('input')); }", value)
            expect(box).to_have_value(value)
        page.locator("#study-start").click(timeout=60_000)
        expect(page.locator("#studies-msg")).to_contain_text("8 runs", timeout=10_000)
        row = page.locator("#studies-body tr").first
        expect(row.locator("td").nth(3)).to_have_text("done", timeout=120_000)
        expect(row.locator("td").nth(4)).to_have_text("8/8")
        study_id = row.get_attribute("data-id")
        # Progress reached the page as websocket frames, the last one "done".
        last = page.evaluate(f"window.myohand.studies.progress.get('{study_id}')")
        assert last["status"] == "done" and last["done"] == last["total"] == 8

        row.get_by_role("button", name="Show").click()
        expect(page.locator("#study-view")).to_be_visible()
        page.locator("#study-metric").select_option("max_abs_estimation_error_nmm")
        page.locator("#study-x").select_option("epsilon")
        page.locator("#study-y").select_option("k_scale")
        expect(page.locator("#study-heatmap")).to_have_attribute("data-cells", "4")
        # Each cell: the worst value over stiffness, computed here from the stored runs.
        cols = get_json(server, f"/api/studies/{study_id}/runs")["columns"]
        expected: dict[tuple[float, float], float] = {}
        for e, k, v in zip(cols["epsilon"], cols["k_scale"], cols["max_abs_estimation_error_nmm"],
                           strict=True):  # fmt: skip
            expected[(e, k)] = max(v, expected.get((e, k), v))
        grid = page.evaluate(
            """async () => {
                const m = await import('/js/studies.js');
                const s = window.myohand.studies.selected;
                return m.heatGrid(s.columns, 'max_abs_estimation_error_nmm', 'epsilon', 'k_scale');
            }"""
        )
        assert grid["xLabels"] == ["0.004", "0.008"] and grid["yLabels"] == ["1", "1.3"]
        for iy, k in enumerate((1.0, 1.3)):
            for ix, e in enumerate((0.004, 0.008)):
                assert grid["cells"][iy][ix] == expected[(e, k)]
        # +30 % spring mismatch biases the estimate: the k_scale 1.3 row is the darker one.
        assert min(grid["cells"][1]) > max(grid["cells"][0])
        expect(page.locator("#study-summary")).to_contain_text("8/8 runs ok")
        worst = page.locator("#study-worst li")
        expect(worst).to_have_count(5)

        page.locator("#study-metric").select_option("max_abs_steady_state_error_nmm")
        page.locator("#study-y").select_option("stiffness")
        expect(page.locator("#study-heatmap")).to_have_attribute("data-cells", "4")
        shot = panel.screenshot()
        paths = [ROOT / "artifacts" / "studies.png"]
        if os.environ.get("MYOHAND_UPDATE_SCREENSHOT"):
            paths.append(ROOT / "docs" / "studies.png")
        for path in paths:
            Path(path).parent.mkdir(parents=True, exist_ok=True)
            Path(path).write_bytes(shot)

        # Replay the worst run: a fast trial with its document, opened in the trials panel.
        worst.first.get_by_role("button", name="Replay").click()
        expect(page.locator("#studies-msg")).to_contain_text("replayed as trial", timeout=60_000)
        expect(page.locator("#replay-bar")).to_be_visible()
        trial_id = page.evaluate("window.myohand.trials.replay.id")
        trial = get_json(server, f"/api/trials/{trial_id}")
        summary = get_json(server, f"/api/studies/{study_id}")["summary"]
        assert trial["protocol"]["controller"] == summary["worst"][0]["document"]["controller"]
        assert trial["protocol"]["hand"]["k_scale"] == summary["worst"][0]["k_scale"]
        assert log.errors == []
    finally:
        context.close()
