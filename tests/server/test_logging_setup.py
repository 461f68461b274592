"""Structured logs (server.logging_setup)."""

from __future__ import annotations

import io
import json
import logging
import logging.config
from collections.abc import Iterator

import pytest

from server.logging_setup import configure_logging, uvicorn_log_config


@pytest.fixture
def restore_root() -> Iterator[None]:
    root = logging.getLogger()
    handlers, level = list(root.handlers), root.level
    yield
    for h in list(root.handlers):
        root.removeHandler(h)
    for h in handlers:
        root.addHandler(h)
    root.setLevel(level)


def test_json_lines_carry_fields_extras_and_tracebacks(restore_root: None) -> None:
    stream = io.StringIO()
    configure_logging("info", "json", stream)
    log = logging.getLogger("myohand.test")
    log.debug("not shown")
    log.warning("trip %s: %s", "estop", "operator", extra={"t_s": 1.5, "bad": float("nan")})
    try:
        raise ValueError("boom")
    except ValueError:
        log.exception("failed")
    lines = [json.loads(line) for line in stream.getvalue().splitlines()]
    assert len(lines) == 2
    first, second = lines
    assert first["level"] == "WARNING" and first["logger"] == "myohand.test"
    assert first["message"] == "trip estop: operator"
    assert first["t_s"] == 1.5 and first["bad"] is None  # NaN is not JSON
    assert first["ts"].endswith("Z") and "T" in first["ts"]
    assert second["level"] == "ERROR" and "ValueError: boom" in second["exc"]


def test_text_format_and_bad_arguments(restore_root: None) -> None:
    stream = io.StringIO()
    configure_logging(logging.INFO, "text", stream)
    logging.getLogger("x").info("hello")
    assert stream.getvalue().rstrip().endswith("INFO x: hello")
    with pytest.raises(ValueError, match="log format"):
        configure_logging("info", "yaml")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="log level"):
        configure_logging("loud", "text")


def test_uvicorn_loggers_propagate_in_json_mode() -> None:
    from uvicorn.config import LOGGING_CONFIG

    text = uvicorn_log_config("text")
    assert text["loggers"] == LOGGING_CONFIG["loggers"]
    # uvicorn's own handlers, each with the filter that blanks secrets (server.security.redact)
    assert set(text["handlers"]) == set(LOGGING_CONFIG["handlers"])
    assert all(h["filters"] == ["redact"] for h in text["handlers"].values())
    logging.config.dictConfig(text)
    access = logging.getLogger("uvicorn.access").handlers[0]
    record = logging.LogRecord("uvicorn.access", 20, "x", 1, "%s", ("/ws?token=sekrit",), None)
    assert all(f.filter(record) for f in access.filters) and "sekrit" not in record.getMessage()
    config = uvicorn_log_config("json")
    assert all(v["propagate"] and not v["handlers"] for v in config["loggers"].values())
    logging.config.dictConfig(config)  # a valid configuration
    assert logging.getLogger("uvicorn.error").propagate
