"""Replay a stored trial through another controller, set point or plant ("what if").

A replay is a fast trial whose EMG is the source trial's recorded ``emg`` column, tick by
tick (an ``emg`` trace naming the source, :class:`~controller.sim.scenario.EmgTraceSpec`),
with the source's parameters except the ones the request overrides. It is stored as a new
trial linked to its source (``trials.source_id``, schema v5); the source is only read.

Where the parameters come from:

- a **fast** source: its protocol (the trial document), so a replay with no overrides is the
  same closed loop with the same seed and reproduces the source bit for bit;
- a **live** source (a realtime trial or a recording): its snapshot (the console's plant and
  object, design, set point and feedback maps, seed, rate, safety limits). What a fast
  simulation cannot know of a live session is said in ``snapshot.replay.notes``: the plant's
  and controller's state at the first sample (the replay runs ``settle_s`` seconds at the first
  level before tick 0, :data:`LIVE_SETTLE_S` by default, so a hand that was settled starts
  settled), the noise generator's position (the live one has run since the session started),
  the supervisor's alpha slew limit (applied as the set point's slew) and torque limit
  (applied as the torque limit), and gaps in the recording (the level is held over them).
  A hardware recording has no simulated plant: the replay runs the nominal model's hand with
  the object of the request (else the default sponge).

Level changes of a live session land on tick boundaries: the ``emg`` column holds the level
each tick used, so the replay's tick ``i`` uses exactly the level the source's tick ``i`` used.

When the replay ends its metrics carry ``replay``: the source's and the replay's metrics side
by side with the differences (per segment: the source's segments, so they compare one to one;
and the summary), and the largest sample differences of the target, the estimate, the true
grip, the angle and the torque, also relative to the source target's span (:func:`compare`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field

from controller.core.setpoint import MAX_TORQUE_NMM
from controller.jsonsafe import json_safe
from controller.plant.contact import (
    CONTACT_RAD_RANGE,
    DAMPING_MAX_NMMS_PER_RAD,
    STIFFNESS_MAX_NMM_PER_RAD,
    ContactKind,
)
from controller.plant.true_plant import SCALE_RANGE
from controller.sim.scenario import MAX_NAME_CHARS, MAX_SETTLE_S, Scenario
from controller.sim.scenario import FiniteFloat as Finite

__all__ = [
    "COMPARED_COLUMNS",
    "LIVE_SETTLE_S",
    "ReplayError",
    "ReplayPlan",
    "ReplayRequest",
    "compare",
    "plan_replay",
    "trace_levels",
]

LIVE_SETTLE_S = 5.0
"""Default pre-roll of a live source's replay, s: the closed loop held at the first level
this long before tick 0 (the paper-grasp loop settles within 1 % in about 1 s)."""

COMPARED_COLUMNS = ("alpha_nmm", "xi_hat_nmm", "xi_true_nmm", "theta_rad", "torque_nmm")
"""The sample columns whose largest replay-minus-source difference :func:`compare` reports."""

SUMMARY_FIELDS = (
    "max_abs_steady_state_error_nmm",
    "mean_abs_steady_state_error_nmm",
    "max_abs_estimation_error_nmm",
    "mean_abs_estimation_error_nmm",
    "worst_settling_time_s",
    "unsettled_segments",
    "max_overshoot_pct",
    "max_grip_std_nmm",
)
SEGMENT_FIELDS = (
    "target_grip_nmm",
    "settled_grip_true_nmm",
    "settled_grip_est_nmm",
    "steady_state_error_nmm",
    "estimation_error_nmm",
    "step_nmm",
    "settling_time_s",
    "overshoot_pct",
    "grip_std_nmm",
)


class ReplayError(ValueError):
    """The source cannot be replayed (``field`` names why; the service maps it to 409)."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"{field}: {message}")
        self.field = field
        self.message = message


class ReplayRequest(BaseModel):
    """``POST /api/trials/{id}/replay``: what to change; every field left out keeps the
    source's value. The bounds are the trial document's (``controller.sim.scenario``)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str | None = Field(default=None, max_length=MAX_NAME_CHARS)
    epsilon: Finite | None = Field(default=None, gt=0, le=1.0, examples=[0.008])
    rho: Finite | None = Field(default=None, gt=0, le=10.0)
    gain_nmm: Finite | None = Field(default=None, ge=-MAX_TORQUE_NMM, le=MAX_TORQUE_NMM)
    offset_nmm: Finite | None = Field(default=None, ge=-MAX_TORQUE_NMM, le=MAX_TORQUE_NMM)
    mode: Literal["proportional", "integrating"] | None = None
    object_kind: ContactKind | None = None
    contact_rad: Finite | None = Field(
        default=None, ge=CONTACT_RAD_RANGE[0], le=CONTACT_RAD_RANGE[1]
    )
    stiffness_nmm_per_rad: Finite | None = Field(default=None, gt=0, le=STIFFNESS_MAX_NMM_PER_RAD)
    object_damping_nmms_per_rad: Finite | None = Field(
        default=None, ge=0, le=DAMPING_MAX_NMMS_PER_RAD
    )
    k_scale: Finite | None = Field(default=None, ge=SCALE_RANGE[0], le=SCALE_RANGE[1])
    c_scale: Finite | None = Field(default=None, ge=SCALE_RANGE[0], le=SCALE_RANGE[1])
    seed: int | None = Field(default=None, ge=0, le=2**63 - 1)
    settle_s: Finite | None = Field(default=None, ge=0, le=MAX_SETTLE_S)

    def overrides(self) -> dict[str, Any]:
        """The fields the request sets (``name`` left out)."""
        return self.model_dump(exclude_none=True, exclude={"name"})


@dataclass(frozen=True)
class ReplayPlan:
    """A replay ready to store: its trial document, name and the snapshot's ``replay``."""

    scenario: Scenario
    protocol: dict[str, Any]
    name: str
    info: dict[str, Any] = field(default_factory=dict)


def _live_base(snapshot: Mapping[str, Any], notes: list[str]) -> dict[str, Any]:
    """A trial document from a live trial's snapshot (the console's parameters)."""
    doc: dict[str, Any] = {"rate_hz": float(snapshot.get("rate_hz") or 1000.0)}
    limits = ((snapshot.get("safety") or {}).get("limits")) or {}
    plant = snapshot.get("plant")
    if isinstance(plant, Mapping):
        hand = {k: v for k, v in plant.items() if k != "contact"}
        sup_torque = limits.get("torque_limit_nmm")
        if isinstance(sup_torque, int | float) and sup_torque < hand.get("torque_limit_nmm", 1e9):
            hand["torque_limit_nmm"] = float(sup_torque)
            notes.append(
                f"the live supervisor limited the torque to {sup_torque:g} N·mm: the replay's "
                "torque limit"
            )
        doc["hand"] = hand
        obj = snapshot.get("object") or plant.get("contact")
        if isinstance(obj, Mapping):
            doc["object"] = dict(obj)
        if float(plant.get("noise_rad") or 0.0) > 0:
            notes.append(
                "the live sensor noise came from a generator that had run since the session "
                "started: the replay's noise (same seed) is another draw"
            )
    else:
        notes.append(
            "the source ran on real hardware: the replay runs the simulated hand with the "
            "nominal model (no mismatch) and the request's object (else the default sponge)"
        )
    ctrl = snapshot.get("controller") or {}
    if "epsilon" in ctrl and "rho" in ctrl:
        doc["controller"] = {"epsilon": float(ctrl["epsilon"]), "rho": float(ctrl["rho"])}
    if ctrl.get("released"):
        notes.append("the hand was released when the source started; the replay starts grasping")
    setpoint = dict(snapshot.get("setpoint") or {})
    if setpoint:
        regrasp = setpoint.pop("regrasp_on_emg", True)
        if not regrasp:
            notes.append("the source's set point had regrasp_on_emg off; the replay's has it on")
        sup_slew = limits.get("alpha_slew_nmm_per_s")
        slew = float(setpoint.get("max_slew_nmm_per_s", 1.0e6))
        if isinstance(sup_slew, int | float) and sup_slew < slew:
            setpoint["max_slew_nmm_per_s"] = float(sup_slew)
            notes.append(
                f"the live supervisor limited alpha's slew to {sup_slew:g} N·mm/s: the replay's "
                "set-point slew"
            )
        doc["setpoint"] = setpoint
    feedback = snapshot.get("feedback")
    if isinstance(feedback, Mapping):
        doc["feedback"] = {k: feedback[k] for k in ("full_scale_nmm", "n_steps", "hysteresis")
                           if k in feedback}  # fmt: skip
    seed = snapshot.get("seed")
    doc["seed"] = int(seed) if isinstance(seed, int) and seed >= 0 else 0
    return doc


def plan_replay(
    source: Any,
    request: ReplayRequest,
    *,
    n_ticks: int,
    gaps: int = 0,
    events: Sequence[Mapping[str, Any]] | None = None,
) -> ReplayPlan:
    """The replay of ``source`` (a :class:`~controller.trials.store.TrialRecord` that has
    ended, with ``n_ticks`` ticks of samples, ``gaps`` of them missing, and its stored
    ``events``) with ``request``'s changes.

    Raises
    ------
    ReplayError
        The source has no samples, or is still running (HTTP 409).
    pydantic.ValidationError
        The combination is not a valid trial document (HTTP 422).
    """
    if source.status in ("queued", "running"):
        raise ReplayError("status", f"trial {source.id} is {source.status}; replay it once it ends")
    if n_ticks <= 0:
        raise ReplayError("samples", f"trial {source.id} has no samples to replay")
    notes: list[str] = []
    live = source.pace != "fast"
    if live:
        base = _live_base(source.snapshot or {}, notes)
    else:
        base = {k: v for k, v in (source.protocol or {}).items() if k not in ("name", "pace")}
    rate_hz = float(base.get("rate_hz") or 1000.0)
    over = request.overrides()
    controller = dict(base.get("controller") or {})
    for key in ("epsilon", "rho"):
        if key in over:
            controller[key] = over[key]
    setpoint = dict(base.get("setpoint") or {})
    for key in ("gain_nmm", "offset_nmm", "mode"):
        if key in over:
            setpoint[key] = over[key]
    obj = dict(base.get("object") or {})
    for key, doc_key in (
        ("object_kind", "kind"),
        ("contact_rad", "contact_rad"),
        ("stiffness_nmm_per_rad", "stiffness_nmm_per_rad"),
        ("object_damping_nmms_per_rad", "damping_nmms_per_rad"),
    ):
        if key in over:
            obj[doc_key] = over[key]
    hand = dict(base.get("hand") or {})
    hand.pop("kind", None)
    for key in ("k_scale", "c_scale"):
        if key in over:
            hand[key] = over[key]
    settle_s = over.get("settle_s", LIVE_SETTLE_S if live else 0.0)
    if live and settle_s > 0:
        notes.append(
            f"the live hand's state at the first sample is not recorded: the replay holds the "
            f"first level for {settle_s:g} s before tick 0 (a settled hand starts settled)"
        )
    if live and gaps:
        notes.append(
            f"{gaps} ticks are missing in the source: the replay holds the level over them"
        )
    trips = [e for e in events or [] if e.get("kind") == "trip"]
    if trips:
        seen = []
        for trip in trips[:3]:
            raw = trip.get("cause")
            cause: Mapping[str, Any] = raw if isinstance(raw, Mapping) else {}
            seen.append(f"{cause.get('cause') or 'safety'} at {float(trip.get('t_s', 0.0)):.3f} s")
        more = ", ..." if len(trips) > 3 else ""
        notes.append(
            f"the source's supervisor tripped {len(trips)} time(s) ({', '.join(seen)}{more}): "
            "the replay models no trips, nor the disabled hand after one"
        )
    segments = _source_segments(source.metrics)
    doc = {
        **base,
        "duration_s": n_ticks / rate_hz,
        "rate_hz": rate_hz,
        "hand": hand,
        "object": obj,
        "controller": controller,
        "setpoint": setpoint,
        "seed": int(over.get("seed", base.get("seed", 0))),
        "emg": {
            "kind": "trace",
            "trial_id": source.id,
            "settle_s": settle_s,
            "segments": segments,
        },
        "pace": "fast",
    }
    label = source.name or source.id
    name = request.name or f"replay of {label}"[:MAX_NAME_CHARS]
    doc["name"] = name
    scenario = Scenario.model_validate(doc)
    info = {
        "source_id": source.id,
        "source_name": source.name,
        "source_kind": source.kind,
        "source_pace": source.pace,
        "base": "snapshot" if live else "protocol",
        "overrides": over,
        "settle_s": settle_s,
        "n_ticks": n_ticks,
        "gaps": gaps,
        "source_trips": len(trips),
        "notes": notes,
    }
    return ReplayPlan(
        scenario=scenario, protocol=scenario.model_dump(mode="json"), name=name, info=info
    )


def _source_segments(metrics: Mapping[str, Any] | None) -> list[dict[str, Any]] | None:
    """The source's metric segments, so that the replay's compare with them one to one."""
    segs = (metrics or {}).get("segments") if isinstance(metrics, Mapping) else None
    if not segs:
        return None
    out = []
    for seg in segs:
        t0, t1 = seg.get("t_start_s"), seg.get("t_end_s")
        if isinstance(t0, int | float) and isinstance(t1, int | float) and t1 > t0 >= 0:
            out.append({"t_start_s": float(t0), "t_end_s": float(t1), "emg": seg.get("emg")})
    return out or None


def trace_levels(
    seq: NDArray[np.int64], emg: NDArray[np.float64], n_ticks: int
) -> NDArray[np.float64]:
    """The per-tick level of a stored trial: ``emg`` at each recorded ``seq``, the last
    level held over missing ticks (a gap) and non-finite levels (0 before any)."""
    levels = np.zeros(n_ticks)
    have = np.zeros(n_ticks, dtype=bool)
    seq = np.asarray(seq, dtype=np.int64)
    emg = np.asarray(emg, dtype=np.float64)
    ok = (seq >= 0) & (seq < n_ticks) & np.isfinite(emg)
    levels[seq[ok]] = emg[ok]
    have[seq[ok]] = True
    if have.all():
        return levels
    # Forward-fill: the index of the last tick with a level, at every tick.
    idx = np.where(have, np.arange(n_ticks), 0)
    np.maximum.accumulate(idx, out=idx)
    filled = levels[idx]
    filled[: int(np.argmax(have))] = 0.0  # before the first recorded level
    return filled


def _diff(a: Any, b: Any) -> float | None:
    if isinstance(a, bool) or isinstance(b, bool):
        return None
    if isinstance(a, int | float) and isinstance(b, int | float):
        d = float(b) - float(a)
        return d if math.isfinite(d) else None
    return None


def _side_by_side(src: Mapping[str, Any], rep: Mapping[str, Any], keys: tuple[str, ...]) -> dict:
    return {
        k: {"source": src.get(k), "replay": rep.get(k), "diff": _diff(src.get(k), rep.get(k))}
        for k in keys
    }


def compare(
    source_metrics: Mapping[str, Any] | None,
    replay_metrics: Mapping[str, Any] | None,
    source_seq: NDArray[np.int64],
    source_columns: Mapping[str, NDArray[np.float64]],
    replay_columns: Mapping[str, NDArray[np.float64]],
) -> dict[str, Any]:
    """Source and replay side by side (``diff`` = replay - source) and their sample differences.

    ``samples``: over the ticks both have (the source's ``seq`` indexes the replay's ticks),
    ``max_abs_diff`` per column of :data:`COMPARED_COLUMNS`, ``target_span_nmm`` (the source
    target's largest minus smallest value), ``max_abs_diff_rel_span`` (each difference over that
    span), and ``start`` (both at tick 0: where each started).
    """
    src_m = source_metrics or {}
    rep_m = replay_metrics or {}
    summary = _side_by_side(src_m.get("summary") or {}, rep_m.get("summary") or {}, SUMMARY_FIELDS)
    rep_segs = {s.get("index"): s for s in rep_m.get("segments") or []}
    segments = []
    for s in src_m.get("segments") or []:
        r = rep_segs.get(s.get("index"), {})
        segments.append(
            {
                "index": s.get("index"),
                "t_start_s": s.get("t_start_s"),
                "t_end_s": s.get("t_end_s"),
                "emg": s.get("emg"),
                **_side_by_side(s, r, SEGMENT_FIELDS),
            }
        )
    seq = np.asarray(source_seq, dtype=np.int64)
    n_rep = len(replay_columns["t_s"])
    keep = (seq >= 0) & (seq < n_rep)
    idx = seq[keep]
    max_abs: dict[str, float | None] = {}
    for c in COMPARED_COLUMNS:
        a = np.asarray(source_columns[c], dtype=np.float64)[keep]
        b = np.asarray(replay_columns[c], dtype=np.float64)[idx]
        d = np.abs(b - a)
        d = d[np.isfinite(d)]
        max_abs[c] = float(d.max()) if d.size else None
    alpha = np.asarray(source_columns["alpha_nmm"], dtype=np.float64)
    alpha = alpha[np.isfinite(alpha)]
    span = float(alpha.max() - alpha.min()) if alpha.size else 0.0
    rel = {
        c: (v / span if v is not None and span > 0 and c != "theta_rad" else None)
        for c, v in max_abs.items()
    }
    start = {}
    if idx.size:
        i0 = int(np.argmin(seq[keep]))
        start = {
            "source": {c: float(source_columns[c][keep][i0]) for c in ("theta_rad", "xi_true_nmm",
                                                                       "xi_hat_nmm", "alpha_nmm")},
            "replay": {c: float(replay_columns[c][idx[i0]]) for c in ("theta_rad", "xi_true_nmm",
                                                                      "xi_hat_nmm", "alpha_nmm")},
        }  # fmt: skip
    return json_safe(
        {
            "summary": summary,
            "segments": segments,
            "samples": {
                "n_compared": int(idx.size),
                "max_abs_diff": max_abs,
                "target_span_nmm": span,
                "max_abs_diff_rel_span": rel,
                "start": start,
            },
        }
    )


def _cell(value: Any, digits: int = 4) -> str:
    if value is None:
        return "-"
    if isinstance(value, bool):
        return str(value)
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return f"{value:.{digits}g}"
    return str(value)


def format_comparison(comparison: Mapping[str, Any]) -> str:
    """A plain-text table of :func:`compare`'s result (for the CLI): the summary and the
    per-segment metrics side by side with ``diff`` = replay - source, then the largest
    sample differences."""
    lines = [f"{'summary':<34}  {'source':>12}  {'replay':>12}  {'diff':>12}"]
    for key, row in (comparison.get("summary") or {}).items():
        lines.append(
            f"{key:<34}  {_cell(row.get('source')):>12}  {_cell(row.get('replay')):>12}  "
            f"{_cell(row.get('diff')):>12}"
        )
    segs = comparison.get("segments") or []
    if segs:
        lines.append("")
        head = ["seg", "t0_s", "E"]
        fields = ("target_grip_nmm", "settled_grip_true_nmm", "steady_state_error_nmm",
                  "settling_time_s", "overshoot_pct")  # fmt: skip
        short = ("target", "grip_true", "ss_err", "settle_s", "ovs_%")
        for s in short:
            head += [f"{s}:src", f"{s}:rep", f"{s}:diff"]
        rows = []
        for seg in segs:
            row = [_cell(seg.get("index")), _cell(seg.get("t_start_s")), _cell(seg.get("emg"))]
            for f in fields:
                cell = seg.get(f) or {}
                row += [
                    _cell(cell.get("source")),
                    _cell(cell.get("replay")),
                    _cell(cell.get("diff")),
                ]
            rows.append(row)
        widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(head)]
        lines.append("  ".join(h.rjust(w) for h, w in zip(head, widths, strict=True)))
        lines += ["  ".join(c.rjust(w) for c, w in zip(r, widths, strict=True)) for r in rows]
    samples = comparison.get("samples") or {}
    if samples:
        lines.append("")
        lines.append(
            f"samples compared: {samples.get('n_compared')}, source target span "
            f"{_cell(samples.get('target_span_nmm'))} N·mm"
        )
        rel = samples.get("max_abs_diff_rel_span") or {}
        for col, value in (samples.get("max_abs_diff") or {}).items():
            share = rel.get(col)
            tail = f"  ({share * 100:.3g} % of the span)" if isinstance(share, float) else ""
            lines.append(f"  max |replay - source| {col:<12} {_cell(value)}{tail}")
    return "\n".join(lines)
