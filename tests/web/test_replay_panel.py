"""The page's "what if" replay in Chromium against the real server (issue 14, part 3).

The operator records the live session from the page (Record, slider up, Stop), picks the
recording (Replay in the trials list), sets another epsilon and runs the replay: the replay
is stored as a new trial linked to the recording (its row names the source), its target,
estimated and true grip are drawn over the grip chart (checked against the replay's stored
samples), and the metrics table shows source, replay and difference (checked against the
replay's ``metrics.replay``). Back to live removes the overlay. Screenshots of the charts
(the overlay) and of the replay bar (the table) go to ``artifacts/replay.png`` and
``artifacts/replay-metrics.png`` (and to ``docs/`` with ``MYOHAND_UPDATE_SCREENSHOT=1``).
No console or page errors are allowed.
"""

from __future__ import annotations

import math
import os
from pathlib import Path

import httpx
import pytest
from playwright.sync_api import Browser, expect
from web_page_tools import ROOT, ConsoleLog, get_json, wait_number, without_3d_view

pytestmark = [pytest.mark.browser, pytest.mark.timeout(120)]

EPSILON = 0.02  # a slower force loop than the live 0.00408: the overlay shows the lag
OVERLAY_LABELS = ["replay target", "replay estimated", "replay true"]


def _cell(page: object, metric: str, role: str) -> str:
    return page.locator(  # type: ignore[attr-defined,no-any-return]
        f'#whatif-table tr[data-metric="{metric}"] td[data-role="{role}"]'
    ).inner_text()


def _close(text: str, value: float | None) -> bool:
    if value is None:
        return text == "–"
    return math.isclose(float(text.split()[0]), value, rel_tol=2e-3, abs_tol=1e-9)


def test_replay_a_recording_with_another_epsilon(server: str, browser: Browser) -> None:
    context = browser.new_context(viewport={"width": 1440, "height": 1000})
    without_3d_view(context, server)
    page = context.new_page()
    log = ConsoleLog(page)
    try:
        page.goto(server + "/")
        expect(page.locator("#conn-state")).to_have_text("connected", timeout=15_000)
        expect(page.locator(".panel-trials")).to_be_visible(timeout=10_000)

        # Record from the page while E steps from 0 (target grip 100 N·mm) to 1.0 (150 N·mm).
        # The level is set as the page's operator over REST (the slider's own flow is
        # tests/web/test_trials_panel.py's; on a loaded machine its status round trips lag).
        def set_level(level: float) -> None:
            # The page's lease now (a page starved of CPU may have had to take it again).
            lease = {"X-Myohand-Lease": page.evaluate("sessionStorage.getItem('myohand.lease')")}
            r = httpx.put(f"{server}/api/emg", json={"level": level}, headers=lease, timeout=10.0)
            assert r.status_code in (200, 204), r.text

        set_level(0.0)
        wait_number(page, "#target-grip", "Math.abs(v - 100) < 0.05", timeout_ms=30_000)
        page.wait_for_timeout(1500)  # the hand closes on the sponge at E = 0
        page.locator("#record-name").fill("what-if source")
        page.locator("#record").click()
        expect(page.locator("#record")).to_have_text("Stop", timeout=30_000)
        source_id = str(page.evaluate("window.myohand.trials.recordingId"))
        page.wait_for_timeout(1000)
        set_level(1.0)
        wait_number(page, "#target-grip", "Math.abs(v - 150) < 0.05", timeout_ms=30_000)
        page.wait_for_timeout(1500)
        page.locator("#record").click()
        expect(page.locator("#record")).to_have_text("Record", timeout=30_000)
        row = page.locator(f'#trials-body tr[data-id="{source_id}"]')
        expect(row).to_have_attribute("data-status", "done", timeout=30_000)

        # Pick it: the what-if panel opens with the recording's own values as placeholders.
        row.locator('button[data-action="replay"]').click()
        panel = page.locator("#whatif")
        expect(panel).to_be_visible()
        expect(panel).to_have_attribute("data-source", source_id)
        source = get_json(server, f"/api/trials/{source_id}")
        live_eps = source["snapshot"]["controller"]["epsilon"]
        assert float(page.locator("#whatif-epsilon").get_attribute("placeholder")) == live_eps
        assert live_eps != EPSILON

        # Bad input is refused on the page, naming the field, and nothing is created.
        page.locator("#whatif-epsilon").fill("fast")
        page.locator("#whatif-run").click()
        expect(page.locator("#whatif-msg")).to_contain_text("epsilon: a number")
        page.locator("#whatif-epsilon").fill("-1")
        page.locator("#whatif-run").click()
        expect(page.locator("#whatif-msg")).to_contain_text("epsilon", timeout=10_000)
        expect(page.locator("#whatif-msg")).to_have_class("form-msg error")
        assert log.take_expected("422")  # the refused POST shows in the console

        page.locator("#whatif-epsilon").fill(str(EPSILON))
        page.locator("#whatif-run").click()
        expect(page.locator("#whatif-msg")).to_contain_text(
            "is drawn over the grip chart", timeout=60_000
        )
        replay_id = panel.get_attribute("data-replay")
        assert replay_id
        replay = get_json(server, f"/api/trials/{replay_id}")
        assert replay["status"] == "done" and replay["source_id"] == source_id
        assert replay["protocol"]["controller"]["epsilon"] == EPSILON
        # Linked in the list.
        expect(page.locator(f'#trials-body tr[data-id="{replay_id}"]')).to_have_attribute(
            "data-source", source_id, timeout=10_000
        )

        # The overlay: three more series on the grip chart, the replay's grips at the
        # recording's samples (decimated like the charts).
        grip = page.locator("#chart-grip")
        expect(grip).to_have_attribute("data-overlay", replay_id)
        labels = page.evaluate(
            "window.myohand.charts.plots[0].plot.series.slice(1).map(s => s.label)"
        )
        # The grip chart's own series (grips, and the trust band) come first.
        own = int(page.evaluate("window.myohand.charts.plots[0].spec.series.length"))
        assert labels[-3:] == OVERLAY_LABELS and len(labels) == own + 3
        shown = page.evaluate(
            """() => {
                const c = window.myohand.charts;
                return {stride: window.myohand.trials.replay.stride,
                        true_: c.overlay.columns.replay_true_grip_nmm,
                        target: c.overlay.columns.replay_target_grip_nmm};
            }"""
        )
        samples = get_json(server, f"/api/trials/{replay_id}/samples?format=json")
        src_samples = get_json(server, f"/api/trials/{source_id}/samples?format=json")
        seq = src_samples["seq"][:: shown["stride"]]
        assert len(shown["true_"]) == len(seq)
        for k in (0, len(seq) // 2, len(seq) - 1):
            assert shown["true_"][k] == -samples["xi_true_nmm"][seq[k]]
            assert shown["target"][k] == -samples["alpha_nmm"][seq[k]]
        # Another epsilon, the same EMG: the same target, another true grip.
        assert samples["alpha_nmm"] == [samples["alpha_nmm"][s] for s in src_samples["seq"]]
        comparison = replay["metrics"]["replay"]
        assert comparison["samples"]["max_abs_diff"]["alpha_nmm"] == 0.0
        assert comparison["samples"]["max_abs_diff"]["xi_true_nmm"] > 2.0

        # The metrics table: source, replay and difference, as the server computed them.
        table = page.locator("#whatif-table")
        expect(table).to_be_visible()
        for key in ("worst_settling_time_s", "max_overshoot_pct", "max_abs_steady_state_error_nmm"):
            cell = comparison["summary"][key]
            assert _close(_cell(page, key, "source"), cell["source"]), key
            assert _close(_cell(page, key, "replay"), cell["replay"]), key
            assert _close(_cell(page, key, "diff"), cell["diff"]), key
        segments = comparison["segments"]
        assert segments, "the recording has segments (slider at 0, then at 1.0)"
        last = segments[-1]
        metric = f"segment.{last['index']}.settling_time_s"
        assert _close(_cell(page, metric, "diff"), last["settling_time_s"]["diff"])
        diff_true = _cell(page, "samples.xi_true_nmm", "diff")
        assert _close(diff_true, comparison["samples"]["max_abs_diff"]["xi_true_nmm"])
        assert "% of the target's span" in diff_true

        page.locator("#chart-grip").scroll_into_view_if_needed()
        page.wait_for_timeout(300)
        shots = {
            "replay.png": page.locator(".panel-charts").screenshot(),
            "replay-metrics.png": page.locator("#replay-bar").screenshot(),
        }
        for name, shot in shots.items():
            paths = [ROOT / "artifacts" / name]
            if os.environ.get("MYOHAND_UPDATE_SCREENSHOT"):
                paths.append(ROOT / "docs" / name)
            for path in paths:
                Path(path).parent.mkdir(parents=True, exist_ok=True)
                Path(path).write_bytes(shot)

        # Back to live: the overlay goes with the replay.
        page.locator("#replay-exit").click()
        expect(panel).to_be_hidden()
        assert page.evaluate("window.myohand.charts.plots[0].plot.series.length") == 1 + own
        expect(grip).to_have_attribute("data-overlay", "")

        # The replay itself, opened from the list, shows its comparison with its source.
        page.locator(f'#trials-body tr[data-id="{replay_id}"] button[data-action="replay"]').click()
        expect(panel).to_be_visible()
        expect(page.locator("#whatif-table caption")).to_contain_text(source_id)
        key = "worst_settling_time_s"
        assert _close(_cell(page, key, "diff"), comparison["summary"][key]["diff"])
        assert log.errors == []
    finally:
        context.close()
