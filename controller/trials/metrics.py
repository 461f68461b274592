"""Trial metrics: per EMG segment and per trial, from the recorded sample columns.

Definitions (also in docs/trials.md). Grip is ``grip = -xi`` (N·mm, positive while squeezing),
target grip ``-alpha``. A *segment* is the time one EMG step is held, ``[t_start, t_end)``.

- settled window: the last 20 % of the segment, ``t >= t_end - 0.2 (t_end - t_start)``;
- ``target_nmm``: mean ``alpha`` over the settled window; ``target_grip_nmm = -target_nmm``;
- ``settled_grip_true_nmm`` / ``settled_grip_est_nmm``: mean ``-xi_true`` / ``-xi_hat`` there;
- ``steady_state_error_nmm``: settled grip minus target grip, with the *true* grip in
  simulation and the *estimate* on hardware (no true value): ``error_source`` says which;
- ``estimation_error_nmm``: mean of ``xi_hat - xi_true`` over the settled window (simulation
  only; ``None`` on hardware);
- ``step_nmm``: settled grip minus the grip at the segment's first sample;
- ``settling_time_s``: from ``t_start`` to the first sample after the last one with
  ``|grip - settled grip| > 5 % |step|`` (0 when no sample is outside the band); ``None`` when
  ``|step| < min_step_nmm`` (nothing to settle) or when the last sample is still outside the
  band (``settled`` is then ``False``). For a first-order response with time constant ``tau``
  this is ``tau ln 20 ~ 3 tau``;
- ``overshoot_pct``: the largest excursion beyond the settled grip, in the direction of the
  step, in percent of ``|step|`` (0 for a monotone response); ``None`` when the step is too small;
- ``grip_std_nmm``: standard deviation of the grip (the same source as the error) over the
  settled window — the grip variability.

The trial summary takes the maximum and mean of the absolute errors over the segments, the
worst (largest) settling time, the largest overshoot and variability, and counts the segments
that did not settle.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from controller.jsonsafe import json_safe

SETTLED_FRACTION = 0.2
SETTLING_BAND = 0.05
MIN_STEP_NMM = 1.0


@dataclass(frozen=True)
class Segment:
    """An EMG step held over ``[t_start_s, t_end_s)`` at level ``emg`` (NaN when unknown)."""

    index: int
    t_start_s: float
    t_end_s: float
    emg: float = math.nan


@dataclass(frozen=True)
class SegmentMetrics:
    """Metrics of one segment (see the module docstring for each definition); N·mm and s."""

    index: int
    t_start_s: float
    t_end_s: float
    emg: float | None
    n_samples: int
    target_nmm: float
    target_grip_nmm: float
    settled_grip_true_nmm: float | None
    settled_grip_est_nmm: float
    steady_state_error_nmm: float
    error_source: str
    estimation_error_nmm: float | None
    step_nmm: float
    settling_time_s: float | None
    settled: bool
    overshoot_pct: float | None
    grip_std_nmm: float
    grip_est_std_nmm: float

    def as_dict(self) -> dict[str, Any]:
        out: dict[str, Any] = json_safe(asdict(self))
        return out


def segments_from_steps(steps: Sequence[Sequence[float]], duration_s: float) -> list[Segment]:
    """Segments of a step protocol ``[[t_s, E], ...]`` (each held until the next) over
    ``[0, duration_s)``; before the first step ``E`` is 0. Empty segments are left out."""
    points = sorted((float(t), float(e)) for t, e in steps)
    if not points or points[0][0] > 0.0:
        points.insert(0, (0.0, 0.0))
    out: list[Segment] = []
    for i, (t0, e) in enumerate(points):
        t1 = points[i + 1][0] if i + 1 < len(points) else float(duration_s)
        t0c, t1c = max(0.0, t0), min(float(duration_s), t1)
        if t1c > t0c:
            out.append(Segment(len(out), t0c, t1c, e))
    return out


def segments_from_alpha(
    t_s: NDArray[np.float64],
    alpha_nmm: NDArray[np.float64],
    *,
    min_duration_s: float = 0.5,
    tol_nmm: float = 1e-6,
) -> list[Segment]:
    """Segments of a recording without a protocol: runs where ``alpha`` stays within
    ``tol_nmm`` of the run's first value and that last at least ``min_duration_s``."""
    n = len(t_s)
    if n == 0:
        return []
    breaks = np.flatnonzero(np.abs(np.diff(alpha_nmm)) > tol_nmm) + 1
    starts = np.concatenate(([0], breaks))
    stops = np.concatenate((breaks, [n]))
    dt = float(np.median(np.diff(t_s))) if n > 1 else 0.0
    out: list[Segment] = []
    for a, b in zip(starts.tolist(), stops.tolist(), strict=True):
        t0 = float(t_s[a])
        t1 = float(t_s[b]) if b < n else float(t_s[-1]) + dt
        if t1 - t0 >= min_duration_s:
            out.append(Segment(len(out), t0, t1))
    return out


def settling_time(
    t_s: NDArray[np.float64],
    y: NDArray[np.float64],
    final: float,
    step: float,
    *,
    band: float = SETTLING_BAND,
) -> float | None:
    """Time from ``t_s[0]`` until ``y`` enters and stays within ``band |step|`` of ``final``.

    Returns 0 when no sample is outside the band and ``None`` when the last one is.
    """
    outside = np.flatnonzero(np.abs(y - final) > band * abs(step))
    if outside.size == 0:
        return 0.0
    k = int(outside[-1])
    if k + 1 >= len(t_s):
        return None
    return float(t_s[k + 1] - t_s[0])


def overshoot_pct(y: NDArray[np.float64], final: float, step: float) -> float:
    """Largest excursion of ``y`` past ``final`` in the direction of ``step``, in % of |step|."""
    excess = (y - final) if step > 0 else (final - y)
    return max(0.0, float(np.max(excess)) / abs(step) * 100.0)


def _segment_slice(t: NDArray[np.float64], segment: Segment) -> slice | NDArray[np.intp]:
    """The samples with ``t_start_s <= t < t_end_s``: a slice when ``t`` is non-decreasing
    (two binary searches instead of a mask over the whole trial, the same samples), else
    their indices."""
    if t.size < 2 or bool(np.all(t[1:] >= t[:-1])):
        lo, hi = np.searchsorted(t, (segment.t_start_s, segment.t_end_s), side="left")
        return slice(int(lo), max(int(lo), int(hi)))
    return np.flatnonzero((t >= segment.t_start_s) & (t < segment.t_end_s))


def segment_metrics(
    columns: Mapping[str, NDArray[np.float64]],
    segment: Segment,
    *,
    min_step_nmm: float = MIN_STEP_NMM,
) -> SegmentMetrics | None:
    """Metrics of one segment, or ``None`` when it holds fewer than 2 samples (e.g. an aborted
    trial that ended before it)."""
    t = np.asarray(columns["t_s"], dtype=np.float64)
    sel = _segment_slice(t, segment)
    n_sel = sel.stop - sel.start if isinstance(sel, slice) else sel.size
    if n_sel < 2:
        return None
    ts = t[sel]
    alpha = np.asarray(columns["alpha_nmm"], dtype=np.float64)[sel]
    grip_est = -np.asarray(columns["xi_hat_nmm"], dtype=np.float64)[sel]
    xi_true = np.asarray(columns["xi_true_nmm"], dtype=np.float64)[sel]
    has_true = bool(np.all(np.isfinite(xi_true)))
    grip_true = -xi_true

    t_end = min(segment.t_end_s, float(ts[-1]) + (float(ts[-1] - ts[-2])))
    win = ts >= t_end - SETTLED_FRACTION * (t_end - segment.t_start_s)
    if np.count_nonzero(win) < 1:
        win[-1] = True

    target = float(np.mean(alpha[win]))
    target_grip = -target
    est_settled = float(np.mean(grip_est[win]))
    true_settled = float(np.mean(grip_true[win])) if has_true else None
    grip = grip_true if has_true else grip_est
    settled_value = true_settled if true_settled is not None else est_settled

    step = settled_value - float(grip[0])
    if abs(step) >= min_step_nmm:
        ts_settle = settling_time(ts, grip, settled_value, step)
        settled = ts_settle is not None
        ovs: float | None = overshoot_pct(grip, settled_value, step)
    else:
        ts_settle, settled, ovs = None, True, None

    return SegmentMetrics(
        index=segment.index,
        t_start_s=segment.t_start_s,
        t_end_s=segment.t_end_s,
        emg=None if math.isnan(segment.emg) else segment.emg,
        n_samples=int(n_sel),
        target_nmm=target,
        target_grip_nmm=target_grip,
        settled_grip_true_nmm=true_settled,
        settled_grip_est_nmm=est_settled,
        steady_state_error_nmm=settled_value - target_grip,
        error_source="true" if has_true else "estimate",
        estimation_error_nmm=float(np.mean((-grip_est - xi_true)[win])) if has_true else None,
        step_nmm=step,
        settling_time_s=ts_settle,
        settled=settled,
        overshoot_pct=ovs,
        grip_std_nmm=float(np.std(grip[win])),
        grip_est_std_nmm=float(np.std(grip_est[win])),
    )


def summarize(segments: Sequence[SegmentMetrics]) -> dict[str, Any]:
    """The trial summary over its segment metrics."""

    def _max_abs(values: list[float]) -> float | None:
        return max(abs(v) for v in values) if values else None

    def _mean_abs(values: list[float]) -> float | None:
        return float(np.mean(np.abs(values))) if values else None

    sse = [s.steady_state_error_nmm for s in segments]
    est = [s.estimation_error_nmm for s in segments if s.estimation_error_nmm is not None]
    settle = [s.settling_time_s for s in segments if s.settling_time_s is not None]
    ovs = [s.overshoot_pct for s in segments if s.overshoot_pct is not None]
    sources = {s.error_source for s in segments}
    return {
        "n_segments": len(segments),
        "error_source": sources.pop() if len(sources) == 1 else ("mixed" if sources else None),
        "max_abs_steady_state_error_nmm": _max_abs(sse),
        "mean_abs_steady_state_error_nmm": _mean_abs(sse),
        "max_abs_estimation_error_nmm": _max_abs(est),
        "mean_abs_estimation_error_nmm": _mean_abs(est),
        "worst_settling_time_s": max(settle) if settle else None,
        "unsettled_segments": sum(1 for s in segments if not s.settled),
        "max_overshoot_pct": max(ovs) if ovs else None,
        "max_grip_std_nmm": max((s.grip_std_nmm for s in segments), default=None),
    }


def trial_metrics(
    columns: Mapping[str, NDArray[np.float64]],
    segments: Sequence[Segment],
    *,
    min_step_nmm: float = MIN_STEP_NMM,
) -> dict[str, Any]:
    """``{"segments": [per-segment dicts], "summary": {...}}`` for a trial's samples."""
    kept = all_segment_metrics(columns, segments, min_step_nmm=min_step_nmm)
    return {"segments": [m.as_dict() for m in kept], "summary": summarize(kept)}


def all_segment_metrics(
    columns: Mapping[str, NDArray[np.float64]],
    segments: Sequence[Segment],
    *,
    min_step_nmm: float = MIN_STEP_NMM,
) -> list[SegmentMetrics]:
    """:func:`segment_metrics` of every segment that holds samples (a sweep needs only these
    and :func:`summarize`, not the per-segment dicts)."""
    per = [segment_metrics(columns, s, min_step_nmm=min_step_nmm) for s in segments]
    return [m for m in per if m is not None]


def protocol_segments(
    protocol: Mapping[str, Any], columns: Mapping[str, NDArray[np.float64]]
) -> list[Segment]:
    """Segments of a stored trial: from its EMG steps when it has them, a trace's own
    ``segments`` (a replay's: its source's), else from ``alpha``."""
    emg = protocol.get("emg") if isinstance(protocol, Mapping) else None
    if isinstance(emg, Mapping) and emg.get("kind") == "trace" and emg.get("segments"):
        return [
            Segment(
                i,
                float(seg["t_start_s"]),
                float(seg["t_end_s"]),
                math.nan if seg.get("emg") is None else float(seg["emg"]),
            )
            for i, seg in enumerate(emg["segments"])
        ]
    if isinstance(emg, Mapping) and emg.get("kind") == "steps" and emg.get("steps"):
        duration = float(protocol.get("duration_s", 0.0))
        t = columns["t_s"]
        if len(t) and not duration:
            duration = float(t[-1])
        return segments_from_steps(emg["steps"], duration)
    return segments_from_alpha(columns["t_s"], columns["alpha_nmm"])


def compute_metrics(
    protocol: Mapping[str, Any], columns: Mapping[str, NDArray[np.float64]]
) -> dict[str, Any]:
    """Per-segment metrics and the summary of a stored trial's samples (JSON-safe)."""
    return json_safe(trial_metrics(columns, protocol_segments(protocol, columns)))


def compute_summary(
    protocol: Mapping[str, Any], columns: Mapping[str, NDArray[np.float64]]
) -> dict[str, Any]:
    """The trial summary alone: ``compute_metrics(protocol, columns)["summary"]``, without
    building the per-segment dicts."""
    return json_safe(summarize(all_segment_metrics(columns, protocol_segments(protocol, columns))))


METRIC_TABLE_COLUMNS: tuple[tuple[str, str, str], ...] = (
    ("index", "seg", "{:d}"),
    ("t_start_s", "t0_s", "{:.2f}"),
    ("emg", "E", "{:.3f}"),
    ("target_grip_nmm", "target", "{:.2f}"),
    ("settled_grip_true_nmm", "grip_true", "{:.2f}"),
    ("settled_grip_est_nmm", "grip_est", "{:.2f}"),
    ("steady_state_error_nmm", "ss_err", "{:.3f}"),
    ("estimation_error_nmm", "est_err", "{:.3f}"),
    ("settling_time_s", "settle_s", "{:.3f}"),
    ("overshoot_pct", "ovs_%", "{:.2f}"),
    ("grip_std_nmm", "std", "{:.3f}"),
)


def format_metrics(metrics: Mapping[str, Any]) -> str:
    """A plain-text table of the per-segment metrics and the summary (for the CLI)."""
    headers = [h for _, h, _ in METRIC_TABLE_COLUMNS]
    rows = []
    for seg in metrics.get("segments", []):
        row = []
        for key, _, fmt in METRIC_TABLE_COLUMNS:
            value = seg.get(key)
            row.append("-" if value is None else fmt.format(value))
        rows.append(row)
    widths = [max(len(h), *(len(r[i]) for r in rows)) if rows else len(h)
              for i, h in enumerate(headers)]  # fmt: skip
    lines = ["  ".join(h.rjust(w) for h, w in zip(headers, widths, strict=True))]
    lines += ["  ".join(c.rjust(w) for c, w in zip(r, widths, strict=True)) for r in rows]
    summary = metrics.get("summary", {})
    if summary:
        lines.append("")
        for key, value in summary.items():
            shown = f"{value:.4g}" if isinstance(value, float) else str(value)
            lines.append(f"{key}: {shown}")
    return "\n".join(lines)
