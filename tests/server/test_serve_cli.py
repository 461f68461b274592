"""``myohand serve`` options and the server settings."""

from __future__ import annotations

import math
import os
import platform
from pathlib import Path

import pytest
from pydantic import ValidationError

from server.cli import build_parser, main
from server.commands import UsageError
from server.commands.serve import settings_from_args
from server.settings import Settings


def test_options_override_the_defaults(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("MYOHAND_RATE_HZ", "500")
    args = build_parser().parse_args(
        ["serve", "--port", "9123", "--viser-port", "0", "--hand", "sim", "--data-dir", "/tmp/x"]
    )
    settings = settings_from_args(args)
    assert (settings.port, settings.viser_port, settings.hand) == (9123, 0, "sim")
    assert settings.data_dir == Path("/tmp/x")
    assert settings.rate_hz == 500.0  # from the environment
    assert settings.host == "127.0.0.1" and settings.emg == "slider"


@pytest.mark.parametrize(
    ("argv", "field"),
    [
        (["--hand", "usb"], "hand"),
        (["--hand", "serial://"], "hand"),
        (["--port", "70000"], "port"),
        (["--rate-hz", "0"], "rate_hz"),
        (["--rate-hz", "nan"], "rate_hz"),
        (["--host", "0.0.0.0"], "token"),
    ],
)
def test_bad_options_are_usage_errors_naming_the_field(argv: list[str], field: str) -> None:
    args = build_parser().parse_args(["serve", *argv])
    with pytest.raises(UsageError, match=field):
        settings_from_args(args)


def test_bad_emg_url_exits_2(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["serve", "--emg", "carrier-pigeon:1", "--port", "0"]) == 2
    assert "--emg" in capsys.readouterr().err


def test_settings_refuse_unknown_fields_and_non_finite_numbers() -> None:
    with pytest.raises(ValidationError):
        Settings(colour="red")  # type: ignore[call-arg]
    with pytest.raises(ValidationError, match="finite"):
        Settings(object_contact_rad=math.inf)
    assert Settings(host="0.0.0.0", token="t").is_loopback is False
    assert Settings(host="::1").is_loopback is True
    assert Settings().dt_s == pytest.approx(1e-3)


def test_a_hand_that_cannot_open_exits_1_with_the_reason(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    argv = ["serve", "--port", "0", "--viser-port", "0", "--data-dir", str(tmp_path)]
    assert main([*argv, "--hand", "serial:///dev/no-such-hand", "--log-level", "error"]) == 1
    err = capsys.readouterr().err
    assert "the console did not start" in err and "/dev/no-such-hand" in err


def test_serve_caps_malloc_arenas_unless_the_user_chose(monkeypatch: pytest.MonkeyPatch) -> None:
    from server.commands.serve import MALLOC_ARENAS, limit_malloc_arenas

    monkeypatch.setenv("MALLOC_ARENA_MAX", "")  # unset for the function, restored after
    applied = limit_malloc_arenas()
    assert os.environ["MALLOC_ARENA_MAX"] == str(MALLOC_ARENAS)  # the loop process inherits it
    assert applied is (platform.libc_ver()[0] == "glibc")
    monkeypatch.setenv("MALLOC_ARENA_MAX", "4")
    assert limit_malloc_arenas() is False and os.environ["MALLOC_ARENA_MAX"] == "4"
