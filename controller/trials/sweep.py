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
import functools
import itertools
import math
import multiprocessing
import threading
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Literal, TextIO, get_args

if TYPE_CHECKING:
    from controller.core.imc import DiscreteForceController

SummaryField = Literal[
    "max_abs_steady_state_error_nmm",
    "mean_abs_steady_state_error_nmm",
    "max_abs_estimation_error_nmm",
    "mean_abs_estimation_error_nmm",
    "worst_settling_time_s",
    "max_overshoot_pct",
    "max_grip_std_nmm",
    "unsettled_segments",
]
"""A run's summary figures (the sweep table's columns; a study ranks by one of them)."""
SUMMARY_FIELDS: tuple[str, ...] = get_args(SummaryField)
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


@functools.lru_cache(maxsize=1024)
def _controller(epsilon: float, rho: float, rate_hz: float) -> DiscreteForceController:
    """One design per distinct controller (``epsilon``, ``rho``) and tick, per process.

    The model is always the paper's hand (``hand_design``'s default): the grid's ``k_scale``
    and ``c_scale`` change the simulated true plant only, never the design. A refused design
    raises each time (``lru_cache`` keeps no exceptions)."""
    from controller.sim.scenario import ControllerSpec, Scenario
    from controller.sim.simulate import force_controller

    spec = Scenario(duration_s=1.0, rate_hz=rate_hz, controller=ControllerSpec(
        epsilon=epsilon, rho=rho))  # fmt: skip
    return force_controller(spec)


def run_point(index: int, doc: Mapping[str, Any], point: Mapping[str, float]) -> dict[str, Any]:
    """Simulate one grid point and return its results row (errors become a ``status``).

    The same samples and summary as ``simulate(doc)`` then ``compute_metrics``; the design
    comes from this process's cache."""
    from controller.sim.scenario import Scenario
    from controller.sim.simulate import prepare
    from controller.trials.metrics import compute_summary

    t0 = time.perf_counter()
    row: dict[str, Any] = {"run": index, **point}
    try:
        scenario = Scenario.model_validate(dict(doc))
        ctrl = _controller(scenario.controller.epsilon, scenario.controller.rho, scenario.rate_hz)
        result = prepare(scenario, ctrl).run()
        summary = compute_summary(doc, result.columns)
        row["status"] = "ok"
        row.update({k: summary.get(k) for k in SUMMARY_FIELDS})
    except Exception as exc:  # a refused design (DesignError) is a result, not a crash
        row["status"] = f"error: {exc}"
        row.update(dict.fromkeys(SUMMARY_FIELDS))
    row["elapsed_s"] = time.perf_counter() - t0
    return row


Batch = Sequence[tuple[int, Mapping[str, float]]]


def run_batch(base: Mapping[str, Any], batch: Batch) -> list[dict[str, Any]]:
    """Run ``(index, point)`` pairs around ``base``: one task of a pool or a Dask cluster
    (one round trip per batch, not per run)."""
    return [run_point(i, apply_point(base, p), p) for i, p in batch]


def batch_size(n_runs: int, workers: int) -> int:
    """Runs per task: about eight tasks per worker (so the last ones balance the load and
    progress moves), at most 50 runs (a fraction of a second of ten-second trials)."""
    return max(1, min(MAX_BATCH, math.ceil(n_runs / (max(1, workers) * 8))))


MAX_BATCH = 50


def _batches(points: Sequence[Mapping[str, float]], size: int) -> list[list[tuple[int, Any]]]:
    indexed = list(enumerate(points))
    return [indexed[k : k + size] for k in range(0, len(indexed), size)]


def _warm_up() -> None:
    from controller.sim.simulate import warm_up

    warm_up()


class Cancelled(Exception):
    """The study was cancelled; ``rows`` holds the runs that had finished (grid order)."""

    def __init__(self, rows: list[dict[str, Any]]) -> None:
        super().__init__(f"cancelled after {len(rows)} runs")
        self.rows = rows


def run_points(
    base: Mapping[str, Any],
    points: Sequence[Mapping[str, float]],
    *,
    jobs: int = 2,
    scheduler: str | None = None,
    batch: int | None = None,
    on_row: Callable[[dict[str, Any]], None] | None = None,
    cancel: threading.Event | None = None,
    inline: bool = True,
) -> list[dict[str, Any]]:
    """Run every point around ``base``; rows come back in point order.

    ``scheduler=None`` runs in a local pool of ``jobs`` processes (``jobs == 1``: in this
    process unless ``inline=False``, which a server passes: the kernel holds the GIL);
    ``scheduler="tcp://HOST:8786"`` on that Dask distributed cluster (``jobs`` is then
    unused). ``on_row`` is called as each run finishes (any order). When ``cancel`` is set,
    the runs not yet started are dropped and :class:`Cancelled` carries those that finished.
    """
    if jobs < 1:
        raise ValueError(f"jobs must be >= 1, got {jobs}")
    rows: list[dict[str, Any] | None] = [None] * len(points)

    def take(done: list[dict[str, Any]]) -> None:
        for row in done:
            rows[row["run"]] = row
            if on_row is not None:
                on_row(row)

    def finished() -> list[dict[str, Any]]:
        return [r for r in rows if r is not None]

    if scheduler is not None:
        _run_dask(scheduler, base, points, batch, take, cancel)
    elif jobs == 1 and inline:
        for chunk in _batches(points, 1):
            if cancel is not None and cancel.is_set():
                break
            take(run_batch(base, chunk))
    else:
        _run_pool(jobs, base, points, batch, take, cancel)
    if cancel is not None and cancel.is_set():
        raise Cancelled(finished())
    return finished()


def _run_pool(
    jobs: int,
    base: Mapping[str, Any],
    points: Sequence[Mapping[str, float]],
    batch: int | None,
    take: Callable[[list[dict[str, Any]]], None],
    cancel: threading.Event | None,
) -> None:
    # Forking a process that runs other threads can copy their held locks into the
    # child; a single-threaded parent (the CLI) forks safely and saves the import.
    fork_ok = "fork" in multiprocessing.get_all_start_methods() and threading.active_count() == 1
    if fork_ok:
        _warm_up()
    ctx = multiprocessing.get_context("fork" if fork_ok else "spawn")
    init = None if fork_ok else _warm_up
    chunks = _batches(points, batch or batch_size(len(points), jobs))
    ex = cf.ProcessPoolExecutor(max_workers=jobs, mp_context=ctx, initializer=init)
    try:
        futures = [ex.submit(run_batch, base, chunk) for chunk in chunks]
        pending = set(futures)
        while pending:
            done, pending = cf.wait(pending, timeout=0.2, return_when=cf.FIRST_COMPLETED)
            for fut in done:
                take(fut.result())
            if cancel is not None and cancel.is_set():
                for fut in pending:
                    fut.cancel()
                break
    finally:
        ex.shutdown(wait=True, cancel_futures=True)


def _run_dask(
    address: str,
    base: Mapping[str, Any],
    points: Sequence[Mapping[str, float]],
    batch: int | None,
    take: Callable[[list[dict[str, Any]]], None],
    cancel: threading.Event | None,
) -> None:
    from distributed import Client, as_completed

    # as_completed finds the client as the default one (set while the context is open).
    with Client(address, timeout="10s") as client:
        workers = max(1, sum(client.nthreads().values()))
        chunks = _batches(points, batch or batch_size(len(points), workers))
        base_doc = dict(base)
        futures = [client.submit(run_batch, base_doc, chunk, pure=False) for chunk in chunks]
        for fut in as_completed(futures):
            take(fut.result())
            if cancel is not None and cancel.is_set():
                client.cancel(futures)
                break


def run_sweep(
    base: Mapping[str, Any],
    grid: SweepGrid,
    *,
    jobs: int = 2,
    scheduler: str | None = None,
    on_row: Callable[[dict[str, Any]], None] | None = None,
) -> list[dict[str, Any]]:
    """Run every grid point (:func:`run_points`); rows come back in grid order."""
    return run_points(base, grid.points(), jobs=jobs, scheduler=scheduler, on_row=on_row)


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


def write_parquet(rows: Iterable[Mapping[str, Any]], where: Any) -> None:
    """The results as Parquet (``TABLE_FIELDS`` columns, typed; missing values null) to a path
    or a binary file object (pyarrow; ``pandas.read_parquet`` reads it)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    types = {"run": pa.int64(), "status": pa.string(), "unsettled_segments": pa.int64()}
    schema = pa.schema([(c, types.get(c, pa.float64())) for c in TABLE_FIELDS])
    table = pa.Table.from_pylist([{c: r.get(c) for c in TABLE_FIELDS} for r in rows], schema)
    pq.write_table(table, where)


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
