"""``myohand replay ID``: a stored trial's recorded EMG through another controller, set point
or plant ("what if"), locally on the store or on a running server.

    myohand replay ID [--epsilon E] [--rho R] [--gain G] [--offset O] [--mode M]
        [--object KIND] [--contact RAD] [--stiffness K] [--object-damping C]
        [--k-scale S] [--c-scale S] [--seed N] [--settle S] [--name TEXT]
        [--out CSV] [--server URL | --data-dir DIR] [--token TOKEN]

Without ``--server`` the replay runs in this process on the store in ``--data-dir`` (else
``$MYOHAND_DATA_DIR``, else ``./data``) and is stored there, linked to its source; with it,
``POST URL/api/trials/ID/replay`` and the replay is followed with a progress bar. Prints the
replay's metrics and the comparison with the source (side by side, ``diff`` = replay -
source); ``--out`` writes the replay's samples as CSV. Exit codes as ``myohand trial``: 0 the
replay ended ``done``, 1 otherwise or an unreachable server, 2 bad input (the flag is named).
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

from pydantic import ValidationError

from server.commands import UsageError
from server.commands.trial import (
    _client,
    _http_error,
    _open_store,
    follow_remote,
    report_local,
)

FLAGS: tuple[tuple[str, str, Any, str], ...] = (
    ("--epsilon", "epsilon", float, "controller epsilon (eq. 5)"),
    ("--rho", "rho", float, "controller rho (eq. 6)"),
    ("--gain", "gain_nmm", float, "set-point gain, N·mm per unit E (eq. 37)"),
    ("--offset", "offset_nmm", float, "set-point offset, N·mm (eq. 37)"),
    ("--mode", "mode", str, "set-point mode: proportional | integrating"),
    ("--object", "object_kind", str, "object kind: none | sponge | rigid"),
    ("--contact", "contact_rad", float, "object contact angle, rad"),
    ("--stiffness", "stiffness_nmm_per_rad", float, "object stiffness, N·mm/rad"),
    ("--object-damping", "object_damping_nmms_per_rad", float, "object damping, N·mm·s/rad"),
    ("--k-scale", "k_scale", float, "true spring / model spring"),
    ("--c-scale", "c_scale", float, "true damping / model damping"),
    ("--seed", "seed", int, "noise seed"),
    ("--settle", "settle_s", float, "pre-roll at the first level before tick 0, s"),
    ("--name", "name", str, "the replay's name"),
)
"""Flag, request field, type, help."""


def add_parser(sub: Any) -> None:
    p = sub.add_parser(
        "replay",
        help="replay a stored trial's EMG through another controller, set point or plant",
        description="Run a stored trial's recorded EMG level trace through the fast simulator "
        "with the given changes; stores a new trial linked to its source and prints both "
        "side by side.",
    )
    p.add_argument("id", metavar="ID", help="the source trial (myohand trial list)")
    for flag, dest, kind, text in FLAGS:
        metavar = flag.lstrip("-").split("-")[0].upper()
        p.add_argument(flag, dest=dest, type=kind, default=None, metavar=metavar, help=text)
    p.add_argument("--out", metavar="CSV", help="write the replay's samples here")
    p.add_argument("--timeout", type=float, default=3600.0, help="give up waiting after S seconds")
    p.add_argument("--server", metavar="URL", help="a running console, e.g. http://127.0.0.1:8000")
    p.add_argument(
        "--data-dir", metavar="DIR", help="local store (default $MYOHAND_DATA_DIR or ./data)"
    )
    p.add_argument("--token", metavar="TOKEN", help="the server's operator token ($MYOHAND_TOKEN)")
    p.set_defaults(run=run)


def _request(args: argparse.Namespace) -> dict[str, Any]:
    """The request body from the flags, validated here so that a bad value names its flag."""
    from controller.trials.replay import ReplayRequest

    body = {dest: getattr(args, dest) for _, dest, _, _ in FLAGS if getattr(args, dest) is not None}
    try:
        ReplayRequest.model_validate(body)
    except ValidationError as exc:
        flag_of = {dest: flag for flag, dest, _, _ in FLAGS}
        parts = []
        for err in exc.errors():
            field = str(err["loc"][0]) if err["loc"] else "body"
            parts.append(f"{flag_of.get(field, field)}: {err['msg']}")
        raise UsageError("; ".join(parts)) from None
    return body


def _print_comparison(record: dict[str, Any]) -> None:
    from controller.trials.replay import format_comparison

    comparison = (record.get("metrics") or {}).get("replay")
    if comparison:
        print()
        print(f"compared with the source trial {comparison.get('source_id')}:")
        print(format_comparison(comparison))
    notes = ((record.get("snapshot") or {}).get("replay") or {}).get("notes") or []
    for note in notes:
        print(f"note: {note}")


def run(args: argparse.Namespace) -> int:
    body = _request(args)
    if args.server:
        return _run_remote(args, body)
    from controller.sim.scenario import describe_errors
    from controller.trials.service import (
        TrialConflict,
        TrialNotFound,
        TrialRequestError,
        run_replay_inline,
    )

    store = _open_store(args, must_exist=True)
    try:
        try:
            record = run_replay_inline(store, args.id, body)
        except TrialNotFound:
            raise UsageError(f"ID: no trial {args.id!r} in {store.path}") from None
        except TrialConflict as exc:
            raise UsageError(f"ID: {exc}") from None
        except ValidationError as exc:
            raise UsageError(describe_errors(exc)) from None
        except TrialRequestError as exc:
            raise UsageError(str(exc)) from None
        return report_local(store, record, args, _print_comparison, f", source {args.id}")
    finally:
        store.close()


def _run_remote(args: argparse.Namespace, body: dict[str, Any]) -> int:
    import httpx

    with _client(args) as client:
        try:
            resp = client.post(f"/api/trials/{args.id}/replay", json=body)
        except httpx.HTTPError as exc:
            print(f"myohand replay: cannot reach {args.server}: {exc}", file=sys.stderr)
            return 1
        if resp.status_code == 404:
            raise UsageError(f"ID: no trial {args.id!r} on {args.server}")
        if resp.status_code in (409, 422):
            raise UsageError(_http_error(resp))
        if resp.status_code != 201:
            print(f"myohand replay: {_http_error(resp)}", file=sys.stderr)
            return 1
        return follow_remote(client, args, resp.json(), "replay", _print_comparison)
