"""LslOutlet: the grip/target/angle/feedback stream a lab recorder sees."""

from __future__ import annotations

import xml.etree.ElementTree as ET

import numpy as np
import pytest
from emg_rigs import unique, wait_until

from controller.columns import SAMPLE_COLUMNS
from controller.devices.lsl_outlet import LslOutlet
from controller.runtime.telemetry import TelemetryRing

COLUMNS = SAMPLE_COLUMNS


def _append(ring: TelemetryRing, i: int) -> None:
    row = np.array([i * 1e-3, 0.5, -125.0, -120.0 - i, np.nan, 0.3 + 1e-4 * i, 40.0, 0.25])
    ring.append(row)


def test_outlet_publishes_every_sample_with_labels_units_and_loop_timing() -> None:
    import pylsl

    ring = TelemetryRing(COLUMNS, capacity=4096)
    for i in range(100):  # history before start is not re-sent
        _append(ring, i)
    name = unique("h7-myohand")
    # reanchor_s 1 s: a loaded test machine must not make the stamps jump.
    outlet = LslOutlet(ring, rate_hz=1000.0, name=name, period_s=0.01, reanchor_s=1.0)
    outlet.start()
    try:
        found = pylsl.resolve_byprop("name", name, 1, 5.0)
        assert found, "the outlet's stream was not found"
        inlet = pylsl.StreamInlet(found[0])
        inlet.open_stream(5.0)
        info = inlet.info(5.0)
        assert (info.type(), info.channel_count(), info.nominal_srate()) == ("Grip", 4, 1000.0)
        channels = ET.fromstring(info.as_xml()).find("desc/channels")
        assert channels is not None
        labels = [(c.findtext("label"), c.findtext("unit")) for c in channels]
        assert labels == [("grip", "N.mm"), ("target", "N.mm"), ("angle", "rad"), ("feedback", "1")]

        # Two batches, appended when a 1 kHz loop would have made them (t_s in step with
        # the clock), the outlet reading in between.
        t0 = pylsl.local_clock()
        for i in range(100, 350):
            _append(ring, i)
        assert wait_until(lambda: outlet.samples_sent >= 250)
        assert wait_until(lambda: pylsl.local_clock() >= t0 + 0.25, timeout_s=2.0)
        for i in range(350, 600):
            _append(ring, i)
        got: list[np.ndarray] = []
        stamps: list[float] = []

        def pulled_all() -> bool:
            data, ts = inlet.pull_chunk(timeout=0.05, max_samples=1000, as_numpy=True)
            if len(ts):
                got.append(np.asarray(data))
                stamps.extend(ts)
            return len(stamps) >= 500

        assert wait_until(pulled_all, timeout_s=5.0)
        data = np.concatenate(got)
        k = np.arange(100, 600)
        np.testing.assert_allclose(data[:, 0], 120.0 + k, rtol=1e-6)  # grip = -xi_hat
        np.testing.assert_allclose(data[:, 1], 125.0)  # target = -alpha
        np.testing.assert_allclose(data[:, 2], 0.3 + 1e-4 * k, rtol=1e-6)
        np.testing.assert_allclose(data[:, 3], 0.25)
        # Stamps follow the samples' t_s spacing (1 ms), on the local LSL clock.
        np.testing.assert_allclose(np.diff(stamps), 1e-3, atol=1e-6)
        assert abs(stamps[-1] - pylsl.local_clock()) < 5.0
        assert outlet.stats()["samples_sent"] == 500
        assert outlet.stats()["reanchors"] == 1  # set once; t_s kept in step with the clock
    finally:
        outlet.stop()
        outlet.stop()
    assert outlet.stats()["running"] is False


def test_bad_settings() -> None:
    ring = TelemetryRing(COLUMNS, capacity=16)
    with pytest.raises(ValueError, match="rate_hz"):
        LslOutlet(ring, rate_hz=0.0)
