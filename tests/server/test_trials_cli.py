"""``myohand trial`` and ``myohand sweep`` without a server."""

from __future__ import annotations

import csv
import io
import json
from pathlib import Path

import numpy as np
import pytest

from controller.sim import PRESETS, SAMPLE_COLUMNS, read_csv, samples_to_csv_text, simulate
from controller.trials.sweep import SweepGrid, apply_point, run_sweep
from server.cli import main


def _doc_file(tmp_path: Path, **changes: object) -> Path:
    path = tmp_path / "trial.json"
    path.write_text(json.dumps({**PRESETS["paper-grasp"], **changes}), encoding="utf-8")
    return path


def test_trial_run_list_export(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    data = tmp_path / "data"
    doc = _doc_file(tmp_path, seed=4, duration_s=3.0)
    out = tmp_path / "samples.csv"
    assert main(["trial", "run", str(doc), "--data-dir", str(data), "--out", str(out)]) == 0
    printed = capsys.readouterr().out
    assert "done, 3000 samples" in printed and "worst_settling_time_s" in printed
    expected = simulate(json.loads(doc.read_text())).columns
    assert out.read_text() == samples_to_csv_text(expected, names=SAMPLE_COLUMNS)

    assert main(["trial", "list", "--data-dir", str(data)]) == 0
    listing = capsys.readouterr().out.splitlines()
    assert len(listing) == 2 and "done" in listing[1] and "paper-grasp" in listing[1]
    tid = listing[1].split()[0]

    exported = tmp_path / "e.json"
    args = ["trial", "export", tid, "--data-dir", str(data), "--format", "json"]
    assert main([*args, "--out", str(exported)]) == 0
    body = json.loads(exported.read_text())
    np.testing.assert_array_equal(np.array(body["torque_nmm"]), expected["torque_nmm"])
    assert main(["trial", "export", tid, "--data-dir", str(data)]) == 0
    back = read_csv(io.StringIO(capsys.readouterr().out))
    assert back["t_s"].shape == (3000,)


def test_trial_bad_input_exits_2(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    data = str(tmp_path / "data")
    bad = _doc_file(tmp_path, duration_s=-1)
    assert main(["trial", "run", str(bad), "--data-dir", data]) == 2
    assert "duration_s" in capsys.readouterr().err
    rt = _doc_file(tmp_path, pace="realtime")
    assert main(["trial", "run", str(rt), "--data-dir", data]) == 2
    assert "--server" in capsys.readouterr().err
    assert main(["trial", "run", str(tmp_path / "missing.json"), "--data-dir", data]) == 2
    assert main(["trial", "list", "--data-dir", str(tmp_path / "empty")]) == 2
    assert "no trial store" in capsys.readouterr().err
    main(["trial", "run", str(_doc_file(tmp_path, duration_s=0.2)), "--data-dir", data])
    assert main(["trial", "export", "nope", "--data-dir", data]) == 2
    assert "nope" in capsys.readouterr().err
    assert main(["trial", "list", "--data-dir", data, "--status", "finished"]) == 2


def test_sweep_cli_writes_the_table(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "results.csv"
    argv = ["sweep", "--epsilon", "0.004,0.008", "--k-scale", "1,1.3", "--duration", "2",
            "--jobs", "1", "--out", str(out), "--quiet"]  # fmt: skip
    assert main(argv) == 0
    printed = capsys.readouterr().out
    assert "4 runs of 2 s" in printed
    assert "max|ss_err|" not in printed and len(printed.splitlines()) < 12  # no table with --out
    rows = list(csv.DictReader(out.open()))
    assert [(r["epsilon"], r["k_scale"]) for r in rows] == [
        ("0.004", "1"), ("0.004", "1.3"), ("0.008", "1"), ("0.008", "1.3"),
    ]  # fmt: skip
    assert all(r["status"] == "ok" for r in rows)
    # An exact model estimates without bias; +30 % spring stiffness biases the estimate.
    assert float(rows[0]["max_abs_estimation_error_nmm"]) < 0.05
    assert float(rows[1]["max_abs_estimation_error_nmm"]) > 0.5
    with pytest.raises(SystemExit):
        main(["sweep", "--rho", "0,1"])
    assert main(["sweep", "--jobs", "0"]) == 2


def test_sweep_in_processes_matches_inline() -> None:
    base = {**PRESETS["paper-grasp"], "duration_s": 1.0}
    grid = SweepGrid(rho=(0.01, 0.02), stiffness=(100.0, 300.0))
    parallel = run_sweep(base, grid, jobs=2)
    inline = run_sweep(base, grid, jobs=1)
    keys = ("epsilon", "rho", "stiffness", "status", "max_abs_steady_state_error_nmm")
    assert [{k: r[k] for k in keys} for r in parallel] == [{k: r[k] for k in keys} for r in inline]
    doc = apply_point(base, grid.points()[3])
    assert doc["object"]["stiffness_nmm_per_rad"] == 300.0 and doc["controller"]["rho"] == 0.02
    with pytest.raises(ValueError, match="rho"):
        SweepGrid(rho=(-1.0,))
    # A design that cannot be built is a row with its reason, not a crash.
    with np.errstate(divide="ignore"):
        bad = run_sweep({**base, "duration_s": 0.1}, SweepGrid(epsilon=(1e-300,)), jobs=1)
    assert bad[0]["status"].startswith("error: epsilon")
    assert bad[0]["max_abs_steady_state_error_nmm"] is None


def test_monte_carlo_cli_stores_the_study(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from controller.trials.store import TrialStore
    from controller.trials.studies import StudyStore

    out = tmp_path / "mc.parquet"
    data = tmp_path / "data"
    argv = ["sweep", "--monte-carlo", "6", "--seed", "2", "--dist", "k_scale=normal:1:0.2:0.6:1.4",
            "--dist", "epsilon=loguniform:0.002:0.02", "--duration", "1", "--jobs", "2",
            "--out", str(out), "--store", "mc", "--data-dir", str(data),
            "--worst", "2"]  # fmt: skip
    assert main(argv) == 0
    printed = capsys.readouterr().out
    assert "6/6 runs ok" in printed and printed.count("worst run") == 2
    import pyarrow.parquet as pq

    table = pq.read_table(out)
    assert table.num_rows == 6 and len(set(table.column("epsilon").to_pylist())) == 6
    with TrialStore(data) as store:
        (study,) = StudyStore(store).list_studies()
        assert study.name == "mc" and study.kind == "montecarlo" and study.n_done == 6
        runs = StudyStore(store).runs(study.id)
    assert [r["k_scale"] for r in runs] == table.column("k_scale").to_pylist()


@pytest.mark.parametrize(
    ("argv", "field"),
    [
        (["--monte-carlo", "5", "--dist", "gain=uniform:0:1"], "--dist"),
        (["--monte-carlo", "5", "--dist", "rho=uniform:0.02:0.01"], "distributions.rho"),
        (["--monte-carlo", "5"], "--monte-carlo"),
        (
            ["--monte-carlo", "5", "--rho", "0.1", "--dist", "rho=uniform:0.01:0.02"],
            "--monte-carlo",
        ),
        (["--dist", "rho=uniform:0.01:0.02"], "--dist"),
        (["--scheduler", "http://x"], "--scheduler"),
    ],
)
def test_sweep_bad_input_exits_2_naming_the_field(
    argv: list[str], field: str, capsys: pytest.CaptureFixture[str]
) -> None:
    try:
        code = main(["sweep", "--duration", "1", "--quiet", *argv])
    except SystemExit as exc:  # argparse's own refusal of a malformed value
        code = int(exc.code or 0)
    assert code == 2
    assert field in capsys.readouterr().err
