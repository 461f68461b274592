"""``myohand sweep``: a grid of fast trials over controller, object and plant parameters.

    myohand sweep --epsilon 0.002,0.004,0.008 --rho 0.01,0.015,0.02 --stiffness 100,300 \\
        --k-scale 1,1.3 --duration 10 --jobs 2 --out results.csv

The base trial is ``--preset`` (default ``paper-grasp``) or ``--scenario FILE.json``; each
grid point sets ``controller.epsilon``, ``controller.rho``, ``object.stiffness_nmm_per_rad``,
``hand.k_scale`` and ``hand.c_scale``. ``--monte-carlo N --dist NAME=KIND:A:B ...`` draws N
points instead (``controller.trials.study``). Runs in ``--jobs`` processes (or on a Dask
cluster with ``--scheduler tcp://HOST:8786``) with a progress bar on stderr; prints the results
table, or writes it with ``--out`` (CSV, or Parquet for ``.parquet``) instead; then the
study's summary (percentiles, fractions unsettled / unstable, the worst runs). ``--store
NAME`` also keeps it as a study in the trial store. Exit 0 when every run succeeded, 1 when
some did not, 2 for bad input.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

from server.commands import UsageError, load_settings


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


def _dist(text: str) -> tuple[str, dict[str, Any]]:
    """``NAME=KIND:A:B``: ``uniform:LOW:HIGH``, ``loguniform:LOW:HIGH``, ``normal:MEAN:STD``
    (optionally ``normal:MEAN:STD:LOW:HIGH``, clipped)."""
    from controller.trials.sweep import PARAM_FIELDS

    name, _, rest = text.partition("=")
    name = name.strip().replace("-", "_")
    parts = rest.split(":")
    if name not in PARAM_FIELDS or len(parts) < 3:
        raise argparse.ArgumentTypeError(
            f"--dist: expected NAME=KIND:A:B with NAME one of {', '.join(PARAM_FIELDS)}, "
            f"got {text!r}"
        )
    kind = parts[0]
    try:
        nums = [float(v) for v in parts[1:]]
    except ValueError:
        raise argparse.ArgumentTypeError(f"--dist {name}: expected numbers in {text!r}") from None
    if kind in ("uniform", "loguniform") and len(nums) == 2:
        return name, {"kind": kind, "low": nums[0], "high": nums[1]}
    if kind == "normal" and len(nums) in (2, 4):
        spec: dict[str, Any] = {"kind": kind, "mean": nums[0], "std": nums[1]}
        if len(nums) == 4:
            spec.update(low=nums[2], high=nums[3])
        return name, spec
    raise argparse.ArgumentTypeError(
        f"--dist {name}: uniform:LOW:HIGH, loguniform:LOW:HIGH or normal:MEAN:STD[:LOW:HIGH], "
        f"got {rest!r}"
    )


def add_parser(sub: Any) -> None:
    p = sub.add_parser(
        "sweep",
        help="run a grid (or Monte Carlo draws) of fast trials in parallel and tabulate them",
        description="Grid over eps, rho, object stiffness and plant mismatch (k, c scale), or "
        "--monte-carlo N draws from --dist distributions.",
    )
    p.add_argument("--preset", default=None, help="base scenario preset (default paper-grasp)")
    p.add_argument("--scenario", metavar="FILE.json", help="base trial document instead")
    p.add_argument("--epsilon", type=_floats("--epsilon"), help="e.g. 0.002,0.004,0.008")
    p.add_argument("--rho", type=_floats("--rho"), help="e.g. 0.01,0.015,0.02")
    p.add_argument("--stiffness", type=_floats("--stiffness"), help="object N·mm/rad, e.g. 100,300")
    p.add_argument("--k-scale", type=_floats("--k-scale"), help="true spring / model, e.g. 1,1.3")
    p.add_argument("--c-scale", type=_floats("--c-scale"), help="true damping / model, e.g. 1,0.8")
    p.add_argument("--monte-carlo", type=int, metavar="N", help="N random draws instead of a grid")
    p.add_argument(
        "--dist",
        type=_dist,
        action="append",
        metavar="NAME=KIND:A:B",
        help="a Monte Carlo distribution, e.g. epsilon=loguniform:0.002:0.02, "
        "k_scale=normal:1:0.1, stiffness=uniform:100:500 (repeatable)",
    )
    p.add_argument("--seed", type=int, default=0, help="Monte Carlo seed (default 0)")
    p.add_argument("--duration", type=float, help="seconds per trial (default: the base's)")
    p.add_argument("--jobs", type=int, default=2, help="worker processes (default 2)")
    p.add_argument(
        "--scheduler",
        metavar="tcp://HOST:8786",
        default=None,
        help="run on this Dask distributed cluster instead of local processes "
        "(default: $MYOHAND_STUDY_SCHEDULER, else local)",
    )
    p.add_argument("--out", metavar="FILE", help="write the results table (.csv or .parquet)")
    p.add_argument("--worst", type=int, default=5, help="worst runs listed (default 5)")
    p.add_argument(
        "--store",
        metavar="NAME",
        help="also store the study under NAME in the trial store (--data-dir)",
    )
    p.add_argument("--data-dir", default=None, help="trial store for --store (default ./data)")
    p.add_argument("--quiet", action="store_true", help="no progress bar on stderr")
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


def _spec(args: argparse.Namespace, base: dict[str, Any]) -> Any:
    from pydantic import ValidationError

    from controller.sim.scenario import describe_errors
    from controller.trials.study import StudySpec

    grid = {
        name: list(values)
        for name, values in (
            ("epsilon", args.epsilon),
            ("rho", args.rho),
            ("stiffness", args.stiffness),
            ("k_scale", args.k_scale),
            ("c_scale", args.c_scale),
        )
        if values
    }
    if args.monte_carlo is not None:
        if grid:
            raise UsageError(f"--monte-carlo: give --dist, not grid lists ({', '.join(grid)})")
        if args.monte_carlo < 1:
            raise UsageError("--monte-carlo: N must be >= 1")
        if not args.dist:
            raise UsageError("--monte-carlo: give at least one --dist NAME=KIND:A:B")
        body: dict[str, Any] = {
            "kind": "montecarlo",
            "n": args.monte_carlo,
            "seed": args.seed,
            "distributions": dict(args.dist),
        }
    else:
        if args.dist:
            raise UsageError("--dist: only with --monte-carlo N")
        body = {"kind": "grid", "grid": grid}
    if not 0 <= args.worst <= 100:
        raise UsageError("--worst: must be between 0 and 100")
    try:
        return StudySpec.model_validate(
            {**body, "name": args.store or "", "base": base, "worst": args.worst}
        )
    except ValidationError as exc:
        raise UsageError(describe_errors(exc)) from None


def _write(path: str, rows: list[dict[str, Any]]) -> None:
    from controller.trials.sweep import write_parquet, write_table

    try:
        if path.endswith(".parquet"):
            write_parquet(rows, path)
        else:
            with open(path, "w", encoding="utf-8", newline="") as fp:
                write_table(rows, fp)
    except OSError as exc:
        raise UsageError(f"--out: cannot write {path}: {exc.strerror}") from None


def run(args: argparse.Namespace) -> int:
    from controller.trials.study import format_summary, study_points, summarize_rows
    from controller.trials.sweep import format_table, run_points

    if not 1 <= args.jobs <= 64:
        raise UsageError("--jobs: must be between 1 and 64")
    scheduler = args.scheduler or load_settings().study_scheduler
    if scheduler is not None and not scheduler.startswith(("tcp://", "tls://", "inproc://")):
        raise UsageError(f"--scheduler: expected tcp://HOST:PORT, got {scheduler!r}")
    base = _base(args)
    spec = _spec(args, base)
    try:
        points = study_points(spec)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    total = len(points)
    t0 = time.perf_counter()
    bar = None
    if not args.quiet:
        from tqdm import tqdm

        bar = tqdm(total=total, unit="run", file=sys.stderr, dynamic_ncols=True, smoothing=0.1)

    def progress(_row: dict[str, Any]) -> None:
        if bar is not None:
            bar.update(1)

    try:
        rows = run_points(spec.base, points, jobs=args.jobs, scheduler=scheduler, on_row=progress)
    except OSError as exc:  # an unreachable scheduler
        raise UsageError(f"--scheduler: {exc}") from None
    finally:
        if bar is not None:
            bar.close()
    elapsed = time.perf_counter() - t0
    if args.out:
        _write(args.out, rows)
    else:
        print(format_table(rows))
    summary = summarize_rows(rows, base=spec.base, metric=spec.metric, worst=spec.worst)
    print(format_summary(summary))
    where = f"on {scheduler}" if scheduler else f"with {args.jobs} job(s)"
    print(
        f"{total} runs of {float(base['duration_s']):g} s in {elapsed:.2f} s {where} "
        f"({total / elapsed:.0f} runs/s, {float(base['duration_s']) * total / elapsed:.0f}x "
        "real time)"
    )
    if args.out:
        print(f"results written to {args.out}")
    if args.store:
        from controller.trials.store import TrialStore
        from controller.trials.studies import StudyStore

        data_dir = args.data_dir or load_settings().data_dir
        with TrialStore(data_dir, recover=False) as store:
            studies = StudyStore(store)
            sid = studies.create(spec, status="running")
            studies.add_runs(sid, rows)
            studies.update(sid, status="done", ended_at=_now(), summary=summary)
        print(f"study {sid} stored in {data_dir}")
    failed = [r for r in rows if r["status"] != "ok"]
    return 1 if failed else 0


def _now() -> str:
    from controller.trials.store import utc_now

    return utc_now()
