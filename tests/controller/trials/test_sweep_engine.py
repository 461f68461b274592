"""The sweep engine: cached designs, batched tasks, the same rows as one run at a time."""

from __future__ import annotations

import threading

import pytest

from controller.sim import PRESETS, simulate
from controller.trials import sweep
from controller.trials.metrics import compute_metrics
from controller.trials.sweep import (
    SUMMARY_FIELDS,
    Cancelled,
    SweepGrid,
    apply_point,
    batch_size,
    run_points,
    run_sweep,
)

BASE = {**PRESETS["paper-grasp"], "duration_s": 2.0}
GRID = SweepGrid(epsilon=(0.002, 0.008), rho=(0.01, 0.03), stiffness=(100.0,), k_scale=(1.0, 1.3))


def reference_rows(base: dict, grid: SweepGrid) -> list[dict]:
    """Each point the way a sweep ran it before batching and caching: design, simulate and
    compute the full metrics, one point at a time."""
    out = []
    for p in grid.points():
        doc = apply_point(base, p)
        summary = compute_metrics(doc, simulate(doc).columns)["summary"]
        out.append({**p, "status": "ok", **{k: summary[k] for k in SUMMARY_FIELDS}})
    return out


def _strip(rows: list[dict]) -> list[dict]:
    return [{k: v for k, v in r.items() if k not in ("run", "elapsed_s")} for r in rows]


def test_batched_cached_sweep_equals_one_run_at_a_time() -> None:
    expected = reference_rows(BASE, GRID)
    assert _strip(run_sweep(BASE, GRID, jobs=2)) == expected  # exact, not approximate
    sweep._controller.cache_clear()
    assert _strip(run_sweep(BASE, GRID, jobs=1)) == expected
    # Inline, one design per distinct (epsilon, rho): 4 designs for 8 runs.
    info = sweep._controller.cache_info()
    assert (info.misses, info.hits) == (4, 4)


def test_batch_size_and_order() -> None:
    assert batch_size(1000, 2) == 50 and batch_size(40, 2) == 3 and batch_size(1, 8) == 1
    points = GRID.points()
    rows = run_points(BASE, points, jobs=2, batch=3)
    assert [r["run"] for r in rows] == list(range(len(points)))
    assert [r["epsilon"] for r in rows] == [p["epsilon"] for p in points]


def test_cancel_keeps_the_finished_runs() -> None:
    cancel = threading.Event()
    seen: list[int] = []

    def on_row(row: dict) -> None:
        seen.append(row["run"])
        if len(seen) == 2:
            cancel.set()

    with pytest.raises(Cancelled) as info:
        run_points(BASE, GRID.points(), jobs=1, on_row=on_row, cancel=cancel)
    assert [r["run"] for r in info.value.rows] == [0, 1]
