"""The trial / scenario document of docs/design.md §7 as pydantic models.

Every field but ``duration_s`` has a default (the paper's values); unknown fields are refused.
A bad document raises ``pydantic.ValidationError`` whose messages name the field
(``object.stiffness_nmm_per_rad``, ``emg.steps.1``, ...). :func:`load_scenario` takes a path,
JSON text or a dict; :func:`describe_errors` turns a ``ValidationError`` into one line.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Annotated, Any, Literal

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationError,
    ValidatorFunctionWrapHandler,
    field_validator,
    model_validator,
)

from controller.core.feedback import FeedbackParams
from controller.core.setpoint import SetpointParams
from controller.plant.contact import (
    CONTACT_RAD_RANGE,
    DAMPING_MAX_NMMS_PER_RAD,
    STIFFNESS_MAX_NMM_PER_RAD,
    ContactKind,
    ContactParams,
)
from controller.plant.true_plant import (
    COULOMB_MAX_NMM,
    COUNTS_PER_RAD_MAX,
    MAX_DELAY_TICKS,
    NOISE_MAX_RAD,
    SCALE_RANGE,
    THETA_RANGE_RAD,
    TORQUE_LIMIT_MAX_NMM,
    TruePlantParams,
)

FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]

MAX_EMG_STEPS = 10_000
"""Most steps in ``emg.steps`` (the same bound as a script file's,
``controller.devices.emg.script.MAX_STEPS``)."""

MAX_NAME_CHARS = 200
"""Longest trial ``name``."""

MAX_TRACE_LEVELS = 36_000_000
"""Most levels in an inline ``emg.levels`` trace (one hour at the top rate, 10 kHz); a
server's ``max_trial_samples`` and body size bound it further."""

MAX_TRACE_SEGMENTS = 10_000
"""Most metric segments in ``emg.segments`` (as many as EMG steps)."""

MAX_SETTLE_S = 60.0
"""Longest ``emg.settle_s`` pre-roll, s."""

TRIAL_ID_PATTERN = r"^[0-9a-f]{12}$"
"""A stored trial's id (``controller.trials.store.new_trial_id``)."""


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class HandSpec(_Model):
    """``hand``: which hand, and the simulated true plant (model mismatch, imperfections)."""

    kind: Literal["sim", "serial"] = "sim"
    # The bounds are the true plant's own (controller.plant.true_plant), so a document is
    # refused here, with the field's name, rather than when the simulator is built.
    k_scale: FiniteFloat = Field(default=1.0, ge=SCALE_RANGE[0], le=SCALE_RANGE[1])
    c_scale: FiniteFloat = Field(default=1.0, ge=SCALE_RANGE[0], le=SCALE_RANGE[1])
    theta_min_rad: FiniteFloat = Field(default=0.0, ge=THETA_RANGE_RAD[0], le=THETA_RANGE_RAD[1])
    theta_max_rad: FiniteFloat = Field(default=1.6, ge=THETA_RANGE_RAD[0], le=THETA_RANGE_RAD[1])
    torque_limit_nmm: FiniteFloat = Field(default=600.0, gt=0, le=TORQUE_LIMIT_MAX_NMM)
    encoder_counts_per_rad: FiniteFloat = Field(default=0.0, ge=0, le=COUNTS_PER_RAD_MAX)
    coulomb_nmm: FiniteFloat = Field(default=0.0, ge=0, le=COULOMB_MAX_NMM)
    noise_rad: FiniteFloat = Field(default=0.0, ge=0, le=NOISE_MAX_RAD)
    delay_ticks: int = Field(default=0, ge=0, le=MAX_DELAY_TICKS)
    actuation_delay_ticks: FiniteFloat = Field(default=0.0, ge=0, le=MAX_DELAY_TICKS)

    @model_validator(mode="after")
    def _stops_ordered(self) -> HandSpec:
        if not self.theta_min_rad < self.theta_max_rad:
            raise ValueError("theta_max_rad must be > theta_min_rad")
        return self


class ObjectSpec(_Model):
    """``object``: the grasped object (docs/design.md §3)."""

    kind: ContactKind = "sponge"
    contact_rad: FiniteFloat = Field(default=0.35, ge=CONTACT_RAD_RANGE[0], le=CONTACT_RAD_RANGE[1])
    stiffness_nmm_per_rad: FiniteFloat | None = Field(
        default=None, gt=0, le=STIFFNESS_MAX_NMM_PER_RAD
    )
    damping_nmms_per_rad: FiniteFloat = Field(default=0.2, ge=0, le=DAMPING_MAX_NMMS_PER_RAD)

    def to_contact(self) -> ContactParams:
        return ContactParams(
            kind=self.kind,
            contact_rad=self.contact_rad,
            stiffness_nmm_per_rad=self.stiffness_nmm_per_rad,
            damping_nmms_per_rad=self.damping_nmms_per_rad,
        )


class EmgSpec(_Model):
    """``emg``: ``steps`` ``[[t_s, E], ...]``, each level held until the next step."""

    kind: Literal["steps"] = "steps"
    steps: list[tuple[FiniteFloat, FiniteFloat]] = Field(
        default_factory=lambda: [(0.0, 0.0)], min_length=1, max_length=MAX_EMG_STEPS
    )

    @field_validator("steps")
    @classmethod
    def _steps_valid(cls, steps: list[tuple[float, float]]) -> list[tuple[float, float]]:
        for i, (t_s, level) in enumerate(steps):
            if t_s < 0:
                raise ValueError(f"step {i}: t_s must be >= 0, got {t_s}")
            if not 0.0 <= level <= 2.0:
                raise ValueError(f"step {i}: E must be in [0, 2], got {level}")
            if i and t_s <= steps[i - 1][0]:
                raise ValueError(f"step {i}: times must increase, {t_s} after {steps[i - 1][0]}")
        return steps


class TraceSegment(_Model):
    """One metric segment of a trace: ``[t_start_s, t_end_s)`` at level ``emg`` (when known)."""

    t_start_s: FiniteFloat = Field(ge=0)
    t_end_s: FiniteFloat = Field(gt=0)
    emg: FiniteFloat | None = None

    @model_validator(mode="after")
    def _ordered(self) -> TraceSegment:
        if not self.t_end_s > self.t_start_s:
            raise ValueError("t_end_s must be > t_start_s")
        return self


class EmgTraceSpec(_Model):
    """``emg`` of kind ``trace``: a recorded EMG level per tick.

    ``levels[i]`` is the level at tick ``i`` (``t_s = i / rate_hz``), the last one held to the
    end. The levels are inline (``levels``) or the ``emg`` column of a stored trial
    (``trial_id``: a replay, ``controller.trials.replay``; the trial store reads them, so a
    document naming a trial runs through the trial service, not ``myohand simulate``).
    ``settle_s`` runs the closed loop that long at ``levels[0]`` before tick 0 (a recording
    starts mid-session, with the hand already settled); ``segments`` are the metric segments
    (the source trial's, so the metrics of a replay compare segment by segment), else they
    are found where ``alpha`` changes, as for a recording.
    """

    kind: Literal["trace"]
    levels: list[FiniteFloat] | None = Field(
        default=None, min_length=1, max_length=MAX_TRACE_LEVELS
    )
    trial_id: str | None = Field(default=None, pattern=TRIAL_ID_PATTERN)
    settle_s: FiniteFloat = Field(default=0.0, ge=0, le=MAX_SETTLE_S)
    segments: list[TraceSegment] | None = Field(default=None, max_length=MAX_TRACE_SEGMENTS)

    @field_validator("levels")
    @classmethod
    def _levels_valid(cls, levels: list[float] | None) -> list[float] | None:
        if levels is not None:
            for i, level in enumerate(levels):
                if not 0.0 <= level <= 10.0:
                    raise ValueError(f"level {i}: E must be in [0, 10], got {level}")
        return levels

    @model_validator(mode="after")
    def _one_source(self) -> EmgTraceSpec:
        if (self.levels is None) == (self.trial_id is None):
            raise ValueError("give exactly one of levels (inline) and trial_id (a stored trial)")
        return self


class ControllerSpec(_Model):
    """``controller``: the design parameters of eq. 5 and eq. 6."""

    epsilon: FiniteFloat = Field(default=0.00408, gt=0)
    rho: FiniteFloat = Field(default=0.015, gt=0)


class SetpointSpec(_Model):
    """``setpoint``: eq. 37 and its integrating mode (see :mod:`controller.core.setpoint`)."""

    gain_nmm: FiniteFloat = -50.0
    offset_nmm: FiniteFloat = -100.0
    mode: Literal["proportional", "integrating"] = "proportional"
    rise_per_s: FiniteFloat = Field(default=0.5, gt=0)
    fall_per_s: FiniteFloat = Field(default=0.5, gt=0)
    threshold_on: FiniteFloat = 0.1
    threshold_off: FiniteFloat = 0.05
    e_max: FiniteFloat = Field(default=2.0, gt=0)
    release_nmm: FiniteFloat = 50.0
    max_slew_nmm_per_s: FiniteFloat = Field(default=1.0e6, gt=0)

    @model_validator(mode="after")
    def _thresholds_ordered(self) -> SetpointSpec:
        if self.threshold_off > self.threshold_on:
            raise ValueError("threshold_off must be <= threshold_on")
        return self

    def to_params(self) -> SetpointParams:
        return SetpointParams(**self.model_dump())


class FeedbackSpec(_Model):
    """``feedback``: the bio-feedback map (see :mod:`controller.core.feedback`)."""

    full_scale_nmm: FiniteFloat = Field(default=200.0, gt=0)
    n_steps: int = Field(default=4, ge=1, le=100)
    hysteresis: FiniteFloat = Field(default=0.03, ge=0)

    @model_validator(mode="after")
    def _hysteresis_fits(self) -> FeedbackSpec:
        if self.hysteresis >= 0.5 / self.n_steps:
            raise ValueError(
                f"hysteresis must be < {0.5 / self.n_steps:g} for {self.n_steps} steps"
            )
        return self

    def to_params(self) -> FeedbackParams:
        return FeedbackParams(**self.model_dump())


class Scenario(_Model):
    """A trial: how long, how fast, which hand, object, EMG script and parameters."""

    duration_s: FiniteFloat = Field(gt=0, le=3600)
    rate_hz: FiniteFloat = Field(default=1000.0, ge=100, le=10000)
    hand: HandSpec = HandSpec()
    object: ObjectSpec = ObjectSpec()
    emg: EmgSpec | EmgTraceSpec = EmgSpec()
    controller: ControllerSpec = ControllerSpec()
    setpoint: SetpointSpec = SetpointSpec()
    feedback: FeedbackSpec = FeedbackSpec()
    seed: int = 0
    name: str = Field(default="", max_length=MAX_NAME_CHARS)
    pace: Literal["fast", "realtime"] = "fast"

    @field_validator("emg", mode="wrap")
    @classmethod
    def _emg_by_kind(cls, value: Any, handler: ValidatorFunctionWrapHandler) -> Any:
        """``kind: "trace"`` is a trace, anything else (``kind`` left out too, as in every
        document before traces) the steps: the errors then name ``emg.steps``, not a union
        member."""
        if isinstance(value, dict):
            if value.get("kind") == "trace":
                return EmgTraceSpec.model_validate(value)
            return EmgSpec.model_validate(value)
        return handler(value)

    @property
    def dt_s(self) -> float:
        """The tick, s."""
        return 1.0 / self.rate_hz

    @property
    def n_samples(self) -> int:
        """``round(duration_s * rate_hz)``: sample ``i`` is at ``t_s = i / rate_hz``."""
        return max(1, round(self.duration_s * self.rate_hz))

    def plant_params(self) -> TruePlantParams:
        """The simulated hand's physics (``hand`` plus ``object``)."""
        fields = self.hand.model_dump(exclude={"kind"})
        return TruePlantParams(**fields, contact=self.object.to_contact())


def load_scenario(source: str | Path | dict[str, Any]) -> Scenario:
    """A validated :class:`Scenario` from a dict, a JSON file path or JSON text.

    Raises
    ------
    ValueError
        Unreadable file or invalid JSON (the message says which).
    pydantic.ValidationError
        A wrong field or value (the messages name the field).
    """
    if isinstance(source, dict):
        return Scenario.model_validate(source)
    if isinstance(source, Path) or not str(source).lstrip().startswith("{"):
        path = Path(source)
        try:
            text = path.read_text(encoding="utf-8")
        except OSError as exc:
            raise ValueError(f"cannot read scenario file {str(path)!r}: {exc.strerror}") from exc
    else:
        text = str(source)
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ValueError(f"scenario is not valid JSON: {exc}") from exc
    if not isinstance(data, dict):
        raise ValueError("scenario must be a JSON object")
    return Scenario.model_validate(data)


def describe_errors(exc: ValidationError) -> str:
    """One line per problem, ``field.path: message``, joined by ``; ``."""
    parts = []
    for err in exc.errors():
        loc = ".".join(str(x) for x in err["loc"]) or "(document)"
        parts.append(f"{loc}: {err['msg']}")
    return "; ".join(parts)


def emg_level_at(scenario: Scenario, t_s: float) -> float:
    """The scripted EMG level at ``t_s`` (0 before the first step; a trace's level at the
    tick, NaN when its levels are in the trial store)."""
    if isinstance(scenario.emg, EmgTraceSpec):
        levels = scenario.emg.levels
        if levels is None:
            return math.nan
        i = min(len(levels) - 1, max(0, math.floor(t_s * scenario.rate_hz + 1e-9)))
        return float(levels[i])
    level = 0.0
    for t0, e in scenario.emg.steps:
        if t0 <= t_s or math.isclose(t0, t_s):
            level = e
        else:
            break
    return level
