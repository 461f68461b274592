"""Trial store and sweep throughput (``make bench`` or ``python -m bench trials``).

Figures:

- ``sweep_100x10s_s``: wall time of a 100-point sweep of ten-second paper-grasp trials with
  two worker processes (the issue's goal: under 60 s on a 2-core machine);
- ``sweep_sim_x_realtime``: simulated seconds per wall second in that sweep;
- ``writer_rows_per_s``: samples per second through :class:`SampleWriter` in 50-sample
  batches (what a 1 kHz recording sends at 20 Hz), submit to committed;
- ``writer_rows_per_busy_s``: the same per second of the writer thread's busy time;
- ``service_start_stop_cpu_s``: CPU time (this process and its reaped children) of
  ``TrialService`` start and stop in process mode without a trial: no worker is spawned;
- ``fast_worker_warm_up_cpu_s``: CPU time of spawning and warming the worker
  (``FastRunner.warm`` to done, then stop): what each server start paid before the worker
  became lazy, and what the first fast trial (or ``warm_fast_worker=True``) pays now;
- ``fast_trial_cold_s``: ``TrialService.create`` of the first ten-second fast trial to
  ``done``, the worker's spawn, imports and numba cache load included;
- ``fast_trial_latency_s``: the same for the next trial (worker process already warm),
  samples and metrics stored;
- ``csv_export_rows_per_s``: streaming a stored trial as CSV.
"""

from __future__ import annotations

import resource
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np


def _sweep() -> Iterator[tuple[str, float]]:
    from controller.sim import PRESETS
    from controller.trials.sweep import SweepGrid, run_sweep

    grid = SweepGrid(
        epsilon=(0.002, 0.004, 0.008, 0.012, 0.016),
        rho=(0.01, 0.015, 0.02, 0.03, 0.04),
        stiffness=(100.0, 300.0),
        k_scale=(1.0, 1.3),
    )
    t0 = time.perf_counter()
    rows = run_sweep({**PRESETS["paper-grasp"], "duration_s": 10.0}, grid, jobs=2)
    elapsed = time.perf_counter() - t0
    yield "sweep_runs", len(rows)
    yield "sweep_100x10s_s", elapsed
    yield "sweep_sim_x_realtime", 10.0 * len(rows) / elapsed


def _writer(data_dir: Path) -> Iterator[tuple[str, float]]:
    from controller.trials.store import STORED_COLUMNS, TrialStore
    from controller.trials.writer import SampleWriter

    n_batches, batch = 4000, 50
    cols = {name: np.random.default_rng(0).normal(size=batch) for name in STORED_COLUMNS}
    with TrialStore(data_dir) as store:
        tid = store.create_trial({}, pace="realtime", status="running")
        # Room for the whole burst: this measures throughput, not the back-pressure limit.
        writer = SampleWriter(store, max_pending_samples=n_batches * batch)
        writer.start()
        t0 = time.perf_counter()
        for k in range(n_batches):
            writer.submit(tid, k * batch, cols)
        writer.flush(60.0)
        elapsed = time.perf_counter() - t0
        stats = writer.stats()
        writer.stop()
        if store.count_samples(tid) != n_batches * batch:
            raise RuntimeError(f"writer lost samples: {writer.failure(tid)}")
        yield "writer_rows_per_s", n_batches * batch / elapsed
        yield "writer_rows_per_busy_s", float(stats["rows_per_busy_s"])
        yield "writer_commits", int(stats["commits"])


def _cpu_s() -> float:
    """CPU seconds (user + system) of this process and of its children that have ended."""
    own = resource.getrusage(resource.RUSAGE_SELF)
    children = resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + children.ru_utime + children.ru_stime


def _worker_start(data_dir: Path) -> Iterator[tuple[str, float]]:
    from controller.trials.fast_runner import FastRunner
    from controller.trials.service import TrialService
    from controller.trials.store import TrialStore

    with TrialStore(data_dir) as store:
        cpu0 = _cpu_s()
        with TrialService(store, None, fast_mode="process"):
            pass
        yield "service_start_stop_cpu_s", _cpu_s() - cpu0
        runner = FastRunner(store, mode="process")
        runner.start()
        cpu0 = _cpu_s()
        runner.warm().result(timeout=120)
        runner.stop()  # joins the worker, so its CPU time is in RUSAGE_CHILDREN
        yield "fast_worker_warm_up_cpu_s", _cpu_s() - cpu0


def _service(data_dir: Path) -> Iterator[tuple[str, float]]:
    from controller.sim import PRESETS
    from controller.trials.service import TrialService
    from controller.trials.store import TrialStore

    with TrialStore(data_dir) as store, TrialService(store, None) as service:
        t0 = time.perf_counter()
        cold = service.create({**PRESETS["paper-grasp"], "seed": 2})
        cold_done = service.wait(cold.id, timeout_s=120)
        yield "fast_trial_cold_s", time.perf_counter() - t0
        if cold_done.status != "done":
            raise RuntimeError(f"fast trial ended {cold_done.status}: {cold_done.error}")
        t0 = time.perf_counter()
        record = service.create({**PRESETS["paper-grasp"], "seed": 1})
        done = service.wait(record.id, timeout_s=120)
        yield "fast_trial_latency_s", time.perf_counter() - t0
        if done.status != "done":
            raise RuntimeError(f"fast trial ended {done.status}: {done.error}")
        t0 = time.perf_counter()
        size = sum(len(chunk) for chunk in service.samples_csv(record.id))
        elapsed = time.perf_counter() - t0
        yield "csv_export_rows_per_s", done.n_samples / elapsed
        yield "csv_export_mb_per_s", size / elapsed / 1e6


def run() -> Iterator[tuple[str, float]]:
    yield from _sweep()
    with tempfile.TemporaryDirectory() as tmp:
        yield from _writer(Path(tmp) / "w")
        yield from _worker_start(Path(tmp) / "p")
        yield from _service(Path(tmp) / "s")


if __name__ == "__main__":
    for name, value in run():
        text = f"{value:.6g}" if isinstance(value, float) else str(value)
        print(f"trials.{name}: {text}")
