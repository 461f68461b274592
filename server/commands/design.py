"""``myohand design``: the IMC design report (docs/design.md §7) as a table or as JSON."""

from __future__ import annotations

import argparse
import json
import math

from server.commands import UsageError


def _positive_float(option: str, text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise UsageError(f"{option} must be a number > 0, got {text!r}") from None
    if not (math.isfinite(value) and value > 0.0):
        raise UsageError(f"{option} must be a finite number > 0, got {text!r}")
    return value


def add_parser(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Register ``design`` on the ``myohand`` sub-command parser."""
    parser = sub.add_parser(
        "design",
        help="print the controller design report (gain, inverse, stability, eq. 36 check)",
        description="The IMC design of the paper (eqs 2-36) for the hand, as a table or JSON.",
    )
    # Values are parsed in run() so that a bad one raises UsageError (exit 2 with a message).
    parser.add_argument("--epsilon", default="0.00408", help="LQR weight of eq. 5 (> 0)")
    parser.add_argument("--rho", default="0.015", help="inverse-filter time constant, s (> 0)")
    parser.add_argument("--json", action="store_true", help="print the report as JSON")
    parser.add_argument(
        "--k-scale",
        default=None,
        help="true spring stiffness / model stiffness, for a mismatched true plant (> 0)",
    )
    parser.add_argument(
        "--c-scale",
        default=None,
        help="true damping / model damping, for a mismatched true plant (> 0)",
    )
    parser.set_defaults(run=run)


def run(args: argparse.Namespace) -> int:
    """Print the report; bad values raise ``UsageError`` naming the option."""
    from controller.design import DesignError, hand_design
    from controller.design.report import design_report, format_report
    from controller.plant.hand import HandModel

    epsilon = _positive_float("--epsilon", str(args.epsilon))
    rho = _positive_float("--rho", str(args.rho))
    true_plant = None
    if args.k_scale is not None or args.c_scale is not None:
        k_scale = 1.0 if args.k_scale is None else _positive_float("--k-scale", str(args.k_scale))
        c_scale = 1.0 if args.c_scale is None else _positive_float("--c-scale", str(args.c_scale))
        true_plant = HandModel().scaled(k_scale, c_scale)
    try:
        design = hand_design(epsilon=epsilon, rho=rho)
        report = design_report(design, true_plant=true_plant)
    except DesignError as exc:
        message = str(exc)
        for name in ("epsilon", "rho"):
            if message.startswith(name):
                message = "--" + message
        raise UsageError(message) from exc
    if args.json:
        print(json.dumps(report, indent=2, allow_nan=False))
    else:
        print(format_report(report), end="")
    return 0
