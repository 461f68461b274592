"""``myohand simulate``: output file, summary table, exit code 2 on bad input."""

from __future__ import annotations

import json

import pytest

from controller.sim.samples import SAMPLE_COLUMNS
from server.cli import main


def test_preset_writes_the_csv_and_prints_each_segment(tmp_path, capsys) -> None:
    out = tmp_path / "samples.csv"
    assert main(["simulate", "--preset", "paper-grasp", "--out", str(out)]) == 0
    lines = out.read_text().splitlines()
    assert lines[0] == ",".join(SAMPLE_COLUMNS)
    assert len(lines) == 1 + 10_000
    text = capsys.readouterr().out
    rows = [
        line.split()
        for line in text.splitlines()
        if line.strip()[:4] in ("0.00", "2.00", "5.00", "8.00")
    ]
    assert len(rows) == 4
    for row in rows:
        alpha, xi_true, theta, expected = float(row[3]), float(row[4]), float(row[8]), float(row[9])
        assert xi_true == pytest.approx(alpha, rel=0.01)
        assert theta == pytest.approx(expected, rel=0.01)


def test_file_and_seed_and_plot(tmp_path) -> None:
    doc = tmp_path / "s.json"
    doc.write_text(json.dumps({"duration_s": 0.5, "hand": {"noise_rad": 0.001}}))
    png = tmp_path / "run.png"
    out = tmp_path / "o.csv"
    assert main(["simulate", str(doc), "--seed", "3", "--out", str(out), "--plot", str(png)]) == 0
    assert png.stat().st_size > 1000
    assert len(out.read_text().splitlines()) == 501


@pytest.mark.parametrize(
    ("doc", "needle"),
    [
        ({"duration_s": 1, "object": {"stifness": 3}}, "object.stifness"),
        ({"duration_s": -1}, "duration_s"),
        ({"duration_s": 1, "hand": {"kind": "serial"}}, "hand.kind"),
    ],
)
def test_bad_documents_exit_2_naming_the_field(tmp_path, capsys, doc, needle) -> None:
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(doc))
    assert main(["simulate", str(path)]) == 2
    assert needle in capsys.readouterr().err


def test_usage_errors_exit_2(tmp_path, capsys) -> None:
    assert main(["simulate"]) == 2
    assert main(["simulate", "--preset", "nope"]) == 2
    assert main(["simulate", str(tmp_path / "missing.json")]) == 2
    assert main(["simulate", "x.json", "--preset", "paper-grasp"]) == 2
    (tmp_path / "t.json").write_text("[1, 2]")
    assert main(["simulate", str(tmp_path / "t.json")]) == 2
    err = capsys.readouterr().err
    assert "exactly one" in err and "--preset" in err and "JSON object" in err
