"""Secrets never reach a log line: a ``logging.Filter`` that blanks them.

The page sends its token in a websocket subprotocol and its lease in a message, never in a
URL; older clients may still put ``?token=``, ``?lease=`` or ``?ticket=`` in one, and
uvicorn's access log writes the request line whole. :class:`RedactSecrets`, installed on
every handler ``myohand serve`` configures, rewrites those query values (and a bearer token
or lease header value quoted in a message) to ``[redacted]`` before any formatter sees them.
"""

from __future__ import annotations

import logging
import re
from urllib.parse import unquote_plus

SECRET_PARAMS = ("token", "lease", "lease_id", "ticket", "access_token")
"""Query parameters whose values are secrets."""

REDACTED = "[redacted]"

_QUERY = re.compile(r"(?P<key>[?&;](?P<name>[^=&;#\s\"'?]+)=)(?P<value>[^&;#\s\"']*)")
_BEARER = re.compile(r"(?P<key>\bBearer\s+)(?P<value>[A-Za-z0-9._~+/=-]+)", re.IGNORECASE)
_SUBPROTOCOL = re.compile(r"(?P<key>\bmyohand\.token\.)(?P<value>[A-Za-z0-9_-]+)")


def redact(text: str) -> str:
    """``text`` with every secret query value, bearer token and token subprotocol blanked."""
    if "=" not in text and "earer" not in text and "myohand.token." not in text:
        return text
    text = _QUERY.sub(_query_value, text)
    for pattern in (_BEARER, _SUBPROTOCOL):
        text = pattern.sub(lambda m: m.group("key") + REDACTED, text)
    return text


def _query_value(match: re.Match[str]) -> str:
    # The server decodes parameter names (``?%74oken=`` is ``token``), so the filter does too.
    name = unquote_plus(match.group("name")).lower()
    return match.group("key") + REDACTED if name in SECRET_PARAMS else match.group(0)


class RedactSecrets(logging.Filter):
    """Blank secrets in a record's message and arguments (see :func:`redact`)."""

    def filter(self, record: logging.LogRecord) -> bool:
        if isinstance(record.msg, str):
            record.msg = redact(record.msg)
        args = record.args
        if isinstance(args, tuple):
            record.args = tuple(redact(a) if isinstance(a, str) else a for a in args)
        elif isinstance(args, dict):
            record.args = {k: redact(v) if isinstance(v, str) else v for k, v in args.items()}
        return True


def install_redaction(handler: logging.Handler) -> None:
    """Add one :class:`RedactSecrets` to ``handler`` (idempotent)."""
    if not any(isinstance(f, RedactSecrets) for f in handler.filters):
        handler.addFilter(RedactSecrets())
