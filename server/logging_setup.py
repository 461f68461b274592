"""Logging for ``myohand serve``: readable text (default) or one JSON object per line.

JSON lines carry ``ts`` (ISO 8601, UTC, ms), ``level``, ``logger``, ``message``, ``thread``,
any ``extra={...}`` fields given to the logging call, and ``exc`` (the formatted traceback)
when there is one, so a log shipper can index them without parsing text::

    {"ts": "2026-12-13T21:14:09.123Z", "level": "WARNING", "logger": "controller.runtime.events",
     "message": "trip estop: emergency stop (operator (REST))", "thread": "myohand-events"}
"""

from __future__ import annotations

import json
import logging
import sys
from datetime import UTC, datetime
from typing import IO, Any, Literal

from controller.jsonsafe import json_safe
from server.security.redact import install_redaction

LogFormat = Literal["text", "json"]

TEXT_FORMAT = "%(asctime)s %(levelname)s %(name)s: %(message)s"

# Attributes every LogRecord has; anything else on a record came from ``extra=``.
_RESERVED = frozenset(
    vars(logging.LogRecord("x", logging.INFO, "x", 0, "x", None, None)).keys()
) | {"message", "asctime", "taskName"}


class JsonFormatter(logging.Formatter):
    """One JSON object per record (see the module docstring)."""

    def format(self, record: logging.LogRecord) -> str:
        out: dict[str, Any] = {
            "ts": datetime.fromtimestamp(record.created, UTC)
            .isoformat(timespec="milliseconds")
            .replace("+00:00", "Z"),
            "level": record.levelname,
            "logger": record.name,
            "message": record.getMessage(),
            "thread": record.threadName,
        }
        for key, value in vars(record).items():
            if key not in _RESERVED and key not in out:
                out[key] = json_safe(value)
        if record.exc_info:
            out["exc"] = self.formatException(record.exc_info)
        elif record.exc_text:
            out["exc"] = record.exc_text
        # Objects JSON has no form for (an exception, a path in ``extra=``) go out as repr.
        return json.dumps(out, ensure_ascii=False, allow_nan=False, default=repr)


def configure_logging(
    level: str | int = "INFO", fmt: LogFormat = "text", stream: IO[str] | None = None
) -> logging.Handler:
    """Replace the root logger's handlers with one that writes ``fmt`` to ``stream``.

    Parameters
    ----------
    level : str or int
        Root level (``"debug"``, ``"INFO"``, ``logging.WARNING``, ...).
    fmt : {"text", "json"}
        Human-readable lines or JSON lines.
    stream : file, optional
        Where to write (default ``sys.stderr``).

    Returns
    -------
    logging.Handler
        The installed handler (tests remove it).
    """
    if fmt not in ("text", "json"):
        raise ValueError(f"log format must be 'text' or 'json', got {fmt!r}")
    numeric = logging.getLevelName(level.upper()) if isinstance(level, str) else level
    if not isinstance(numeric, int):
        raise ValueError(f"unknown log level {level!r}")
    handler = logging.StreamHandler(sys.stderr if stream is None else stream)
    handler.setFormatter(JsonFormatter() if fmt == "json" else logging.Formatter(TEXT_FORMAT))
    install_redaction(handler)  # no token, lease or ticket in any line
    root = logging.getLogger()
    for old in list(root.handlers):
        root.removeHandler(old)
    root.addHandler(handler)
    root.setLevel(numeric)
    # Python warnings (a device library's deprecation notice) become records of this format
    # too, not stray lines on stderr.
    logging.captureWarnings(True)
    return handler


def uvicorn_log_config(fmt: LogFormat) -> dict[str, Any]:
    """``uvicorn.Config(log_config=...)`` for ``fmt``.

    Text: uvicorn's own configuration. JSON: uvicorn's loggers get no handlers of their own
    and propagate to the root handler installed by :func:`configure_logging`.
    """
    redact = {"redact": {"()": "server.security.redact.RedactSecrets"}}
    if fmt == "text":
        import copy

        from uvicorn.config import LOGGING_CONFIG

        config = copy.deepcopy(LOGGING_CONFIG)
        config["filters"] = redact
        for handler in config.get("handlers", {}).values():
            handler["filters"] = ["redact"]
        return config
    return {
        "version": 1,
        "disable_existing_loggers": False,
        "loggers": {
            "uvicorn": {"handlers": [], "propagate": True},
            "uvicorn.error": {"handlers": [], "propagate": True},
            "uvicorn.access": {"handlers": [], "propagate": True},
        },
    }
