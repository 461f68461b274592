"""One module per ``myohand`` subcommand; each has ``add_parser(subparsers)`` and ``run(args)``.

``server.cli`` imports them lazily so that ``myohand design`` does not pay for FastAPI.
"""

from __future__ import annotations

from typing import Any


class UsageError(Exception):
    """Bad input from the command line; printed without a traceback, exit code 2.

    Raise it with a message that names the offending option or field.
    """


def load_settings(**overrides: Any) -> Any:
    """``server.settings.Settings`` from the environment with the non-``None`` ``overrides``
    (command-line options) on top; ``UsageError`` naming the field if one is bad."""
    from pydantic import ValidationError

    from server.settings import Settings

    try:
        return Settings(**{k: v for k, v in overrides.items() if v is not None})
    except ValidationError as exc:
        problems = "; ".join(
            f"{'.'.join(str(p) for p in e['loc']) or 'settings'}: {e['msg']}" for e in exc.errors()
        )
        raise UsageError(problems) from None
