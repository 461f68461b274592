"""The same sweep on a Dask distributed cluster (workers in processes, on loopback) gives the
same rows as the local process pool."""

from __future__ import annotations

import pytest
from distributed import LocalCluster

from controller.sim import PRESETS
from controller.trials.sweep import SweepGrid, run_points, run_sweep

BASE = {**PRESETS["paper-grasp"], "duration_s": 2.0}
GRID = SweepGrid(epsilon=(0.002, 0.008), rho=(0.01, 0.03), stiffness=(100.0, 300.0), k_scale=(1.3,))


def _strip(rows: list[dict]) -> list[dict]:
    return [{k: v for k, v in r.items() if k != "elapsed_s"} for r in rows]


@pytest.mark.timeout(240)
def test_dask_cluster_rows_equal_the_local_pool() -> None:
    local = run_sweep(BASE, GRID, jobs=2)
    with LocalCluster(
        processes=True, n_workers=2, threads_per_worker=1, host="127.0.0.1",
        dashboard_address=None, silence_logs=40,
    ) as cluster:  # fmt: skip
        seen: list[int] = []
        remote = run_points(
            BASE, GRID.points(), scheduler=cluster.scheduler_address, batch=3,
            on_row=lambda r: seen.append(r["run"]),
        )  # fmt: skip
    assert _strip(remote) == _strip(local)
    assert sorted(seen) == list(range(len(GRID)))
    assert all(r["status"] == "ok" for r in remote)
