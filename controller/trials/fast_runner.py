"""Supervision of the fast-trial worker: one spawned process, started by the first fast
trial, reused after, replaced when it dies.

The simulator's numba kernel holds the GIL for the whole run, so inside the console fast
trials run in a separate *process*: the live loop's thread never waits for them. The worker
runs :func:`~controller.trials.fast_worker.execute_fast_trial`, which finishes the trial
itself; the runner here only handles errors and the worker's death.

The worker is a :class:`concurrent.futures.ProcessPoolExecutor` of one process, watched with
public means only: its initializer sends the worker's pid over a pipe (the runner then holds
the :class:`multiprocessing.Process`, from :func:`multiprocessing.active_children`, for its
sentinel and exit code), and a death shows on the futures as
:class:`~concurrent.futures.process.BrokenProcessPool`.
"""

from __future__ import annotations

import concurrent.futures as cf
import dataclasses
import functools
import logging
import multiprocessing
import multiprocessing.connection as mp_connection
import signal
import threading
import time
from collections.abc import Mapping
from concurrent.futures.process import BrokenProcessPool
from typing import Any

from controller.trials.fast_worker import execute_fast_trial, report_pid, warm_up_worker
from controller.trials.store import TrialStore

log = logging.getLogger(__name__)

RETRIES_AFTER_WORKER_DEATH = 1
"""How often a trial that was still queued when its worker died is resubmitted to a new one
(a worker that dies at every start must not loop forever)."""

WORKER_START_S = 60.0
"""How long a starting worker may take to report its pid (a spawned interpreter importing
the simulator; seconds on a loaded machine)."""


class FastRunnerStopped(RuntimeError):
    """A trial was submitted to a :class:`FastRunner` before :meth:`~FastRunner.start` or
    after :meth:`~FastRunner.stop`."""


@dataclasses.dataclass(eq=False)
class _Pool:
    """One executor and what the runner knows about its worker."""

    executor: cf.Executor
    link: mp_connection.Connection | None = None
    """The runner's end of the pipe the worker reports its pid on (process mode)."""
    worker_end: mp_connection.Connection | None = None
    """The worker's end, held here until the worker has it (then closed in this process)."""
    pid: int | None = None
    process: Any = None
    """The worker (``multiprocessing.Process``) once it reported its pid."""
    broken: bool = False
    """A future of this pool failed with ``BrokenProcessPool``: its worker died."""
    stopping: bool = False
    """Set by :meth:`FastRunner.stop`: failures of its futures are interruptions."""
    death: str | None = None
    """How the worker died (``"pid 123, killed by SIGKILL"``), once it did."""
    lock: threading.Lock = dataclasses.field(default_factory=threading.Lock)

    def worker(self, timeout_s: float = 0.0) -> Any:
        """The worker process; waits up to ``timeout_s`` for a starting worker to report
        (less when the pool breaks meanwhile). ``None`` in thread mode or when unknown."""
        deadline = time.monotonic() + timeout_s
        with self.lock:
            while self.pid is None and self.link is not None:
                if self.link.poll(min(0.05, max(0.0, deadline - time.monotonic()))):
                    self._receive_pid()
                elif self.broken or time.monotonic() >= deadline:
                    break
            return self.process

    def _receive_pid(self) -> None:
        assert self.link is not None
        try:
            self.pid = int(self.link.recv())
        except EOFError:  # it exited before its initializer ran
            self.close()
            return
        if self.worker_end is not None:
            self.worker_end.close()  # the worker has its copy
            self.worker_end = None
        self.process = next(
            (p for p in multiprocessing.active_children() if p.pid == self.pid), None
        )
        log.info("started the fast-trial worker (pid %s)", self.pid)

    def exited(self) -> bool:
        """Whether the worker is known to have exited (does not reap it: the executor's own
        thread does; a process's sentinel is readable once it has exited)."""
        if self.broken:
            return True
        proc = self.worker(0.0)
        return proc is not None and bool(mp_connection.wait([proc.sentinel], timeout=0))

    def describe_death(self) -> str:
        """``"pid 123, killed by SIGKILL"``; kept once known."""
        if self.death is None:
            proc = self.worker(0.0)
            if proc is not None:
                self.death = _describe_exit(proc)
            elif self.pid is not None:
                self.death = f"pid {self.pid}, exit status unknown"
            else:
                self.death = "the worker process exited while starting"
        return self.death

    def close(self) -> None:
        for end in (self.link, self.worker_end):
            if end is not None:
                end.close()
        self.link = self.worker_end = None


def _describe_exit(proc: Any) -> str:
    """``"pid 123, killed by SIGKILL"`` for a worker process that has exited."""
    code = proc.exitcode
    if code is None:
        # Another thread may be reaping it right now; its status is kept once reaped.
        proc.join(1.0)
        code = proc.exitcode
    if code is None:
        return f"pid {proc.pid}, exit status unknown"
    if code < 0:
        try:
            return f"pid {proc.pid}, killed by {signal.Signals(-code).name}"
        except ValueError:
            return f"pid {proc.pid}, killed by signal {-code}"
    return f"pid {proc.pid}, exit code {code}"


class FastRunner:
    """Runs fast trials one at a time off the server's threads.

    The worker starts lazily: :meth:`start` spawns nothing, the first :meth:`submit` starts
    the worker (which then imports and compiles the simulator while running that trial) and
    later trials reuse it. :meth:`warm` starts it ahead of time, in the background. A worker
    that died (killed, crashed) is replaced at the next submit; the trial it was running
    ends ``failed`` with the reason, and trials still queued behind it are resubmitted to
    the new worker (once).

    Parameters
    ----------
    store : TrialStore
        Where the worker writes (it opens its own connection to ``store.data_dir``).
    mode : {"process", "thread"}
        ``process`` (default, for the console: a spawned worker, so the jitted simulator
        never holds the live loop's GIL) or ``thread`` (tests and scripts without a loop).
    """

    def __init__(self, store: TrialStore, *, mode: str = "process") -> None:
        if mode not in ("process", "thread"):
            raise ValueError(f"mode must be 'process' or 'thread', got {mode!r}")
        self.store = store
        self.mode = mode
        self._pool: _Pool | None = None
        self._futures: dict[str, cf.Future[int]] = {}
        self._lock = threading.Lock()
        self._running = False

    # -- lifecycle ---------------------------------------------------------------------------

    def start(self) -> None:
        """Accept trials from now on; starts no process or thread (idempotent)."""
        with self._lock:
            self._running = True

    def stop(self, timeout_s: float = 10.0) -> None:
        """Refuse new trials, cancel queued ones, give a running one ``timeout_s`` to end,
        then (process mode) terminate the worker. Trials that did not finish end
        ``interrupted``. Idempotent; returns at once when no worker was ever started."""
        with self._lock:
            pool, self._pool = self._pool, None
            self._running = False
            if pool is not None:
                pool.stopping = True
        if pool is None:
            return
        # The executor has no public way to stop a running task: a long fast trial would
        # hold up the server's shutdown, so the worker process is terminated after a grace.
        if self.mode == "thread":
            pool.executor.shutdown(wait=True, cancel_futures=True)
            return
        unfinished = self.pending()
        pool.executor.shutdown(wait=False, cancel_futures=True)
        deadline = time.monotonic() + timeout_s
        # A worker still starting reports soon; it must not be left running its trial.
        proc = pool.worker(max(timeout_s, WORKER_START_S))
        if proc is not None:
            # Wait on the sentinel (readable once the worker has exited) rather than with
            # join()/is_alive(): those reap the process, and the executor's own thread reaps
            # it too; the loser of that race would see a dead worker as alive.
            if not mp_connection.wait([proc.sentinel], max(0.0, deadline - time.monotonic())):
                log.warning("terminating the fast-trial worker (pid %s)", proc.pid)
                proc.terminate()
                mp_connection.wait([proc.sentinel], 5.0)
            # Reap it now. The executor's thread may be reaping it at the same moment (then
            # our waitpid finds nothing and that thread records the exit code): wait for it.
            reaped_by = time.monotonic() + 2.0
            proc.join(0.05)
            while proc.exitcode is None and time.monotonic() < reaped_by:
                proc.join(0.05)
        pool.close()
        # Done callbacks run on the executor's own thread, later; the first final status
        # wins. Wait for that thread (bounded: the worker is gone, so it ends at once), so
        # that no callback still writes to the store when the caller closes it: closing a
        # connection another thread is using crashed the interpreter (SQLite, 1 run in 5).
        waiter = threading.Thread(
            target=pool.executor.shutdown, kwargs={"wait": True}, name="fast-stop", daemon=True
        )
        waiter.start()
        waiter.join(5.0)
        if waiter.is_alive():
            log.warning("the fast-trial executor's thread did not end after its worker")
        for tid in unfinished:
            self._finish_safely(tid, "interrupted", "the server stopped during the trial")

    def warm(self) -> cf.Future[None]:
        """Start the worker now and compile the simulator in it, in the background, so that
        the first trial does not wait for it (optional). Returns at once; the future is done
        when the worker is warm. Raises :class:`FastRunnerStopped` when not started."""
        with self._lock:
            if not self._running:
                raise FastRunnerStopped("fast trial runner is not started")
            pool = self._pool_locked()
            fut = pool.executor.submit(warm_up_worker)
        fut.add_done_callback(functools.partial(self._warmed, pool))
        return fut

    @staticmethod
    def _warmed(pool: _Pool, fut: cf.Future[None]) -> None:
        exc = None if fut.cancelled() else fut.exception()
        if isinstance(exc, BrokenProcessPool):
            pool.broken = True
        if exc is not None:
            log.warning("warming the fast-trial worker failed: %s: %s", type(exc).__name__, exc)

    @property
    def worker_pid(self) -> int | None:
        """The process id of the live worker (waiting for a starting one to report it);
        ``None`` before the first trial, after :meth:`stop` and in thread mode."""
        with self._lock:
            pool = self._pool
        if pool is None or self.mode != "process":
            return None
        proc = pool.worker(WORKER_START_S)
        if proc is None or pool.exited():
            return None
        return int(proc.pid)

    # -- trials ------------------------------------------------------------------------------

    def submit(self, trial_id: str, document: Mapping[str, Any]) -> cf.Future[int]:
        """Queue a trial (already created, ``queued``) for the worker; starts the worker
        when there is none (or the last one died). Thread-safe: concurrent first submits
        start one worker. Raises :class:`FastRunnerStopped` before :meth:`start` and after
        :meth:`stop`."""
        return self._submit(trial_id, dict(document), 0)

    def _submit(self, trial_id: str, document: dict[str, Any], attempt: int) -> cf.Future[int]:
        data_dir = str(self.store.data_dir)
        with self._lock:
            if not self._running:
                raise FastRunnerStopped("fast trial runner is not started")
            pool = self._pool_locked()
            try:
                fut = pool.executor.submit(execute_fast_trial, data_dir, trial_id, document)
            except cf.BrokenExecutor:
                # The worker died after the liveness check; one fresh pool, no loop.
                pool = self._pool_locked(force_new=True)
                fut = pool.executor.submit(execute_fast_trial, data_dir, trial_id, document)
            self._futures[trial_id] = fut
        fut.add_done_callback(functools.partial(self._done, trial_id, document, attempt, pool))
        return fut

    def _pool_locked(self, *, force_new: bool = False) -> _Pool:
        """The current pool, a new one when there is none or its worker died (holds the lock)."""
        pool = self._pool
        if pool is not None and (force_new or pool.exited()):
            log.warning("replacing the fast-trial worker that died (%s)", pool.describe_death())
            self._pool = None
            try:
                pool.executor.shutdown(wait=False)  # it is broken: nothing left to wait for
            except Exception:
                log.exception("could not shut down the dead fast-trial worker's executor")
            pool.close()
        if self._pool is None:
            self._pool = self._new_pool()
        return self._pool

    def _new_pool(self) -> _Pool:
        if self.mode == "thread":
            return _Pool(cf.ThreadPoolExecutor(max_workers=1, thread_name_prefix="fast"))
        # spawn, not fork: forking a process that runs threads (the loop, uvicorn) can copy
        # held locks into the child.
        context = multiprocessing.get_context("spawn")
        link, worker_end = context.Pipe(duplex=False)
        executor = cf.ProcessPoolExecutor(
            max_workers=1, mp_context=context, initializer=report_pid, initargs=(worker_end,)
        )
        return _Pool(executor, link=link, worker_end=worker_end)

    def _done(
        self,
        trial_id: str,
        document: dict[str, Any],
        attempt: int,
        pool: _Pool,
        fut: cf.Future[int],
    ) -> None:
        with self._lock:
            if self._futures.get(trial_id) is fut:
                del self._futures[trial_id]
        if fut.cancelled():
            self._finish_safely(trial_id, "interrupted", "the server stopped before it ran")
            return
        exc = fut.exception()
        if exc is None:
            return
        if isinstance(exc, BrokenProcessPool):
            pool.broken = True
        if pool.stopping:
            self._finish_safely(trial_id, "interrupted", "the server stopped during the trial")
        elif isinstance(exc, BrokenProcessPool):
            self._worker_died(trial_id, document, attempt, pool)
        else:
            log.error("fast trial %s failed: %s", trial_id, exc)
            self._finish_safely(trial_id, "failed", f"{type(exc).__name__}: {exc}")

    def _worker_died(
        self, trial_id: str, document: dict[str, Any], attempt: int, pool: _Pool
    ) -> None:
        """The trial's worker died: fail it if it had started, else run it on a new worker."""
        death = pool.describe_death()
        try:
            status = self.store.get_trial(trial_id).status
        except Exception:
            log.exception("could not read fast trial %s after its worker died", trial_id)
            status = "running"
        if status == "queued" and attempt < RETRIES_AFTER_WORKER_DEATH:
            log.warning("fast-trial worker died (%s) before trial %s ran; resubmitting it",
                        death, trial_id)  # fmt: skip
            try:
                self._submit(trial_id, document, attempt + 1)
                return
            except FastRunnerStopped:
                self._finish_safely(trial_id, "interrupted", "the server stopped before it ran")
                return
            except Exception as exc:
                log.exception("could not resubmit fast trial %s", trial_id)
                reason = f"its worker died ({death}) and a new one failed: {exc}"
                self._finish_safely(trial_id, "failed", reason)
                return
        if status in ("queued", "running"):
            log.error("fast trial %s failed: its worker process died (%s)", trial_id, death)
            when = "during" if status == "running" else "before"
            reason = f"the fast-trial worker process died {when} the trial ({death})"
            self._finish_safely(trial_id, "failed", reason)

    def _finish_safely(self, trial_id: str, status: str, error: str) -> None:
        try:
            self.store.finish_trial(trial_id, status, error=error)
        except Exception:
            log.exception("could not mark fast trial %s %s", trial_id, status)

    def pending(self) -> list[str]:
        """Ids of the trials submitted and not yet ended (queued or running)."""
        with self._lock:
            return list(self._futures)
