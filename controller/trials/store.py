"""The durable trial store: one SQLite file (stdlib ``sqlite3``, WAL mode) in a data directory.

Layout (``<data_dir>/trials.sqlite3``; schema version in ``PRAGMA user_version``):

- ``trials``: one row per trial — ``id``, ``name``, ``kind`` (``scripted`` | ``recording``),
  ``status`` (``queued`` | ``running`` | ``done`` | ``aborted`` | ``interrupted`` | ``failed``),
  ``pace`` (``fast`` | ``realtime``), ISO-8601 UTC ``created_at`` / ``started_at`` /
  ``ended_at``, ``protocol`` / ``snapshot`` / ``metrics`` as JSON text, ``progress`` (percent)
  and ``error``; ``source_id`` (v5): the trial a replay re-ran (``controller.trials.replay``),
  NULL for every other trial.
- ``samples``: ``(trial_id, seq)`` primary key (``WITHOUT ROWID``: the rows are clustered by
  trial and sequence, so a trial's samples are one range scan) and one ``REAL`` column per
  sample column of docs/design.md §7. NaN is stored as NULL (SQLite does that itself) and read back
  as NaN.
- ``markers``: ``(trial_id, t_s, seq, label)``; ``events``: ``(trial_id, t_s, kind, cause)``
  with ``cause`` JSON.

Durability: WAL with ``synchronous=NORMAL`` on the sample writer's connection — a committed
transaction is in the WAL before ``COMMIT`` returns, so a process crash (SIGKILL) loses
nothing committed; only an OS crash or power cut can lose the last commits, and at one commit
per flush interval that costs no more than the ~1 s the issue allows. The metadata
connections (trial creation and status changes: a few writes per trial) use
``synchronous=FULL`` so a trial's lifecycle survives a power cut as well; an fsync per status
change costs milliseconds and happens a handful of times per trial.

Threads: one connection per thread (``sqlite3`` connections must not be shared across threads
without care); the :class:`~controller.trials.writer.SampleWriter` thread owns its own
connection for samples. Every connection waits up to ``busy_timeout_ms`` for the write lock,
so writers in several threads (or a worker process) serialise instead of failing.
"""

from __future__ import annotations

import json
import logging
import sqlite3
import threading
import uuid
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from controller.columns import SAMPLE_COLUMNS
from controller.jsonsafe import json_safe

log = logging.getLogger(__name__)

DB_FILENAME = "trials.sqlite3"

STORED_COLUMNS: tuple[str, ...] = SAMPLE_COLUMNS
"""Sample columns of the ``samples`` table: the live sample columns, which schema version 1
stores. Changing :data:`controller.columns.SAMPLE_COLUMNS` changes the table: it needs a
new schema version and a migration."""

STATUSES = ("queued", "running", "done", "aborted", "interrupted", "failed")
FINAL_STATUSES = frozenset({"done", "aborted", "interrupted", "failed"})
PACES = ("fast", "realtime")
KINDS = ("scripted", "recording")


class TrialNotFound(KeyError):
    """No trial with this id."""


class TrialStateError(RuntimeError):
    """The trial is in a state that does not allow the operation (e.g. deleting a running one)."""


def utc_now() -> str:
    """Current UTC time as ISO-8601 with microseconds (sorts as text)."""
    return datetime.now(UTC).isoformat(timespec="microseconds")


def new_trial_id() -> str:
    """A short random id: 12 hex digits of a UUID4 (collisions are refused by the primary key)."""
    return uuid.uuid4().hex[:12]


# ---------------------------------------------------------------------------------------------
# Migrations: an ordered list; migration i (1-based) brings the schema from version i-1 to i.


def _migrate_v1(conn: sqlite3.Connection) -> None:
    """Initial schema: trials, samples, markers, events."""
    sample_cols = ", ".join(f"{name} REAL" for name in STORED_COLUMNS)
    # Statement by statement: executescript() would COMMIT the migration's transaction.
    script = f"""
        CREATE TABLE trials (
            id TEXT PRIMARY KEY,
            name TEXT,
            status TEXT NOT NULL,
            pace TEXT NOT NULL,
            created_at TEXT NOT NULL,
            started_at TEXT,
            ended_at TEXT,
            protocol TEXT NOT NULL,
            snapshot TEXT,
            metrics TEXT,
            progress REAL NOT NULL DEFAULT 0,
            error TEXT
        );
        CREATE TABLE samples (
            trial_id TEXT NOT NULL,
            seq INTEGER NOT NULL,
            {sample_cols},
            PRIMARY KEY (trial_id, seq)
        ) WITHOUT ROWID;
        CREATE TABLE markers (
            trial_id TEXT NOT NULL,
            t_s REAL NOT NULL,
            seq INTEGER,
            label TEXT NOT NULL
        );
        CREATE INDEX markers_trial ON markers (trial_id, t_s);
        CREATE TABLE events (
            trial_id TEXT NOT NULL,
            t_s REAL NOT NULL,
            kind TEXT NOT NULL,
            cause TEXT
        );
        CREATE INDEX events_trial ON events (trial_id, t_s)
        """
    for statement in script.split(";"):
        conn.execute(statement)


def _migrate_v2(conn: sqlite3.Connection) -> None:
    """Live recordings: ``trials.kind`` (``scripted`` | ``recording``), list ordering index."""
    conn.execute("ALTER TABLE trials ADD COLUMN kind TEXT NOT NULL DEFAULT 'scripted'")
    conn.execute("CREATE INDEX trials_created ON trials (created_at)")


def _migrate_v3(conn: sqlite3.Connection) -> None:
    """``trials.n_samples``: the sample count of a finished trial, so listing many long trials
    does not count millions of rows each time (running trials are still counted live)."""
    conn.execute("ALTER TABLE trials ADD COLUMN n_samples INTEGER")
    conn.execute(
        "UPDATE trials SET n_samples = (SELECT COUNT(*) FROM samples WHERE trial_id = trials.id) "
        "WHERE status IN ('done', 'aborted', 'interrupted', 'failed')"
    )


def _migrate_v4(conn: sqlite3.Connection) -> None:
    """Studies (``controller.trials.studies``): one row per study, one per run with its
    parameters, status and summary metrics."""
    from controller.trials.sweep import PARAM_FIELDS, SUMMARY_FIELDS

    params = ", ".join(f"{name} REAL" for name in PARAM_FIELDS)
    metrics = ", ".join(f"{name} REAL" for name in SUMMARY_FIELDS)
    conn.execute(
        """CREATE TABLE studies (
            id TEXT PRIMARY KEY,
            name TEXT,
            kind TEXT NOT NULL,
            status TEXT NOT NULL,
            created_at TEXT NOT NULL,
            started_at TEXT,
            ended_at TEXT,
            spec TEXT NOT NULL,
            n_runs INTEGER NOT NULL,
            n_done INTEGER NOT NULL DEFAULT 0,
            summary TEXT,
            error TEXT
        )"""
    )
    conn.execute("CREATE INDEX studies_created ON studies (created_at)")
    conn.execute(
        f"""CREATE TABLE study_runs (
            study_id TEXT NOT NULL REFERENCES studies (id) ON DELETE CASCADE,
            run INTEGER NOT NULL,
            {params},
            status TEXT NOT NULL,
            {metrics},
            elapsed_s REAL,
            PRIMARY KEY (study_id, run)
        ) WITHOUT ROWID"""
    )


def _migrate_v5(conn: sqlite3.Connection) -> None:
    """Replays (``controller.trials.replay``): ``trials.source_id``, the trial a replay re-ran
    through another controller, set point or plant (NULL for every trial before, and for
    every trial that is not a replay), indexed to list a trial's replays."""
    conn.execute("ALTER TABLE trials ADD COLUMN source_id TEXT")
    conn.execute("CREATE INDEX trials_source ON trials (source_id)")


MIGRATIONS: tuple[Callable[[sqlite3.Connection], None], ...] = (
    _migrate_v1,
    _migrate_v2,
    _migrate_v3,
    _migrate_v4,
    _migrate_v5,
)
SCHEMA_VERSION = len(MIGRATIONS)


def schema_version(conn: sqlite3.Connection) -> int:
    """The schema version recorded in ``PRAGMA user_version`` (0 for an empty file)."""
    return int(conn.execute("PRAGMA user_version").fetchone()[0])


def migrate(conn: sqlite3.Connection, target: int = SCHEMA_VERSION) -> int:
    """Apply the pending migrations up to ``target``, each in its own transaction.

    Returns the new version. A file newer than this code is refused (``RuntimeError``):
    opening it could corrupt data written by a newer version.
    """
    current = schema_version(conn)
    if current > SCHEMA_VERSION:
        raise RuntimeError(
            f"trial store schema version {current} is newer than this software "
            f"({SCHEMA_VERSION}); upgrade myohand"
        )
    if not 0 <= target <= SCHEMA_VERSION:
        raise ValueError(f"target must be between 0 and {SCHEMA_VERSION}, got {target}")
    for version in range(current + 1, target + 1):
        # BEGIN IMMEDIATE takes the write lock first, so two processes opening a fresh store
        # at once cannot both run the same migration.
        conn.execute("BEGIN IMMEDIATE")
        try:
            if schema_version(conn) >= version:
                conn.execute("ROLLBACK")
                continue
            MIGRATIONS[version - 1](conn)
            conn.execute(f"PRAGMA user_version = {version}")
            conn.execute("COMMIT")
        except BaseException:
            conn.execute("ROLLBACK")
            raise
        log.info("trial store migrated to schema version %d", version)
    return schema_version(conn)


READ_BLOCK_ROWS = 2048
"""Rows :meth:`TrialStore.read_samples` converts at a time (bounds its Python objects)."""

METADATA_CACHE_KIB = 64
"""Page cache of each thread's metadata connection, KiB (SQLite's default is 2000). These
connections read small rows (trial records, events, and sample blocks that the OS's page
cache serves anyway); with the default, each of a server's request threads would grow its
cache with the file (docs/RELIABILITY.md has the soak figures)."""


def connect(
    path: Path, *, synchronous: str = "NORMAL", busy_timeout_ms: int = 10_000
) -> sqlite3.Connection:
    """Open a connection in autocommit mode (we issue BEGIN/COMMIT ourselves), WAL journal."""
    conn = sqlite3.connect(
        path, timeout=busy_timeout_ms / 1000.0, isolation_level=None, check_same_thread=False
    )
    conn.execute(f"PRAGMA busy_timeout = {int(busy_timeout_ms)}")
    conn.execute("PRAGMA journal_mode = WAL")
    conn.execute(f"PRAGMA synchronous = {synchronous}")
    conn.execute("PRAGMA foreign_keys = ON")
    return conn


# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class TrialRecord:
    """One row of ``trials``, with JSON fields decoded."""

    id: str
    name: str | None
    kind: str
    status: str
    pace: str
    created_at: str
    started_at: str | None
    ended_at: str | None
    protocol: dict[str, Any]
    snapshot: dict[str, Any] | None
    metrics: dict[str, Any] | None
    progress: float
    error: str | None
    n_samples: int = 0
    source_id: str | None = None
    """The trial this one replayed (``None``: not a replay)."""

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready dict (the ``GET /api/trials/{id}`` body)."""
        return {
            "id": self.id,
            "name": self.name,
            "kind": self.kind,
            "status": self.status,
            "pace": self.pace,
            "created_at": self.created_at,
            "started_at": self.started_at,
            "ended_at": self.ended_at,
            "progress": self.progress,
            "error": self.error,
            "n_samples": self.n_samples,
            "source_id": self.source_id,
            "protocol": self.protocol,
            "snapshot": self.snapshot,
            "metrics": self.metrics,
        }


_TRIAL_FIELDS = (
    "id, name, kind, status, pace, created_at, started_at, ended_at, protocol, snapshot, "
    "metrics, progress, error, n_samples, source_id"
)
_COUNT_SQL = "(SELECT COUNT(*) FROM samples WHERE samples.trial_id = trials.id)"


def _loads(text: str | None) -> Any:
    return None if text is None else json.loads(text)


def _dumps(value: Any) -> str | None:
    # allow_nan=False: NaN is not JSON; callers pass None for "not available".
    return None if value is None else json.dumps(value, allow_nan=False, sort_keys=True)


class TrialStore:
    """The trial database in ``data_dir`` (created if missing).

    Parameters
    ----------
    data_dir : str or Path
        Directory holding ``trials.sqlite3`` and its WAL files.
    recover : bool
        On open, mark every trial left ``queued`` or ``running`` by a previous process as
        ``interrupted`` (crash recovery). A worker process opening the store of a live
        server must pass ``False``.

    Methods are thread-safe: each thread uses its own connection, closed once that thread
    has ended (servers run requests on pools whose threads come and go; their connections
    and page caches must not pile up).
    """

    def __init__(self, data_dir: str | Path, *, recover: bool = True) -> None:
        self.data_dir = Path(data_dir)
        self.data_dir.mkdir(parents=True, exist_ok=True)
        self.path = self.data_dir / DB_FILENAME
        self._local = threading.local()
        self._connections: list[tuple[threading.Thread, sqlite3.Connection]] = []
        self._lock = threading.Lock()
        self._closed = False
        migrate(self._conn())
        self.recovered: list[str] = self._recover() if recover else []

    # -- connections ----------------------------------------------------------------------

    def _conn(self) -> sqlite3.Connection:
        """This thread's metadata connection (``synchronous=FULL``)."""
        if self._closed:
            raise RuntimeError("trial store is closed")
        conn: sqlite3.Connection | None = getattr(self._local, "conn", None)
        if conn is None:
            conn = connect(self.path, synchronous="FULL")
            conn.execute(f"PRAGMA cache_size = -{METADATA_CACHE_KIB}")
            self._local.conn = conn
            with self._lock:
                ended = [c for thread, c in self._connections if not thread.is_alive()]
                self._connections = [
                    (thread, c) for thread, c in self._connections if thread.is_alive()
                ]
                self._connections.append((threading.current_thread(), conn))
            for old in ended:  # their threads are gone: nothing can be using them
                try:
                    old.close()
                except sqlite3.Error:
                    log.exception("closing an ended thread's trial store connection failed")
        return conn

    def connection(self) -> sqlite3.Connection:
        """This thread's metadata connection, for the study tables
        (:class:`~controller.trials.studies.StudyStore`)."""
        return self._conn()

    @property
    def open_connections(self) -> int:
        """Metadata connections open now (one per live thread that used the store)."""
        with self._lock:
            return len(self._connections)

    def open_sample_connection(self) -> sqlite3.Connection:
        """A new ``synchronous=NORMAL`` connection for bulk sample writes (caller closes it)."""
        return connect(self.path, synchronous="NORMAL")

    def close(self) -> None:
        """Close every connection this store opened (idempotent)."""
        with self._lock:
            conns = [c for _, c in self._connections]
            self._connections = []
            self._closed = True
        for conn in conns:
            try:
                conn.close()
            except sqlite3.Error:
                log.exception("closing a trial store connection failed")
        self._local = threading.local()

    def __enter__(self) -> TrialStore:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def integrity_check(self) -> str:
        """``PRAGMA integrity_check``: ``"ok"`` for a sound file, else the first problems."""
        rows = self._conn().execute("PRAGMA integrity_check").fetchall()
        return "\n".join(str(r[0]) for r in rows)

    @property
    def schema_version(self) -> int:
        return schema_version(self._conn())

    def _recover(self) -> list[str]:
        conn = self._conn()
        ids = [
            r[0]
            for r in conn.execute(
                "SELECT id FROM trials WHERE status IN ('queued', 'running')"
            ).fetchall()
        ]
        if ids:
            conn.execute(
                "UPDATE trials SET status = 'interrupted', ended_at = COALESCE(ended_at, ?), "
                "error = COALESCE(error, 'the server stopped while the trial was running'), "
                f"n_samples = {_COUNT_SQL} WHERE status IN ('queued', 'running')",
                (utc_now(),),
            )
            log.warning("marked %d trial(s) interrupted after an unclean stop: %s", len(ids), ids)
        return ids

    # -- trials ----------------------------------------------------------------------------

    def create_trial(
        self,
        protocol: Mapping[str, Any],
        *,
        pace: str,
        name: str | None = None,
        kind: str = "scripted",
        status: str = "queued",
        snapshot: Mapping[str, Any] | None = None,
        trial_id: str | None = None,
        source_id: str | None = None,
    ) -> str:
        """Insert a trial and return its id (``source_id``: the trial a replay re-runs)."""
        if pace not in PACES:
            raise ValueError(f"pace must be one of {PACES}, got {pace!r}")
        if kind not in KINDS:
            raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
        if status not in STATUSES:
            raise ValueError(f"status must be one of {STATUSES}, got {status!r}")
        tid = trial_id or new_trial_id()
        self._conn().execute(
            "INSERT INTO trials (id, name, kind, status, pace, created_at, protocol, snapshot, "
            "source_id) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
            (
                tid,
                name,
                kind,
                status,
                pace,
                utc_now(),
                _dumps(json_safe(dict(protocol))),
                _dumps(json_safe(snapshot)),
                source_id,
            ),
        )
        return tid

    def update_trial(self, trial_id: str, **fields: Any) -> None:
        """Set the given columns (``status``, ``progress``, ``snapshot``, ``metrics``, ``error``,
        ``started_at``, ``ended_at``, ``name``). JSON columns take Python values."""
        allowed = {
            "status",
            "progress",
            "snapshot",
            "metrics",
            "error",
            "started_at",
            "ended_at",
            "name",
        }
        unknown = set(fields) - allowed
        if unknown:
            raise ValueError(f"cannot update trial field(s) {sorted(unknown)}")
        if "status" in fields and fields["status"] not in STATUSES:
            raise ValueError(f"status must be one of {STATUSES}, got {fields['status']!r}")
        values = [
            _dumps(json_safe(v)) if k in ("snapshot", "metrics") else v for k, v in fields.items()
        ]
        sets = ", ".join(f"{k} = ?" for k in fields)
        cur = self._conn().execute(f"UPDATE trials SET {sets} WHERE id = ?", (*values, trial_id))
        if cur.rowcount == 0:
            raise TrialNotFound(trial_id)

    def mark_running(self, trial_id: str) -> bool:
        """``queued`` -> ``running`` (with ``started_at``); ``False`` if it was not queued
        (e.g. aborted before its worker picked it up)."""
        cur = self._conn().execute(
            "UPDATE trials SET status = 'running', started_at = ?, progress = 0 "
            "WHERE id = ? AND status = 'queued'",
            (utc_now(), trial_id),
        )
        return cur.rowcount == 1

    def finish_trial(
        self,
        trial_id: str,
        status: str,
        *,
        metrics: Mapping[str, Any] | None = None,
        error: str | None = None,
    ) -> bool:
        """Move a trial to a final status unless it already has one (first writer wins).

        Returns ``True`` when this call set the status. ``progress`` becomes 100 for ``done``.
        """
        if status not in FINAL_STATUSES:
            raise ValueError(f"status must be one of {sorted(FINAL_STATUSES)}, got {status!r}")
        qmarks = ", ".join("?" for _ in FINAL_STATUSES)
        cur = self._conn().execute(
            "UPDATE trials SET status = ?, ended_at = ?, metrics = COALESCE(?, metrics), "
            "error = COALESCE(?, error), progress = CASE WHEN ? = 'done' THEN 100 ELSE progress "
            f"END, n_samples = {_COUNT_SQL} WHERE id = ? AND status NOT IN ({qmarks})",
            (
                status,
                utc_now(),
                _dumps(json_safe(metrics)),
                error,
                status,
                trial_id,
                *sorted(FINAL_STATUSES),
            ),
        )
        if cur.rowcount == 0:
            self.get_trial(trial_id)  # raises TrialNotFound for an unknown id
            return False
        return True

    def recount(self, trial_id: str) -> int:
        """Store the trial's current sample count (after late writes to a finished trial)."""
        self._conn().execute(
            f"UPDATE trials SET n_samples = {_COUNT_SQL} WHERE id = ?", (trial_id,)
        )
        return self.get_trial(trial_id).n_samples

    def _record(self, row: Sequence[Any]) -> TrialRecord:
        """A record from a ``_TRIAL_FIELDS`` row; the sample count is stored for a finished
        trial and counted for one that is still writing."""
        (tid, name, kind, status, pace, created, started, ended, protocol, snapshot, metrics,
         progress, error, stored_count, source_id) = row  # fmt: skip
        n_samples = stored_count
        if n_samples is None or status not in FINAL_STATUSES:
            n_samples = self.count_samples(tid)
        return TrialRecord(
            id=tid,
            name=name,
            kind=kind,
            status=status,
            pace=pace,
            created_at=created,
            started_at=started,
            ended_at=ended,
            protocol=_loads(protocol),
            snapshot=_loads(snapshot),
            metrics=_loads(metrics),
            progress=float(progress),
            error=error,
            n_samples=int(n_samples),
            source_id=source_id,
        )

    def get_trial(self, trial_id: str) -> TrialRecord:
        """The trial's row; ``TrialNotFound`` for an unknown id."""
        conn = self._conn()
        row = conn.execute(
            f"SELECT {_TRIAL_FIELDS} FROM trials WHERE id = ?", (trial_id,)
        ).fetchone()
        if row is None:
            raise TrialNotFound(trial_id)
        return self._record(row)

    def list_trials(
        self,
        *,
        name: str | None = None,
        status: str | None = None,
        limit: int = 100,
        offset: int = 0,
        source_id: str | None = None,
    ) -> list[TrialRecord]:
        """Trials newest first, optionally filtered by exact ``status``, ``name`` substring
        and ``source_id`` (the replays of that trial)."""
        where: list[str] = []
        params: list[Any] = []
        if source_id is not None:
            where.append("source_id = ?")
            params.append(source_id)
        if status is not None:
            where.append("status = ?")
            params.append(status)
        if name is not None:
            where.append("instr(name, ?) > 0")
            params.append(name)
        clause = f"WHERE {' AND '.join(where)}" if where else ""
        rows = (
            self._conn()
            .execute(
                f"SELECT {_TRIAL_FIELDS} FROM trials {clause} "
                "ORDER BY created_at DESC, rowid DESC LIMIT ? OFFSET ?",
                (*params, int(limit), int(offset)),
            )
            .fetchall()
        )
        return [self._record(r) for r in rows]

    def delete_trial(self, trial_id: str) -> None:
        """Delete a finished trial and everything recorded for it (``TrialStateError`` while
        it is queued or running)."""
        conn = self._conn()
        record = self.get_trial(trial_id)
        if record.status not in FINAL_STATUSES:
            raise TrialStateError(f"trial {trial_id} is {record.status}; abort it first")
        conn.execute("BEGIN IMMEDIATE")
        try:
            for table, key in (
                ("samples", "trial_id"),
                ("markers", "trial_id"),
                ("events", "trial_id"),
                ("trials", "id"),
            ):
                conn.execute(f"DELETE FROM {table} WHERE {key} = ?", (trial_id,))
            conn.execute("COMMIT")
        except BaseException:
            conn.execute("ROLLBACK")
            raise

    # -- samples ---------------------------------------------------------------------------

    def seq_extent(self, trial_id: str) -> tuple[int, int]:
        """``(count, ticks)`` of the trial's samples: how many are stored, and the largest
        ``seq`` plus one (more than the count when the recording has gaps; 0 without any)."""
        row = (
            self._conn()
            .execute("SELECT COUNT(*), MAX(seq) FROM samples WHERE trial_id = ?", (trial_id,))
            .fetchone()
        )
        return int(row[0]), (0 if row[1] is None else int(row[1]) + 1)

    def count_samples(self, trial_id: str) -> int:
        row = (
            self._conn()
            .execute("SELECT COUNT(*) FROM samples WHERE trial_id = ?", (trial_id,))
            .fetchone()
        )
        return int(row[0])

    def insert_samples(
        self,
        trial_id: str,
        seq0: int,
        columns: Mapping[str, NDArray[np.float64]],
        *,
        conn: sqlite3.Connection | None = None,
    ) -> int:
        """Insert ``n`` samples with sequence numbers ``seq0 .. seq0 + n - 1`` in one transaction.

        ``columns`` maps every name of :data:`STORED_COLUMNS` to an array of shape ``(n,)``.
        Returns ``n``. Pass ``conn`` to use a bulk connection (see
        :meth:`open_sample_connection`); the default is this thread's connection.
        """
        c = conn if conn is not None else self._conn()
        c.execute("BEGIN")
        try:
            n = insert_sample_rows(c, trial_id, seq0, columns)
            c.execute("COMMIT")
        except BaseException:
            c.execute("ROLLBACK")
            raise
        return n

    def read_samples(
        self, trial_id: str, *, start_seq: int = 0, limit: int | None = None
    ) -> tuple[NDArray[np.int64], dict[str, NDArray[np.float64]]]:
        """``(seq, columns)`` of the trial's samples with ``seq >= start_seq``, in order.

        ``columns`` maps each of :data:`STORED_COLUMNS` to a float64 array of shape ``(n,)``
        (NULL -> NaN); the arrays are contiguous views of one buffer. Rows are converted
        :data:`READ_BLOCK_ROWS` at a time, so the transient memory is the result's twice
        over, not a Python object per value.
        """
        cols = ", ".join(STORED_COLUMNS)
        sql = f"SELECT seq, {cols} FROM samples WHERE trial_id = ? AND seq >= ? ORDER BY seq"
        params: tuple[Any, ...] = (trial_id, int(start_seq))
        if limit is not None:
            sql += " LIMIT ?"
            params = (*params, int(limit))
        width = len(STORED_COLUMNS) + 1
        cursor = self._conn().execute(sql, params)
        # Block by block: sqlite3 makes a tuple of Python floats per row (~0.5 kB), so a
        # fetchall of a whole trial holds ~25 MiB per minute at 1 kHz at once, and the
        # allocator keeps most of that peak resident after it is freed.
        blocks: list[NDArray[np.float64]] = []
        while rows := cursor.fetchmany(READ_BLOCK_ROWS):
            blocks.append(np.array(rows, dtype=np.float64).reshape(len(rows), width))
        data = np.concatenate(blocks) if blocks else np.empty((0, width))
        blocks.clear()
        by_column = np.ascontiguousarray(data.T)  # one buffer; each column a contiguous row
        del data
        seq = by_column[0].astype(np.int64)
        return seq, {name: by_column[i + 1] for i, name in enumerate(STORED_COLUMNS)}

    def iter_samples(
        self, trial_id: str, *, chunk: int = 10_000
    ) -> Iterator[tuple[NDArray[np.int64], dict[str, NDArray[np.float64]]]]:
        """Chunks of :meth:`read_samples` (keyset paging by ``seq``): bounded memory for any
        trial length. Each chunk is one query on the calling thread's connection, so the
        iterator may be advanced from different threads (as Starlette's streaming does)."""
        next_seq = 0
        while True:
            seq, cols = self.read_samples(trial_id, start_seq=next_seq, limit=chunk)
            if seq.size == 0:
                return
            yield seq, cols
            next_seq = int(seq[-1]) + 1

    # -- markers and events ----------------------------------------------------------------

    def add_marker(self, trial_id: str, t_s: float, label: str, seq: int | None = None) -> None:
        self.get_trial(trial_id)
        self._conn().execute(
            "INSERT INTO markers (trial_id, t_s, seq, label) VALUES (?, ?, ?, ?)",
            (trial_id, float(t_s), seq, label),
        )

    def markers(self, trial_id: str) -> list[dict[str, Any]]:
        rows = (
            self._conn()
            .execute(
                "SELECT t_s, seq, label FROM markers WHERE trial_id = ? ORDER BY t_s, rowid",
                (trial_id,),
            )
            .fetchall()
        )
        return [{"t_s": t, "seq": s, "label": lab} for t, s, lab in rows]

    def add_event(
        self, trial_id: str, t_s: float, kind: str, cause: Mapping[str, Any] | None = None
    ) -> None:
        self._conn().execute(
            "INSERT INTO events (trial_id, t_s, kind, cause) VALUES (?, ?, ?, ?)",
            (trial_id, float(t_s), kind, _dumps(json_safe(dict(cause or {})))),
        )

    def events(self, trial_id: str) -> list[dict[str, Any]]:
        rows = (
            self._conn()
            .execute(
                "SELECT t_s, kind, cause FROM events WHERE trial_id = ? ORDER BY t_s, rowid",
                (trial_id,),
            )
            .fetchall()
        )
        return [{"t_s": t, "kind": k, "cause": _loads(c)} for t, k, c in rows]


_INSERT_SQL = (
    f"INSERT INTO samples (trial_id, seq, {', '.join(STORED_COLUMNS)}) "
    f"VALUES (?, ?, {', '.join('?' for _ in STORED_COLUMNS)})"
)


def insert_sample_rows(
    conn: sqlite3.Connection,
    trial_id: str,
    seq0: int,
    columns: Mapping[str, NDArray[np.float64]],
) -> int:
    """Insert rows inside the caller's open transaction; returns the number of rows.

    Every column is converted with ``tolist`` once (no per-element numpy scalars), and the
    rows are zipped lazily, so the cost is one ``executemany`` over Python floats.
    """
    missing = [c for c in STORED_COLUMNS if c not in columns]
    if missing:
        raise ValueError(f"sample columns missing: {missing}")
    lists = [np.asarray(columns[c], dtype=np.float64).tolist() for c in STORED_COLUMNS]
    n = len(lists[0])
    if any(len(col) != n for col in lists):
        raise ValueError("sample columns have different lengths")
    seqs = range(int(seq0), int(seq0) + n)
    conn.executemany(_INSERT_SQL, zip([trial_id] * n, seqs, *lists, strict=True))
    return n
