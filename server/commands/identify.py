"""``myohand identify --server URL``: calibrate the hand model on a running console.

Asks the operator to confirm the hand is free (``--yes`` confirms on the command line), starts
the calibration run (``POST /api/model/identify``), follows its progress on stderr (Ctrl-C
cancels it: ``DELETE /api/model/identification``), prints the identified spring, damping and
friction against the model's with the fit's R² and residual, and with ``--apply`` re-designs
the controller for the identified model (``POST /api/model/apply``). ``--json`` prints the
identification's JSON instead of the table.

Exit codes: 0 identified (and applied, with ``--apply``); 1 the run was aborted or failed,
the apply was refused, or the server could not be reached; 2 bad input or not confirmed.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from typing import Any

from server.commands import UsageError
from server.commands import trial as http  # its HTTP client helpers, looked up at call time


def add_parser(sub: Any) -> None:
    p = sub.add_parser(
        "identify",
        help="identify the hand's spring and damping on a running console",
        description="Calibration run on the free hand; prints the identified model.",
    )
    p.add_argument("--server", metavar="URL", required=True, help="e.g. http://127.0.0.1:8000")
    p.add_argument("--token", metavar="TOKEN", help="the server's operator token ($MYOHAND_TOKEN)")
    p.add_argument("--duration", type=float, default=10.0, help="excitation length, s (4..60)")
    p.add_argument("--yes", action="store_true", help="confirm the hand holds no object")
    p.add_argument("--apply", action="store_true", help="re-design for the identified model")
    p.add_argument("--json", action="store_true", help="print the identification as JSON")
    p.set_defaults(run=run)


def _detail(response: Any) -> str:
    try:
        body = response.json()
    except ValueError:
        return http._http_error(response)
    detail = body.get("detail") if isinstance(body, dict) else None
    if isinstance(detail, list) and detail and isinstance(detail[0], dict):
        return f"HTTP {response.status_code}: {detail[0].get('msg')}"
    return http._http_error(response)


def _confirmed(args: argparse.Namespace) -> bool:
    if args.yes:
        return True
    if not sys.stdin.isatty():
        return False
    answer = input("Is the hand free (no object between the fingers)? [y/N] ")
    return answer.strip().lower() in ("y", "yes")


def _table(ident: dict[str, Any]) -> None:
    fit = ident["fit"]
    model = ident["model_at_start"]
    rows = (
        (
            "spring 2kr² (N·mm/rad)",
            model["spring_nmm_per_rad"],
            fit["spring_nmm_per_rad"],
            fit["spring_se"],
        ),
        (
            "damping 2cr² (N·mm·s/rad)",
            model["damping_nmms_per_rad"],
            fit["damping_nmms_per_rad"],
            fit["damping_se"],
        ),
        ("Coulomb friction (N·mm)", 0.0, fit["coulomb_nmm"], fit["coulomb_se"]),
    )
    print(f"{'':28} {'model':>10} {'identified':>11} {'± se':>9}")
    for name, m, v, se in rows:
        print(f"{name:28} {m:10.4f} {v:11.4f} {se:9.4f}")
    print(
        f"spring ratio {fit['spring_ratio']:.4f}, damping ratio {fit['damping_ratio']:.4f}, "
        f"Coulomb {'kept' if fit['coulomb_used'] else 'not needed'}"
    )
    print(
        f"R² {fit['r2']:.6f}, residual RMS {fit['residual_rms_nmm']:.4f} N·mm over "
        f"{fit['n_samples']} samples; excitation {ident['duration_s']:g} s, peak torque "
        f"{ident['excitation'].get('torque_peak_nmm', 0.0):.1f} N·mm"
    )


def run(args: argparse.Namespace) -> int:
    import httpx

    if not 4.0 <= args.duration <= 60.0:
        raise UsageError(f"--duration must be in 4..60 s, got {args.duration:g}")
    if not _confirmed(args):
        raise UsageError("not confirmed that the hand is free (answer y, or pass --yes)")
    with http._client(args) as client:
        try:
            resp = client.post(
                "/api/model/identify", json={"confirm_free": True, "duration_s": args.duration}
            )
        except httpx.HTTPError as exc:
            print(f"myohand identify: cannot reach {args.server}: {exc}", file=sys.stderr)
            return 1
        if resp.status_code != 200:
            print(f"myohand identify: {_detail(resp)}", file=sys.stderr)
            return 1
        ident: dict[str, Any] = resp.json()
        try:
            while ident.get("state") == "running":
                sys.stderr.write(f"\rcalibrating {100 * ident.get('progress', 0.0):5.1f} %")
                sys.stderr.flush()
                time.sleep(0.25)
                ident = client.get("/api/model/identification").json()
        except KeyboardInterrupt:
            client.delete("/api/model/identification")
            sys.stderr.write("\ncancelled\n")
            return 130
        sys.stderr.write("\n")
        if ident.get("state") != "done":
            print(f"myohand identify: {ident.get('state')}: {ident.get('reason')}", file=sys.stderr)
            return 1
        if args.json:
            print(json.dumps(ident))
        else:
            _table(ident)
        if args.apply:
            resp = client.post("/api/model/apply")
            if resp.status_code != 200:
                print(f"myohand identify: apply refused: {_detail(resp)}", file=sys.stderr)
                return 1
            print("applied: the controller is designed for the identified model")
    return 0
