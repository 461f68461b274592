"""Studies: a grid or a Monte Carlo draw of sweep points, and what a study's rows summarise to.

A study is a base trial document plus either a *grid* (values per parameter, their Cartesian
product: :class:`~controller.trials.sweep.SweepGrid`) or ``n`` *Monte Carlo* draws from declared
distributions per parameter (the others keep the base's value). The parameters are the sweep's
(:data:`~controller.trials.sweep.PARAM_FIELDS`: ``epsilon``, ``rho``, ``stiffness``, ``k_scale``,
``c_scale``). Draws are reproducible: ``numpy.random.default_rng(seed)``, one vector of ``n``
values per parameter in ``PARAM_FIELDS`` order.

Distributions: ``uniform`` on ``[low, high)``; ``loguniform`` (``exp`` of a uniform draw on
``[ln low, ln high)``, for values spanning decades such as ``epsilon``); ``normal`` with ``mean``
and ``std``, optionally clipped to ``[low, high]``. A drawn value outside what a trial accepts
(e.g. a negative stiffness) gives an ``error: ...`` row, not a crash.

:func:`summarize_rows`: percentiles of each summary metric over the runs that finished ``ok``,
the fraction *failed* (the design was refused or the document invalid: ``status`` not ``ok``),
*unsettled* (at least one segment did not settle) and *unstable* (failed, or a metric came out
non-finite), and the worst runs by a chosen metric with their documents for replay.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from controller.trials.sweep import (
    PARAM_FIELDS,
    SUMMARY_FIELDS,
    SummaryField,
    SweepGrid,
    apply_point,
)
from controller.validation import FiniteFloat

Metric = SummaryField
PERCENTILES: tuple[float, ...] = (5.0, 25.0, 50.0, 75.0, 95.0)
MAX_NAME_CHARS = 200
MAX_VALUES_PER_PARAM = 10_000

Values = Annotated[list[FiniteFloat], Field(min_length=1, max_length=MAX_VALUES_PER_PARAM)]


class _Model(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class Distribution(_Model):
    """One parameter's distribution (see the module docstring)."""

    kind: Literal["uniform", "loguniform", "normal"]
    low: FiniteFloat | None = None
    high: FiniteFloat | None = None
    mean: FiniteFloat | None = None
    std: FiniteFloat | None = Field(default=None, ge=0)

    @model_validator(mode="after")
    def _complete(self) -> Distribution:
        if self.kind in ("uniform", "loguniform"):
            if self.low is None or self.high is None:
                raise ValueError(f"{self.kind} needs low and high")
            if not self.low < self.high:
                raise ValueError("high must be > low")
            if self.kind == "loguniform" and self.low <= 0:
                raise ValueError("loguniform needs low > 0")
        else:
            if self.mean is None or self.std is None:
                raise ValueError("normal needs mean and std")
            if self.low is not None and self.high is not None and not self.low < self.high:
                raise ValueError("high must be > low")
        return self

    def draw(self, rng: np.random.Generator, n: int) -> np.ndarray:
        """``n`` values (float64)."""
        low = float("nan") if self.low is None else self.low
        high = float("nan") if self.high is None else self.high
        if self.kind == "uniform":
            return rng.uniform(low, high, n)
        if self.kind == "loguniform":
            return np.exp(rng.uniform(math.log(low), math.log(high), n))
        assert self.mean is not None and self.std is not None
        values = rng.normal(self.mean, self.std, n)
        if self.low is not None or self.high is not None:
            values = np.clip(values, self.low, self.high)
        return values


class StudySpec(_Model):
    """What to run: ``base`` (a trial document; its ``duration_s`` is required) around which
    either ``grid`` (values per parameter) or ``n`` draws from ``distributions`` vary the
    sweep parameters. ``metric`` ranks the worst runs (largest first)."""

    name: str = Field(default="", max_length=MAX_NAME_CHARS)
    kind: Literal["grid", "montecarlo"] = "grid"
    base: dict[str, Any]
    grid: dict[str, Values] = Field(default_factory=dict)
    distributions: dict[str, Distribution] = Field(default_factory=dict)
    n: int | None = Field(default=None, ge=1)
    seed: int = Field(default=0, ge=0, le=2**63 - 1)
    metric: Metric = "max_abs_steady_state_error_nmm"
    worst: int = Field(default=5, ge=0, le=100)

    @field_validator("grid", "distributions")
    @classmethod
    def _known_params(cls, value: dict[str, Any]) -> dict[str, Any]:
        unknown = sorted(set(value) - set(PARAM_FIELDS))
        if unknown:
            raise ValueError(f"unknown parameter(s) {unknown}; known: {list(PARAM_FIELDS)}")
        return value

    @model_validator(mode="after")
    def _one_kind(self) -> StudySpec:
        if self.kind == "grid":
            if self.distributions or self.n is not None:
                raise ValueError("a grid study takes grid, not distributions or n")
        else:
            if self.grid:
                raise ValueError("a montecarlo study takes distributions and n, not grid")
            if self.n is None:
                raise ValueError("a montecarlo study needs n")
            if not self.distributions:
                raise ValueError("a montecarlo study needs at least one distribution")
        return self

    @property
    def n_runs(self) -> int:
        """How many runs the study has (without building its points)."""
        if self.kind == "montecarlo":
            return int(self.n or 0)
        return math.prod(len(self.grid.get(p, [0.0])) for p in PARAM_FIELDS)


def base_values(base: Mapping[str, Any]) -> dict[str, float]:
    """The sweep parameters' values in a base document (the scenario defaults otherwise)."""
    controller = base.get("controller") or {}
    obj = base.get("object") or {}
    hand = base.get("hand") or {}
    return {
        "epsilon": float(controller.get("epsilon", 0.00408)),
        "rho": float(controller.get("rho", 0.015)),
        "stiffness": float(obj.get("stiffness_nmm_per_rad") or 300.0),
        "k_scale": float(hand.get("k_scale", 1.0)),
        "c_scale": float(hand.get("c_scale", 1.0)),
    }


def study_points(spec: StudySpec) -> list[dict[str, float]]:
    """Every run's parameters, in run order (reproducible for the spec's ``seed``)."""
    fixed = base_values(spec.base)
    if spec.kind == "grid":
        grid = SweepGrid(**{p: tuple(spec.grid.get(p, [fixed[p]])) for p in PARAM_FIELDS})
        return grid.points()
    n = int(spec.n or 0)
    rng = np.random.default_rng(spec.seed)
    columns: dict[str, list[float]] = {}
    for p in PARAM_FIELDS:
        dist = spec.distributions.get(p)
        columns[p] = dist.draw(rng, n).tolist() if dist is not None else [fixed[p]] * n
    return [{p: columns[p][i] for p in PARAM_FIELDS} for i in range(n)]


def _is_number(value: Any) -> bool:
    return isinstance(value, int | float) and math.isfinite(value)


def summarize_rows(
    rows: Sequence[Mapping[str, Any]],
    *,
    base: Mapping[str, Any] | None = None,
    metric: str = "max_abs_steady_state_error_nmm",
    worst: int = 5,
) -> dict[str, Any]:
    """Percentiles per metric (``{"p5": ..., "p50": ..., ...}``, over the ``ok`` runs), the
    fractions failed / unsettled / unstable, and the ``worst`` runs by ``metric`` (largest
    first; each with its trial ``document`` when ``base`` is given)."""
    if metric not in SUMMARY_FIELDS:
        raise ValueError(f"metric must be one of {SUMMARY_FIELDS}, got {metric!r}")
    n = len(rows)
    ok = [r for r in rows if r.get("status") == "ok"]
    percentiles: dict[str, dict[str, float] | None] = {}
    for name in SUMMARY_FIELDS:
        values = np.array([r[name] for r in ok if _is_number(r.get(name))], dtype=float)
        percentiles[name] = (
            {
                f"p{q:g}": float(v)
                for q, v in zip(PERCENTILES, np.percentile(values, PERCENTILES), strict=True)
            }
            if values.size
            else None
        )
    failed = n - len(ok)
    unsettled = sum(1 for r in ok if (r.get("unsettled_segments") or 0) > 0)
    non_finite = sum(1 for r in ok if not all(_is_number(r.get(k)) for k in _ALWAYS_SET))
    ranked = sorted(
        (r for r in ok if _is_number(r.get(metric))), key=lambda r: float(r[metric]), reverse=True
    )
    worst_rows = []
    for r in ranked[:worst]:
        entry: dict[str, Any] = {
            "run": r["run"],
            **{p: r[p] for p in PARAM_FIELDS},
            metric: r[metric],
        }
        if base is not None:
            entry["document"] = {**apply_point(base, r), "name": f"study run {r['run']}"}
        worst_rows.append(entry)
    return {
        "n_runs": n,
        "n_ok": len(ok),
        "fraction_failed": failed / n if n else None,
        "fraction_unsettled": unsettled / n if n else None,
        "fraction_unstable": (failed + non_finite) / n if n else None,
        "percentiles": percentiles,
        "metric": metric,
        "worst": worst_rows,
    }


_ALWAYS_SET: tuple[str, ...] = (
    "max_abs_steady_state_error_nmm",
    "mean_abs_steady_state_error_nmm",
    "max_grip_std_nmm",
)
"""Summary metrics every finished simulated run has (the others may be ``None`` by
definition, e.g. no settling time for a step too small to settle); one of these non-finite
means the run blew up."""


def format_summary(summary: Mapping[str, Any]) -> str:
    """A few lines for the terminal: fractions, percentiles of the ranking metric, worst runs."""
    metric = summary["metric"]
    fractions = ", ".join(
        f"{k} {summary[f'fraction_{k}'] or 0.0:.3f}" for k in ("failed", "unsettled", "unstable")
    )
    lines = [f"{summary['n_ok']}/{summary['n_runs']} runs ok; {fractions}"]
    pct = summary["percentiles"].get(metric)
    if pct:
        lines.append(f"{metric}: " + "  ".join(f"{k} {v:.4g}" for k, v in pct.items()))
    for w in summary["worst"]:
        params = " ".join(f"{p}={w[p]:.6g}" for p in PARAM_FIELDS)
        lines.append(f"  worst run {w['run']}: {metric}={w[metric]:.4g}  {params}")
    return "\n".join(lines)
