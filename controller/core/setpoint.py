"""The force set point from the EMG level: eq. 37 ``alpha = gain_nmm * E + offset_nmm``.

Modes:

- ``proportional``: ``E`` is the input level itself (the slider sets ``E``; ``E = 1`` gives
  ``alpha = -150`` N·mm with the paper's ``gain_nmm = -50``, ``offset_nmm = -100``).
- ``integrating`` (the paper's circuit, "E increases linearly while the myoelectric signal is
  gained"): an internal ``E`` ramps up at ``rise_per_s`` while the input is at or above
  ``threshold_on``, down at ``fall_per_s`` while it is below ``threshold_off``, holds between
  them, and stays in ``[0, e_max]``.

Release: eq. 37 alone never opens the hand (``alpha <= offset``). After :meth:`SetpointMap.release`
``alpha = +release_nmm`` (the hand opens to its open stop) until :meth:`SetpointMap.grasp`, or,
with ``regrasp_on_emg``, until the input falls below ``threshold_off`` and rises again to
``threshold_on`` (a fresh contraction). Finally ``alpha`` moves at most ``max_slew_nmm_per_s``.

The kernel :func:`setpoint_step` is numba-jitted on small arrays; :class:`SetpointMap` wraps it
for the live loop.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numba
import numpy as np
from numpy.typing import NDArray

from controller.validation import require_finite

SetpointMode = Literal["proportional", "integrating"]

# Parameter vector layout.
SP_GAIN = 0
SP_OFFSET = 1
SP_MODE = 2  # 0 proportional, 1 integrating
SP_RISE = 3
SP_FALL = 4
SP_ON = 5
SP_OFF = 6
SP_EMAX = 7
SP_RELEASE = 8
SP_SLEW = 9
SP_REGRASP = 10
N_SP_PARAMS = 11

#: Largest accepted magnitude of ``gain_nmm``, ``offset_nmm`` and ``release_nmm``, N·mm
#: (10 N·m, far beyond the hand); it keeps ``gain_nmm * E + offset_nmm`` finite.
MAX_TORQUE_NMM = 1.0e4
#: Largest accepted ``e_max`` and threshold magnitude (EMG level units).
MAX_LEVEL = 1.0e3
#: Largest accepted ramp rate, 1/s, and slew rate, N·mm/s.
MAX_RATE_PER_S = 1.0e6
MAX_SLEW_NMM_PER_S = 1.0e12

# State vector layout.
SS_E = 0  # E after the mode (integrated or clamped input)
SS_ALPHA = 1  # last alpha, N·mm
SS_RELEASED = 2  # 1 while released
SS_ARMED = 3  # 1 once the input fell below threshold_off after a release
SS_STARTED = 4  # 0 before the first tick (no slew limit from an arbitrary start)
N_SP_STATE = 5


@dataclass(frozen=True)
class SetpointParams:
    """Parameters of the set-point map (eq. 37 and its extensions).

    Parameters
    ----------
    gain_nmm, offset_nmm : float
        ``alpha = gain_nmm * E + offset_nmm``, N·mm (-50, -100; magnitude <= 1e4).
    mode : {"proportional", "integrating"}
    rise_per_s, fall_per_s : float
        Ramp rates of the integrated ``E``, 1/s (0 < rate <= 1e6).
    threshold_on, threshold_off : float
        Input levels that start the ramp up / down, ``threshold_off <= threshold_on``
        (magnitude <= 1e3).
    e_max : float
        Largest ``E`` (0 < e_max <= 1e3, 2).
    release_nmm : float
        ``alpha`` while released, N·mm (> 0 opens the hand, 50; magnitude <= 1e4).
    max_slew_nmm_per_s : float
        Largest rate of change of ``alpha``, N·mm/s (0 < slew <= 1e12).

    The bounds keep every ``alpha`` finite for every input (no overflow of
    ``gain_nmm * E + offset_nmm``); errors name the field.
    regrasp_on_emg : bool
        Whether a fresh contraction ends a release.
    """

    gain_nmm: float = -50.0
    offset_nmm: float = -100.0
    mode: SetpointMode = "proportional"
    rise_per_s: float = 0.5
    fall_per_s: float = 0.5
    threshold_on: float = 0.1
    threshold_off: float = 0.05
    e_max: float = 2.0
    release_nmm: float = 50.0
    max_slew_nmm_per_s: float = 1.0e6
    regrasp_on_emg: bool = True

    def __post_init__(self) -> None:
        bounds = {
            "gain_nmm": MAX_TORQUE_NMM,
            "offset_nmm": MAX_TORQUE_NMM,
            "release_nmm": MAX_TORQUE_NMM,
            "threshold_on": MAX_LEVEL,
            "threshold_off": MAX_LEVEL,
        }
        for name, bound in bounds.items():
            if abs(require_finite(name, getattr(self, name))) > bound:
                raise ValueError(
                    f"{name} must be in [{-bound:g}, {bound:g}], got {getattr(self, name)!r}"
                )
        positive = {
            "rise_per_s": MAX_RATE_PER_S,
            "fall_per_s": MAX_RATE_PER_S,
            "e_max": MAX_LEVEL,
            "max_slew_nmm_per_s": MAX_SLEW_NMM_PER_S,
        }
        for name, bound in positive.items():
            value = require_finite(name, getattr(self, name))
            if value <= 0.0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)!r}")
            if value > bound:
                raise ValueError(f"{name} must be <= {bound:g}, got {getattr(self, name)!r}")
        if self.mode not in ("proportional", "integrating"):
            raise ValueError(f"mode must be 'proportional' or 'integrating', got {self.mode!r}")
        if self.threshold_off > self.threshold_on:
            raise ValueError(
                f"threshold_off ({self.threshold_off}) must be <= "
                f"threshold_on ({self.threshold_on})"
            )

    def pack(self) -> NDArray[np.float64]:
        """The parameter vector :func:`setpoint_step` reads."""
        p = np.zeros(N_SP_PARAMS)
        p[SP_GAIN] = self.gain_nmm
        p[SP_OFFSET] = self.offset_nmm
        p[SP_MODE] = 1.0 if self.mode == "integrating" else 0.0
        p[SP_RISE] = self.rise_per_s
        p[SP_FALL] = self.fall_per_s
        p[SP_ON] = self.threshold_on
        p[SP_OFF] = self.threshold_off
        p[SP_EMAX] = self.e_max
        p[SP_RELEASE] = self.release_nmm
        p[SP_SLEW] = self.max_slew_nmm_per_s
        p[SP_REGRASP] = 1.0 if self.regrasp_on_emg else 0.0
        return p


def new_setpoint_state() -> NDArray[np.float64]:
    """A fresh set-point state (``E = 0``, not released, no slew history)."""
    return np.zeros(N_SP_STATE)


@numba.njit(cache=True)
def setpoint_step(p: NDArray[np.float64], s: NDArray[np.float64], emg: float, dt_s: float) -> float:
    """``alpha`` in N·mm for the input level ``emg`` this tick; updates ``s`` in place.

    Hot path: runs on the control thread, allocates nothing. A non-finite ``emg`` counts as 0.
    """
    level = emg if math.isfinite(emg) else 0.0
    e_max = p[SP_EMAX]
    if p[SP_MODE] > 0.0:
        e = s[SS_E]
        if level >= p[SP_ON]:
            e += p[SP_RISE] * dt_s
        elif level < p[SP_OFF]:
            e -= p[SP_FALL] * dt_s
        s[SS_E] = min(max(e, 0.0), e_max)
    else:
        s[SS_E] = min(max(level, 0.0), e_max)
    if s[SS_RELEASED] > 0.0 and p[SP_REGRASP] > 0.0:
        if level < p[SP_OFF]:
            s[SS_ARMED] = 1.0
        elif s[SS_ARMED] > 0.0 and level >= p[SP_ON]:
            s[SS_RELEASED] = 0.0
            s[SS_ARMED] = 0.0
            if p[SP_MODE] > 0.0:
                s[SS_E] = 0.0  # a new grasp starts from the offset
    if s[SS_RELEASED] > 0.0:
        target = p[SP_RELEASE]
    else:
        target = p[SP_GAIN] * s[SS_E] + p[SP_OFFSET]
    if s[SS_STARTED] > 0.0:
        step = p[SP_SLEW] * dt_s
        prev = s[SS_ALPHA]
        target = min(max(target, prev - step), prev + step)
    s[SS_ALPHA] = target
    s[SS_STARTED] = 1.0
    return target


@numba.njit(cache=True)
def setpoint_release(s: NDArray[np.float64]) -> None:
    """Release: ``alpha = +release_nmm`` until a grasp (see the module docstring)."""
    s[SS_RELEASED] = 1.0
    s[SS_ARMED] = 0.0


@numba.njit(cache=True)
def setpoint_grasp(p: NDArray[np.float64], s: NDArray[np.float64]) -> None:
    """End a release; an integrating ``E`` restarts from 0."""
    s[SS_RELEASED] = 0.0
    s[SS_ARMED] = 0.0
    if p[SP_MODE] > 0.0:
        s[SS_E] = 0.0


class SetpointMap:
    """The set-point map with its state, for the live loop (one instance per loop thread).

    ``step``, ``release`` and ``grasp`` run on the control thread; other threads send
    commands through the loop's mailbox.
    """

    def __init__(self, params: SetpointParams | None = None, *, dt_s: float = 0.001) -> None:
        self.params = SetpointParams() if params is None else params
        if not (math.isfinite(dt_s) and dt_s > 0.0):
            raise ValueError(f"dt_s must be a finite number > 0, got {dt_s!r}")
        self.dt_s = float(dt_s)
        self._p = self.params.pack()
        self._s = new_setpoint_state()

    def step(self, emg: float) -> float:
        """``alpha_nmm`` for this tick's EMG level (hot path)."""
        return float(setpoint_step(self._p, self._s, float(emg), self.dt_s))

    def release(self) -> None:
        setpoint_release(self._s)

    def grasp(self) -> None:
        setpoint_grasp(self._p, self._s)

    def reset(self) -> None:
        """Back to ``E = 0``, not released, no slew history."""
        self._s[:] = 0.0

    @property
    def released(self) -> bool:
        return bool(self._s[SS_RELEASED] > 0.0)

    @property
    def e_level(self) -> float:
        """``E`` after the mode (the integrated level in ``integrating`` mode)."""
        return float(self._s[SS_E])

    @property
    def alpha_nmm(self) -> float:
        """The last ``alpha`` returned, N·mm."""
        return float(self._s[SS_ALPHA])
