"""``myohand trial run | list | export``: scripted trials, locally or on a running server.

- ``trial run FILE.json [--server URL] [--out CSV] [--data-dir DIR]``: without ``--server``
  the (fast) trial runs in this process and is stored in the data directory; with it, the
  document is posted to ``URL/api/trials`` and followed with a progress bar on stderr (Ctrl-C
  aborts it). Prints the metrics table; ``--out`` downloads the samples CSV.
- ``trial list [--server URL] [--status S] [--name TEXT]``: newest first.
- ``trial export ID [--format csv|json] [--out FILE] [--server URL]``.

The data directory is ``--data-dir``, else ``$MYOHAND_DATA_DIR``, else ``./data``. The CLI
opens it without crash recovery (a server using it owns that). The server's operator token
comes from ``--token`` or ``$MYOHAND_TOKEN``.

Exit codes: 0 the trial finished ``done``; 1 it ended otherwise (failed, aborted,
interrupted) or the server could not be reached; 2 bad input.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from server.commands import UsageError, load_settings

FINAL = ("done", "aborted", "interrupted", "failed")


def add_parser(sub: Any) -> None:
    p = sub.add_parser(
        "trial",
        help="run, list and export scripted trials",
        description="Scripted trials: fast (simulated) or realtime (on a running console).",
    )
    tsub = p.add_subparsers(dest="trial_command", metavar="SUBCOMMAND")
    tsub.required = True

    def common(q: argparse.ArgumentParser) -> None:
        q.add_argument(
            "--server", metavar="URL", help="a running console, e.g. http://127.0.0.1:8000"
        )
        q.add_argument(
            "--data-dir", metavar="DIR", help="local store (default $MYOHAND_DATA_DIR or ./data)"
        )
        q.add_argument(
            "--token", metavar="TOKEN", help="the server's operator token ($MYOHAND_TOKEN)"
        )

    r = tsub.add_parser("run", help="run a trial document and print its metrics")
    r.add_argument(
        "file", metavar="FILE.json", help="trial document (docs/design.md §7, plus pace)"
    )
    r.add_argument("--out", metavar="CSV", help="write the samples here")
    r.add_argument("--timeout", type=float, default=3600.0, help="give up waiting after S seconds")
    common(r)
    r.set_defaults(run=run_trial)

    lst = tsub.add_parser("list", help="list trials, newest first")
    lst.add_argument("--status", help="only this status")
    lst.add_argument("--name", help="only names containing this text")
    lst.add_argument("--limit", type=int, default=50)
    common(lst)
    lst.set_defaults(run=list_trials)

    ex = tsub.add_parser("export", help="write a trial's samples (CSV or JSON)")
    ex.add_argument("id", metavar="ID")
    ex.add_argument("--format", choices=("csv", "json"), default="csv")
    ex.add_argument("--out", metavar="FILE", help="default: standard output")
    common(ex)
    ex.set_defaults(run=export_trial)


# -- helpers ---------------------------------------------------------------------------------


def _data_dir(args: argparse.Namespace) -> Path:
    return Path(args.data_dir) if args.data_dir else Path(load_settings().data_dir)


def _open_store(args: argparse.Namespace, *, must_exist: bool) -> Any:
    from controller.trials.store import DB_FILENAME, TrialStore

    path = _data_dir(args)
    if must_exist and not (path / DB_FILENAME).is_file():
        raise UsageError(f"--data-dir: no trial store in {path} (run a trial first)")
    try:
        return TrialStore(path, recover=False)
    except (OSError, RuntimeError) as exc:
        raise UsageError(f"--data-dir: cannot open the trial store in {path}: {exc}") from None


def _client(args: argparse.Namespace) -> Any:
    import httpx

    headers = {}
    token = args.token or load_settings().token
    if token:
        headers["Authorization"] = f"Bearer {token}"
    base = args.server.rstrip("/")
    if not base.startswith(("http://", "https://")):
        raise UsageError(f"--server: expected http://HOST:PORT, got {args.server!r}")
    return httpx.Client(base_url=base, headers=headers, timeout=30.0)


def _http_error(response: Any) -> str:
    try:
        body = response.json()
    except ValueError:
        return f"HTTP {response.status_code}: {response.text[:200]}"
    if isinstance(body, dict):
        detail = body.get("message") or body.get("detail")
        return f"HTTP {response.status_code}: {detail}"
    return f"HTTP {response.status_code}"


def _load_document(path_text: str) -> dict[str, Any]:
    path = Path(path_text)
    if not path.is_file():
        raise UsageError(f"FILE: no such file: {path_text}")
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as exc:
        raise UsageError(f"{path_text}: not a readable JSON document: {exc}") from None
    if not isinstance(doc, dict):
        raise UsageError(f"{path_text}: a trial document is a JSON object")
    return doc


def _progress(record: dict[str, Any], started: float) -> None:
    pct = float(record.get("progress") or 0.0)
    filled = int(pct / 100 * 30)
    bar = "#" * filled + "." * (30 - filled)
    status = record.get("status", "?")
    elapsed_s = time.monotonic() - started
    sys.stderr.write(f"\r[{bar}] {pct:5.1f}%  {status:<11} {elapsed_s:6.1f} s")
    sys.stderr.flush()


def _print_result(record: dict[str, Any]) -> int:
    from controller.trials.metrics import format_metrics

    print(
        f"trial {record['id']} ({record.get('name') or 'unnamed'}): {record['status']}, "
        f"{record.get('n_samples', 0)} samples"
        + (f" — {record['error']}" if record.get("error") else "")
    )
    if record.get("metrics"):
        print(format_metrics(record["metrics"]))
    return 0 if record["status"] == "done" else 1


def _write_chunks(chunks: Iterator[str], out: str | None) -> None:
    if out is None:
        try:
            for chunk in chunks:
                sys.stdout.write(chunk)
            sys.stdout.flush()
        except BrokenPipeError:
            # A reader such as `head` closed the pipe: not an error of ours.
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return
    try:
        with open(out, "w", encoding="utf-8", newline="") as fp:
            for chunk in chunks:
                fp.write(chunk)
    except OSError as exc:
        raise UsageError(f"--out: cannot write {out}: {exc.strerror}") from None


# -- subcommands -----------------------------------------------------------------------------


def run_trial(args: argparse.Namespace) -> int:
    doc = _load_document(args.file)
    if args.server:
        return _run_remote(args, doc)
    from controller.sim.scenario import describe_errors
    from controller.trials.service import TrialRequestError, run_fast_inline

    store = _open_store(args, must_exist=False)
    try:
        try:
            record = run_fast_inline(store, doc)
        except ValidationError as exc:
            raise UsageError(f"{args.file}: {describe_errors(exc)}") from None
        except TrialRequestError as exc:
            raise UsageError(f"{args.file}: {exc}") from None
        return report_local(store, record, args)
    finally:
        store.close()


def report_local(
    store: Any, record: Any, args: argparse.Namespace, after: Any = None, stored: str = ""
) -> int:
    """Print a locally run trial's result (and ``after(record dict)``), where it is stored,
    and write its samples to ``args.out``; returns the exit code."""
    from controller.trials.service import TrialService

    result = record.as_dict()
    code = _print_result(result)
    if after is not None:
        after(result)
    print(f"stored in {store.path} (id {record.id}{stored})")
    if args.out:
        _write_chunks(TrialService(store, None).samples_csv(record.id), args.out)
        print(f"samples written to {args.out}")
    return code


def _run_remote(args: argparse.Namespace, doc: dict[str, Any]) -> int:
    import httpx

    with _client(args) as client:
        try:
            resp = client.post("/api/trials", json=doc)
        except httpx.HTTPError as exc:
            print(f"myohand trial: cannot reach {args.server}: {exc}", file=sys.stderr)
            return 1
        if resp.status_code == 422:
            raise UsageError(f"{args.file}: {_http_error(resp)}")
        if resp.status_code != 201:
            print(f"myohand trial: {_http_error(resp)}", file=sys.stderr)
            return 1
        return follow_remote(client, args, resp.json(), "trial")


def follow_remote(
    client: Any,
    args: argparse.Namespace,
    record: dict[str, Any],
    command: str,
    after: Any = None,
) -> int:
    """Follow a trial the server accepted until it ends (a progress bar on stderr; Ctrl-C
    aborts it; ``args.timeout``), print its result and ``after(record)`` if given, then write
    its samples to ``args.out``. Returns the exit code (``myohand trial``, ``myohand replay``)."""
    tid = record["id"]
    started = time.monotonic()
    try:
        while record["status"] not in FINAL:
            if time.monotonic() - started > args.timeout:
                print(f"\nmyohand {command}: gave up after {args.timeout:g} s", file=sys.stderr)
                return 1
            _progress(record, started)
            time.sleep(0.25)
            record = client.get(f"/api/trials/{tid}").json()
    except KeyboardInterrupt:
        client.post(f"/api/trials/{tid}/abort")
        sys.stderr.write("\naborted\n")
        return 130
    _progress(record, started)
    sys.stderr.write("\n")
    code = _print_result(record)
    if after is not None:
        after(record)
    if args.out:
        with client.stream("GET", f"/api/trials/{tid}/samples") as stream:
            if stream.status_code != 200:
                print(f"myohand {command}: samples: HTTP {stream.status_code}", file=sys.stderr)
                return 1
            _write_chunks(stream.iter_text(), args.out)
        print(f"samples written to {args.out}")
    return code


def _list_rows(records: list[dict[str, Any]]) -> None:
    header = f"{'id':<12}  {'created_at':<26}  {'status':<11}  {'pace':<8}  {'samples':>8}  name"
    print(header)
    for r in records:
        print(
            f"{r['id']:<12}  {r['created_at'][:26]:<26}  {r['status']:<11}  {r['pace']:<8}  "
            f"{r.get('n_samples', 0):>8}  {r.get('name') or ''}"
            + (f"  (replay of {r['source_id']})" if r.get("source_id") else "")
        )


def list_trials(args: argparse.Namespace) -> int:
    if not 1 <= args.limit <= 1000:
        raise UsageError("--limit: must be between 1 and 1000")
    if args.server:
        params = {"limit": args.limit}
        if args.status:
            params["status"] = args.status
        if args.name:
            params["name"] = args.name
        with _client(args) as client:
            resp = client.get("/api/trials", params=params)
        if resp.status_code == 422:
            raise UsageError(_http_error(resp))
        if resp.status_code != 200:
            print(f"myohand trial list: {_http_error(resp)}", file=sys.stderr)
            return 1
        _list_rows(resp.json()["trials"])
        return 0
    from controller.trials.store import STATUSES

    if args.status and args.status not in STATUSES:
        raise UsageError(f"--status: must be one of {', '.join(STATUSES)}")
    store = _open_store(args, must_exist=True)
    try:
        records = store.list_trials(status=args.status, name=args.name, limit=args.limit)
        _list_rows([r.as_dict() for r in records])
    finally:
        store.close()
    return 0


def export_trial(args: argparse.Namespace) -> int:
    if args.server:
        with _client(args) as client:
            with client.stream(
                "GET", f"/api/trials/{args.id}/samples", params={"format": args.format}
            ) as stream:
                if stream.status_code == 404:
                    raise UsageError(f"ID: no trial {args.id!r} on {args.server}")
                if stream.status_code != 200:
                    print(f"myohand trial export: HTTP {stream.status_code}", file=sys.stderr)
                    return 1
                _write_chunks(stream.iter_text(), args.out)
        return 0
    from controller.trials.service import TrialService
    from controller.trials.store import TrialNotFound

    store = _open_store(args, must_exist=True)
    try:
        service = TrialService(store, None)
        try:
            chunks = (
                service.samples_json(args.id)
                if args.format == "json"
                else service.samples_csv(args.id)
            )
        except TrialNotFound:
            raise UsageError(f"ID: no trial {args.id!r} in {store.path}") from None
        _write_chunks(chunks, args.out)
    finally:
        store.close()
    return 0
