"""Parameter sweeps: a grid of fast trials run in parallel processes, one results row each.

The grid varies the controller (``epsilon``, ``rho``), the object (``stiffness``) and the
plant mismatch (``k_scale``, ``c_scale``) around a base scenario. Each run is
``controller.sim.simulate`` plus :func:`controller.trials.metrics.trial_metrics`; the row holds
the parameters, the trial summary and the run's wall time. Nothing is stored in the trial
database: a sweep's product is its table.

Workers are forked from a warmed-up parent when that is safe (Linux, and the parent runs no
other thread: the CLI), so they start with the simulator imported and compiled; otherwise
they are spawned (a clean interpreter each; numba's on-disk cache turns their compile into a
load) and warm up once. Either way the per-run cost is the simulation itself.
"""

from __future__ import annotations

import concurrent.futures as cf
import csv
import itertools
import math
import multiprocessing
import threading
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, TextIO

SUMMARY_FIELDS: tuple[str, ...] = (
    "max_abs_steady_state_error_nmm",
    "mean_abs_steady_state_error_nmm",
    "max_abs_estimation_error_nmm",
    "mean_abs_estimation_error_nmm",
    "worst_settling_time_s",
    "max_overshoot_pct",
    "max_grip_std_nmm",
    "unsettled_segments",
)
PARAM_FIELDS: tuple[str, ...] = ("epsilon", "rho", "stiffness", "k_scale", "c_scale")
TABLE_FIELDS: tuple[str, ...] = ("run", *PARAM_FIELDS, "status", *SUMMARY_FIELDS, "elapsed_s")


def _positive_values(name: str, values: Sequence[float]) -> tuple[float, ...]:
    out = tuple(float(v) for v in values)
    if not out:
        raise ValueError(f"{name}: give at least one value")
    for v in out:
        if not (math.isfinite(v) and v > 0):
            raise ValueError(f"{name}: values must be finite and > 0, got {v!r}")
    return out


@dataclass(frozen=True)
class SweepGrid:
    """Values per parameter; the sweep runs their Cartesian product (validated on build)."""

    epsilon: tuple[float, ...] = (0.00408,)
    rho: tuple[float, ...] = (0.015,)
    stiffness: tuple[float, ...] = (300.0,)
    k_scale: tuple[float, ...] = (1.0,)
    c_scale: tuple[float, ...] = (1.0,)
    _size: int = field(default=0, init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        size = 1
        for name in PARAM_FIELDS:
            values = _positive_values(name, getattr(self, name))
            object.__setattr__(self, name, values)
            size *= len(values)
        object.__setattr__(self, "_size", size)

    def __len__(self) -> int:
        return self._size

    def points(self) -> list[dict[str, float]]:
        """Every grid point as ``{parameter: value}``, in ``PARAM_FIELDS`` order."""
        values = [getattr(self, name) for name in PARAM_FIELDS]
        return [dict(zip(PARAM_FIELDS, combo, strict=True)) for combo in itertools.product(*values)]


def apply_point(base: Mapping[str, Any], point: Mapping[str, float]) -> dict[str, Any]:
    """The base trial document with one grid point's parameters set (pace ``fast``)."""
    doc = {k: (dict(v) if isinstance(v, Mapping) else v) for k, v in base.items()}
    doc["pace"] = "fast"
    doc.setdefault("controller", {})
    doc.setdefault("object", {})
    doc.setdefault("hand", {})
    doc["controller"] = {**doc["controller"], "epsilon": point["epsilon"], "rho": point["rho"]}
    doc["object"] = {**doc["object"], "stiffness_nmm_per_rad": point["stiffness"]}
    doc["hand"] = {**doc["hand"], "k_scale": point["k_scale"], "c_scale": point["c_scale"]}
    return doc


def run_point(index: int, doc: Mapping[str, Any], point: Mapping[str, float]) -> dict[str, Any]:
    """Simulate one grid point and return its results row (errors become a ``status``)."""
    from controller.sim import simulate
    from controller.trials.runner import compute_metrics

    t0 = time.perf_counter()
    row: dict[str, Any] = {"run": index, **point}
    try:
        result = simulate(dict(doc))
        summary = compute_metrics(doc, result.columns)["summary"]
        row["status"] = "ok"
        row.update({k: summary.get(k) for k in SUMMARY_FIELDS})
    except Exception as exc:  # a refused design (DesignError) is a result, not a crash
        row["status"] = f"error: {exc}"
        row.update(dict.fromkeys(SUMMARY_FIELDS))
    row["elapsed_s"] = time.perf_counter() - t0
    return row


def _warm_up() -> None:
    from controller.sim.simulate import warm_up

    warm_up()


def run_sweep(
    base: Mapping[str, Any],
    grid: SweepGrid,
    *,
    jobs: int = 2,
    on_row: Callable[[dict[str, Any]], None] | None = None,
) -> list[dict[str, Any]]:
    """Run every grid point; rows come back in grid order. ``jobs == 1`` runs inline.

    ``on_row`` is called as each run finishes (any order), e.g. for a progress line.
    """
    if jobs < 1:
        raise ValueError(f"jobs must be >= 1, got {jobs}")
    points = grid.points()
    docs = [apply_point(base, p) for p in points]
    rows: list[dict[str, Any] | None] = [None] * len(points)
    if jobs == 1:
        for i, (doc, p) in enumerate(zip(docs, points, strict=True)):
            rows[i] = run_point(i, doc, p)
            if on_row is not None:
                on_row(rows[i])  # type: ignore[arg-type]
    else:
        # Forking a process that runs other threads can copy their held locks into the
        # child; a single-threaded parent (the CLI) forks safely and saves the import.
        fork_ok = (
            "fork" in multiprocessing.get_all_start_methods() and threading.active_count() == 1
        )
        if fork_ok:
            _warm_up()
        ctx = multiprocessing.get_context("fork" if fork_ok else "spawn")
        init = None if fork_ok else _warm_up
        with cf.ProcessPoolExecutor(max_workers=jobs, mp_context=ctx, initializer=init) as ex:
            futures = {
                ex.submit(run_point, i, doc, p): i
                for i, (doc, p) in enumerate(zip(docs, points, strict=True))
            }
            for fut in cf.as_completed(futures):
                row = fut.result()
                rows[futures[fut]] = row
                if on_row is not None:
                    on_row(row)
    return [r for r in rows if r is not None]


def _cell(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return f"{value:.6g}"
    return str(value)


def write_table(rows: Iterable[Mapping[str, Any]], fp: TextIO) -> None:
    """The results as CSV (``TABLE_FIELDS`` columns; missing values empty)."""
    writer = csv.writer(fp, lineterminator="\n")
    writer.writerow(TABLE_FIELDS)
    for row in rows:
        writer.writerow([_cell(row.get(k)) for k in TABLE_FIELDS])


def format_table(rows: Sequence[Mapping[str, Any]]) -> str:
    """The results as an aligned text table (short headers) for the terminal."""
    short = {
        "max_abs_steady_state_error_nmm": "max|ss_err|",
        "mean_abs_steady_state_error_nmm": "mean|ss_err|",
        "max_abs_estimation_error_nmm": "max|est_err|",
        "mean_abs_estimation_error_nmm": "mean|est_err|",
        "worst_settling_time_s": "settle_s",
        "max_overshoot_pct": "ovs_%",
        "max_grip_std_nmm": "std",
        "unsettled_segments": "unsettled",
        "elapsed_s": "wall_s",
    }
    headers = [short.get(k, k) for k in TABLE_FIELDS]
    body = [[_cell(r.get(k)) or "-" for k in TABLE_FIELDS] for r in rows]
    widths = [max([len(h)] + [len(b[i]) for b in body]) for i, h in enumerate(headers)]
    lines = ["  ".join(h.rjust(w) for h, w in zip(headers, widths, strict=True))]
    lines += ["  ".join(c.rjust(w) for c, w in zip(b, widths, strict=True)) for b in body]
    return "\n".join(lines)
