"""LslEmg against real pylsl outlets on this machine: resolution, channels, modes, staleness."""

from __future__ import annotations

import math
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from emg_rigs import CALIBRATION, Feeder, make_lsl_outlet, mean_level, poll, unique, wait_until

from controller.devices.emg._stream import EmgSourceError
from controller.devices.emg.lsl import LslEmg


def test_resolves_by_type_and_uses_the_chosen_channel() -> None:
    stream_type = unique("H7EMG")
    outlet = make_lsl_outlet(unique("h7-typed"), n_channels=3, stream_type=stream_type)
    feeder = Feeder(
        lambda b, _: outlet.push_chunk(b.astype(np.float32)), n_channels=3, signal_channel=2
    )
    feeder.level = 1.0
    feeder.start()
    on_signal = LslEmg(stream_type=stream_type, channel=2, calibration=CALIBRATION)
    on_silence = LslEmg(stream_type=stream_type, channel=0, calibration=CALIBRATION)
    try:
        on_signal.open()
        on_silence.open()
        assert on_signal.mode == "raw"
        assert wait_until(lambda: poll(on_signal).level > 0.1)
        assert mean_level(on_silence) < 0.01 * mean_level(on_signal)
        stats: dict[str, Any] = on_signal.stats()
        assert stats["stream"]["channel_count"] == 3
        assert math.isfinite(stats["time_correction_s"])
        assert abs(stats["time_correction_s"]) < 0.01  # same host: offset ~0
        assert len(poll(on_signal).raw) == 1
    finally:
        feeder.stop()
        on_signal.close()
        on_silence.close()


def test_level_stream_is_taken_as_e() -> None:
    import pylsl

    name = unique("h7-level")
    info = pylsl.StreamInfo(name, "EMGLevel", 1, 0.0, pylsl.cf_float32, name)  # irregular rate
    outlet = pylsl.StreamOutlet(info)
    src = LslEmg(name=name)
    try:
        src.open()
        assert src.mode == "level" and src.processor is None
        for value, expected in ((0.4, 0.4), (1.5, 1.5), (7.0, 2.0), (-1.0, 0.0)):
            outlet.push_sample([value])
            assert wait_until(lambda e=expected: abs(poll(src).level - e) < 1e-6)  # type: ignore[misc]
        with pytest.raises(Exception, match="not raw EMG"):
            src.record_envelope(2.0)
    finally:
        src.close()


def test_forced_raw_mode_refuses_an_irregular_stream() -> None:
    import pylsl

    name = unique("h7-irregular")
    outlet = pylsl.StreamOutlet(pylsl.StreamInfo(name, "EMG", 1, 0.0, pylsl.cf_float32, name))
    src = LslEmg(name=name, mode="raw")
    with pytest.raises(ValueError, match="regular sample rate"):
        src.open()
    src.close()
    del outlet


def test_missing_stream_is_a_clear_error() -> None:
    src = LslEmg(name=unique("h7-nobody"), resolve_timeout_s=0.3)
    with pytest.raises(EmgSourceError, match=r"no LSL stream with name .* within 0.3 s"):
        src.open()


def test_gaps_are_counted_as_dropouts(lsl_rig) -> None:
    src = lsl_rig.source
    src.open()
    assert wait_until(lambda: poll(src).age_s < 0.1)
    assert poll(src).dropouts == 0
    lsl_rig.feeder.skip = 50  # 50 ms of samples never sent: one gap in the timestamps
    assert wait_until(lambda: poll(src).dropouts >= 1, timeout_s=3.0)


def test_sender_killed_then_age_grows_past_the_watchdog_timeout() -> None:
    # The stream disappears as it does in a lab: the sending process dies (SIGKILL).
    name = unique("h7-killed")
    sender = subprocess.Popen(
        [sys.executable, str(Path(__file__).with_name("lsl_sender.py")), name],
        stdout=subprocess.PIPE,
        text=True,
    )
    src = LslEmg(name=name, resolve_timeout_s=5.0)
    try:
        assert sender.stdout is not None and sender.stdout.readline().strip() == "ready"
        src.open()
        assert wait_until(lambda: poll(src).age_s < 0.1, timeout_s=5.0)
        sender.kill()
        sender.wait(timeout=5.0)
        t0 = time.perf_counter()
        assert wait_until(lambda: poll(src).age_s > 0.5, timeout_s=5.0)
        # age is measured from the last sample, not from when we started looking
        assert poll(src).age_s >= time.perf_counter() - t0 - 0.1
        assert src.stats()["errors"] == 0  # the inlet waits for recovery quietly
    finally:
        src.close()
        if sender.poll() is None:
            sender.kill()
            sender.wait(timeout=5.0)


def test_a_vanished_lsl_stream_trips_the_supervisors_emg_watchdog() -> None:
    # End to end: the sender process dies, the source's age grows, and the safety supervisor
    # (as the control loop calls it every tick) holds the last good level and raises the event.
    from controller.runtime.events import EventBus
    from controller.runtime.supervisor import SafetyLimits, SafetySupervisor

    bus = EventBus()
    seen: list[dict[str, Any]] = []
    bus.subscribe(seen.append)
    supervisor = SafetySupervisor(SafetyLimits(emg_timeout_s=0.25, emg_stale_action="hold"), bus)
    name = unique("h7-watchdog")
    sender = subprocess.Popen(
        [sys.executable, str(Path(__file__).with_name("lsl_sender.py")), name],
        stdout=subprocess.PIPE,
        text=True,
    )
    src = LslEmg(name=name, resolve_timeout_s=5.0)
    try:
        assert sender.stdout is not None and sender.stdout.readline().strip() == "ready"
        src.open()
        assert wait_until(lambda: poll(src).age_s < 0.1, timeout_s=5.0)
        reading = poll(src)
        good = supervisor.filter_emg(reading.level, reading.age_s)
        assert good == reading.level and not supervisor.state().get("emg_stale", False)
        sender.kill()
        sender.wait(timeout=5.0)

        def tripped() -> bool:
            r = poll(src)
            return supervisor.filter_emg(r.level, r.age_s) == good and r.age_s > 0.25

        assert wait_until(tripped, timeout_s=5.0)
        bus.flush()
        kinds = [(e.get("kind"), e.get("cause")) for e in seen]
        assert ("warning", "emg_stale") in kinds, kinds
    finally:
        src.close()
        if sender.poll() is None:
            sender.kill()
            sender.wait(timeout=5.0)
