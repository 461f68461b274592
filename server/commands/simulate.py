"""``myohand simulate FILE.json | --preset NAME [--out CSV] [--seed N] [--plot PNG]``.

Runs a scenario's closed loop as fast as it can, writes the samples (docs/design.md §7 columns) and
prints one line per EMG segment: settled target, true reflection, estimate, estimation bias,
ripple, angle, and the angle a sponge/rigid object should settle at.
"""

from __future__ import annotations

import argparse
import logging
import math
import time
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from server.commands import UsageError

logger = logging.getLogger(__name__)


def add_parser(sub: Any) -> None:
    p = sub.add_parser(
        "simulate",
        help="run a scenario (or a preset) in the fast simulator and write the samples",
        description=(
            "Run the closed loop (simulated hand + IMC controller + set point + feedback) "
            "as fast as possible. Give exactly one of FILE or --preset."
        ),
    )
    p.add_argument("file", nargs="?", metavar="FILE.json", help="scenario document (JSON)")
    p.add_argument("--preset", metavar="NAME", help="a named scenario, e.g. paper-grasp")
    p.add_argument("--out", metavar="CSV", help="write the samples here")
    p.add_argument("--seed", type=int, help="override the scenario's seed")
    p.add_argument("--plot", metavar="PNG", help="plot the run (needs matplotlib)")
    p.set_defaults(run=run)


def _load(args: argparse.Namespace) -> Any:
    from controller.sim.presets import PRESETS, preset
    from controller.sim.scenario import describe_errors, load_scenario

    if (args.file is None) == (args.preset is None):
        raise UsageError("give exactly one of FILE.json or --preset NAME")
    if args.preset is not None:
        if args.preset not in PRESETS:
            known = ", ".join(sorted(PRESETS))
            raise UsageError(f"--preset: unknown preset {args.preset!r} (known: {known})")
        scenario = preset(args.preset)
    else:
        path = Path(args.file)
        if not path.is_file():
            raise UsageError(f"FILE: no such file: {args.file}")
        try:
            scenario = load_scenario(path)
        except ValidationError as exc:
            raise UsageError(f"{args.file}: {describe_errors(exc)}") from None
        except ValueError as exc:
            raise UsageError(f"{args.file}: {exc}") from None
    if scenario.hand.kind != "sim":
        raise UsageError("hand.kind: the simulator runs the simulated hand only (use 'sim')")
    if args.seed is not None:
        scenario = scenario.model_copy(update={"seed": args.seed})
    return scenario


def _fmt(value: float, spec: str = "9.2f") -> str:
    return format(value, spec) if math.isfinite(value) else "        -"


def run(args: argparse.Namespace) -> int:
    from controller.sim.samples import SAMPLE_COLUMNS, write_csv
    from controller.sim.simulate import expected_angle_rad, prepare

    scenario = _load(args)
    if args.plot is not None:
        try:
            import matplotlib

            matplotlib.use("Agg")
        except ImportError:
            raise UsageError(
                "--plot needs matplotlib: pip install 'myohand[plot]' (or matplotlib)"
            ) from None
    run_ = prepare(scenario)
    t0 = time.perf_counter()
    result = run_.run()
    elapsed_s = time.perf_counter() - t0
    if args.out is not None:
        try:
            with open(args.out, "w", encoding="utf-8") as fp:
                write_csv(result.columns, fp, names=SAMPLE_COLUMNS)
        except OSError as exc:
            raise UsageError(f"--out: cannot write {args.out}: {exc.strerror}") from None

    name = scenario.name or (args.preset or Path(args.file).stem)
    print(
        f"{name}: {result.n_samples} samples, {scenario.duration_s:g} s at "
        f"{scenario.rate_hz:g} Hz, object {scenario.object.kind}, seed {scenario.seed} "
        f"(simulated in {elapsed_s * 1e3:.1f} ms)"
    )
    header = (
        f"{'t0_s':>6} {'t1_s':>6} {'E':>5} {'alpha':>9} {'xi_true':>9} {'xi_hat':>9} "
        f"{'bias':>9} {'ripple':>9} {'theta':>8} {'expected':>8}"
    )
    print(header + "   (torques N·mm, angles rad; last 20 % of each segment)")
    for seg in result.segments():
        expected = expected_angle_rad(scenario, seg.alpha_nmm)
        print(
            f"{seg.t0_s:6.2f} {seg.t1_s:6.2f} {seg.emg:5.2f} {_fmt(seg.alpha_nmm)} "
            f"{_fmt(seg.xi_true_nmm)} {_fmt(seg.xi_hat_nmm)} {_fmt(seg.bias_nmm, '9.3f')} "
            f"{_fmt(seg.xi_true_ripple_nmm, '9.3f')} {_fmt(seg.theta_rad, '8.4f')} "
            f"{_fmt(expected, '8.4f')}"
        )
    if args.out is not None:
        print(f"samples written to {args.out}")
    if args.plot is not None:
        _plot(result, args.plot)
        print(f"plot written to {args.plot}")
    return 0


def _plot(result: Any, path: str) -> None:
    import matplotlib.pyplot as plt

    c = result.columns
    fig, axes = plt.subplots(3, 1, sharex=True, figsize=(9, 7))
    axes[0].plot(c["t_s"], c["emg"], label="E")
    axes[0].plot(c["t_s"], c["feedback_level"], label="feedback level")
    axes[0].set_ylabel("level")
    axes[1].plot(c["t_s"], c["alpha_nmm"], label="alpha (target)")
    axes[1].plot(c["t_s"], c["xi_true_nmm"], label="xi true")
    axes[1].plot(c["t_s"], c["xi_hat_nmm"], "--", label="xi hat (estimate)")
    axes[1].set_ylabel("torque, N·mm")
    axes[2].plot(c["t_s"], c["theta_rad"], label="theta")
    axes[2].set_ylabel("angle, rad")
    axes[2].set_xlabel("t, s")
    for ax in axes:
        ax.legend(loc="best", fontsize="small")
        ax.grid(True, alpha=0.3)
    fig.suptitle(result.scenario.name or "simulation")
    fig.tight_layout()
    try:
        fig.savefig(path, dpi=110)
    except OSError as exc:
        raise UsageError(f"--plot: cannot write {path}: {exc.strerror}") from None
    finally:
        plt.close(fig)
