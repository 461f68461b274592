"""The sample writer thread: batches in, SQLite transactions out, at least every flush interval.

Producers (the live recorder, never the control thread) call :meth:`SampleWriter.submit`, which
only takes a short lock and appends to an in-memory queue: it never blocks on the database.
The writer thread commits whatever arrived within ``flush_interval_s`` of the first pending
batch, so a SIGKILL loses at most about one flush interval plus the recorder's poll period.

Back-pressure is counted, never silent: the queue holds at most ``max_pending_samples``
samples; a batch that would exceed it is refused, the trial is marked ``failed`` with the
reason, and every later batch of that trial is refused too (so what is stored stays a
contiguous prefix of the recording).
"""

from __future__ import annotations

import logging
import queue
import sqlite3
import threading
import time
from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from controller.trials.store import TrialStore, insert_sample_rows

log = logging.getLogger(__name__)


@dataclass
class _Batch:
    trial_id: str
    seq0: int
    columns: Mapping[str, NDArray[np.float64]]
    n: int


@dataclass
class _Flush:
    done: threading.Event = field(default_factory=threading.Event)


_STOP = object()


class SampleWriter:
    """Writes sample batches for any number of trials from one thread with its own connection.

    Parameters
    ----------
    store : TrialStore
        The store to write into.
    flush_interval_s : float
        Longest time a submitted batch waits before its transaction commits (s).
    max_pending_samples : int
        Most samples queued and not yet written (120 000 = 2 min at 1 kHz) before batches
        are refused.

    Lifecycle: :meth:`start` and :meth:`stop` are idempotent; ``stop`` writes what is queued.
    """

    def __init__(
        self,
        store: TrialStore,
        *,
        flush_interval_s: float = 0.25,
        max_pending_samples: int = 120_000,
    ) -> None:
        if not flush_interval_s > 0:
            raise ValueError(f"flush_interval_s must be > 0, got {flush_interval_s}")
        if max_pending_samples < 1:
            raise ValueError(f"max_pending_samples must be >= 1, got {max_pending_samples}")
        self.store = store
        self.flush_interval_s = float(flush_interval_s)
        self.max_pending_samples = int(max_pending_samples)
        self._queue: queue.SimpleQueue[object] = queue.SimpleQueue()
        self._lock = threading.Lock()
        self._pending = 0
        self._max_pending_seen = 0
        self._written: dict[str, int] = {}
        self._failed: dict[str, str] = {}
        self._write_failed: set[str] = set()
        self._failures_to_record: list[tuple[str, str]] = []
        self._refused_samples = 0
        self._commits = 0
        self._rows_total = 0
        self._busy_s = 0.0
        self._thread: threading.Thread | None = None

    # -- lifecycle -------------------------------------------------------------------------

    def start(self) -> None:
        if self._thread is not None:
            return
        self._thread = threading.Thread(target=self._run, name="trial-writer", daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 5.0) -> None:
        """Write everything queued, commit, close the connection and join the thread."""
        thread, self._thread = self._thread, None
        if thread is None:
            return
        self._queue.put(_STOP)
        thread.join(timeout_s)
        if thread.is_alive():
            log.error("trial writer did not stop within %.1f s", timeout_s)

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    # -- producer side ---------------------------------------------------------------------

    def submit(self, trial_id: str, seq0: int, columns: Mapping[str, NDArray[np.float64]]) -> bool:
        """Queue samples ``seq0 .. seq0 + n - 1`` of ``trial_id`` (any thread; never blocks).

        Returns ``False`` when the batch was refused (the writer is stopped, the queue is full,
        or the trial already failed); the trial's failure reason is then in :meth:`failure`.
        """
        n = len(next(iter(columns.values()))) if columns else 0
        if n == 0:
            return True
        with self._lock:
            reason = self._failed.get(trial_id)
            if reason is None and self._thread is None:
                reason = "the sample writer is not running"
                self._fail_locked(trial_id, reason)
            elif reason is None and self._pending + n > self.max_pending_samples:
                reason = (
                    f"sample writer queue full ({self._pending} samples pending, limit "
                    f"{self.max_pending_samples}); refused samples from seq {seq0} on"
                )
                self._fail_locked(trial_id, reason)
            if reason is not None:
                self._refused_samples += n
                return False
            self._pending += n
            self._max_pending_seen = max(self._max_pending_seen, self._pending)
        self._queue.put(_Batch(trial_id, int(seq0), columns, n))
        return True

    def _fail_locked(self, trial_id: str, reason: str) -> None:
        self._failed[trial_id] = reason
        self._failures_to_record.append((trial_id, reason))
        log.error("trial %s: %s", trial_id, reason)

    def flush(self, timeout_s: float = 5.0) -> bool:
        """Block until every batch submitted before this call is committed (not the producer's
        hot path). ``False`` on timeout or when the writer is not running."""
        if not self.running:
            return False
        marker = _Flush()
        self._queue.put(marker)
        return marker.done.wait(timeout_s)

    def failure(self, trial_id: str) -> str | None:
        """Why the trial's samples were refused, or ``None``."""
        with self._lock:
            return self._failed.get(trial_id)

    def written(self, trial_id: str) -> int:
        """Samples of ``trial_id`` committed so far."""
        with self._lock:
            return self._written.get(trial_id, 0)

    def forget(self, trial_id: str) -> None:
        """Drop the per-trial counters of a finished trial."""
        with self._lock:
            self._written.pop(trial_id, None)
            self._failed.pop(trial_id, None)
        self._write_failed.discard(trial_id)

    def stats(self) -> dict[str, float | int]:
        """Counters: rows and commits so far, queue depth now and at most, refused samples,
        and rows per second of writer busy time."""
        with self._lock:
            return {
                "rows_written": self._rows_total,
                "commits": self._commits,
                "pending_samples": self._pending,
                "max_pending_samples_seen": self._max_pending_seen,
                "refused_samples": self._refused_samples,
                "busy_s": self._busy_s,
                "rows_per_busy_s": self._rows_total / self._busy_s if self._busy_s > 0 else 0.0,
            }

    # -- writer thread ---------------------------------------------------------------------

    def _run(self) -> None:
        conn = self.store.open_sample_connection()
        try:
            stopping = False
            while not stopping:
                item = self._queue.get()
                items = [item]
                deadline = time.monotonic() + self.flush_interval_s
                # Gather what arrives within the flush interval; a flush or stop ends it early.
                while not isinstance(items[-1], _Flush) and items[-1] is not _STOP:
                    remaining = deadline - time.monotonic()
                    if remaining <= 0:
                        break
                    try:
                        items.append(self._queue.get(timeout=remaining))
                    except queue.Empty:
                        break
                stopping = items[-1] is _STOP
                if stopping:
                    items.extend(self._drain_nowait())
                self._write(conn, items)
        except Exception:
            log.exception("trial writer thread crashed")
            with self._lock:
                self._thread = None
        finally:
            conn.close()

    def _drain_nowait(self) -> list[object]:
        out: list[object] = []
        while True:
            try:
                out.append(self._queue.get_nowait())
            except queue.Empty:
                return out

    def _write(self, conn: sqlite3.Connection, items: list[object]) -> None:
        batches = [i for i in items if isinstance(i, _Batch)]
        t0 = time.perf_counter()
        written: dict[str, int] = {}
        if batches:
            conn.execute("BEGIN")
            for b in batches:
                # Batches accepted before a refusal are still written (a contiguous prefix);
                # after a failed insert, later batches of that trial would leave a gap.
                if b.trial_id in self._write_failed:
                    continue
                # A savepoint per batch: one bad batch (say a duplicate seq) fails its own
                # trial, not the other trials sharing the transaction.
                conn.execute("SAVEPOINT batch")
                try:
                    insert_sample_rows(conn, b.trial_id, b.seq0, b.columns)
                    conn.execute("RELEASE batch")
                    written[b.trial_id] = written.get(b.trial_id, 0) + b.n
                except (sqlite3.Error, ValueError) as exc:
                    conn.execute("ROLLBACK TO batch")
                    conn.execute("RELEASE batch")
                    self._write_failed.add(b.trial_id)
                    with self._lock:
                        self._fail_locked(b.trial_id, f"writing samples from seq {b.seq0}: {exc}")
            conn.execute("COMMIT")
        busy = time.perf_counter() - t0
        with self._lock:
            self._pending -= sum(b.n for b in batches)
            for tid, n in written.items():
                self._written[tid] = self._written.get(tid, 0) + n
                self._rows_total += n
            if batches:
                self._commits += 1
            self._busy_s += busy
            failures, self._failures_to_record = self._failures_to_record, []
        for tid, reason in failures:
            try:
                self.store.finish_trial(tid, "failed", error=reason)
            except Exception:
                log.exception("could not mark trial %s failed", tid)
        for i in items:
            if isinstance(i, _Flush):
                i.done.set()
