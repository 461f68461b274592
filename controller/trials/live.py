"""The live recorder: trials recorded from the running control loop.

Scripted trials with ``pace: "realtime"`` and recordings of the live session.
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

import logging
import threading
import time
from collections.abc import Callable, Mapping
from typing import Any

import controller
from controller.identify.trial import trust_metrics
from controller.jsonsafe import json_safe
from controller.runtime.port import ConsolePort
from controller.trials.metrics import compute_metrics
from controller.trials.store import STORED_COLUMNS, TrialStore
from controller.trials.writer import SampleWriter

log = logging.getLogger(__name__)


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
                metrics["trust"] = trust_metrics(cols, snapshot, self.protocol)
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
