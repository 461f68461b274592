"""The page's EMG panel in Chromium against the real server (issue 5, the page part).

The operator chooses the EMG source from the page (slider, a script file, BrainFlow's
synthetic board, a raw serial stream) and ``GET /api/emg/sources`` follows; the processing
delay the page shows is the server's; the guided calibration ("relax", "squeeze", Apply) runs
from the page and ``GET /api/emg/calibration`` agrees with what it shows.

Two raw sources are calibrated:

- ``brainflow:synthetic?channel=6`` (a 35 Hz sine of constant amplitude): rest and max record
  the same signal, so which is larger is chance and Apply is either accepted or refused with
  409; the page must show whichever the server answered.
- a serial stream on a pseudo-terminal fed by this test with an 80 Hz sine (inside the
  20-450 Hz band) of amplitude 5 while "relaxed" and 50 while "squeezing": Apply maps them to
  E = 0 and E = 1, and the page's E and target grip follow (eq. 37: 100 and 150 N·mm).

No console or page errors are allowed except the 4xx responses provoked on purpose.
"""

from __future__ import annotations

import json
import math
import os
import pty
import threading
import time
import tty
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest
from playwright.sync_api import Browser, Page, expect
from web_page_tools import (
    ConsoleLog,
    get_json,
    number,
    running_server,
    wait_number,
    without_3d_view,
)

from controller.devices.emg.serial_emg import format_line

pytestmark = [pytest.mark.browser, pytest.mark.timeout(120)]

SCRIPT_LEVEL = 0.4
"""The scripted source's constant E: target grip 50·0.4 + 100 = 120 N·mm (eq. 37)."""
CAL_DURATION_S = 2.0
SERIAL_RATE_HZ = 1000.0
SINE_HZ = 80.0
REST_AMPLITUDE = 5.0
MAX_AMPLITUDE = 50.0


class SineFeeder(threading.Thread):
    """Writes ``t_us,value`` lines of a sine at ``SERIAL_RATE_HZ`` in real time to a pty."""

    def __init__(self, fd: int) -> None:
        super().__init__(name="serial-emg-feeder", daemon=True)
        self.fd = fd
        self.amplitude = REST_AMPLITUDE
        self.sent = 0
        self._halt = threading.Event()

    def run(self) -> None:
        t0 = time.perf_counter()
        period_us = 1e6 / SERIAL_RATE_HZ
        while not self._halt.wait(0.005):
            due = int((time.perf_counter() - t0) * SERIAL_RATE_HZ)
            data = b"".join(
                format_line(
                    round(k * period_us),
                    [self.amplitude * math.sin(2 * math.pi * SINE_HZ * k / SERIAL_RATE_HZ)],
                )
                for k in range(self.sent, due)
            )
            self.sent = due
            try:
                os.write(self.fd, data)
            except BlockingIOError:
                pass  # nobody reads the port yet: the data is lost, as from a real device

    def stop(self) -> None:
        self._halt.set()
        self.join(timeout=5.0)


@pytest.fixture(scope="module")
def script_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The console's EMG script folder (``script:`` from the page reads only there)."""
    return tmp_path_factory.mktemp("emg-scripts").resolve()


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory, script_dir: Path) -> Iterator[str]:
    """The console of these tests: scripts from ``script_dir``; and the test setting that lets
    the API open any serial port, since this test's device is a pseudo-terminal (/dev/pts/N),
    which the API refuses by default (it takes /dev/tty*, /dev/serial/*, COMn)."""
    env = {
        "MYOHAND_EMG_SCRIPT_DIR": str(script_dir),
        "MYOHAND_ALLOW_SERIAL_URL_HANDLERS": "true",
    }
    with running_server(tmp_path_factory.mktemp("data"), env=env) as base:
        yield base


@pytest.fixture
def serial_emg() -> Iterator[tuple[str, SineFeeder]]:
    """A pseudo-terminal carrying the sine stream: (device path, feeder)."""
    master, slave = pty.openpty()
    os.set_blocking(master, False)  # the feeder must never block on a full pty
    tty.setraw(slave)  # no line discipline: bytes pass as written
    feeder = SineFeeder(master)
    feeder.start()
    try:
        yield os.ttyname(slave), feeder
    finally:
        feeder.stop()
        for fd in (master, slave):
            os.close(fd)


def _active(server: str) -> dict[str, Any]:
    active: dict[str, Any] = get_json(server, "/api/emg/sources")["active"]
    return active


def _use_source(page: Page, url: str) -> None:
    page.locator("#emg-url").fill(url)
    page.locator("#emg-source-form button[type=submit]").click()
    expect(page.locator("#emg-msg")).to_have_text(f"EMG source is now {url}.", timeout=15_000)
    expect(page.locator("#emg-active")).to_have_text(url)


def _leading_number(text: str) -> float:
    return float(text.split()[0])


def _record(page: Page, phase: str, server: str) -> dict[str, Any]:
    """Record ``phase`` from the page; the progress shows; returns the server's result."""
    page.locator("#cal-rest" if phase == "rest" else "#cal-max").click()
    prompt = "Relax your arm" if phase == "rest" else "Squeeze"
    expect(page.locator("#cal-state")).to_contain_text(prompt)
    progress = page.locator("#cal-progress")
    expect(progress).to_be_visible()
    page.wait_for_function(
        "() => { const p = document.getElementById('cal-progress');"
        " return !p.hidden && p.value > 0.1 && p.value < 1; }",
        timeout=5_000,
    )
    expect(progress).to_be_hidden(timeout=10_000)
    cal = get_json(server, "/api/emg/calibration")
    assert cal["state"] == "idle"
    result: dict[str, Any] = cal["results"][phase]
    # the page's result is the server's: level (4 significant digits) and the sample count
    shown = page.locator(f"#cal-{phase}-result").inner_text()
    assert _leading_number(shown) == pytest.approx(result["level"], rel=1e-3)
    assert f"({result['n_samples']} samples)" in shown
    # the level is the envelope's mean over the last 80 % of the recording
    assert result["duration_s"] == CAL_DURATION_S
    return result


def _check_delay(page: Page, server: str) -> None:
    processing = _active(server)["processing"]
    delay_ms = float(processing["delay_ms"])
    expect(page.locator("#emg-delay-ms")).to_have_text(f"{delay_ms:.1f}")
    detail = page.locator("#emg-delay-detail").inner_text()
    assert f"band-pass {processing['band_delay_ms']:.1f}" in detail
    assert f"envelope {processing['envelope_delay_ms']:.1f}" in detail


def test_emg_source_and_calibration(
    server: str, browser: Browser, script_dir: Path, serial_emg: tuple[str, SineFeeder]
) -> None:
    context = browser.new_context(viewport={"width": 1440, "height": 1000})
    without_3d_view(context, server)
    page = context.new_page()
    log = ConsoleLog(page)
    try:
        page.goto(server + "/")
        expect(page.locator("#conn-state")).to_have_text("connected", timeout=15_000)
        expect(page.locator(".panel-emg")).to_be_visible(timeout=10_000)

        # The slider is the active source; no calibration for it.
        expect(page.locator("#emg-active")).to_have_text("slider")
        assert _active(server)["kind"] == "slider"
        expect(page.locator("#emg-kinds li")).to_have_count(5)
        expect(page.locator("#calibration")).to_be_hidden()
        expect(page.locator("#emg-slider")).to_be_enabled()
        page.locator("#emg-slider").focus()
        page.keyboard.press("Home")
        wait_number(page, "#target-grip", "Math.abs(v - 100) < 0.05")

        # A bad URL is refused with the server's reason; the slider stays.
        page.locator("#emg-url").fill("nonsense:here")
        page.locator("#emg-source-form button[type=submit]").click()
        expect(page.locator("#emg-msg")).to_contain_text("Refused: url:")
        assert _active(server)["kind"] == "slider"
        assert len(log.take_expected("status of 422")) == 1

        # A script file: E comes from it, the slider is read-only and follows.
        script = script_dir / "hold.json"
        script.write_text(json.dumps({"steps": [[0.0, SCRIPT_LEVEL]]}))
        _use_source(page, f"script:{script}")
        assert _active(server)["kind"] == "script"
        expect(page.locator("#emg-slider")).to_be_disabled()
        expect(page.locator("#emg-source-note")).to_be_visible()
        wait_number(page, "#target-grip", f"Math.abs(v - {50 * SCRIPT_LEVEL + 100}) < 0.05")
        expect(page.locator("#emg-value")).to_have_text(f"{SCRIPT_LEVEL:.2f}")

        # BrainFlow's synthetic board: raw EMG, so processing and calibration appear.
        synthetic = "brainflow:synthetic?channel=6"
        _use_source(page, synthetic)
        active = _active(server)
        assert active["url"] == synthetic and active["kind"] == "brainflow"
        assert active["calibratable"] is True
        expect(page.locator("#calibration")).to_be_visible()
        # 250 Hz board: the 20-450 Hz band-pass is limited below its Nyquist frequency (125 Hz)
        expect(page.locator("#emg-band")).to_contain_text("20–112.5 Hz")
        _check_delay(page, server)
        page.locator("#cal-duration").fill(str(CAL_DURATION_S))
        rest = _record(page, "rest", server)
        expect(page.locator("#cal-state")).to_have_text("rest recorded: now record max")
        expect(page.locator("#cal-apply")).to_be_disabled()
        top = _record(page, "max", server)
        expect(page.locator("#cal-apply")).to_be_enabled()
        page.locator("#cal-apply").click()
        cal = get_json(server, "/api/emg/calibration")
        if top["level"] > rest["level"]:
            expect(page.locator("#cal-msg")).to_contain_text("Calibration applied")
            assert cal["applied"] == {"rest": rest["level"], "max": top["level"]}
            expect(page.locator("#cal-state")).to_have_text("calibrated")
        else:
            # the same sine at "rest" and "max": max did not exceed rest, and the page says so
            expect(page.locator("#cal-msg")).to_contain_text(
                "Calibration refused: max (", timeout=5_000
            )
            expect(page.locator("#cal-msg")).to_contain_text("must exceed rest")
            expect(page.locator("#cal-state")).to_have_text(
                "max is not above rest: squeeze harder and record max again"
            )
            assert cal["applied"] is None
            assert len(log.take_expected("status of 409")) == 1
        expect(page.locator("#cal-applied")).to_have_text(
            "not applied"
            if cal["applied"] is None
            else f"rest {cal['applied']['rest']:.4g}, max {cal['applied']['max']:.4g}"
        )

        # A raw serial stream whose amplitude this test controls: a deterministic calibration.
        device, feeder = serial_emg
        serial_url = f"serial://{device}?rate={SERIAL_RATE_HZ:g}&mode=raw"
        _use_source(page, serial_url)
        assert _active(server)["kind"] == "serial"
        expect(page.locator("#cal-rest-result")).to_have_text("not recorded")  # a fresh flow
        expect(page.locator("#cal-applied")).to_have_text("not applied")
        expect(page.locator("#emg-connected")).to_have_text("connected", timeout=5_000)
        _check_delay(page, server)
        feeder.amplitude = REST_AMPLITUDE
        page.wait_for_timeout(500)  # the envelope settles on the resting amplitude
        rest = _record(page, "rest", server)
        feeder.amplitude = MAX_AMPLITUDE
        page.wait_for_timeout(500)
        top = _record(page, "max", server)
        # a band-passed, rectified, low-passed sine of amplitude A has the envelope 2A/pi: the
        # levels are in the amplitudes' ratio
        ratio = top["level"] / rest["level"]
        assert ratio == pytest.approx(MAX_AMPLITUDE / REST_AMPLITUDE, rel=0.1)
        page.locator("#cal-apply").click()
        expect(page.locator("#cal-msg")).to_contain_text("Calibration applied")
        cal = get_json(server, "/api/emg/calibration")
        assert cal["applied"] == {"rest": rest["level"], "max": top["level"]}
        expect(page.locator("#cal-state")).to_have_text("calibrated")
        expect(page.locator("#cal-applied")).to_have_text(
            f"rest {rest['level']:.4g}, max {top['level']:.4g}"
        )
        # the processor uses it (the panel polls the sources once a second)
        expect(page.locator("#emg-cal-values")).to_have_text(
            f"rest {rest['level']:.4g}, max {top['level']:.4g}", timeout=5_000
        )
        # squeezing (amplitude 50) is now E = 1 and the target grip 150 N·mm (eq. 37)
        wait_number(page, "#target-grip", "Math.abs(v - 150) < 3")
        assert abs(number(page, "#emg-value") - 1.0) < 0.05
        feeder.amplitude = REST_AMPLITUDE  # relaxing is E = 0, the target 100 N·mm
        wait_number(page, "#target-grip", "Math.abs(v - 100) < 3")

        # Back to the slider: it drives E again, from the slider's own level (0).
        _use_source(page, "slider")
        assert _active(server)["kind"] == "slider"
        expect(page.locator("#emg-slider")).to_be_enabled()
        expect(page.locator("#calibration")).to_be_hidden()
        expect(page.locator("#emg-value")).to_have_text("0.00")
        page.locator("#emg-slider").focus()
        for _ in range(5):
            page.keyboard.press("PageUp")
        expect(page.locator("#emg-value")).to_have_text("1.00")
        wait_number(page, "#target-grip", "Math.abs(v - 150) < 0.05")
        assert get_json(server, "/api/state")["sample"]["emg"] == pytest.approx(1.0)

        assert log.errors == []
    finally:
        context.close()
