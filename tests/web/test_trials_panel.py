"""The page's trials panel in Chromium against the real server (issue 4, the page part).

The operator records the live session from the page (Record, a slider move, a marker, Stop),
the trial is listed as done with its sample count, and the stored trial (``GET
/api/trials/{id}`` and its CSV) has every sample contiguous and the marker with its label.
Replay puts the recorded samples in the charts (decimated to at most 4000 points) and the
time cursor's readout shows the recorded values at the cursor, checked against the CSV. The
download is the CSV. A fast trial posted through the API appears in the list without a
reload; a realtime one is aborted from the page; a trial is deleted from the page. No console
or page errors are allowed.
"""

from __future__ import annotations

import bisect
import csv
import io
import itertools
import math
from pathlib import Path
from typing import Any

import httpx
import pytest
from playwright.sync_api import Browser, Page, expect
from web_page_tools import CSV_HEADER, ConsoleLog, get_json, wait_number, without_3d_view

pytestmark = [pytest.mark.browser, pytest.mark.timeout(90)]

# eq. 37 with the paper's gain -50 N·mm and offset -100 N·mm: alpha = -50 E - 100.
TARGET_GRIP_AT_LEVEL_0_NMM = 100.0
TARGET_GRIP_AT_LEVEL_1_NMM = 150.0
LOOP_DT_S = 0.001  # the live loop's 1 kHz period
REPLAY_MAX_POINTS = 4000  # web/src/js/trials.js: points a replayed trial puts in each chart
MARKER_LABEL = "squeeze starts"


def _fast_document() -> dict[str, Any]:
    """A paper-grasp-like scenario (docs/design.md §7), shortened to 4 s, run at ``fast`` pace."""
    return {
        "name": "fast paper grasp",
        "duration_s": 4.0,
        "rate_hz": 1000,
        "seed": 3,
        "pace": "fast",
        "object": {
            "kind": "sponge",
            "contact_rad": 0.35,
            "stiffness_nmm_per_rad": 300.0,
            "damping_nmms_per_rad": 0.2,
        },
        "emg": {"kind": "steps", "steps": [[0.0, 0.0], [1.0, 0.6], [2.5, 1.0]]},
        "controller": {"epsilon": 0.00408, "rho": 0.015},
        "setpoint": {"gain_nmm": -50.0, "offset_nmm": -100.0},
    }


def _csv_rows(text: str) -> tuple[str, list[dict[str, float]]]:
    lines = text.splitlines()
    reader = csv.DictReader(io.StringIO(text))
    rows = [{k: float(v) if v != "" else math.nan for k, v in r.items()} for r in reader]
    return lines[0], rows


def _row(page: Page, trial_id: str) -> Any:
    return page.locator(f'#trials-body tr[data-id="{trial_id}"]')


def _set_cursor(page: Page, t_s: float) -> None:
    """Move the replay cursor (a range input) to ``t_s`` as a user's drag would end."""
    page.locator("#replay-cursor").fill(repr(t_s))


def test_record_replay_download(server: str, browser: Browser, tmp_path: Path) -> None:
    context = browser.new_context(viewport={"width": 1440, "height": 1000}, accept_downloads=True)
    without_3d_view(context, server)
    page = context.new_page()
    log = ConsoleLog(page)
    try:
        page.goto(server + "/")
        expect(page.locator("#conn-state")).to_have_text("connected", timeout=15_000)
        expect(page.locator(".panel-trials")).to_be_visible(timeout=10_000)
        slider = page.locator("#emg-slider")
        slider.focus()
        page.keyboard.press("Home")
        wait_number(page, "#target-grip", f"Math.abs(v - {TARGET_GRIP_AT_LEVEL_0_NMM}) < 0.05")

        # Record: the button turns into Stop and the marker button comes alive.
        page.locator("#record-name").fill("page recording")
        record = page.locator("#record")
        record.click()
        expect(record).to_have_text("Stop")
        expect(record).to_have_attribute("aria-pressed", "true")
        expect(page.locator("#marker")).to_be_enabled()
        trial_id = str(page.evaluate("window.myohand.trials.recordingId"))
        expect(_row(page, trial_id).locator(".col-status")).to_have_text("running", timeout=5_000)

        # E = 0 for a while, then the slider to E = 1 (Home, five PageUp steps of 0.2).
        page.wait_for_timeout(600)
        slider.focus()
        for _ in range(5):
            page.keyboard.press("PageUp")
        expect(page.locator("#emg-value")).to_have_text("1.00")
        wait_number(page, "#target-grip", f"Math.abs(v - {TARGET_GRIP_AT_LEVEL_1_NMM}) < 0.05")
        page.wait_for_timeout(300)
        page.locator("#marker-label").fill(MARKER_LABEL)
        page.locator("#marker").click()
        expect(page.locator("#trials-msg")).to_contain_text(f'Marker "{MARKER_LABEL}" at t =')
        page.wait_for_timeout(600)

        # Stop: the trial is listed as done with its sample count.
        record.click()
        expect(record).to_have_text("Record")
        expect(page.locator("#marker")).to_be_disabled()
        row = _row(page, trial_id)
        expect(row.locator(".col-status")).to_have_text("done", timeout=5_000)
        detail = get_json(server, f"/api/trials/{trial_id}")
        assert detail["status"] == "done"
        assert detail["kind"] == "recording"
        assert detail["name"] == "page recording"
        n = int(detail["n_samples"])
        # 0.6 + 0.3 + 0.6 s of waiting at 1 kHz, plus the clicks: well over 1500 samples.
        assert n > 1500
        expect(row.locator(".col-samples")).to_have_text(str(n))
        assert [m["label"] for m in detail["markers"]] == [MARKER_LABEL]
        marker_t_s = float(detail["markers"][0]["t_s"])

        # The stored samples: every loop sample, contiguous, in the columns of docs/design.md §7.
        csv_text = httpx.get(f"{server}/api/trials/{trial_id}/samples", timeout=10.0).text
        header, rows = _csv_rows(csv_text)
        assert header == CSV_HEADER
        assert len(rows) == n
        seq = get_json(server, f"/api/trials/{trial_id}/samples?format=json")["seq"]
        assert seq == list(range(n))
        t = [r["t_s"] for r in rows]
        steps = [b - a for a, b in itertools.pairwise(t)]
        assert min(steps) == pytest.approx(LOOP_DT_S, abs=1e-9)
        assert max(steps) == pytest.approx(LOOP_DT_S, abs=1e-9)
        # The slider move is in the recording: target 100 N·mm first, 150 N·mm after.
        grip_target = [-r["alpha_nmm"] for r in rows]
        assert grip_target[0] == pytest.approx(TARGET_GRIP_AT_LEVEL_0_NMM)
        i_move = next(i for i, g in enumerate(grip_target) if g > TARGET_GRIP_AT_LEVEL_0_NMM + 1)
        assert grip_target[-1] == pytest.approx(TARGET_GRIP_AT_LEVEL_1_NMM)
        assert 400 < i_move < n - 500
        assert t[i_move] < marker_t_s < t[-1]

        # Replay: the charts hold the recorded trial, decimated for drawing.
        row.get_by_role("button", name="Replay").click()
        bar = page.locator("#replay-bar")
        expect(bar).to_be_visible()
        expect(page.locator("#chart-mode")).to_have_text("replay")
        stride = max(1, math.ceil(n / REPLAY_MAX_POINTS))
        expected_points = math.ceil(n / stride)
        expect(bar).to_have_attribute("data-samples", str(n))
        for chart in ("#chart-grip", "#chart-angle", "#chart-torque", "#chart-emg"):
            expect(page.locator(chart)).to_have_attribute("data-points", str(expected_points))
        expect(row).to_have_attribute("aria-current", "true")

        # The cursor's readout is the recorded sample at the cursor (compare with the CSV).
        def check_readout(k: int) -> None:
            r = rows[k]
            expect(page.locator("#replay-time")).to_have_text(f"{r['t_s']:.3f}")
            expect(page.locator("#replay-target")).to_have_text(f"{-r['alpha_nmm']:.1f}")
            expect(page.locator("#replay-est")).to_have_text(f"{-r['xi_hat_nmm']:.1f}")
            expect(page.locator("#replay-true")).to_have_text(f"{-r['xi_true_nmm']:.1f}")
            expect(page.locator("#replay-theta")).to_have_text(f"{r['theta_rad']:.4f}")
            expect(page.locator("#replay-emg")).to_have_text(f"{r['emg']:.3f}")
            # the operate panel's readouts follow the cursor too
            expect(page.locator("#target-grip")).to_have_text(f"{-r['alpha_nmm']:.1f}")

        k_before = i_move // 2
        _set_cursor(page, t[k_before])
        check_readout(k_before)
        assert rows[k_before]["alpha_nmm"] == pytest.approx(-TARGET_GRIP_AT_LEVEL_0_NMM)
        expect(page.locator("#replay-target")).to_have_text("100.0")
        k_after = min(i_move + 500, n - 1)  # 0.5 s after the slider move: settling on 150
        _set_cursor(page, t[k_after])
        check_readout(k_after)
        expect(page.locator("#replay-target")).to_have_text("150.0")
        # The marker's button moves the cursor to the marker.
        page.get_by_role("button", name=f"Move the cursor to marker {MARKER_LABEL}").click()
        check_readout(bisect.bisect_right(t, marker_t_s + 1e-9) - 1)
        # The arrow key moves one sample.
        page.locator("#replay-cursor").focus()
        k_marker = bisect.bisect_right(t, marker_t_s + 1e-9) - 1
        page.keyboard.press("ArrowRight")
        check_readout(k_marker + 1)

        # Download: the CSV with the header of docs/design.md §7 and every sample.
        with page.expect_download() as info:
            page.locator("#replay-download").click()
        download = info.value
        assert download.suggested_filename == f"trial-{trial_id}.csv"
        saved = tmp_path / "download.csv"
        download.save_as(saved)
        lines = saved.read_text().splitlines()
        assert lines[0] == CSV_HEADER
        assert len(lines) - 1 == n

        # Back to live: the charts scroll again.
        page.locator("#replay-exit").click()
        expect(bar).to_be_hidden()
        expect(page.locator("#chart-mode")).to_have_text("live")

        # A fast trial posted through the API shows up in the page's list without a reload.
        # (as the page's operator: the page took the free lease when it loaded)
        lease = {"X-Myohand-Lease": page.evaluate("sessionStorage.getItem('myohand.lease')")}
        r = httpx.post(f"{server}/api/trials", json=_fast_document(), headers=lease, timeout=10.0)
        assert r.status_code == 201, r.text
        fast_id = str(r.json()["id"])
        assert r.headers["location"] == f"/api/trials/{fast_id}"
        fast_row = _row(page, fast_id)
        expect(fast_row.locator(".col-status")).to_have_text("done", timeout=20_000)
        expect(fast_row.locator(".col-pace")).to_have_text("fast")
        fast = get_json(server, f"/api/trials/{fast_id}")
        assert fast["status"] == "done"
        assert fast["n_samples"] == 4000  # 4 s at 1 kHz
        expect(fast_row.locator(".col-samples")).to_have_text("4000")
        # newest first: the fast trial is above the recording
        ids = page.locator("#trials-body tr").evaluate_all("rows => rows.map(r => r.dataset.id)")
        assert ids.index(fast_id) < ids.index(trial_id)

        # A realtime trial started by a script can be aborted from the page.
        realtime = {
            "name": "long hold",
            "duration_s": 60.0,
            "pace": "realtime",
            "emg": {"kind": "steps", "steps": [[0.0, 0.5]]},
        }
        r = httpx.post(f"{server}/api/trials", json=realtime, headers=lease, timeout=10.0)
        assert r.status_code == 201, r.text
        rt_id = str(r.json()["id"])
        rt_row = _row(page, rt_id)
        expect(rt_row.locator(".col-status")).to_contain_text("running", timeout=10_000)
        # it drives the live loop's EMG: E = 0.5, target grip 125 N·mm (eq. 37)
        wait_number(page, "#target-grip", "Math.abs(v - 125) < 0.05")
        expect(rt_row.get_by_role("button", name="Delete trial long hold")).to_be_disabled()
        rt_row.get_by_role("button", name=f"Abort trial long hold ({rt_id})").click()
        expect(rt_row.locator(".col-status")).to_have_text("aborted", timeout=10_000)
        assert get_json(server, f"/api/trials/{rt_id}")["status"] == "aborted"
        # the operator's slider level (E = 1) is restored afterwards
        wait_number(page, "#target-grip", f"Math.abs(v - {TARGET_GRIP_AT_LEVEL_1_NMM}) < 0.05")

        # Delete from the page: the row goes and the trial is gone from the store.
        fast_row.get_by_role("button", name=f"Delete trial fast paper grasp ({fast_id})").click()
        expect(fast_row).to_have_count(0, timeout=5_000)
        assert httpx.get(f"{server}/api/trials/{fast_id}", timeout=5.0).status_code == 404

        assert log.errors == []
    finally:
        context.close()
