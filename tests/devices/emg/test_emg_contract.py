"""One contract suite over every EmgSource: slider, script, LSL on localhost, BrainFlow's
synthetic board, serial EMG over a pseudo-terminal."""

from __future__ import annotations

import math
import time
from collections.abc import Iterator

import pytest
from emg_rigs import Rig, mean_level, poll, wait_until

from controller.core.emg import DEFAULT_LEVEL_CAP
from controller.devices.base import EmgReading, EmgSource
from controller.devices.emg.script import ScriptedEmg
from controller.devices.emg.slider import SliderEmg

KINDS = ["slider", "script", "lsl", "brainflow", "serial"]
STALE_S = 0.25
"""The safety supervisor's default EMG timeout."""


@pytest.fixture(params=KINDS)
def rig(request: pytest.FixtureRequest) -> Iterator[Rig]:
    kind = request.param
    if kind == "slider":
        slider = SliderEmg()
        yield Rig(slider, drive=slider.set_level)
        return
    if kind == "script":
        yield Rig(ScriptedEmg([[0.0, 0.25], [1.0, 1.0]]))
        return
    yield request.getfixturevalue(f"{kind}_rig")


def _opened(rig: Rig) -> EmgSource:
    rig.source.open()
    if rig.nominal_rate_hz is not None:  # a stream: wait for its first samples
        assert wait_until(lambda: poll(rig.source).age_s < 0.1, timeout_s=5.0)
    return rig.source


def _check_reading(reading: EmgReading, kind: str) -> None:
    assert isinstance(reading, EmgReading)
    assert math.isfinite(reading.level) and 0.0 <= reading.level <= DEFAULT_LEVEL_CAP
    assert math.isfinite(reading.age_s) and reading.age_s >= 0.0
    assert isinstance(reading.dropouts, int) and reading.dropouts >= 0
    assert isinstance(reading.rate_hz, float)
    assert isinstance(reading.raw, tuple)


def test_protocol_and_stats(rig: Rig) -> None:
    src = rig.source
    assert isinstance(src, EmgSource)
    assert isinstance(src.kind, str) and src.kind
    _opened(rig)
    _check_reading(poll(src), src.kind)
    stats = src.stats()
    assert stats["kind"] == src.kind


def test_rate_and_health(rig: Rig) -> None:
    src = _opened(rig)
    if rig.nominal_rate_hz is None:
        reading = poll(src)
        assert reading.age_s == 0.0  # operator-set levels are never stale
        assert math.isnan(reading.rate_hz)
        return
    # The rate is measured over a 1 s window.
    assert wait_until(lambda: math.isfinite(poll(src).rate_hz), timeout_s=3.0)
    nominal = rig.nominal_rate_hz
    assert wait_until(
        lambda: abs(poll(src).rate_hz - nominal) < 0.2 * nominal,
        timeout_s=3.0,
    ), poll(src)
    reading = poll(src)
    _check_reading(reading, src.kind)
    assert reading.dropouts == 0
    assert reading.age_s < 0.2
    assert len(reading.raw) == 1


def test_level_follows_the_signal(rig: Rig) -> None:
    src = _opened(rig)
    if isinstance(src, ScriptedEmg):
        t0 = time.perf_counter()
        assert src.poll(t0).level == 0.25
        assert src.poll(t0 + 0.5).level == 0.25
        assert src.poll(t0 + 1.0).level == 1.0
        return
    if rig.drive is None:  # the synthetic board: a live signal, no knob
        assert wait_until(lambda: poll(src).level > 0.01, timeout_s=3.0)
        return
    rig.drive(0.0)
    time.sleep(0.3)
    low = mean_level(src)
    rig.drive(1.0)
    assert wait_until(lambda: poll(src).level > 3.0 * low + 0.05, timeout_s=3.0)
    time.sleep(0.2)
    high = mean_level(src)
    assert high > 3.0 * low + 0.05
    rig.drive(0.0)
    assert wait_until(lambda: poll(src).level < 0.5 * high, timeout_s=3.0)


def test_silence_makes_the_stream_stale_and_close_is_idempotent(rig: Rig) -> None:
    src = _opened(rig)
    if rig.silence is not None:
        rig.silence()
        # The EMG watchdog condition: age grows past the supervisor's timeout.
        assert wait_until(lambda: poll(src).age_s > 2 * STALE_S, timeout_s=5.0)
        first = poll(src).age_s
        time.sleep(0.05)
        assert poll(src).age_s > first
    src.close()
    src.close()
    _check_reading(poll(src), src.kind)  # polling a closed source still answers
