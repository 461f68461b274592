"""``myohand sweep``: a grid of fast trials over controller, object and plant parameters.

    myohand sweep --epsilon 0.002,0.004,0.008 --rho 0.01,0.015,0.02 --stiffness 100,300 \\
        --k-scale 1,1.3 --duration 10 --jobs 2 --out results.csv

The base trial is ``--preset`` (default ``paper-grasp``) or ``--scenario FILE.json``; each
grid point sets ``controller.epsilon``, ``controller.rho``, ``object.stiffness_nmm_per_rad``,
``hand.k_scale`` and ``hand.c_scale``. Runs in ``--jobs`` processes, prints the results table
(trial summary metrics per run, see docs/trials.md) and writes it as CSV with ``--out``.
Exit 0 when every run succeeded, 1 when some did not, 2 for bad input.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

from server.commands import UsageError


def _floats(name: str) -> Any:
    def parse(text: str) -> tuple[float, ...]:
        try:
            values = tuple(float(v) for v in text.split(",") if v.strip())
        except ValueError:
            raise argparse.ArgumentTypeError(f"{name}: expected comma-separated numbers") from None
        if not values or not all(math.isfinite(v) and v > 0 for v in values):
            raise argparse.ArgumentTypeError(f"{name}: values must be finite numbers > 0")
        return values

    return parse


def add_parser(sub: Any) -> None:
    p = sub.add_parser(
        "sweep",
        help="run a grid of fast trials in parallel and tabulate their metrics",
        description="Grid over eps, rho, object stiffness and plant mismatch (k, c scale).",
    )
    p.add_argument("--preset", default=None, help="base scenario preset (default paper-grasp)")
    p.add_argument("--scenario", metavar="FILE.json", help="base trial document instead")
    p.add_argument("--epsilon", type=_floats("--epsilon"), help="e.g. 0.002,0.004,0.008")
    p.add_argument("--rho", type=_floats("--rho"), help="e.g. 0.01,0.015,0.02")
    p.add_argument("--stiffness", type=_floats("--stiffness"), help="object N·mm/rad, e.g. 100,300")
    p.add_argument("--k-scale", type=_floats("--k-scale"), help="true spring / model, e.g. 1,1.3")
    p.add_argument("--c-scale", type=_floats("--c-scale"), help="true damping / model, e.g. 1,0.8")
    p.add_argument("--duration", type=float, help="seconds per trial (default: the base's)")
    p.add_argument("--jobs", type=int, default=2, help="worker processes (default 2)")
    p.add_argument("--out", metavar="CSV", help="write the results table here")
    p.add_argument("--quiet", action="store_true", help="no progress line on stderr")
    p.set_defaults(run=run)


def _base(args: argparse.Namespace) -> dict[str, Any]:
    from pydantic import ValidationError

    from controller.sim.presets import PRESETS
    from controller.sim.scenario import Scenario, describe_errors

    if args.scenario and args.preset:
        raise UsageError("give at most one of --scenario and --preset")
    if args.scenario:
        path = Path(args.scenario)
        try:
            doc = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError) as exc:
            raise UsageError(f"--scenario: cannot read {args.scenario}: {exc}") from None
        if not isinstance(doc, dict):
            raise UsageError("--scenario: a trial document is a JSON object")
    else:
        name = args.preset or "paper-grasp"
        if name not in PRESETS:
            raise UsageError(f"--preset: unknown preset {name!r} (known: {', '.join(PRESETS)})")
        doc = dict(PRESETS[name])
    if args.duration is not None:
        if not (math.isfinite(args.duration) and args.duration > 0):
            raise UsageError("--duration: must be a finite number > 0")
        doc["duration_s"] = args.duration
    try:
        Scenario.model_validate({**doc, "pace": "fast"})
    except ValidationError as exc:
        raise UsageError(f"base scenario: {describe_errors(exc)}") from None
    return doc


def run(args: argparse.Namespace) -> int:
    from controller.trials.sweep import SweepGrid, format_table, run_sweep, write_table

    if not 1 <= args.jobs <= 64:
        raise UsageError("--jobs: must be between 1 and 64")
    base = _base(args)
    controller = base.get("controller", {})
    obj = base.get("object", {})
    hand = base.get("hand", {})
    try:
        grid = SweepGrid(
            epsilon=args.epsilon or (controller.get("epsilon", 0.00408),),
            rho=args.rho or (controller.get("rho", 0.015),),
            stiffness=args.stiffness or (obj.get("stiffness_nmm_per_rad") or 300.0,),
            k_scale=args.k_scale or (hand.get("k_scale", 1.0),),
            c_scale=args.c_scale or (hand.get("c_scale", 1.0),),
        )
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    total = len(grid)
    done = 0
    t0 = time.perf_counter()

    def progress(_row: dict[str, Any]) -> None:
        nonlocal done
        done += 1
        if not args.quiet:
            sys.stderr.write(f"\r{done}/{total} runs  {time.perf_counter() - t0:6.1f} s")
            sys.stderr.flush()

    rows = run_sweep(base, grid, jobs=args.jobs, on_row=progress)
    elapsed = time.perf_counter() - t0
    if not args.quiet:
        sys.stderr.write("\n")
    print(format_table(rows))
    sim_s = float(base["duration_s"]) * total
    print(
        f"{total} runs of {float(base['duration_s']):g} s in {elapsed:.2f} s with {args.jobs} "
        f"job(s) ({sim_s / elapsed:.0f}x real time)"
    )
    if args.out:
        try:
            with open(args.out, "w", encoding="utf-8", newline="") as fp:
                write_table(rows, fp)
        except OSError as exc:
            raise UsageError(f"--out: cannot write {args.out}: {exc.strerror}") from None
        print(f"results written to {args.out}")
    failed = [r for r in rows if r["status"] != "ok"]
    return 1 if failed else 0
