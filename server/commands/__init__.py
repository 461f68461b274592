"""One module per ``myohand`` subcommand; each has ``add_parser(subparsers)`` and ``run(args)``.

``server.cli`` imports them lazily so that ``myohand design`` does not pay for FastAPI.
"""
