"""Scripted EMG: a deterministic level profile, and a synthetic raw-EMG waveform generator.

``ScriptedEmg(steps=[[t_s, E], ...])`` holds each level from its time until the next step's
(the trial document's ``emg: {"kind": "steps", ...}``); time runs from ``start_s`` (by
default the first ``poll``). A script file (``script:FILE.json`` in the factory) is either the
list of steps, or an object ``{"steps": [[t_s, E], ...], "loop_s": 10.0}`` (``kind: "steps"``
allowed, so a trial document's ``emg`` object works as is). A profile has at most
:data:`MAX_STEPS` steps; a file at most :data:`MAX_SCRIPT_BYTES` bytes, and must be a regular
file (a FIFO or a device is refused rather than read).

The errors of :meth:`ScriptedEmg.from_file` never quote the file: they say where (line and
column, ``steps[3]``) and what is wrong, not what the file holds, so that an error shown to a
client (``PUT /api/emg/source``) cannot be used to read a file.

:func:`synthetic_emg` makes raw EMG for tests and feeders: zero-mean Gaussian noise whose RMS
follows the same kind of step profile, optionally with mains hum.
"""

from __future__ import annotations

import json
import math
import os
import stat
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from controller.core.emg import DEFAULT_LEVEL_CAP
from controller.devices.base import EmgReading

FloatArray = NDArray[np.float64]

MAX_STEPS = 10_000
"""Most steps in one EMG profile (a script file, a trial document's ``emg.steps``)."""

MAX_SCRIPT_BYTES = 1 << 20
"""Largest script file read, bytes (10 000 steps take about 250 kB)."""


def validate_steps(
    steps: object, *, level_cap: float = DEFAULT_LEVEL_CAP, quote: bool = True
) -> FloatArray:
    """Check a step profile and return it as an array of shape (n, 2).

    Raises ``ValueError`` naming the offending step: each must be ``[t_s, E]`` with finite
    ``t_s >= 0`` strictly increasing and ``0 <= E <= level_cap``; at most :data:`MAX_STEPS`.
    ``quote=False`` leaves the offending values out of the message (a file's content).
    """
    if not isinstance(steps, Sequence) or isinstance(steps, str | bytes) or not steps:
        raise ValueError("steps must be a non-empty list of [t_s, E] pairs")
    if len(steps) > MAX_STEPS:
        raise ValueError(f"steps: at most {MAX_STEPS} steps, got {len(steps)}")

    def got(value: object) -> str:
        return f", got {value!r}" if quote else ""

    out = np.empty((len(steps), 2))
    for i, step in enumerate(steps):
        if (
            not isinstance(step, Sequence)
            or isinstance(step, str | bytes)
            or len(step) != 2
            or any(isinstance(v, bool) or not isinstance(v, int | float) for v in step)
        ):
            raise ValueError(f"steps[{i}] must be a pair of numbers [t_s, E]{got(step)}")
        t_s, level = float(step[0]), float(step[1])
        if not (math.isfinite(t_s) and t_s >= 0.0):
            raise ValueError(f"steps[{i}]: t_s must be finite and >= 0{got(t_s)}")
        if i and t_s <= out[i - 1, 0]:
            raise ValueError(f"steps[{i}]: t_s must be after the previous step's{got(t_s)}")
        if not (math.isfinite(level) and 0.0 <= level <= level_cap):
            raise ValueError(f"steps[{i}]: E must be between 0 and {level_cap}{got(level)}")
        out[i] = t_s, level
    return out


def read_script_text(path: str | Path, *, max_bytes: int = MAX_SCRIPT_BYTES) -> str:
    """The text of a script file: a regular file of at most ``max_bytes``, UTF-8.

    Opened without blocking (a FIFO would wait for a writer), checked to be a regular file
    before anything is read, read up to ``max_bytes + 1``. Raises ``ValueError`` saying what
    is wrong, never quoting the content.
    """
    label = repr(str(path))
    flags = os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0)
    try:
        fd = os.open(path, flags)
    except OSError as exc:
        raise ValueError(f"cannot read EMG script {label}: {exc.strerror}") from None
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            raise ValueError(f"EMG script {label} is not a regular file")
        with os.fdopen(fd, "rb", closefd=False) as f:
            data = f.read(max_bytes + 1)
    except OSError as exc:
        raise ValueError(f"cannot read EMG script {label}: {exc.strerror}") from None
    finally:
        os.close(fd)
    if len(data) > max_bytes:
        raise ValueError(f"EMG script {label} is larger than {max_bytes} bytes")
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError:
        raise ValueError(f"EMG script {label} is not UTF-8 text") from None


def parse_script(text: str, *, label: str = "the EMG script") -> tuple[FloatArray, float | None]:
    """``(steps, loop_s)`` of a script's JSON text; ``ValueError`` that never quotes it."""
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(
            f"{label} is not valid JSON (line {exc.lineno}, column {exc.colno})"
        ) from None
    except RecursionError:
        raise ValueError(f"{label} is nested too deeply") from None
    if isinstance(doc, list):
        steps: object = doc
        loop_s = None
    elif isinstance(doc, dict):
        if set(doc) - {"kind", "steps", "loop_s"}:
            raise ValueError(f"{label} has unknown fields; allowed: kind, steps, loop_s")
        if doc.get("kind", "steps") != "steps":
            raise ValueError(f"{label}: kind must be 'steps'")
        if "steps" not in doc:
            raise ValueError(f"{label} has no 'steps'")
        steps, loop_s = doc["steps"], doc.get("loop_s")
        if loop_s is not None and (isinstance(loop_s, bool) or not isinstance(loop_s, int | float)):
            raise ValueError(f"{label}: loop_s must be a number")
    else:
        raise ValueError(f"{label} must be a list of steps or an object with 'steps'")
    try:
        profile = validate_steps(steps, quote=False)
    except ValueError as exc:
        raise ValueError(f"{label}: {exc}") from None
    if loop_s is not None:
        loop_s = float(loop_s)
        if not (math.isfinite(loop_s) and loop_s > profile[-1, 0]):
            raise ValueError(f"{label}: loop_s must be finite and longer than the last step")
    return profile, loop_s


def level_at(steps: FloatArray, t_s: float) -> float:
    """The held level of ``steps`` (shape (n, 2)) at time ``t_s``; 0 before the first step."""
    i = int(np.searchsorted(steps[:, 0], t_s, side="right")) - 1
    return float(steps[i, 1]) if i >= 0 else 0.0


class ScriptedEmg:
    """A deterministic level profile (see the module docstring).

    Parameters
    ----------
    steps : list of [t_s, E]
        Levels held from each time until the next.
    start_s : float, optional
        Time (on the poll clock) of ``t_s = 0``; the first ``poll``'s ``now_s`` by default.
    loop_s : float, optional
        Repeat the profile with this period, s (longer than the last step's time).
    """

    kind = "script"

    def __init__(
        self,
        steps: Sequence[Sequence[float]],
        *,
        start_s: float | None = None,
        loop_s: float | None = None,
    ) -> None:
        self.steps = validate_steps(steps)
        if loop_s is not None and not (math.isfinite(loop_s) and loop_s > self.steps[-1, 0]):
            raise ValueError(
                f"loop_s must be finite and longer than the last step ({self.steps[-1, 0]} s)"
            )
        if start_s is not None and not math.isfinite(start_s):
            raise ValueError("start_s must be finite")
        self.loop_s = loop_s
        self._start_s = start_s
        self._polls = 0

    @classmethod
    def from_file(cls, path: str | Path) -> ScriptedEmg:
        """Load a script file (a list of steps, or ``{"steps": ..., "loop_s": ...}``).

        ``ValueError`` (unreadable, not a regular file, too large, not JSON, not a script)
        says where and why, never what the file holds (see the module docstring).
        """
        text = read_script_text(path)
        steps, loop_s = parse_script(text, label=f"EMG script {str(path)!r}")
        return cls(steps.tolist(), loop_s=loop_s)

    def open(self) -> None:
        """Nothing to open; present for the protocol."""

    def close(self) -> None:
        """Nothing to close; present for the protocol."""

    def poll(self, now_s: float) -> EmgReading:
        """The scripted level at ``now_s`` (hot path: arithmetic only). Never stale."""
        if self._start_s is None:
            self._start_s = now_s
        self._polls += 1
        t_s = now_s - self._start_s
        if self.loop_s is not None:
            t_s %= self.loop_s
        return EmgReading(level=level_at(self.steps, t_s), age_s=0.0)

    def stats(self) -> dict[str, object]:
        return {
            "kind": self.kind,
            "steps": self.steps.tolist(),
            "loop_s": self.loop_s,
            "polls": self._polls,
        }


def synthetic_emg(
    steps: Sequence[Sequence[float]],
    *,
    rate_hz: float,
    duration_s: float,
    rest_rms: float = 5.0,
    max_rms: float = 100.0,
    hum_hz: float | None = None,
    hum_amplitude: float = 0.0,
    seed: int = 0,
) -> FloatArray:
    """Raw synthetic EMG: Gaussian noise with RMS ``rest_rms + E (max_rms - rest_rms)``.

    Parameters
    ----------
    steps : list of [t_s, E]
        The level profile (held, as :class:`ScriptedEmg`).
    rate_hz, duration_s : float
        Sample rate, Hz, and length, s.
    rest_rms, max_rms : float
        Noise RMS at ``E = 0`` and ``E = 1``, in the signal's units (e.g. µV).
    hum_hz, hum_amplitude : float
        Optional mains hum added (frequency, Hz, and amplitude).
    seed : int
        Seed of the noise (the output is a pure function of the arguments).

    Returns
    -------
    ndarray, shape (round(duration_s * rate_hz),)
    """
    profile = validate_steps(steps)
    n = round(duration_s * rate_hz)
    t = np.arange(n) / rate_hz
    idx = np.searchsorted(profile[:, 0], t, side="right") - 1
    level = np.where(idx >= 0, profile[np.maximum(idx, 0), 1], 0.0)
    rms = rest_rms + level * (max_rms - rest_rms)
    x = np.random.default_rng(seed).standard_normal(n) * rms
    if hum_hz is not None:
        x += hum_amplitude * np.sin(2.0 * np.pi * hum_hz * t)
    return x
