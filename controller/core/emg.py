"""EMG processing: raw surface EMG to the normalised level ``E`` of the set-point map (eq. 37).

The chain, per channel, designed offline with :mod:`scipy.signal` and applied in blocks with
filter state (so a stream may be cut into blocks of any size and gives the same output):

1. band-pass, Butterworth, ``band_low_hz``..``band_high_hz`` (20-450 Hz by default); the upper
   edge is lowered to ``0.9 * rate_hz / 2`` when the source's Nyquist frequency is below it, and
   a band that collapses (upper edge <= lower edge) is refused;
2. optional notch at ``notch_hz`` (50 or 60 Hz mains hum, :func:`scipy.signal.iirnotch`);
3. envelope: full-wave rectification and a 2nd-order Butterworth low-pass at
   ``envelope_cutoff_hz`` (``envelope="lowpass"``), or the root mean square over a sliding
   window of ``rms_window_s`` (``envelope="rms"``);
4. the mean over the chosen channels, then the calibration
   ``E = clip((env - rest) / (max - rest), 0, level_cap)``.

Delay. The default envelope low-pass is 10 Hz, not the 4-6 Hz common in offline EMG work:
a 2nd-order Butterworth low-pass at ``f_c`` delays slow changes by its DC group delay
``sqrt(2) / (2 pi f_c)`` (45 ms at 5 Hz, 22.5 ms at 10 Hz), and the time for ``E`` to reach
50 % of an amplitude step is about the same (47 ms at 5 Hz, 24 ms at 10 Hz at 1 kHz). The
10 Hz envelope meets the 30 ms processing budget (issue 5) at the price of more ripple: for a
white-noise EMG model the envelope's coefficient of variation is about 0.12 at 10 Hz against
0.08 at 5 Hz. :attr:`EmgProcessor.delay_ms` gives the filter-based figure and
:func:`step_delay_ms` the simulated step figure.

This module is pure (no I/O, threads, clocks or logging). :meth:`EmgProcessor.process` runs
on a source's reader thread, never on the control thread.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from numpy.typing import NDArray
from scipy import signal

FloatArray = NDArray[np.float64]

NYQUIST_FRACTION = 0.9
"""Largest band-pass upper edge as a fraction of the Nyquist frequency."""

DEFAULT_LEVEL_CAP = 2.0
"""Largest ``E`` (twice the calibrated maximum contraction)."""


class EmgConfigError(ValueError):
    """An EMG processing setting that cannot be realised; the message names the field."""


def _positive_finite(name: str, value: float) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise EmgConfigError(f"{name} must be a number, got {type(value).__name__}")
    if not math.isfinite(value) or value <= 0.0:
        raise EmgConfigError(f"{name} must be finite and > 0, got {value}")
    return float(value)


@dataclass(frozen=True, slots=True)
class EmgFilterParams:
    """Settings of the processing chain (validated when built, errors name the field).

    Parameters
    ----------
    rate_hz : float
        Sample rate of the raw EMG, Hz.
    band_low_hz, band_high_hz : float
        Band-pass edges, Hz; the upper edge is limited to ``0.9 * rate_hz / 2``.
    band_order : int
        Butterworth order of each band-pass edge (the band-pass has ``2 * band_order`` poles).
    notch_hz : float or None
        Mains frequency to remove (50 or 60 Hz), or ``None`` for no notch.
    notch_q : float
        Quality factor of the notch (centre frequency / -3 dB width).
    envelope : {"lowpass", "rms"}
        Envelope detector: rectification and low-pass, or a sliding RMS window.
    envelope_cutoff_hz : float
        Cut-off of the 2nd-order Butterworth envelope low-pass, Hz.
    rms_window_s : float
        Length of the RMS window, s (at least 2 samples).
    level_cap : float
        Largest ``E`` returned.
    """

    rate_hz: float = 1000.0
    band_low_hz: float = 20.0
    band_high_hz: float = 450.0
    band_order: int = 4
    notch_hz: float | None = None
    notch_q: float = 30.0
    envelope: Literal["lowpass", "rms"] = "lowpass"
    envelope_cutoff_hz: float = 10.0
    rms_window_s: float = 0.05
    level_cap: float = DEFAULT_LEVEL_CAP

    def __post_init__(self) -> None:
        rate = _positive_finite("rate_hz", self.rate_hz)
        low = _positive_finite("band_low_hz", self.band_low_hz)
        _positive_finite("band_high_hz", self.band_high_hz)
        if isinstance(self.band_order, bool) or not isinstance(self.band_order, int):
            raise EmgConfigError("band_order must be an int")
        if not 1 <= self.band_order <= 8:
            raise EmgConfigError(f"band_order must be between 1 and 8, got {self.band_order}")
        high = self.effective_band_high_hz
        if high <= low:
            raise EmgConfigError(
                f"band collapses: band_low_hz {low:g} Hz >= upper edge {high:g} Hz "
                f"(band_high_hz {self.band_high_hz:g} Hz limited to 0.9 x Nyquist of "
                f"rate_hz {rate:g} Hz); use a faster source or a lower band_low_hz"
            )
        if self.notch_hz is not None:
            notch = _positive_finite("notch_hz", self.notch_hz)
            if notch >= NYQUIST_FRACTION * rate / 2.0:
                raise EmgConfigError(
                    f"notch_hz {notch:g} Hz must be below 0.9 x Nyquist ({0.45 * rate:g} Hz)"
                )
            _positive_finite("notch_q", self.notch_q)
        if self.envelope not in ("lowpass", "rms"):
            raise EmgConfigError(f"envelope must be 'lowpass' or 'rms', got {self.envelope!r}")
        cutoff = _positive_finite("envelope_cutoff_hz", self.envelope_cutoff_hz)
        if cutoff >= low:
            raise EmgConfigError(
                f"envelope_cutoff_hz {cutoff:g} Hz must be below band_low_hz {low:g} Hz"
            )
        window = _positive_finite("rms_window_s", self.rms_window_s)
        if round(window * rate) < 2:
            raise EmgConfigError(
                f"rms_window_s {window:g} s is shorter than 2 samples at {rate:g} Hz"
            )
        _positive_finite("level_cap", self.level_cap)

    @property
    def effective_band_high_hz(self) -> float:
        """The band-pass upper edge actually used, Hz."""
        return min(float(self.band_high_hz), NYQUIST_FRACTION * float(self.rate_hz) / 2.0)

    @property
    def rms_window_samples(self) -> int:
        """Length of the RMS window in samples."""
        return round(self.rms_window_s * self.rate_hz)


@dataclass(frozen=True, slots=True)
class Calibration:
    """Rest and maximum-contraction envelope levels, in the source's units (e.g. µV).

    The default (0, 1) makes ``E`` the envelope itself.
    """

    rest: float = 0.0
    max: float = 1.0

    def __post_init__(self) -> None:
        for name in ("rest", "max"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise EmgConfigError(f"{name} must be a number")
            if not math.isfinite(value) or value < 0.0:
                raise EmgConfigError(f"{name} must be finite and >= 0, got {value}")
        if not self.max > self.rest:
            raise EmgConfigError(
                f"max ({self.max:g}) must exceed rest ({self.rest:g}): "
                "record the maximum contraction again"
            )


@dataclass(frozen=True, slots=True)
class _Design:
    band_sos: FloatArray  # (n_sections, 6): band-pass and notch
    envelope_sos: FloatArray  # (n_sections, 6): envelope low-pass (lowpass mode)
    rms_taps: FloatArray  # (W,): moving-mean taps (rms mode)


def design_filters(params: EmgFilterParams) -> tuple[FloatArray, FloatArray, FloatArray]:
    """The chain's filters.

    Returns
    -------
    band_sos : ndarray, shape (n, 6)
        Band-pass and (if set) notch sections.
    envelope_sos : ndarray, shape (1, 6)
        The 2nd-order Butterworth envelope low-pass.
    rms_taps : ndarray, shape (W,)
        Moving-mean taps of the RMS window (``1/W`` each).
    """
    fs = float(params.rate_hz)
    band = signal.butter(
        params.band_order,
        [params.band_low_hz, params.effective_band_high_hz],
        btype="bandpass",
        fs=fs,
        output="sos",
    )
    if params.notch_hz is not None:
        b, a = signal.iirnotch(params.notch_hz, params.notch_q, fs=fs)
        band = np.vstack([band, signal.tf2sos(b, a)])
    envelope = signal.butter(2, params.envelope_cutoff_hz, btype="lowpass", fs=fs, output="sos")
    width = params.rms_window_samples
    taps = np.full(width, 1.0 / width)
    return np.asarray(band, dtype=float), np.asarray(envelope, dtype=float), taps


def _sos_group_delay_s(sos: FloatArray, freq_hz: float, fs: float) -> float:
    """Group delay of a cascade at one frequency (the sum over sections), s."""
    total = 0.0
    for section in sos:
        _, gd = signal.group_delay((section[:3], section[3:]), w=[freq_hz], fs=fs)
        total += float(gd[0])
    return total / fs


class EmgProcessor:
    """Streaming EMG processing for ``n_channels`` channels (see the module docstring).

    Runs on a source's reader thread; :meth:`set_calibration` may be called from any thread
    (the calibration is one immutable object swapped atomically).

    Parameters
    ----------
    params : EmgFilterParams
        The chain's settings; :class:`EmgConfigError` when they cannot be realised.
    n_channels : int
        Number of channels in each block given to :meth:`process`.
    calibration : Calibration, optional
        Rest and maximum levels; the default makes ``E`` the envelope.
    """

    def __init__(
        self,
        params: EmgFilterParams | None = None,
        n_channels: int = 1,
        calibration: Calibration | None = None,
    ) -> None:
        if isinstance(n_channels, bool) or not isinstance(n_channels, int) or n_channels < 1:
            raise EmgConfigError(f"n_channels must be an int >= 1, got {n_channels!r}")
        self.params = params if params is not None else EmgFilterParams()
        self.n_channels = n_channels
        band, env, taps = design_filters(self.params)
        self._design = _Design(band, env, taps)
        self.calibration = calibration if calibration is not None else Calibration()
        self.reset()

    @property
    def band_sos(self) -> FloatArray:
        """Band-pass (and notch) sections, shape (n, 6)."""
        return self._design.band_sos

    @property
    def envelope_sos(self) -> FloatArray:
        """Envelope low-pass sections, shape (1, 6)."""
        return self._design.envelope_sos

    @property
    def rms_taps(self) -> FloatArray:
        """Moving-mean taps of the RMS window, shape (W,)."""
        return self._design.rms_taps

    def reset(self) -> None:
        """Forget the filter state (as if the stream started now, from zero)."""
        c = self.n_channels
        self._band_zi = np.zeros((self._design.band_sos.shape[0], 2, c))
        self._env_zi = np.zeros((self._design.envelope_sos.shape[0], 2, c))
        self._rms_zi = np.zeros((self._design.rms_taps.size - 1, c))
        self.last_envelope = 0.0
        self.last_level = 0.0

    def set_calibration(self, calibration: Calibration) -> None:
        """Use new rest and maximum levels from the next sample on (any thread)."""
        self.calibration = calibration

    def envelope(self, block: FloatArray) -> FloatArray:
        """Envelope of a block of raw EMG, advancing the filter state.

        Parameters
        ----------
        block : ndarray, shape (n,) or (n, n_channels)
            Raw samples, oldest first, in the source's units.

        Returns
        -------
        ndarray, shape (n,)
            The envelope, averaged over the channels, in the source's units.
        """
        x = np.asarray(block, dtype=float)
        if x.ndim == 1:
            x = x[:, None]
        if x.ndim != 2 or x.shape[1] != self.n_channels:
            raise ValueError(f"block must have shape (n, {self.n_channels}), got {np.shape(block)}")
        if x.shape[0] == 0:
            return np.empty(0)
        # A NaN would poison the filter state for good; treat it as a missing (zero) sample.
        x = np.where(np.isfinite(x), x, 0.0)
        y, self._band_zi = signal.sosfilt(self._design.band_sos, x, axis=0, zi=self._band_zi)
        if self.params.envelope == "lowpass":
            env, self._env_zi = signal.sosfilt(
                self._design.envelope_sos, np.abs(y), axis=0, zi=self._env_zi
            )
        else:
            taps = self._design.rms_taps
            mean_sq, self._rms_zi = signal.lfilter(taps, [1.0], y * y, axis=0, zi=self._rms_zi)
            env = np.sqrt(np.maximum(mean_sq, 0.0))
        out = np.mean(env, axis=1)
        self.last_envelope = float(out[-1])
        return out

    def normalise(self, env: FloatArray | float) -> FloatArray:
        """``E = clip((env - rest) / (max - rest), 0, level_cap)`` for envelope values."""
        cal = self.calibration
        e = (np.asarray(env, dtype=float) - cal.rest) / (cal.max - cal.rest)
        return np.clip(e, 0.0, self.params.level_cap)

    def process(self, block: FloatArray) -> FloatArray:
        """Levels ``E`` of a block of raw EMG (shape as :meth:`envelope`), shape (n,)."""
        e = self.normalise(self.envelope(block))
        if e.size:
            self.last_level = float(e[-1])
        return e

    @property
    def envelope_delay_ms(self) -> float:
        """Delay of the envelope detector for slow amplitude changes, ms.

        The low-pass's group delay at 1 % of its cut-off (the DC limit), or the RMS window's
        ``(W - 1) / 2`` samples.
        """
        p = self.params
        if p.envelope == "lowpass":
            return 1e3 * _sos_group_delay_s(
                self._design.envelope_sos, 0.01 * p.envelope_cutoff_hz, p.rate_hz
            )
        return 1e3 * (self._design.rms_taps.size - 1) / 2.0 / p.rate_hz

    @property
    def band_delay_ms(self) -> float:
        """Group delay of the band-pass (and notch) at the band's geometric centre, ms."""
        p = self.params
        centre_hz = math.sqrt(p.band_low_hz * p.effective_band_high_hz)
        return 1e3 * _sos_group_delay_s(self._design.band_sos, centre_hz, p.rate_hz)

    @property
    def delay_ms(self) -> float:
        """Processing delay computed from the filters: envelope plus band-pass group delay, ms.

        The carrier (EMG) passes the band-pass, whose group delay at the band's centre delays
        the amplitude too; the envelope detector adds its low-frequency delay.
        """
        return self.envelope_delay_ms + self.band_delay_ms

    def describe(self) -> dict[str, object]:
        """Settings, calibration and delay figures for the API and the page."""
        p = self.params
        return {
            "rate_hz": p.rate_hz,
            "band_hz": [p.band_low_hz, p.effective_band_high_hz],
            "band_order": p.band_order,
            "notch_hz": p.notch_hz,
            "envelope": p.envelope,
            "envelope_cutoff_hz": p.envelope_cutoff_hz,
            "rms_window_s": p.rms_window_s,
            "level_cap": p.level_cap,
            "rest": self.calibration.rest,
            "max": self.calibration.max,
            "delay_ms": self.delay_ms,
            "envelope_delay_ms": self.envelope_delay_ms,
            "band_delay_ms": self.band_delay_ms,
        }


@dataclass(frozen=True, slots=True)
class StepDelay:
    """The response of the chain to a step in EMG amplitude.

    ``delay_ms``: time from the step until the envelope first reaches 50 % of the way from its
    settled value before the step to its settled value after it.
    """

    delay_ms: float
    env_before: float
    env_after: float
    t_s: FloatArray = field(repr=False)
    envelope: FloatArray = field(repr=False)


def step_delay_ms(
    params: EmgFilterParams | None = None,
    *,
    carrier_hz: float | None = None,
    amplitude_before: float = 0.1,
    amplitude_after: float = 1.0,
    settle_s: float = 1.0,
    after_s: float = 0.5,
) -> StepDelay:
    """Simulate an amplitude step of a sine carrier and measure the envelope's 50 % delay.

    Parameters
    ----------
    params : EmgFilterParams, optional
        The chain (defaults if omitted).
    carrier_hz : float, optional
        Carrier frequency; the band's geometric centre by default.
    amplitude_before, amplitude_after : float
        Carrier amplitude before and after the step.
    settle_s, after_s : float
        Time before the step (for the filters to settle) and after it, s.

    Returns
    -------
    StepDelay
    """
    p = params if params is not None else EmgFilterParams()
    fs = p.rate_hz
    f = (
        carrier_hz
        if carrier_hz is not None
        else math.sqrt(p.band_low_hz * p.effective_band_high_hz)
    )
    n_before = round(settle_s * fs)
    n = n_before + round(after_s * fs)
    t = np.arange(n) / fs
    amp = np.where(np.arange(n) < n_before, amplitude_before, amplitude_after)
    x = amp * np.sin(2.0 * np.pi * f * t)
    env = EmgProcessor(p).envelope(x)
    tail = max(1, round(0.1 * fs))  # settled value: the mean over the last 100 ms of each part
    before = float(np.mean(env[n_before - tail : n_before]))
    after = float(np.mean(env[n - tail :]))
    half = before + 0.5 * (after - before)
    crossed = np.nonzero(env[n_before:] >= half)[0]
    if crossed.size == 0:
        raise EmgConfigError("the envelope never reached 50 % of the step; lengthen after_s")
    delay = 1e3 * crossed[0] / fs
    return StepDelay(delay, before, after, t, env)
