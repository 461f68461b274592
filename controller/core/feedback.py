"""The bio-feedback map: estimated grip -> a level for the operator.

``level = clip(|xi_hat| / full_scale_nmm, 0, 1)``, continuous, drives the gauge and the sound.
The vibrotactile output takes a discrete step ``0 .. n_steps``: the nearest step to
``level * n_steps`` with hysteresis ``h`` (in level units) around each boundary
``(j - 1/2) / n_steps``, so the step moves up from ``k`` when ``level > (k + 1/2)/n + h`` and
down when ``level < (k - 1/2)/n - h``. Rounding (not ceiling) leaves a dead zone near zero, so
sensor noise at rest never buzzes.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
import numpy as np
from numpy.typing import NDArray

FB_FULL_SCALE = 0
FB_N_STEPS = 1
FB_HYST = 2
N_FB_PARAMS = 3


@dataclass(frozen=True)
class FeedbackParams:
    """Parameters of the feedback map.

    Parameters
    ----------
    full_scale_nmm : float
        ``|xi_hat|`` shown as level 1, N·mm (> 0, 200).
    n_steps : int
        Highest discrete step (1 .. 100, 4).
    hysteresis : float
        Half-width of the dead band around each step boundary, level units (0 .. 0.5/n_steps).
    """

    full_scale_nmm: float = 200.0
    n_steps: int = 4
    hysteresis: float = 0.03

    def __post_init__(self) -> None:
        fs = self.full_scale_nmm
        if isinstance(fs, bool) or not isinstance(fs, int | float) or not math.isfinite(fs):
            raise ValueError(f"full_scale_nmm must be a finite number > 0, got {fs!r}")
        if fs <= 0:
            raise ValueError(f"full_scale_nmm must be > 0, got {fs!r}")
        n = self.n_steps
        if isinstance(n, bool) or not isinstance(n, int) or not 1 <= n <= 100:
            raise ValueError(f"n_steps must be an integer in 1..100, got {n!r}")
        h = self.hysteresis
        if isinstance(h, bool) or not isinstance(h, int | float) or not math.isfinite(h):
            raise ValueError(f"hysteresis must be a finite number, got {h!r}")
        if not 0.0 <= h < 0.5 / n:
            raise ValueError(f"hysteresis must be in [0, {0.5 / n:g}) for {n} steps, got {h!r}")

    def pack(self) -> NDArray[np.float64]:
        """The parameter vector :func:`feedback_step` reads."""
        return np.array([self.full_scale_nmm, float(self.n_steps), self.hysteresis])


def new_feedback_state() -> NDArray[np.float64]:
    """A fresh feedback state: discrete step 0."""
    return np.zeros(1)


@numba.njit(cache=True)
def feedback_step(
    p: NDArray[np.float64], s: NDArray[np.float64], xi_hat_nmm: float
) -> tuple[float, int]:
    """``(level, step)`` for this tick's estimate; updates the discrete step in ``s``.

    Hot path: runs on the control thread, allocates nothing. A non-finite estimate gives 0.
    """
    level = abs(xi_hat_nmm) / p[FB_FULL_SCALE] if math.isfinite(xi_hat_nmm) else 0.0
    level = min(level, 1.0)
    n = int(p[FB_N_STEPS])
    h = p[FB_HYST]
    k = int(s[0])
    while k < n and level > (k + 0.5) / n + h:
        k += 1
    while k > 0 and level < (k - 0.5) / n - h:
        k -= 1
    s[0] = k
    return level, k


class FeedbackMap:
    """The feedback map with its state, for the live loop (one instance per loop thread)."""

    def __init__(self, params: FeedbackParams | None = None) -> None:
        self.params = FeedbackParams() if params is None else params
        self._p = self.params.pack()
        self._s = new_feedback_state()

    def step(self, xi_hat_nmm: float) -> tuple[float, int]:
        """``(level 0..1, step 0..n_steps)`` for this tick (hot path)."""
        level, k = feedback_step(self._p, self._s, float(xi_hat_nmm))
        return float(level), int(k)

    def reset(self) -> None:
        self._s[:] = 0.0
