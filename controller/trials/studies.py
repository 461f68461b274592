"""Studies in the trial store: their rows, exports, and running one with progress and cancel.

Tables (schema v4 of :mod:`controller.trials.store`):

- ``studies``: ``id``, ``name``, ``kind`` (``grid`` | ``montecarlo``), ``status`` (``queued`` |
  ``running`` | ``done`` | ``cancelled`` | ``failed`` | ``interrupted``), times, ``spec`` JSON
  (the :class:`~controller.trials.study.StudySpec`), ``n_runs``, ``n_done``, ``summary`` JSON,
  ``error``;
- ``study_runs``: one row per run: the study id, ``run``, the five parameters, ``status``, the
  summary metrics, ``elapsed_s``.

:func:`run_study` runs a stored study through :func:`~controller.trials.sweep.run_points` (a
local process pool or a Dask cluster), writes its rows as they finish (one transaction per
second at most), reports progress to a callback and stops at a ``cancel`` event, keeping the
finished runs. Exports: :meth:`StudyStore.write_csv` and :meth:`StudyStore.write_parquet`
(pyarrow; ``pandas.read_parquet`` reads it).
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

from controller.jsonsafe import json_safe
from controller.trials.store import TrialStore, new_trial_id, utc_now
from controller.trials.study import StudySpec, study_points, summarize_rows
from controller.trials.sweep import (
    PARAM_FIELDS,
    SUMMARY_FIELDS,
    Cancelled,
    run_points,
)

STUDY_STATUSES = ("queued", "running", "done", "cancelled", "failed", "interrupted")
RUN_COLUMNS: tuple[str, ...] = ("run", *PARAM_FIELDS, "status", *SUMMARY_FIELDS, "elapsed_s")
FLUSH_S = 1.0


class StudyNotFound(KeyError):
    """No study with that id."""


@dataclass(frozen=True)
class StudyRecord:
    """One row of ``studies``, JSON decoded."""

    id: str
    name: str
    kind: str
    status: str
    created_at: str
    started_at: str | None
    ended_at: str | None
    spec: dict[str, Any]
    n_runs: int
    n_done: int
    summary: dict[str, Any] | None
    error: str | None

    def as_dict(self, *, spec: bool = True) -> dict[str, Any]:
        out = {k: getattr(self, k) for k in self.__dataclass_fields__}
        if not spec:
            out.pop("spec")
        return out


_FIELDS = (
    "id, name, kind, status, created_at, started_at, ended_at, spec, n_runs, n_done, summary, error"
)


def _record(row: Sequence[Any]) -> StudyRecord:
    values = list(row)
    values[7] = json.loads(values[7])
    values[10] = None if values[10] is None else json.loads(values[10])
    return StudyRecord(*values)


class StudyStore:
    """The study tables of a :class:`TrialStore` (thread-safe as the store is)."""

    def __init__(self, store: TrialStore) -> None:
        self.store = store

    def create(self, spec: StudySpec, *, status: str = "queued") -> str:
        sid = new_trial_id()
        self.store.connection().execute(
            f"INSERT INTO studies ({_FIELDS}) "
            "VALUES (?, ?, ?, ?, ?, NULL, NULL, ?, ?, 0, NULL, NULL)",
            (
                sid,
                spec.name,
                spec.kind,
                status,
                utc_now(),
                json.dumps(json_safe(spec.model_dump()), allow_nan=False, sort_keys=True),
                spec.n_runs,
            ),
        )
        return sid

    def get(self, study_id: str) -> StudyRecord:
        row = (
            self.store.connection()
            .execute(f"SELECT {_FIELDS} FROM studies WHERE id = ?", (study_id,))
            .fetchone()
        )
        if row is None:
            raise StudyNotFound(study_id)
        return _record(row)

    def list_studies(self, *, limit: int = 100, offset: int = 0) -> list[StudyRecord]:
        rows = (
            self.store.connection()
            .execute(
                f"SELECT {_FIELDS} FROM studies "
                "ORDER BY created_at DESC, rowid DESC LIMIT ? OFFSET ?",
                (limit, offset),
            )
            .fetchall()
        )
        return [_record(r) for r in rows]

    def update(self, study_id: str, **fields: Any) -> None:
        allowed = {"status", "started_at", "ended_at", "n_done", "summary", "error"}
        if set(fields) - allowed:
            raise ValueError(f"cannot update study field(s) {sorted(set(fields) - allowed)}")
        if "status" in fields and fields["status"] not in STUDY_STATUSES:
            raise ValueError(f"status must be one of {STUDY_STATUSES}")
        values = [
            json.dumps(json_safe(v), allow_nan=False, sort_keys=True) if k == "summary" else v
            for k, v in fields.items()
        ]
        sets = ", ".join(f"{k} = ?" for k in fields)
        cur = self.store.connection().execute(
            f"UPDATE studies SET {sets} WHERE id = ?", (*values, study_id)
        )
        if cur.rowcount == 0:
            raise StudyNotFound(study_id)

    def add_runs(self, study_id: str, rows: Sequence[Mapping[str, Any]]) -> None:
        """Insert finished runs (one transaction) and advance ``n_done``."""
        if not rows:
            return
        conn = self.store.connection()
        cols = ", ".join(RUN_COLUMNS)
        marks = ", ".join("?" for _ in range(len(RUN_COLUMNS) + 1))
        conn.execute("BEGIN IMMEDIATE")
        try:
            conn.executemany(
                f"INSERT OR REPLACE INTO study_runs (study_id, {cols}) VALUES ({marks})",
                [(study_id, *(json_safe(r.get(c)) for c in RUN_COLUMNS)) for r in rows],
            )
            conn.execute(
                "UPDATE studies SET n_done = (SELECT COUNT(*) FROM study_runs WHERE study_id = ?) "
                "WHERE id = ?",
                (study_id, study_id),
            )
            conn.execute("COMMIT")
        except BaseException:
            conn.execute("ROLLBACK")
            raise

    def runs(self, study_id: str) -> list[dict[str, Any]]:
        """Every stored run, in run order (``unsettled_segments`` as an int)."""
        self.get(study_id)
        cur = self.store.connection().execute(
            f"SELECT {', '.join(RUN_COLUMNS)} FROM study_runs WHERE study_id = ? ORDER BY run",
            (study_id,),
        )
        out = []
        for row in cur:
            r = dict(zip(RUN_COLUMNS, row, strict=True))
            if r["unsettled_segments"] is not None:
                r["unsettled_segments"] = int(r["unsettled_segments"])
            out.append(r)
        return out

    def delete(self, study_id: str) -> None:
        conn = self.store.connection()
        self.get(study_id)
        conn.execute("DELETE FROM study_runs WHERE study_id = ?", (study_id,))
        conn.execute("DELETE FROM studies WHERE id = ?", (study_id,))

    def recover(self) -> list[str]:
        """Mark studies left ``queued`` or ``running`` by a previous process ``interrupted``."""
        conn = self.store.connection()
        ids = [
            r[0]
            for r in conn.execute(
                "SELECT id FROM studies WHERE status IN ('queued', 'running')"
            ).fetchall()
        ]
        if ids:
            conn.execute(
                "UPDATE studies SET status = 'interrupted', ended_at = COALESCE(ended_at, ?) "
                "WHERE status IN ('queued', 'running')",
                (utc_now(),),
            )
        return ids

    # -- exports --------------------------------------------------------------------------

    def write_csv(self, study_id: str, fp: TextIO) -> None:
        """The runs as CSV (the ``myohand sweep --out`` columns)."""
        from controller.trials.sweep import write_table

        write_table(self.runs(study_id), fp)

    def csv_chunks(self, study_id: str) -> Iterator[str]:
        """The CSV export in chunks (for a streamed HTTP answer)."""
        import io

        buf = io.StringIO()
        self.write_csv(study_id, buf)
        text = buf.getvalue()
        for k in range(0, len(text), 1 << 16):
            yield text[k : k + (1 << 16)]

    def parquet_bytes(self, study_id: str) -> bytes:
        """The runs as one Parquet file (pyarrow; columns typed, missing values null)."""
        import io

        from controller.trials.sweep import write_parquet

        buf = io.BytesIO()
        write_parquet(self.runs(study_id), buf)
        return buf.getvalue()

    def write_parquet(self, study_id: str, path: str | Path) -> None:
        Path(path).write_bytes(self.parquet_bytes(study_id))


Progress = Callable[[dict[str, Any]], None]


def progress_frame(
    study_id: str, status: str, done: int, total: int, elapsed_s: float
) -> dict[str, Any]:
    """A progress message: runs done, runs/s and the ETA (``None`` until a run finished)."""
    rate = done / elapsed_s if elapsed_s > 0 and done else None
    eta = (total - done) / rate if rate else None
    return {
        "type": "study",
        "id": study_id,
        "status": status,
        "done": done,
        "total": total,
        "runs_per_s": rate,
        "eta_s": eta,
        "elapsed_s": elapsed_s,
    }


def run_study(
    studies: StudyStore,
    study_id: str,
    *,
    jobs: int = 2,
    scheduler: str | None = None,
    on_progress: Progress | None = None,
    progress_every_s: float = 0.5,
    cancel: threading.Event | None = None,
    inline: bool = True,
) -> StudyRecord:
    """Run a stored (``queued``) study to its end; returns the final record.

    Rows are stored as they come; the summary (:func:`summarize_rows`) is stored at the end,
    also for a cancelled study (over the runs that finished)."""
    record = studies.get(study_id)
    spec = StudySpec.model_validate(record.spec)
    points = study_points(spec)
    total = len(points)
    t0 = time.perf_counter()
    studies.update(study_id, status="running", started_at=utc_now())
    pending: list[dict[str, Any]] = []
    done = 0
    last_flush = last_progress = time.monotonic()
    lock = threading.Lock()

    def report(status: str) -> None:
        if on_progress is not None:
            on_progress(progress_frame(study_id, status, done, total, time.perf_counter() - t0))

    def on_row(row: dict[str, Any]) -> None:
        nonlocal done, last_flush, last_progress
        with lock:
            pending.append(row)
            done += 1
            now = time.monotonic()
            if now - last_flush >= FLUSH_S:
                studies.add_runs(study_id, pending)
                pending.clear()
                last_flush = now
            if now - last_progress >= progress_every_s:
                last_progress = now
                report("running")

    report("running")
    status, error = "done", None
    try:
        rows = run_points(
            spec.base,
            points,
            jobs=jobs,
            scheduler=scheduler,
            on_row=on_row,
            cancel=cancel,
            inline=inline,
        )
    except Cancelled as exc:
        rows, status = exc.rows, "cancelled"
    except Exception as exc:
        rows, status, error = [], "failed", f"{type(exc).__name__}: {exc}"
    with lock:
        studies.add_runs(study_id, pending)
        pending.clear()
    if status != "failed":
        summary = summarize_rows(rows, base=spec.base, metric=spec.metric, worst=spec.worst)
    else:
        summary = None
    studies.update(study_id, status=status, ended_at=utc_now(), summary=summary, error=error)
    report(status)
    return studies.get(study_id)
