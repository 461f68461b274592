"""``myohand config``: every setting with its value and its source (option, environment or
default), as ``myohand serve`` with the same options would run; ``--markdown`` prints
``docs/configuration.md``."""

from __future__ import annotations

import argparse
import sys
from typing import Any


def add_parser(sub: Any) -> None:
    from server.commands.serve import add_setting_options

    p = sub.add_parser(
        "config",
        help="print every setting, its value and where it came from",
        description="Print every setting of `myohand serve` with the value it would run with "
        "and its source: a command-line option, the MYOHAND_* environment, or the default. "
        "Takes the same options as serve. The token is never printed.",
    )
    add_setting_options(p)
    out = p.add_mutually_exclusive_group()
    out.add_argument("--json", action="store_true", help="one JSON object per setting")
    out.add_argument(
        "--markdown", action="store_true", help="the reference table (docs/configuration.md)"
    )
    p.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    from server.commands import load_settings
    from server.commands.serve import SERVE_OPTIONS
    from server.config_doc import render_json, render_markdown, render_text, setting_rows

    if args.markdown:
        sys.stdout.write(render_markdown())
        return 0
    given = {key: getattr(args, key, None) for key in SERVE_OPTIONS}
    settings = load_settings(**given)
    rows = setting_rows(settings, (k for k, v in given.items() if v is not None))
    sys.stdout.write(render_json(rows) + "\n" if args.json else render_text(rows))
    return 0
