"""``myohand emulate``: the simulated hand behind the serial protocol, on a pseudo-terminal.

Prints the device path (``/dev/pts/N``) as the first line of standard output, then runs the
emulated firmware at the tick rate until SIGINT or SIGTERM (exit code 0).

With ``--firmware ELF`` the firmware is not emulated but *run*: the reference firmware's ELF
on simavr's ATmega328P (:mod:`firmware.sim.board`), the same plant and object on its pins,
locked to the wall clock.
"""

from __future__ import annotations

import argparse
import logging
import signal
import sys
import threading
from pathlib import Path
from types import FrameType
from typing import Any

from controller.plant.contact import CONTACT_KINDS
from server.commands import UsageError

log = logging.getLogger(__name__)


def add_parser(sub: Any) -> None:
    """Register ``emulate`` on the ``myohand`` subparsers."""
    parser = sub.add_parser(
        "emulate",
        help="run the simulated hand behind the serial protocol (pty or serial device)",
        description=(
            "Emulate the hand's firmware: the simulated plant behind the serial protocol "
            "(docs/serial-protocol.md). With --pty, prints the pseudo-terminal's path first."
        ),
    )
    where = parser.add_mutually_exclusive_group(required=True)
    where.add_argument("--pty", action="store_true", help="open a new pseudo-terminal")
    where.add_argument("--port", metavar="DEVICE", help="serve an existing serial device")
    parser.add_argument(
        "--link",
        metavar="PATH",
        help="symlink re-pointed at the pty (hosts open it to survive a reopen)",
    )
    parser.add_argument("--baudrate", type=int, default=1_000_000, help="baud rate of --port")
    parser.add_argument(
        "--object",
        choices=CONTACT_KINDS,
        default="sponge",
        help="object between the fingers (default sponge)",
    )
    parser.add_argument("--contact-rad", type=float, default=None, help="contact angle, rad")
    parser.add_argument("--stiffness", type=float, default=None, help="object stiffness, N·mm/rad")
    parser.add_argument("--rate-hz", type=int, default=1000, help="tick rate, Hz (1000)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the encoder noise")
    parser.add_argument(
        "--firmware",
        metavar="ELF",
        help="run this firmware ELF (firmware/myohand.elf) on the simulated board (simavr) "
        "instead of the Python emulator; --pty only",
    )
    parser.add_argument(
        "--slice-us",
        type=int,
        default=250,
        help="with --firmware: simulated time between plant steps and pty exchanges, us (250)",
    )
    parser.add_argument("-v", "--verbose", action="store_true", help="log at INFO level")
    parser.set_defaults(run=run)


def _plant_params(args: argparse.Namespace) -> Any:
    from controller.plant import ContactParams, TruePlantParams

    contact_fields: dict[str, Any] = {"kind": args.object}
    if args.contact_rad is not None:
        contact_fields["contact_rad"] = args.contact_rad
    if args.stiffness is not None:
        contact_fields["stiffness_nmm_per_rad"] = args.stiffness
    try:
        return TruePlantParams(contact=ContactParams(**contact_fields))
    except ValueError as exc:
        raise UsageError(str(exc)) from exc


def _build_board(args: argparse.Namespace) -> Any:
    if not Path(args.firmware).is_file():  # before the imports: numba's take seconds
        raise UsageError(
            f"--firmware: {args.firmware} is missing: build it with `make -C firmware avr`"
        )
    from firmware.sim import BoardError, SimulatedBoard

    if args.port is not None:
        raise UsageError("--firmware works with --pty only")
    if args.rate_hz != 1000:
        raise UsageError("--rate-hz: the firmware's tick is 1000 Hz (fixed in main_avr.c)")
    params = _plant_params(args)
    try:
        return SimulatedBoard(
            args.firmware, params, slice_us=args.slice_us, link_path=args.link, seed=args.seed
        )
    except ValueError as exc:
        raise UsageError(str(exc)) from exc
    except BoardError as exc:
        raise UsageError(f"--firmware: {exc}") from exc


def _build(args: argparse.Namespace) -> Any:
    from controller.devices.serial import Emulator, EmulatorSettings
    from controller.devices.simulated import SimulatedHand

    if args.link is not None and args.port is not None:
        raise UsageError("--link works with --pty only")
    if args.firmware is not None:
        return _build_board(args)
    params = _plant_params(args)
    try:
        settings = EmulatorSettings(
            tick_rate_hz=args.rate_hz, torque_limit_nmm=params.torque_limit_nmm
        )
        hand = SimulatedHand(params, dt_s=1.0 / settings.tick_rate_hz, seed=args.seed)
    except ValueError as exc:
        raise UsageError(str(exc)) from exc
    return Emulator(
        hand,
        settings=settings,
        port=args.port,
        baudrate=args.baudrate,
        link_path=args.link,
    )


def run(args: argparse.Namespace) -> int:
    """Open the port, print its path, run until SIGINT/SIGTERM."""
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    emulator = _build(args)
    try:
        path = emulator.open_port()
    except (OSError, ValueError) as exc:
        print(f"myohand emulate: error: cannot open the port: {exc}", file=sys.stderr)
        return 1
    stop = threading.Event()

    def _on_signal(signum: int, frame: FrameType | None) -> None:
        stop.set()

    previous = {sig: signal.signal(sig, _on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        print(emulator.device_path, flush=True)
        if args.link is not None:
            print(f"link {path} -> {emulator.device_path}", file=sys.stderr, flush=True)
        emulator.run(stop)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
        stats = emulator.stats()
        emulator.stop()
        if args.firmware is not None:
            message = (
                "board stopped: {board_time_s:.3f} s of board time in {slices:.0f} slices, "
                "lag behind the wall clock mean {lag_mean_ms:.2f} ms (max {lag_max_ms:.2f}), "
                "{slips:.0f} slips ({slipped_ms:.1f} ms), {resets:.0f} watchdog resets"
            ).format(
                lag_mean_ms=1e3 * stats["lag_mean_s"],
                lag_max_ms=1e3 * stats["lag_max_s"],
                slipped_ms=1e3 * stats["slipped_s"],
                **stats,
            )
        else:
            message = (
                "emulator stopped: {ticks} ticks, {overruns} overruns, {frames_rx} frames in, "
                "{frames_tx} out, tick lateness mean {late_mean_us:.0f} us "
                "(std {late_std_us:.0f}, max {late_max_us:.0f})"
            ).format(**stats)
        print(message, file=sys.stderr)
    return 0
