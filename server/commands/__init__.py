"""One module per ``myohand`` subcommand; each has ``add_parser(subparsers)`` and ``run(args)``.

``server.cli`` imports them lazily so that ``myohand design`` does not pay for FastAPI.
"""


class UsageError(Exception):
    """Bad input from the command line; printed without a traceback, exit code 2.

    Raise it with a message that names the offending option or field.
    """
