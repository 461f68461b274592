"""``myohand design`` through server.cli.main: output, JSON and exit codes."""

from __future__ import annotations

import json

import pytest

from server.cli import main


def test_table_by_default(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["design"]) == 0
    out = capsys.readouterr().out
    assert "F_eps" in out and "-239.171" in out and "122222.2" in out


def test_json(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["design", "--epsilon", "0.00408", "--rho", "0.015", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["F_eps"][0][0] == pytest.approx(-239.17, abs=0.05)
    assert report["Q"]["D"][0][0] == pytest.approx(1833.333, abs=1e-3)
    assert report["stable"] is True


def test_other_rho_changes_q(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["design", "--rho", "0.03", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["Q"]["D"][0][0] == pytest.approx(27.5 / 0.03, rel=1e-12)


def test_mismatched_plant(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["design", "--k-scale", "1.3", "--c-scale", "0.8", "--json"]) == 0
    report = json.loads(capsys.readouterr().out)
    assert report["estimation_bias"]["steady_state_bias_per_output"] == pytest.approx(-1.8)


@pytest.mark.parametrize(
    ("argv", "option"),
    [
        (["--epsilon", "-1"], "--epsilon"),
        (["--epsilon", "0"], "--epsilon"),
        (["--epsilon", "nan"], "--epsilon"),
        (["--rho", "abc"], "--rho"),
        (["--rho", "inf"], "--rho"),
        (["--k-scale", "0"], "--k-scale"),
        (["--c-scale", "x"], "--c-scale"),
    ],
)
def test_bad_values_exit_2_naming_the_option(
    argv: list[str], option: str, capsys: pytest.CaptureFixture[str]
) -> None:
    assert main(["design", *argv]) == 2
    captured = capsys.readouterr()
    assert captured.out == ""
    assert captured.err.startswith(f"myohand design: error: {option} must be")
