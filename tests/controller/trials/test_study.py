"""Studies: Monte Carlo draws, the summary, the study tables and their exports."""

from __future__ import annotations

import io
import math
import threading
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from pydantic import ValidationError

from controller.sim import PRESETS
from controller.trials.store import TrialStore
from controller.trials.studies import StudyStore, run_study
from controller.trials.study import StudySpec, study_points, summarize_rows
from controller.trials.sweep import SUMMARY_FIELDS, apply_point, run_points

BASE = {**PRESETS["paper-grasp"], "duration_s": 1.0}


def mc(n: int = 2000, seed: int = 3) -> StudySpec:
    return StudySpec(
        kind="montecarlo",
        base=BASE,
        n=n,
        seed=seed,
        distributions={
            "epsilon": {"kind": "loguniform", "low": 0.001, "high": 0.1},
            "k_scale": {"kind": "normal", "mean": 1.0, "std": 0.2, "low": 0.7, "high": 1.3},
            "stiffness": {"kind": "uniform", "low": 100.0, "high": 500.0},
        },
    )


def test_monte_carlo_draws_are_seeded_and_follow_their_distributions() -> None:
    a, b, other = study_points(mc()), study_points(mc()), study_points(mc(seed=4))
    assert a == b and a != other
    eps = np.array([p["epsilon"] for p in a])
    k = np.array([p["k_scale"] for p in a])
    stiff = np.array([p["stiffness"] for p in a])
    # log-uniform over two decades: a quarter of the draws per half decade, median ~ 0.01.
    assert 0.001 <= eps.min() and eps.max() < 0.1
    assert abs(np.median(np.log10(eps)) + 2.0) < 0.1
    assert abs(np.mean(eps < 0.01) - 0.5) < 0.05
    # clipped normal: bounded, centred, the clip holds the tails (6.7 % each side at 1.5 std).
    assert k.min() == 0.7 and k.max() == 1.3 and abs(k.mean() - 1.0) < 0.02
    assert 0.05 < np.mean(k == 1.3) < 0.085 and 0.05 < np.mean(k == 0.7) < 0.085
    assert 100.0 <= stiff.min() and stiff.max() < 500.0 and abs(stiff.mean() - 300.0) < 10.0
    # Parameters without a distribution keep the base's value.
    assert {p["rho"] for p in a} == {0.015} and {p["c_scale"] for p in a} == {1.0}


def test_spec_errors_name_the_field() -> None:
    with pytest.raises(ValidationError, match="loguniform needs low > 0"):
        bad = {"rho": {"kind": "loguniform", "low": 0.0, "high": 1.0}}
        StudySpec(kind="montecarlo", base=BASE, n=3, distributions=bad)
    with pytest.raises(ValidationError, match="unknown parameter"):
        StudySpec(base=BASE, grid={"gain": [1.0]})
    with pytest.raises(ValidationError, match="name"):
        StudySpec(base=BASE, name="x" * 201)
    with pytest.raises(ValidationError, match="needs n"):
        dists = {"rho": {"kind": "uniform", "low": 0.01, "high": 0.02}}
        StudySpec(kind="montecarlo", base=BASE, distributions=dists)
    assert StudySpec(base=BASE, grid={"rho": [0.01, 0.02], "epsilon": [1, 2, 3]}).n_runs == 6


def test_summary_of_known_rows() -> None:
    rows = [
        {"run": i, "epsilon": 0.004, "rho": 0.015, "stiffness": 300.0, "k_scale": 1.0,
         "c_scale": 1.0, "status": "ok", **dict.fromkeys(SUMMARY_FIELDS, 1.0),
         "max_abs_steady_state_error_nmm": float(i), "unsettled_segments": int(i >= 8)}
        for i in range(10)
    ]  # fmt: skip
    rows.append({**rows[0], "run": 10, "status": "error: epsilon", **dict.fromkeys(SUMMARY_FIELDS)})
    rows.append({**rows[1], "run": 11, "max_grip_std_nmm": None})
    s = summarize_rows(rows, base=BASE, worst=3)
    assert s["n_runs"] == 12 and s["n_ok"] == 11
    assert s["fraction_failed"] == pytest.approx(1 / 12)
    assert s["fraction_unsettled"] == pytest.approx(2 / 12)
    assert s["fraction_unstable"] == pytest.approx(2 / 12)  # the failure and the null std
    p = s["percentiles"]["max_abs_steady_state_error_nmm"]
    assert p["p50"] == pytest.approx(float(np.percentile([*range(10), 1], 50)))
    assert [w["run"] for w in s["worst"]] == [9, 8, 7]
    doc = s["worst"][0]["document"]
    assert doc["controller"]["epsilon"] == 0.004 and doc["pace"] == "fast"


def test_study_stored_exported_and_cancelled(tmp_path: Path) -> None:
    spec = StudySpec(name="grid", base=BASE, grid={"rho": [0.01, 0.02], "k_scale": [1.0, 1.3]})
    frames: list[dict] = []
    with TrialStore(tmp_path) as store:
        studies = StudyStore(store)
        sid = studies.create(spec)
        record = run_study(studies, sid, jobs=1, on_progress=frames.append)
        assert record.status == "done" and record.n_done == 4 and record.n_runs == 4
        assert frames[-1]["status"] == "done" and frames[-1]["done"] == 4
        runs = studies.runs(sid)
        expected = run_points(BASE, study_points(spec), jobs=1)
        for got, want in zip(runs, expected, strict=True):
            assert {k: got[k] for k in SUMMARY_FIELDS} == {k: want[k] for k in SUMMARY_FIELDS}
            assert (got["rho"], got["k_scale"]) == (want["rho"], want["k_scale"])
        assert record.summary is not None and len(record.summary["worst"]) == 4
        worst = record.summary["worst"][0]
        assert worst["document"] == {
            **apply_point(BASE, worst),
            "name": f"study run {worst['run']}",
        }

        buf = io.StringIO()
        studies.write_csv(sid, buf)
        lines = buf.getvalue().splitlines()
        assert len(lines) == 5 and lines[0].startswith("run,epsilon,rho")
        table = pq.read_table(io.BytesIO(studies.parquet_bytes(sid)))
        assert table.num_rows == 4
        assert table.column("rho").to_pylist() == [r["rho"] for r in runs]
        assert table.column("unsettled_segments").type.bit_width == 64
        a = table.column("max_abs_steady_state_error_nmm").to_pylist()
        assert all(
            math.isclose(x, r["max_abs_steady_state_error_nmm"])
            for x, r in zip(a, runs, strict=True)
        )

        cancel = threading.Event()
        sid2 = studies.create(spec)

        def stop_after_one(frame: dict) -> None:
            if frame["done"] >= 1:
                cancel.set()

        record2 = run_study(
            studies, sid2, jobs=1, cancel=cancel, on_progress=stop_after_one, progress_every_s=0
        )
        assert record2.status == "cancelled" and 1 <= record2.n_done < 4
        assert [s.id for s in studies.list_studies()] == [sid2, sid]
