"""Running trials: fast ones on their own simulator, live ones on the running control loop.

**Fast** (``pace: "fast"``): :func:`execute_fast_trial` runs ``controller.sim.simulate`` and
writes the samples and metrics straight into the store. The simulator's numba kernel holds
the GIL for the whole run, so inside the console it runs in a separate *process*
(:class:`FastRunner` with one spawned worker, started by the first fast trial and reused
after): the live loop's thread never waits for it. The worker opens the store without crash
recovery and finishes the trial itself, so the server process only handles errors.

**Live** (``pace: "realtime"`` scripted trials, and recordings of the live session):
:class:`LiveRun` is a thread that reads the loop's telemetry ring with ``read_since`` and
forwards every sample to the :class:`~controller.trials.writer.SampleWriter`; for a scripted
trial it also sets the EMG level from the protocol's steps, timed by the loop's own sample
count (trial time ``(seq - seq_start) / rate_hz``), not the wall clock. Stored samples have
trial-relative ``seq`` (0, 1, ...) and ``t_s`` (0 at the first sample); the loop's sequence
number and time of the first sample are in the snapshot (``live.seq_start``, ``live.t0_s``).
A ring overrun (should never happen: 65 s of ring at 1 kHz) is stored as a ``gap`` event
and the sequence numbers show the gap.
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
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
from numpy.typing import NDArray

import controller
from controller.runtime.port import ConsolePort
from controller.trials.metrics import (
    all_segment_metrics,
    protocol_segments,
    summarize,
    trial_metrics,
)
from controller.trials.store import STORED_COLUMNS, TrialStore, json_safe
from controller.trials.writer import SampleWriter

log = logging.getLogger(__name__)

WRITE_CHUNK = 20_000
"""Rows per transaction when a fast trial writes its samples (keeps the write lock short)."""


# ---------------------------------------------------------------------------------------------
# Snapshots: every parameter a trial ran with.


def _design_report(design: Any) -> dict[str, Any]:
    """The design report of ``controller.design`` when it exists, else the design's matrices."""
    import controller.design as cd

    report_fn = getattr(cd, "design_report", None)
    if report_fn is not None:
        try:
            return dict(json_safe(report_fn(design)))
        except Exception:
            log.exception("design_report failed; storing the raw design")
    return {
        "epsilon": float(design.epsilon),
        "rho": float(design.rho),
        "F_eps": np.asarray(design.F_eps).tolist(),
        "A_f": np.asarray(design.A_f).tolist(),
        "Q": design.Q.as_lists(),
        "relative_degrees": list(design.relative_degrees),
    }


def scenario_snapshot(scenario: Any) -> dict[str, Any]:
    """Snapshot of a fast trial: software version, seed, hand, plant, object, design, maps."""
    from controller.design import hand_design
    from controller.plant.hand import HandModel

    design = hand_design(epsilon=scenario.controller.epsilon, rho=scenario.controller.rho)
    return json_safe(
        {
            "software_version": controller.__version__,
            "seed": scenario.seed,
            "hand_kind": "sim",
            "rate_hz": scenario.rate_hz,
            "model": dataclasses.asdict(HandModel()),
            "plant": dataclasses.asdict(scenario.plant_params()),
            "object": scenario.object.model_dump(),
            "controller": scenario.controller.model_dump(),
            "setpoint": scenario.setpoint.model_dump(),
            "feedback": scenario.feedback.model_dump(),
            "design": _design_report(design),
        }
    )


def _asdict_or_none(value: Any) -> Any:
    if value is None:
        return None
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return dataclasses.asdict(value)
    dump = getattr(value, "model_dump", None)
    return dump() if callable(dump) else repr(value)


# ---------------------------------------------------------------------------------------------
# Fast trials.


def compute_metrics(
    protocol: Mapping[str, Any], columns: Mapping[str, NDArray[np.float64]]
) -> dict[str, Any]:
    """Per-segment metrics and the summary of a trial's samples (JSON-safe)."""
    return json_safe(trial_metrics(columns, protocol_segments(protocol, columns)))


def compute_summary(
    protocol: Mapping[str, Any], columns: Mapping[str, NDArray[np.float64]]
) -> dict[str, Any]:
    """The trial summary alone: ``compute_metrics(protocol, columns)["summary"]``, without
    building the per-segment dicts."""
    return json_safe(summarize(all_segment_metrics(columns, protocol_segments(protocol, columns))))


def execute_fast_trial(data_dir: str, trial_id: str, document: Mapping[str, Any]) -> int:
    """Simulate the trial, store its samples and metrics, mark it ``done``; return the rows.

    Runs in a worker process (or inline from the CLI). Stops writing when the trial was
    aborted meanwhile (another process set its final status).
    """
    from controller.sim import Scenario, simulate

    store = TrialStore(data_dir, recover=False)
    try:
        scenario = Scenario.model_validate(dict(document))
        if not store.mark_running(trial_id):
            log.info("trial %s was %s before it ran", trial_id, store.get_trial(trial_id).status)
            return 0
        result = simulate(scenario)
        columns = result.columns
        n = len(columns["t_s"])
        store.update_trial(trial_id, progress=50.0)
        conn = store.open_sample_connection()
        try:
            for start in range(0, n, WRITE_CHUNK):
                if store.get_trial(trial_id).status != "running":
                    log.info("trial %s no longer running; stopped writing its samples", trial_id)
                    store.recount(trial_id)
                    return start
                chunk = {c: columns[c][start : start + WRITE_CHUNK] for c in STORED_COLUMNS}
                store.insert_samples(trial_id, start, chunk, conn=conn)
                store.update_trial(trial_id, progress=50.0 + 45.0 * min(n, start + WRITE_CHUNK) / n)
        finally:
            conn.close()
        metrics = compute_metrics(document, columns)
        if not store.finish_trial(trial_id, "done", metrics=metrics):
            store.recount(trial_id)  # aborted while the last chunk was written
        return n
    finally:
        store.close()


def warm_up_worker() -> None:
    """Import and compile the simulator in a fresh worker (numba's cache makes it quick)."""
    from controller.sim.simulate import warm_up

    warm_up()


RETRIES_AFTER_WORKER_DEATH = 1
"""How often a trial that was still queued when its worker died is resubmitted to a new one
(a worker that dies at every start must not loop forever)."""


class FastRunnerStopped(RuntimeError):
    """A trial was submitted to a :class:`FastRunner` before :meth:`~FastRunner.start` or
    after :meth:`~FastRunner.stop`."""


@dataclasses.dataclass(eq=False)
class _Pool:
    """One executor and what the runner knows about it (guarded by ``FastRunner._lock``)."""

    executor: cf.Executor
    processes: list[Any] = dataclasses.field(default_factory=list)
    """The worker processes (``multiprocessing.Process``), empty in thread mode."""
    stopping: bool = False
    """Set by :meth:`FastRunner.stop`: failures of its futures are interruptions."""
    death: str | None = None
    """How the worker died (``"pid 123, killed by SIGKILL"``), once it did."""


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
        for proc in pool.processes:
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
        # Done callbacks run on the executor's thread, later; the first final status wins.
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
            self._note_processes(pool)
        fut.add_done_callback(self._warmed)
        return fut

    @staticmethod
    def _warmed(fut: cf.Future[None]) -> None:
        exc = None if fut.cancelled() else fut.exception()
        if exc is not None:
            log.warning("warming the fast-trial worker failed: %s: %s", type(exc).__name__, exc)

    @property
    def worker_pid(self) -> int | None:
        """The process id of the live worker; ``None`` before the first trial, after
        :meth:`stop` and in thread mode."""
        with self._lock:
            pool = self._pool
            if pool is None or not self._usable(pool):
                return None
            return next((int(p.pid) for p in pool.processes), None)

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
            self._note_processes(pool)
            self._futures[trial_id] = fut
        fut.add_done_callback(functools.partial(self._done, trial_id, document, attempt, pool))
        return fut

    def _pool_locked(self, *, force_new: bool = False) -> _Pool:
        """The current pool, a new one when there is none or its worker died (holds the lock)."""
        pool = self._pool
        if pool is not None and (force_new or not self._usable(pool)):
            self._note_death(pool)
            log.warning("replacing the fast-trial worker that died (%s)", pool.death)
            self._pool = None
            try:
                pool.executor.shutdown(wait=False)  # it is broken: nothing left to wait for
            except Exception:
                log.exception("could not shut down the dead fast-trial worker's executor")
        if self._pool is None:
            executor: cf.Executor
            if self.mode == "process":
                # spawn, not fork: forking a process that runs threads (the loop, uvicorn)
                # can copy held locks into the child.
                executor = cf.ProcessPoolExecutor(
                    max_workers=1, mp_context=multiprocessing.get_context("spawn")
                )
            else:
                executor = cf.ThreadPoolExecutor(max_workers=1, thread_name_prefix="fast")
            self._pool = _Pool(executor)
        return self._pool

    def _note_processes(self, pool: _Pool) -> None:
        """Keep the worker processes of a pool (holds the lock; after a submit)."""
        if self.mode == "process" and not pool.processes:
            # The executor spawns its worker inside its first submit.
            pool.processes = list((getattr(pool.executor, "_processes", None) or {}).values())
            pids = ", ".join(str(p.pid) for p in pool.processes)
            log.info("started the fast-trial worker (pid %s)", pids)

    @staticmethod
    def _usable(pool: _Pool) -> bool:
        """Whether the pool can take work: not marked broken and no worker has exited."""
        if getattr(pool.executor, "_broken", False):
            return False
        # The process's sentinel becomes readable when it exits; unlike is_alive() this
        # does not reap it, which the executor's own thread does.
        sentinels = [p.sentinel for p in pool.processes]
        return not (sentinels and mp_connection.wait(sentinels, timeout=0))

    @staticmethod
    def _note_death(pool: _Pool) -> None:
        if pool.death is None:
            dead = [p for p in pool.processes if p.exitcode is not None] or pool.processes
            pool.death = "; ".join(_describe_exit(p) for p in dead) or "no worker process"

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
        if pool.stopping:
            self._finish_safely(trial_id, "interrupted", "the server stopped during the trial")
        elif isinstance(exc, cf.process.BrokenProcessPool):
            self._worker_died(trial_id, document, attempt, pool)
        else:
            log.error("fast trial %s failed: %s", trial_id, exc)
            self._finish_safely(trial_id, "failed", f"{type(exc).__name__}: {exc}")

    def _worker_died(
        self, trial_id: str, document: dict[str, Any], attempt: int, pool: _Pool
    ) -> None:
        """The trial's worker died: fail it if it had started, else run it on a new worker."""
        with self._lock:
            self._note_death(pool)
        try:
            status = self.store.get_trial(trial_id).status
        except Exception:
            log.exception("could not read fast trial %s after its worker died", trial_id)
            status = "running"
        if status == "queued" and attempt < RETRIES_AFTER_WORKER_DEATH:
            log.warning("fast-trial worker died (%s) before trial %s ran; resubmitting it",
                        pool.death, trial_id)  # fmt: skip
            try:
                self._submit(trial_id, document, attempt + 1)
                return
            except FastRunnerStopped:
                self._finish_safely(trial_id, "interrupted", "the server stopped before it ran")
                return
            except Exception as exc:
                log.exception("could not resubmit fast trial %s", trial_id)
                reason = f"its worker died ({pool.death}) and a new one failed: {exc}"
                self._finish_safely(trial_id, "failed", reason)
                return
        if status in ("queued", "running"):
            log.error("fast trial %s failed: its worker process died (%s)", trial_id, pool.death)
            when = "during" if status == "running" else "before"
            reason = f"the fast-trial worker process died {when} the trial ({pool.death})"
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


# ---------------------------------------------------------------------------------------------
# Live trials.


class LiveLink:
    """What a live trial needs from the running console (a
    :class:`~controller.runtime.port.ConsolePort`, thread or process): its ring, its rate,
    the slider (scripted trials set it), its events and its snapshot."""

    def __init__(self, console: ConsolePort) -> None:
        self.console = console
        self.ring = console.ring
        self.rate_hz = float(console.config.rate_hz)

    @property
    def emg_settable(self) -> bool:
        """Whether the EMG level can be set (the slider is the active source)."""
        return self.console.emg_settable

    def set_emg(self, level: float) -> None:
        """Set the EMG level the loop polls (any thread; the next tick uses it)."""
        if not self.console.emg_settable:
            raise RuntimeError("the active EMG source cannot be set (it is not the slider)")
        self.console.set_emg_level(float(level))

    def emg_level(self) -> float | None:
        """The slider's level now (to restore after a scripted trial)."""
        return self.console.emg_level()

    def subscribe(self, listener: Callable[[dict[str, Any]], None]) -> Callable[[], None]:
        """Receive safety and runtime events (on the event dispatcher thread)."""
        return self.console.events.subscribe(listener)

    def snapshot(self) -> dict[str, Any]:
        """The live session's parameters: hand, plant, object, design, set point, version."""
        return json_safe({"software_version": controller.__version__, **self.console.snapshot()})


class LiveRun:
    """One live trial: a thread recording the ring (and, for a script, driving the EMG).

    Parameters
    ----------
    store, writer : TrialStore, SampleWriter
        Where the samples go (the writer thread batches them into transactions).
    link : LiveLink
        The running loop.
    trial_id : str
        The trial's row (already created, status ``queued``).
    steps : list of (t_s, E), optional
        EMG script; ``None`` for a recording (the operator drives the EMG).
    duration_s : float, optional
        Length of the trial; ``None`` records until :meth:`stop`.
    protocol : mapping
        The stored protocol (for metrics).
    poll_s : float
        Period of the driver loop, s (the EMG steps are applied within it).
    forward_s : float
        How often new ring samples go to the writer, s.
    stall_s : float
        The trial fails when the loop delivers no sample for this long, s (a stopped loop
        would otherwise keep a scripted trial waiting forever).
    on_exit : callable, optional
        Called with the trial id when the thread ends.
    """

    def __init__(
        self,
        store: TrialStore,
        writer: SampleWriter,
        link: LiveLink,
        trial_id: str,
        *,
        steps: list[tuple[float, float]] | None,
        duration_s: float | None,
        protocol: Mapping[str, Any],
        poll_s: float = 0.005,
        forward_s: float = 0.05,
        stall_s: float = 2.0,
        on_exit: Callable[[str], None] | None = None,
    ) -> None:
        self.store = store
        self.writer = writer
        self.link = link
        self.trial_id = trial_id
        self.steps = sorted(steps) if steps else None
        self.duration_s = duration_s
        self.protocol = dict(protocol)
        self.poll_s = poll_s
        self.forward_s = forward_s
        self.stall_s = stall_s
        self.on_exit = on_exit
        self.rate_hz = link.rate_hz
        self.n_target = None if duration_s is None else max(1, round(duration_s * self.rate_hz))
        self.seq_start: int | None = None
        self.t0_s: float | None = None
        self.recorded = 0
        self.gaps = 0
        self._end_status: str | None = None
        self._end_reason: str | None = None
        self._stop = threading.Event()
        self._started = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"trial-{trial_id}", daemon=True)

    # -- control from other threads ----------------------------------------------------------

    def start(self, timeout_s: float = 5.0) -> None:
        """Start the thread and wait until it has fixed its first sample."""
        self._thread.start()
        self._started.wait(timeout_s)

    def stop(self, status: str, reason: str | None = None) -> None:
        """End the trial early with ``status`` (``done`` for a recording's Stop, ``aborted``,
        ``interrupted``); returns at once, :meth:`join` waits."""
        if self._end_status is None:
            self._end_status, self._end_reason = status, reason
        self._stop.set()

    def join(self, timeout_s: float | None = None) -> bool:
        self._thread.join(timeout_s)
        return not self._thread.is_alive()

    @property
    def alive(self) -> bool:
        return self._thread.is_alive()

    def now(self) -> tuple[int, float]:
        """The newest recorded loop sample as trial ``(seq, t_s)``."""
        if self.seq_start is None:
            return 0, 0.0
        seq = max(0, self.link.ring.next_seq - 1 - self.seq_start)
        return seq, seq / self.rate_hz

    # -- thread ------------------------------------------------------------------------------

    def _run(self) -> None:
        ring = self.link.ring
        unsubscribe: Callable[[], None] = lambda: None  # noqa: E731
        previous_level = self.link.emg_level()
        try:
            if not self.store.mark_running(self.trial_id):
                raise RuntimeError(f"trial {self.trial_id} was not queued")
            unsubscribe = self.link.subscribe(self._on_event)
            k = 0
            if self.steps is not None:
                level = 0.0  # the script's level before its first step
                while k < len(self.steps) and self.steps[k][0] <= 0.0:
                    level = self.steps[k][1]
                    k += 1
                self.link.set_emg(level)
            # The tick in progress may have polled the old level; the next one cannot have.
            self.seq_start = ring.next_seq + (1 if self.steps is not None else 0)
            # Where the trial starts in the loop's stream, stored at once: after a crash it
            # tells how much of the session the stored samples cover.
            snapshot = dict(self.store.get_trial(self.trial_id).snapshot or {})
            snapshot["live"] = {"seq_start": self.seq_start}
            self.store.update_trial(self.trial_id, snapshot=snapshot)
            self._started.set()
            next_seq = self.seq_start
            last_forward = time.monotonic()
            last_progress = last_forward
            last_head, last_head_change = ring.next_seq, last_forward
            while True:
                head = ring.next_seq
                trial_seq = max(0, head - self.seq_start)
                if self.steps is not None:
                    t_trial = trial_seq / self.rate_hz
                    while k < len(self.steps) and self.steps[k][0] <= t_trial + 0.5 / self.rate_hz:
                        self.link.set_emg(self.steps[k][1])
                        k += 1
                done = self.n_target is not None and trial_seq >= self.n_target
                now = time.monotonic()
                if done or self._stop.is_set() or now - last_forward >= self.forward_s:
                    next_seq = self._forward(next_seq)
                    last_forward = now
                if now - last_progress >= 0.5 and self.n_target:
                    self.store.update_trial(
                        self.trial_id, progress=min(100.0, 100.0 * self.recorded / self.n_target)
                    )
                    last_progress = now
                if done and (self.n_target is None or next_seq - self.seq_start >= self.n_target):
                    if self.steps is None:  # a recording that reached its maximum duration
                        self._note_max_duration()
                    break
                if self._stop.is_set():
                    break
                if head != last_head:
                    last_head, last_head_change = head, now
                elif now - last_head_change > self.stall_s:
                    self._end_status = "failed"
                    self._end_reason = (
                        f"the control loop delivered no samples for {self.stall_s:g} s "
                        "(stopped or tripped?)"
                    )
                    break
                if self.writer.failure(self.trial_id) is not None:
                    self._end_status = "failed"
                    self._end_reason = self.writer.failure(self.trial_id)
                    break
                self._stop.wait(self.poll_s)
        except Exception as exc:
            log.exception("live trial %s crashed", self.trial_id)
            self._end_status, self._end_reason = "failed", f"{type(exc).__name__}: {exc}"
        finally:
            self._started.set()
            unsubscribe()
            if self.steps is not None and previous_level is not None:
                try:
                    self.link.set_emg(previous_level)
                except Exception:
                    log.exception("could not restore the EMG level after trial %s", self.trial_id)
            self._finish()
            if self.on_exit is not None:
                self.on_exit(self.trial_id)

    def _note_max_duration(self) -> None:
        """Store why a recording ended by itself (its ``max_duration_s``, capped by the
        server's ``max_recording_s``)."""
        try:
            self.store.add_event(
                self.trial_id,
                self.recorded / self.rate_hz,
                "max_duration",
                {"kind": "max_duration", "max_duration_s": self.duration_s,
                 "message": f"the recording reached its maximum duration ({self.duration_s:g} s)"},
            )  # fmt: skip
        except Exception:
            log.exception("could not store the end of recording %s", self.trial_id)

    def _forward(self, next_seq: int) -> int:
        """Send every new ring sample (up to the trial's end) to the writer; returns next seq."""
        assert self.seq_start is not None
        max_n = None
        if self.n_target is not None:
            max_n = max(0, self.seq_start + self.n_target - next_seq)
            if max_n == 0:
                return next_seq
        seq0, cols, dropped = self.link.ring.read_since(next_seq, max_n)
        n = len(cols["seq"])
        if dropped:
            self.gaps += 1
            self.store.add_event(
                self.trial_id,
                (next_seq - self.seq_start) / self.rate_hz,
                "gap",
                {"from_seq": next_seq - self.seq_start, "to_seq": seq0 - self.seq_start,
                 "dropped": dropped, "message": "telemetry ring overran; samples lost"},
            )  # fmt: skip
            log.error("trial %s: ring overran, %d samples lost", self.trial_id, dropped)
        if n == 0:
            return next_seq
        if self.t0_s is None:
            self.t0_s = float(cols["t_s"][0]) - (seq0 - self.seq_start) / self.rate_hz
        batch = {c: cols[c] for c in STORED_COLUMNS}
        batch["t_s"] = cols["t_s"] - self.t0_s
        self.writer.submit(self.trial_id, seq0 - self.seq_start, batch)
        self.recorded += n
        return seq0 + n

    def _on_event(self, event: Mapping[str, Any]) -> None:
        """Store a safety event with trial time (event dispatcher thread)."""
        if self.t0_s is None and self.seq_start is None:
            return
        if event.get("type", "event") != "event":
            return  # not a runtime event (e.g. a study's progress message)
        t_loop = event.get("t_s")
        t0 = self.t0_s if self.t0_s is not None else (self.seq_start or 0) / self.rate_hz
        t_trial = float(t_loop) - t0 if isinstance(t_loop, int | float) else self.now()[1]
        try:
            self.store.add_event(self.trial_id, t_trial, str(event.get("kind", "event")), event)
        except Exception:
            log.exception("could not store an event of trial %s", self.trial_id)

    def _finish(self) -> None:
        flushed = self.writer.flush(10.0)
        status = self._end_status or "done"
        reason = self._end_reason
        failure = self.writer.failure(self.trial_id)
        if failure is not None:
            status, reason = "failed", failure
        elif not flushed:
            status, reason = "failed", "the sample writer did not confirm the last batch"
        metrics = None
        snapshot_live = {"seq_start": self.seq_start, "t0_s": self.t0_s, "gaps": self.gaps,
                         "samples": self.recorded}  # fmt: skip
        try:
            record = self.store.get_trial(self.trial_id)
            snapshot = dict(record.snapshot or {})
            snapshot["live"] = snapshot_live
            self.store.update_trial(self.trial_id, snapshot=snapshot)
            if status in ("done", "aborted") and self.recorded:
                _, cols = self.store.read_samples(self.trial_id)
                metrics = compute_metrics(self.protocol, cols)
        except Exception:
            log.exception("metrics of trial %s failed", self.trial_id)
        # A recording's Stop ends it "done" before its maximum duration; a scripted trial must
        # have recorded all of its samples.
        short = self.n_target is not None and self.recorded < self.n_target
        if status == "done" and short and self.steps is not None:
            status, reason = "failed", f"recorded {self.recorded} of {self.n_target} samples"
        try:
            self.store.finish_trial(self.trial_id, status, metrics=metrics, error=reason)
            self.store.recount(self.trial_id)  # batches that landed after a writer failure
        except Exception:
            log.exception("could not finish trial %s", self.trial_id)
        self.writer.forget(self.trial_id)
        log.info(
            "live trial %s %s: %d samples, %d gaps", self.trial_id, status, self.recorded, self.gaps
        )
