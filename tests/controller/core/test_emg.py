"""EMG processing: filters against closed-form Butterworth / notch magnitudes, streaming,
envelope of a burst, calibration, and the processing delay."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controller.core.emg import (
    Calibration,
    EmgConfigError,
    EmgFilterParams,
    EmgProcessor,
    step_delay_ms,
)
from controller.devices.emg.script import synthetic_emg

FS = 1000.0


def butter_bandpass_gain(
    f_hz: float, low_hz: float, high_hz: float, order: int, fs: float
) -> float:
    """|H| of a digital Butterworth band-pass (bilinear, pre-warped edges), closed form."""
    warp = lambda f: 2.0 * fs * math.tan(math.pi * f / fs)  # noqa: E731
    w, w1, w2 = warp(f_hz), warp(low_hz), warp(high_hz)
    w_lp = (w * w - w1 * w2) / (w * (w2 - w1))  # low-pass prototype frequency
    return 1.0 / math.sqrt(1.0 + w_lp ** (2 * order))


def notch_gain(f_hz: float, f0_hz: float, q: float, fs: float) -> float:
    """|H| of the second-order IIR notch (textbook form, bandwidth f0/Q), closed form."""
    w0 = 2.0 * math.pi * f0_hz / fs
    beta = math.tan(w0 / q / 2.0)
    g = 1.0 / (1.0 + beta)
    z = np.exp(-1j * 2.0 * math.pi * f_hz / fs)
    num = g * (1.0 - 2.0 * math.cos(w0) * z + z * z)
    den = 1.0 - 2.0 * g * math.cos(w0) * z + (2.0 * g - 1.0) * z * z
    return float(abs(num / den))


def mean_envelope_of_sine(params: EmgFilterParams, f_hz: float, amplitude: float = 1.0) -> float:
    """Steady mean envelope for a sine, fed in uneven blocks (streaming)."""
    n = round(4.0 * params.rate_hz)
    t = np.arange(n) / params.rate_hz
    x = amplitude * np.sin(2 * math.pi * f_hz * t)
    proc = EmgProcessor(params)
    cuts = np.cumsum([7, 130, 1, 999, 64])  # uneven blocks, then the rest
    env = np.concatenate([proc.envelope(b) for b in np.split(x, cuts)])
    start = round(2.0 * params.rate_hz)  # filters settled; 2 s is a whole number of periods
    return float(np.mean(env[start:]))


# Off-grid frequencies: a sine with a whole number of samples per period has a biased
# rectified mean; these sweep every sampling phase.
@pytest.mark.parametrize("f_hz", [5.3, 101.3, 301.7])
def test_bandpass_attenuates_by_the_designed_amount(f_hz: float) -> None:
    params = EmgFilterParams(rate_hz=FS)
    expected = butter_bandpass_gain(f_hz, 20.0, 450.0, 4, FS)
    # Full-wave rectified sine of amplitude a has mean 2a/pi; the envelope low-pass has DC gain 1.
    measured = mean_envelope_of_sine(params, f_hz) / (2.0 / math.pi)
    assert measured == pytest.approx(expected, rel=0.01, abs=2e-4)
    if f_hz > 100.0:
        assert measured > 0.99  # in band: passes
    else:
        assert measured < 0.005  # 4th-order edge at 20 Hz: below -46 dB at 5.3 Hz


def test_notch_removes_mains_hum_and_keeps_the_band() -> None:
    plain = EmgFilterParams(rate_hz=FS)
    notched = EmgFilterParams(rate_hz=FS, notch_hz=50.0, notch_q=30.0)
    hum_plain = mean_envelope_of_sine(plain, 50.0) / (2.0 / math.pi)
    hum_notched = mean_envelope_of_sine(notched, 50.0) / (2.0 / math.pi)
    assert hum_plain == pytest.approx(butter_bandpass_gain(50.0, 20.0, 450.0, 4, FS), rel=0.01)
    assert hum_notched < 0.01 * hum_plain  # the notch's designed gain at 50 Hz is 0
    for f_hz in (60.3, 101.3):
        expected = butter_bandpass_gain(f_hz, 20.0, 450.0, 4, FS) * notch_gain(f_hz, 50.0, 30.0, FS)
        measured = mean_envelope_of_sine(notched, f_hz) / (2.0 / math.pi)
        assert measured == pytest.approx(expected, rel=0.01)


def test_upper_edge_follows_the_nyquist_limit() -> None:
    params = EmgFilterParams(rate_hz=250.0)
    assert params.effective_band_high_hz == pytest.approx(112.5)
    measured = mean_envelope_of_sine(params, 112.5) / (2.0 / math.pi)
    # -3 dB at the lowered edge, not the unit gain a 450 Hz edge would give.
    assert measured == pytest.approx(1.0 / math.sqrt(2.0), rel=0.02)
    assert butter_bandpass_gain(112.5, 20.0, 112.5, 4, 250.0) == pytest.approx(1 / math.sqrt(2))


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"rate_hz": 40.0}, "band collapses"),
        ({"rate_hz": 0.0}, "rate_hz"),
        ({"rate_hz": math.nan}, "rate_hz"),
        ({"rate_hz": 100.0, "notch_hz": 50.0}, "notch_hz"),
        ({"envelope_cutoff_hz": 25.0}, "envelope_cutoff_hz"),
        ({"envelope": "hilbert"}, "envelope"),
        ({"band_order": 0}, "band_order"),
        ({"rms_window_s": 0.001}, "rms_window_s"),
    ],
)
def test_bad_settings_are_refused_naming_the_field(kwargs: dict, field: str) -> None:
    with pytest.raises(EmgConfigError, match=field):
        EmgFilterParams(**kwargs)


def test_calibration_refuses_max_not_above_rest() -> None:
    with pytest.raises(EmgConfigError, match="max"):
        Calibration(rest=3.0, max=3.0)


def test_streaming_in_blocks_equals_one_block() -> None:
    x = synthetic_emg([[0, 0.0], [0.5, 1.0]], rate_hz=FS, duration_s=1.5, seed=3)
    whole = EmgProcessor(EmgFilterParams(notch_hz=50.0)).process(x)
    proc = EmgProcessor(EmgFilterParams(notch_hz=50.0))
    rng = np.random.default_rng(1)
    cuts = np.sort(rng.choice(np.arange(1, x.size), size=40, replace=False))
    pieces = np.concatenate([proc.process(b) for b in np.split(x, cuts)])
    np.testing.assert_allclose(pieces, whole, rtol=0, atol=1e-12)


def _bandpass_noise_rms(sigma: float, fs: float = FS) -> float:
    """RMS of white noise of RMS ``sigma`` after the band-pass (integral of |H|^2)."""
    f = np.linspace(0.0, fs / 2.0, 200001)[1:-1]
    gain2 = np.array([butter_bandpass_gain(v, 20.0, 450.0, 4, fs) ** 2 for v in f[::50]])
    return sigma * math.sqrt(float(np.mean(gain2)))


def test_envelope_of_a_burst() -> None:
    sigma = 100.0
    x = synthetic_emg(
        [[0, 0.0], [1.0, 1.0], [2.0, 0.0]], rate_hz=FS, duration_s=3.0, rest_rms=0.0, max_rms=sigma
    )
    env = EmgProcessor(EmgFilterParams()).envelope(x)
    # Mean of |Gaussian| is sqrt(2/pi) times its RMS.
    expected = math.sqrt(2.0 / math.pi) * _bandpass_noise_rms(sigma)
    assert float(np.mean(env[1300:2000])) == pytest.approx(expected, rel=0.03)
    assert float(np.max(env[:1000])) == 0.0  # silence before the burst
    assert float(np.max(np.abs(env[2150:]))) < 0.05 * expected  # gone 150 ms after it ends


def test_rms_envelope_of_a_sine() -> None:
    params = EmgFilterParams(envelope="rms", rms_window_s=0.05)
    n = 3000
    x = 2.0 * np.sin(2 * math.pi * 100.0 * np.arange(n) / FS)
    env = EmgProcessor(params).envelope(x)
    expected = 2.0 / math.sqrt(2.0) * butter_bandpass_gain(100.0, 20.0, 450.0, 4, FS)
    assert float(np.mean(env[2000:])) == pytest.approx(expected, rel=0.01)


def test_calibration_maps_rest_and_max_to_0_and_1() -> None:
    rest_x = synthetic_emg([[0, 0.0]], rate_hz=FS, duration_s=3.0, seed=11)
    max_x = synthetic_emg([[0, 1.0]], rate_hz=FS, duration_s=3.0, seed=12)
    recorder = EmgProcessor(EmgFilterParams())
    rest = float(np.mean(recorder.envelope(rest_x)[600:]))
    recorder.reset()
    top = float(np.mean(recorder.envelope(max_x)[600:]))

    proc = EmgProcessor(EmgFilterParams(), calibration=Calibration(rest=rest, max=top))
    replay = synthetic_emg([[0, 0.0], [3.0, 1.0], [6.0, 0.5]], rate_hz=FS, duration_s=9.0, seed=99)
    e = proc.process(replay)
    assert float(np.median(e[1000:3000])) == pytest.approx(0.0, abs=0.02)
    assert float(np.mean(e[4000:6000])) == pytest.approx(1.0, abs=0.02)
    # The envelope is linear in the noise RMS, so half the RMS span gives E = 0.5.
    assert float(np.mean(e[7000:9000])) == pytest.approx(0.5, abs=0.02)
    assert float(np.min(e)) >= 0.0


def test_level_is_capped() -> None:
    proc = EmgProcessor(EmgFilterParams(level_cap=2.0), calibration=Calibration(rest=0.0, max=1.0))
    e = proc.process(synthetic_emg([[0, 1.0]], rate_hz=FS, duration_s=1.0, max_rms=100.0))
    assert float(np.max(e)) == 2.0


def test_delay_from_the_filters_matches_the_butterworth_group_delay() -> None:
    proc = EmgProcessor(EmgFilterParams())
    # 2nd-order Butterworth low-pass: DC group delay sqrt(2) / (2 pi f_c), 22.5 ms at 10 Hz.
    assert proc.envelope_delay_ms == pytest.approx(
        1e3 * math.sqrt(2) / (2 * math.pi * 10.0), rel=0.01
    )
    assert 0.0 < proc.band_delay_ms < 3.0
    rms = EmgProcessor(EmgFilterParams(envelope="rms", rms_window_s=0.05))
    assert rms.envelope_delay_ms == pytest.approx(24.5)  # (50 - 1) / 2 samples at 1 kHz


@pytest.mark.parametrize("rate_hz", [1000.0, 250.0, 2000.0])
def test_default_step_delay_is_under_30_ms(rate_hz: float) -> None:
    params = EmgFilterParams(rate_hz=rate_hz)
    step = step_delay_ms(params)
    assert step.delay_ms < 30.0
    assert step.env_after > 5.0 * step.env_before
    # The filter-based figure predicts the simulated one.
    assert step.delay_ms == pytest.approx(EmgProcessor(params).delay_ms, abs=3.0)


def test_a_5_hz_envelope_would_miss_the_budget() -> None:
    """The documented trade-off: the classic 5 Hz envelope is too slow for the 30 ms budget."""
    slow = step_delay_ms(EmgFilterParams(envelope_cutoff_hz=5.0))
    assert slow.delay_ms > 40.0


def test_block_shape_is_checked() -> None:
    proc = EmgProcessor(EmgFilterParams(), n_channels=2)
    with pytest.raises(ValueError, match=r"\(n, 2\)"):
        proc.envelope(np.zeros((10, 3)))
    out = proc.envelope(np.column_stack([np.zeros(10), np.full(10, np.nan)]))
    assert np.all(np.isfinite(out))  # NaN samples do not poison the filter state
