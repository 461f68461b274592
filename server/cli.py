"""The ``myohand`` command line: ``serve``, ``design``, ``simulate``, ``trial``, ``replay``,
``sweep``, ``emulate``, ``config``, ``identify``.

Exit codes: 0 success, 1 a run that failed, 2 bad input (with a message naming the field).
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from server.commands import UsageError

# name -> module under server.commands; each module has add_parser(subparsers) and run(args).
COMMANDS = {
    "serve": "serve",
    "design": "design",
    "simulate": "simulate",
    "trial": "trial",
    "replay": "replay",
    "sweep": "sweep",
    "emulate": "emulate",
    "config": "config",
    "identify": "identify",
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="myohand",
        description="Bio-feedback console for a myoelectric hand with sensorless force control.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for module_name in COMMANDS.values():
        try:
            module = importlib.import_module(f"server.commands.{module_name}")
        except ModuleNotFoundError as exc:
            if exc.name == f"server.commands.{module_name}":
                continue  # subcommand not built yet
            raise
        module.add_parser(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        code = int(args.run(args) or 0)
    except UsageError as exc:
        print(f"myohand {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except BrokenPipeError:
        # `myohand simulate ... | head`: the reader left; not an error of ours.
        sys.stderr.close()
        return 0
    return code


if __name__ == "__main__":
    sys.exit(main())
