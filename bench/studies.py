"""Study throughput against the simulator's bound (``make bench`` or ``python -m bench studies``).

The bound is ``jobs / sim_s``: ``sim_s`` is the median wall time of the jitted closed loop
alone (``PreparedRun.run``, design and metrics excluded) for the base ten-second paper-grasp
run, measured in ``jobs`` processes at once just before and just after each sweep (the mean
of the two), so a machine shared with other work slows both sides alike.

Figures (``N`` = 1000, 10000 and 100000 ten-second runs, two processes):

- ``sweep_N_sim_ms_per_run``, ``sweep_N_bound_runs_per_s``;
- ``sweep_N_runs_per_s`` and ``sweep_N_of_bound`` (runs/s over the bound; the goal is >= 0.7);
- ``sweep_N_s``: the wall time of the whole study, pool start and warm-up included.

``MYOHAND_BENCH_STUDY_MAX`` (default 100000) caps ``N``, e.g. ``10000`` for a quicker bench.
"""

from __future__ import annotations

import os
import statistics
import time
from collections.abc import Iterator

JOBS = 2
SIZES = (1_000, 10_000, 100_000)


def study_grid(n_runs: int) -> dict[str, tuple[float, ...]]:
    """A grid of ``n_runs`` points over the five parameters (``n_runs`` = 1000 * 10^k):
    10 epsilons x 5 rhos x 5 stiffnesses x 4 spring scales, times 10^k damping scales."""
    reps = max(1, n_runs // 1000)
    if reps * 1000 != n_runs:
        raise ValueError(f"n_runs must be 1000 * a whole number, got {n_runs}")
    return {
        "epsilon": (0.002, 0.003, 0.004, 0.005, 0.006, 0.007, 0.008, 0.01, 0.012, 0.016),
        "rho": (0.01, 0.015, 0.02, 0.03, 0.04),
        "stiffness": (50.0, 100.0, 200.0, 300.0, 500.0),
        "k_scale": (0.8, 1.0, 1.2, 1.4),
        "c_scale": tuple(round(0.8 + 0.4 * k / max(1, reps - 1), 6) for k in range(reps))
        if reps > 1
        else (1.0,),
    }


def sim_seconds_per_run(base: dict, repeats: int = 9) -> float:
    """Median wall time of the closed loop alone for ``base`` (design and metrics excluded)."""
    from controller.sim.scenario import Scenario
    from controller.sim.simulate import prepare, warm_up

    warm_up()
    scenario = Scenario.model_validate({**base, "pace": "fast"})
    times = []
    for _ in range(repeats):
        prepared = prepare(scenario)
        t0 = time.perf_counter()
        prepared.run()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def concurrent_sim_seconds_per_run(base: dict, jobs: int, repeats: int = 40) -> float:
    """:func:`sim_seconds_per_run` in ``jobs`` processes at once: the closed loop's time per
    run on the cores the sweep will actually get (others' load included)."""
    import concurrent.futures as cf
    import multiprocessing

    from controller.sim.simulate import warm_up

    warm_up()
    ctx = multiprocessing.get_context("fork")
    with cf.ProcessPoolExecutor(max_workers=jobs, mp_context=ctx) as ex:
        medians = list(ex.map(sim_seconds_per_run, [base] * jobs, [repeats] * jobs))
    return statistics.median(medians)


def run() -> Iterator[tuple[str, float | int]]:
    from controller.sim import PRESETS
    from controller.trials.sweep import SweepGrid, run_sweep

    base = {**PRESETS["paper-grasp"], "duration_s": 10.0}
    cap = int(os.environ.get("MYOHAND_BENCH_STUDY_MAX", str(SIZES[-1])))
    for n in (s for s in SIZES if s <= cap):
        grid = SweepGrid(**study_grid(n))
        before = concurrent_sim_seconds_per_run(base, JOBS)
        t0 = time.perf_counter()
        rows = run_sweep(base, grid, jobs=JOBS)
        elapsed = time.perf_counter() - t0
        sim_s = 0.5 * (before + concurrent_sim_seconds_per_run(base, JOBS))
        bound = JOBS / sim_s
        if len(rows) != n or any(r["status"] != "ok" for r in rows):
            raise RuntimeError(f"sweep of {n}: {len(rows)} rows, some not ok")
        yield f"sweep_{n}_sim_ms_per_run", sim_s * 1e3
        yield f"sweep_{n}_bound_runs_per_s", bound
        yield f"sweep_{n}_s", elapsed
        yield f"sweep_{n}_runs_per_s", n / elapsed
        yield f"sweep_{n}_of_bound", n / elapsed / bound
