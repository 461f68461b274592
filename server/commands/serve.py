"""``myohand serve``: the operator console (FastAPI + the control loop + the viser view).

Options override the ``MYOHAND_*`` environment (see ``server.settings.Settings``). Bad
options, and a non-loopback ``--host`` without a token
(:func:`server.security.check_bind_allowed`), are usage errors: exit code 2 with the reason.
"""

from __future__ import annotations

import argparse
import ctypes
import logging
import os
import sys
from typing import Any

from server.commands import UsageError, load_settings

SERVE_OPTIONS = (
    "host",
    "port",
    "viser_port",
    "hand",
    "emg",
    "data_dir",
    "rate_hz",
    "token",
    "lsl_outlet",
    "log_format",
)
"""The settings ``myohand serve`` (and ``myohand config``) take as options."""

WS_MAX_SIZE_BYTES = 64 * 1024
"""uvicorn closes a websocket with 1009 on a message beyond this (smaller ones are checked
by the app against ``ws_max_message_bytes``)."""
WS_PER_MESSAGE_DEFLATE = False
"""No permessage-deflate on the websockets: compression runs once per client and frame (a
context each), which would undo the one encode shared by every telemetry client and cost the
server and each page CPU for data that crosses a LAN (issue 14, the latency budget)."""


def add_parser(sub: Any) -> None:
    """Register ``serve`` on the CLI's subparsers."""
    p = sub.add_parser(
        "serve",
        help="run the operator console",
        description="Run the operator console: http://HOST:PORT (page and API), viser on "
        "VISER_PORT, the control loop in its own process. Every setting can also come from "
        "the MYOHAND_* environment; `myohand config` shows them all.",
    )
    add_setting_options(p)
    p.add_argument("--log-level", default="info", choices=["debug", "info", "warning", "error"])
    p.set_defaults(run=run)


def add_setting_options(p: argparse.ArgumentParser) -> None:
    """The options of :data:`SERVE_OPTIONS` (``serve`` and ``config`` share them)."""
    p.add_argument("--host", help="interface to listen on (default 127.0.0.1)")
    p.add_argument("--port", type=int, help="HTTP port (default 8000)")
    p.add_argument("--viser-port", type=int, help="viser 3D view port (default 8080; 0 = off)")
    p.add_argument("--hand", help="'sim' (default) or 'serial://DEVICE'")
    p.add_argument(
        "--emg",
        help="EMG source: 'slider' (default), 'lsl:NAME', 'lsl-type:TYPE', 'brainflow:BOARD' "
        "(e.g. brainflow:synthetic), 'serial://DEVICE', 'script:FILE.json'",
    )
    p.add_argument("--data-dir", help="where trials are stored (default ./data)")
    p.add_argument("--rate-hz", type=float, help="control loop rate, Hz (default 1000)")
    p.add_argument("--token", help="token for state changes (required beyond loopback)")
    p.add_argument(
        "--lsl-outlet",
        action="store_true",
        default=None,
        help="publish grip, target, angle and feedback level as an LSL stream 'myohand'",
    )
    p.add_argument(
        "--log-format", choices=["text", "json"], help="log lines as text (default) or JSON"
    )


def settings_from_args(args: argparse.Namespace) -> Any:
    """``Settings`` from the environment with the given options on top (``UsageError`` if bad)."""
    from server.security import BindRefused, check_bind_allowed

    settings = load_settings(**{key: getattr(args, key, None) for key in SERVE_OPTIONS})
    try:
        check_bind_allowed(settings.host, settings.token)
    except BindRefused as exc:
        raise UsageError(str(exc)) from None
    return settings


MALLOC_ARENAS = 2
"""glibc malloc arenas for the server and the processes it starts (glibc's default is 8 per
core). Request threads come and go, and each arena keeps its own high-water mark: with the
default, the server's memory crept up by 4-6 MiB per minute of soak load; with 2 it levels
off (docs/RELIABILITY.md, load)."""

_M_ARENA_MAX = -8
"""``mallopt`` parameter number of ``M_ARENA_MAX`` (glibc ``malloc.h``)."""


def limit_malloc_arenas(n: int = MALLOC_ARENAS) -> bool:
    """Cap glibc's malloc arenas at ``n`` for this process (``mallopt``) and, through
    ``MALLOC_ARENA_MAX``, for the processes it starts (the loop process, the fast-trial
    worker). A ``MALLOC_ARENA_MAX`` already set is the user's choice and is left alone.
    Returns whether this process's cap was applied (``False`` off glibc)."""
    if os.environ.get("MALLOC_ARENA_MAX"):
        return False
    os.environ["MALLOC_ARENA_MAX"] = str(n)
    try:
        libc = ctypes.CDLL("libc.so.6")
        return bool(libc.mallopt(_M_ARENA_MAX, n))
    except (OSError, AttributeError):
        return False


def run(args: argparse.Namespace) -> int:
    """Serve until interrupted; exit code 1 if the console cannot start."""
    limit_malloc_arenas()  # before any thread exists
    import uvicorn

    from controller.runtime.factory import make_emg
    from server.app import create_app
    from server.logging_setup import configure_logging, uvicorn_log_config

    settings = settings_from_args(args)
    try:
        make_emg(settings.emg)  # refuse a bad EMG URL before anything starts
    except ValueError as exc:
        raise UsageError(f"--emg: {exc}") from None
    configure_logging(args.log_level, settings.log_format)
    try:
        app = create_app(settings)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    config = uvicorn.Config(
        app,
        host=settings.host,
        port=settings.port,
        log_level=args.log_level,
        log_config=uvicorn_log_config(settings.log_format),
        ws_max_size=WS_MAX_SIZE_BYTES,
        ws_per_message_deflate=WS_PER_MESSAGE_DEFLATE,
        lifespan="on",
        # X-Forwarded-For would let any local program choose the address the rate and
        # connection limits key on (docs/SECURITY.md): the peer is the socket's.
        proxy_headers=False,
    )
    server = uvicorn.Server(config)
    try:
        server.run()
    except SystemExit as exc:  # uvicorn exits 3 when the lifespan (or the bind) fails
        logging.getLogger(__name__).debug("uvicorn exited with %s", exc.code)
    if not server.started:
        reason = getattr(app.state, "startup_error", None) or "see the log above"
        print(f"myohand serve: error: the console did not start: {reason}", file=sys.stderr)
        return 1
    return 0
