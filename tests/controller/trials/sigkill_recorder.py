"""Repeated-SIGKILL durability: the recorder child (run as a script) and the parent's harness.

Child: ``python tests/controller/trials/sigkill_recorder.py --data-dir D --trial ID --salt K
--report FILE [--continue] [--rate-hz 1000] [--forward-s 0.05] [--flush-interval-s 0.25]
[--checkpoint-s 0] [--max-s 30]``.

It does what a live recording does to the store, with synthetic samples instead of the loop's
ring: opens the real :class:`~controller.trials.store.TrialStore` (with crash recovery, as
``myohand serve`` does), creates the trial as ``kind="recording"`` / ``queued`` and moves it to
``running`` with ``live.seq_start`` in its snapshot (as ``TrialService`` and ``LiveRun`` do),
then every ``forward_s`` submits the samples a ``rate_hz`` loop produced since the last forward
to the real :class:`~controller.trials.writer.SampleWriter`. With ``--continue`` an existing
trial is taken up again at its stored sample count, or created if it is missing (the real
recorder never resumes a trial; this mode makes one trial survive several kills).

Side channel: the report file, one line per fact, each written with a single ``os.write`` on an
``O_APPEND`` descriptor, so a SIGKILL leaves whole lines (the reader ignores a final line
without its newline):

- ``T <trial_id> <seq_base> <t0_monotonic_s>``: the trial is ``running``; sample
  ``seq_base + i`` is generated at ``t0 + i / rate_hz`` on ``time.monotonic`` (system-wide
  ``CLOCK_MONOTONIC``, so the parent can count what was generated before its kill);
- ``S <n_submitted> <t_monotonic_s>``: samples up to ``n_submitted - 1`` were submitted to
  the writer at that time;
- ``C <n_committed> <commits>``: samples ``0 .. n_committed - 1`` of the trial are committed;
- ``K <n> <t_monotonic_s>``: checkpoint ``n`` starts (with ``--checkpoint-s``, see
  :func:`record`).

"Committed" comes from :meth:`SampleWriter.written`, which the writer thread raises only after
``COMMIT`` returned; a reporter thread polls it every ``--poll-s`` and writes a ``C`` line on
every change, so a report can lag a commit by one poll period but never precede it. Batches of
one producer are committed in order, so the ``written`` samples after ``seq_base`` are the
prefix ``seq_base .. seq_base + written - 1``.

Sample values are :func:`sample_values` of ``(seq, salt)``: the parent recomputes them to check
that every stored row is intact.

Parent: :func:`make_schedule` (seeded kill moments), :func:`run_round` (spawn, wait, SIGKILL),
:func:`check_store` (reopen with recovery, ``integrity_check``, every trial's rows). Used by
``tests/controller/trials/test_sigkill_repeated.py`` and ``bench/durability.py``.
"""

from __future__ import annotations

import argparse
import fcntl
import logging
import math
import os
import signal
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from controller.trials.store import DB_FILENAME, STORED_COLUMNS, TrialNotFound, TrialStore
from controller.trials.writer import SampleWriter

log = logging.getLogger("sigkill_recorder")

NAN_EVERY = 97
"""Every 97th sample has NaN in ``xi_true_nmm`` (stored as NULL, read back as NaN)."""


def sample_values(
    seq: NDArray[np.int64], salt: int, rate_hz: float
) -> dict[str, NDArray[np.float64]]:
    """Synthetic sample columns, a deterministic function of ``seq`` and ``salt``.

    Parameters
    ----------
    seq : ndarray of int64, shape (n,)
        Trial sequence numbers.
    salt : int
        Distinguishes the trials of one file (a row copied into the wrong trial shows).
    rate_hz : float
        Sample rate: ``t_s = seq / rate_hz`` (s).

    Returns
    -------
    dict of str to ndarray of float64, shape (n,)
        One array per name of :data:`~controller.trials.store.STORED_COLUMNS`.
    """
    s = seq.astype(np.float64)
    out: dict[str, NDArray[np.float64]] = {}
    for i, name in enumerate(STORED_COLUMNS):
        if name == "t_s":
            out[name] = s / rate_hz
        else:
            # Irrational-looking values use all 52 mantissa bits: a torn or shifted row differs.
            out[name] = np.sin(s * (0.001 * (i + 1)) + salt) * (10.0 + i) + salt
    out["xi_true_nmm"] = np.where(seq % NAN_EVERY == 0, np.nan, out["xi_true_nmm"])
    return out


class _Report:
    """Whole-line appends to the report file (one ``write`` system call per line)."""

    def __init__(self, path: Path) -> None:
        self._fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
        self._lock = threading.Lock()

    def line(self, text: str) -> None:
        data = (text + "\n").encode()
        with self._lock:
            os.write(self._fd, data)

    def close(self) -> None:
        os.close(self._fd)


def _start_trial(store: TrialStore, trial_id: str, salt: int, resume: bool) -> int:
    """Create the recording, or with ``resume`` take up an existing one again (created if
    a kill came before its creation); returns the first sequence number to write."""
    if resume:
        try:
            store.update_trial(trial_id, status="running", ended_at=None, error=None)
        except TrialNotFound:
            pass
        else:
            return store.count_samples(trial_id)
    store.create_trial(
        {"kind": "recording", "name": f"sigkill-{salt}", "max_duration_s": None},
        pace="realtime",
        name=f"sigkill-{salt}",
        kind="recording",
        snapshot={"salt": salt},
        trial_id=trial_id,
    )
    if not store.mark_running(trial_id):
        raise RuntimeError(f"trial {trial_id} was not queued")
    store.update_trial(trial_id, snapshot={"salt": salt, "live": {"seq_start": 0}})
    return 0


def record(
    data_dir: Path,
    trial_id: str,
    salt: int,
    report_path: Path,
    *,
    resume: bool = False,
    rate_hz: float = 1000.0,
    forward_s: float = 0.05,
    flush_interval_s: float = 0.25,
    poll_s: float = 0.001,
    checkpoint_s: float = 0.0,
    max_s: float = 30.0,
) -> int:
    """Record until killed (or ``max_s`` s, then stop cleanly as ``done``); returns the
    number of samples of the trial committed at the end.

    With ``checkpoint_s > 0`` a thread on its own connection runs ``PRAGMA
    wal_checkpoint(PASSIVE)`` every ``checkpoint_s`` s, reporting ``K <n> <t_monotonic_s>``
    just before each: what SQLite's auto-checkpoint does every 1000 WAL pages (about 40 s of
    1 kHz recording), made frequent so that kills land in checkpoints."""
    report = _Report(report_path)
    store = TrialStore(data_dir)
    writer = SampleWriter(store, flush_interval_s=flush_interval_s)
    writer.start()
    base = _start_trial(store, trial_id, salt, resume)
    t0 = time.monotonic()
    report.line(f"T {trial_id} {base} {t0!r}")

    done = threading.Event()

    def reporter() -> None:
        last = -1
        while True:
            stopping = done.wait(poll_s)
            n = writer.written(trial_id)
            if n != last:
                report.line(f"C {base + n} {writer.stats()['commits']}")
                last = n
            if stopping:
                return

    def checkpointer() -> None:
        conn = store.open_sample_connection()
        try:
            k = 0
            while not done.wait(checkpoint_s):
                k += 1
                report.line(f"K {k} {time.monotonic()!r}")
                conn.execute("PRAGMA wal_checkpoint(PASSIVE)").fetchall()
        finally:
            conn.close()

    thread = threading.Thread(target=reporter, name="commit-reporter", daemon=True)
    thread.start()
    ckpt_thread = threading.Thread(target=checkpointer, name="checkpointer", daemon=True)
    if checkpoint_s > 0:
        ckpt_thread.start()
    next_seq = base
    while True:
        elapsed = time.monotonic() - t0
        head = base + int(elapsed * rate_hz)
        if head > next_seq:
            seq = np.arange(next_seq, head, dtype=np.int64)
            batch = sample_values(seq, salt, rate_hz)
            t_submit = time.monotonic()
            if not writer.submit(trial_id, next_seq, batch):
                raise RuntimeError(f"writer refused a batch: {writer.failure(trial_id)}")
            next_seq = head
            report.line(f"S {next_seq} {t_submit!r}")
        if elapsed >= max_s:
            break
        time.sleep(forward_s)
    writer.flush(10.0)
    writer.stop()
    done.set()
    thread.join(5.0)
    if checkpoint_s > 0:
        ckpt_thread.join(5.0)
    store.finish_trial(trial_id, "done")
    n = store.count_samples(trial_id)
    store.close()
    report.close()
    return n


# ---------------------------------------------------------------------------------------------
# Parent side: one round is spawn, wait, SIGKILL, reopen and check.

RECORDER = Path(__file__).resolve()
ROOT = RECORDER.parents[3]
KILL_KINDS = ("startup", "random", "after_commit", "near_commit", "in_checkpoint")


@dataclass(frozen=True)
class Round:
    """One scheduled kill.

    ``kill`` is ``startup`` (``delay_s`` after the spawn, during interpreter start, imports,
    store open or trial creation), ``random`` (``delay_s`` after the spawn), ``after_commit``
    (``delay_s`` after the child reported commit number ``commit``) or ``near_commit``
    (aimed into the next commit: the writer commits one flush interval after the first batch
    that follows commit ``commit`` reaches it, so the kill comes ``delay_s`` after that) or
    ``in_checkpoint`` (``delay_s`` after the child reported starting checkpoint ``commit``).
    """

    index: int
    trial_id: str
    salt: int
    resume: bool
    kill: str
    delay_s: float
    commit: int

    def __post_init__(self) -> None:
        if self.kill not in KILL_KINDS:
            raise ValueError(f"kill must be one of {KILL_KINDS}, got {self.kill!r}")
        if not self.delay_s >= 0:
            raise ValueError(f"delay_s must be >= 0, got {self.delay_s}")


@dataclass(frozen=True)
class RecorderConfig:
    """Pacing of the child: ``rate_hz`` samples per second, forwarded every ``forward_s`` s,
    committed at least every ``flush_interval_s`` s (the live service's default is 0.25 s),
    a WAL checkpoint every ``checkpoint_s`` s (0: only SQLite's own; then no
    ``in_checkpoint`` kills are scheduled)."""

    rate_hz: float = 1000.0
    forward_s: float = 0.05
    flush_interval_s: float = 0.25
    checkpoint_s: float = 0.0

    def __post_init__(self) -> None:
        for name in ("rate_hz", "forward_s", "flush_interval_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if not self.checkpoint_s >= 0:
            raise ValueError(f"checkpoint_s must be >= 0, got {self.checkpoint_s}")


def make_schedule(
    seed: int, n_rounds: int, config: RecorderConfig, *, resume_p: float = 0.25
) -> list[Round]:
    """A seeded random schedule: round 0 is killed at start-up on the fresh file (during
    interpreter start, the first migration or trial creation); later rounds draw their kill
    kind uniformly and, with probability ``resume_p``, take up the previous round's trial
    instead of starting a new one."""
    rng = np.random.default_rng(seed)
    kinds = KILL_KINDS if config.checkpoint_s > 0 else KILL_KINDS[:-1]
    rounds: list[Round] = []
    trial_id = ""
    salt = 0
    for i in range(n_rounds):
        kill = "startup" if i == 0 else str(rng.choice(kinds))
        resume = i > 0 and bool(rng.random() < resume_p)
        if not resume:
            trial_id, salt = f"t{seed:04d}r{i:04d}", i + 1
        commit = int(rng.integers(1, 4))
        if kill == "startup":
            delay = float(rng.uniform(0.0, 0.4))
        elif kill == "random":
            delay = float(rng.uniform(0.05, 1.5))
        elif kill == "after_commit":
            delay = float(rng.uniform(0.0, 0.003))
        elif kill == "in_checkpoint":
            # A checkpoint of a few dozen pages takes 1-2 ms; the parent sees its report
            # within about a millisecond, so most of these kills come at once.
            delay = float(rng.uniform(0.0, 0.001))
        else:
            # The writer starts the commit about 0.4 ms after the flush interval, the kill
            # comes about 0.5 ms after its aim, and 250 rows (0.25 s at 1 kHz) take ~1 ms.
            delay = float(rng.uniform(0.0, 0.001))
        rounds.append(Round(i, trial_id, salt, resume, kill, max(0.0, delay), commit))
    return rounds


@dataclass
class ChildReport:
    """What the child reported before its kill (whole lines only).

    ``submitted_after_commit`` maps a reported commit count to the ``time.monotonic`` (s) of
    the first batch submitted after that report; ``checkpoints`` maps a checkpoint's number to
    the time it started.
    """

    started: bool = False
    seq_base: int = 0
    t0_s: float = math.nan
    committed: int = 0
    commits: int = 0
    submitted: int = 0
    submitted_after_commit: dict[int, float] = field(default_factory=dict)
    checkpoints: dict[int, float] = field(default_factory=dict)

    @classmethod
    def parse(cls, text: str) -> ChildReport:
        rep = cls()
        complete = text[: text.rfind("\n") + 1] if "\n" in text else ""
        for line in complete.splitlines():
            parts = line.split()
            if parts[0] == "T":
                rep.started, rep.seq_base, rep.t0_s = True, int(parts[2]), float(parts[3])
                rep.committed = rep.seq_base
            elif parts[0] == "C":
                rep.committed, rep.commits = int(parts[1]), int(parts[2])
            elif parts[0] == "S":
                rep.submitted = int(parts[1])
                rep.submitted_after_commit.setdefault(rep.commits, float(parts[2]))
            elif parts[0] == "K":
                rep.checkpoints[int(parts[1])] = float(parts[2])
        return rep


# WAL-index locks of SQLite's unix VFS: POSIX record locks on bytes of the ``-shm`` file from
# offset 120 (``UNIX_SHM_BASE``): 120 is the write lock (held from a transaction's first write
# to its COMMIT or ROLLBACK), 121 the checkpoint lock (see sqlite's os_unix.c and wal.c).
_SHM_WRITE_LOCK = 120
_SHM_CHECKPOINT_LOCK = 121
_FLOCK = "hhqqi4x"  # struct flock on Linux x86-64 and aarch64: type, whence, start, len, pid


def sqlite_locks_held(db_path: Path) -> tuple[bool, bool]:
    """``(write, checkpoint)``: whether another process holds the WAL write lock (it is inside
    a write transaction) or the checkpoint lock of ``db_path`` now.

    Asks with ``F_GETLK``, which takes no lock, so the writer is not disturbed. A diagnostic
    of where a kill landed, read just before the kill (a lock can change in between).
    """
    try:
        fd = os.open(f"{db_path}-shm", os.O_RDONLY)
    except FileNotFoundError:
        return False, False
    try:
        held = []
        for offset in (_SHM_WRITE_LOCK, _SHM_CHECKPOINT_LOCK):
            query = struct.pack(_FLOCK, fcntl.F_WRLCK, os.SEEK_SET, offset, 1, 0)
            kind = struct.unpack(_FLOCK, fcntl.fcntl(fd, fcntl.F_GETLK, query))[0]
            held.append(kind != fcntl.F_UNLCK)
        return held[0], held[1]
    finally:
        os.close(fd)


@dataclass(frozen=True)
class KillResult:
    """A killed child: its exit code, what it reported, when it was killed (``time.monotonic``,
    s) and whether it held SQLite's write or checkpoint lock just before
    (:func:`sqlite_locks_held`)."""

    returncode: int
    report: ChildReport
    t_kill_s: float
    stderr: str
    in_write_transaction: bool = False
    in_checkpoint: bool = False

    def generated(self, config: RecorderConfig) -> int:
        """Samples of the trial the child had generated when it was killed (its clock)."""
        if not self.report.started:
            return 0
        return self.report.seq_base + int((self.t_kill_s - self.report.t0_s) * config.rate_hz)


def run_round(
    rnd: Round, data_dir: Path, work_dir: Path, config: RecorderConfig, *, timeout_s: float = 30.0
) -> KillResult:
    """Start the recorder child on ``data_dir``, kill it with SIGKILL as ``rnd`` says and
    return what it reported. The child is always dead when this returns."""
    report_path = work_dir / f"round{rnd.index:04d}.report"
    err_path = work_dir / f"round{rnd.index:04d}.stderr"
    cmd = [
        sys.executable, str(RECORDER), "--data-dir", str(data_dir), "--trial", rnd.trial_id,
        "--salt", str(rnd.salt), "--report", str(report_path),
        "--rate-hz", repr(config.rate_hz), "--forward-s", repr(config.forward_s),
        "--flush-interval-s", repr(config.flush_interval_s), "--max-s", repr(timeout_s),
        "--checkpoint-s", repr(config.checkpoint_s),
    ]  # fmt: skip
    if rnd.resume:
        cmd.append("--continue")
    env = {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]),
    }
    with err_path.open("wb") as err:
        proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=err)
        try:
            t_spawn = time.monotonic()
            if rnd.kill in ("startup", "random"):
                time.sleep(max(0.0, t_spawn + rnd.delay_s - time.monotonic()))
            else:
                deadline = t_spawn + timeout_s
                kill_at = math.nan
                while time.monotonic() < deadline and proc.poll() is None:
                    rep = ChildReport.parse(report_path.read_text() if report_path.exists() else "")
                    if rnd.kill == "after_commit" and rep.commits >= rnd.commit:
                        kill_at = time.monotonic() + rnd.delay_s
                        break
                    after = [t for k, t in rep.submitted_after_commit.items() if k >= rnd.commit]
                    if rnd.kill == "near_commit" and after:
                        kill_at = min(after) + config.flush_interval_s + rnd.delay_s
                        break
                    if rnd.kill == "in_checkpoint" and rnd.commit in rep.checkpoints:
                        kill_at = rep.checkpoints[rnd.commit] + rnd.delay_s
                        break
                    time.sleep(0.001)
                if math.isfinite(kill_at):
                    # sleep() overshoots by a millisecond or more on a busy machine, as long as
                    # a commit lasts: sleep to 3 ms before, then spin.
                    time.sleep(max(0.0, kill_at - 0.003 - time.monotonic()))
                    while time.monotonic() < kill_at:
                        pass
            locks = sqlite_locks_held(data_dir / DB_FILENAME)
            if proc.poll() is None:
                proc.send_signal(signal.SIGKILL)
            t_kill = time.monotonic()
        finally:
            if proc.poll() is None:
                proc.kill()
            proc.wait(timeout_s)
    text = report_path.read_text() if report_path.exists() else ""
    report = ChildReport.parse(text)
    return KillResult(proc.returncode, report, t_kill, err_path.read_text(), *locks)


@dataclass
class TrialExpectation:
    """What the parent knows of one trial: its salt, and how many samples were reported
    committed (the stored prefix must be at least that long, in every later round)."""

    salt: int
    committed: int = 0
    stored: int = 0
    created: bool = False


@dataclass(frozen=True)
class Check:
    """The store after one kill: problems found (empty when sound) and figures.

    ``opened`` and ``integrity_ok`` say whether the store opened and passed
    ``integrity_check``; ``lost_committed`` counts reported-committed samples missing (over
    every trial); ``stored`` is the round's trial's row count and ``lost_unflushed`` the samples
    it had generated but not stored (the loss window at this kill); ``open_s`` is the time to
    open the store, recovery included (s).
    """

    problems: list[str]
    opened: bool
    integrity_ok: bool
    lost_committed: int
    open_s: float
    stored: int
    lost_unflushed: int


def check_store(
    data_dir: Path,
    expected: dict[str, TrialExpectation],
    rnd: Round,
    result: KillResult,
    config: RecorderConfig,
) -> Check:
    """Open the store after a kill (with its crash recovery) and check every trial.

    Updates ``expected`` with what this round established. Problems: the child ended other
    than by SIGKILL, the store does not open, ``integrity_check`` is not ``ok``, a trial is
    not ``interrupted`` or its ``n_samples`` is not its row count, a reported trial is missing,
    samples are not contiguous from 0, fewer than reported committed, more than generated,
    a row differs from :func:`sample_values`, or a trial nobody created appears.
    """
    problems: list[str] = []
    tag = f"round {rnd.index} ({rnd.kill}, trial {rnd.trial_id})"
    if result.returncode != -signal.SIGKILL:
        problems.append(f"{tag}: child exited {result.returncode}: {result.stderr[-2000:]}")
    exp = expected.setdefault(rnd.trial_id, TrialExpectation(rnd.salt))
    exp.committed = max(exp.committed, result.report.committed)
    exp.created = exp.created or result.report.started
    t0 = time.perf_counter()
    try:
        store = TrialStore(data_dir)
    except Exception as exc:
        problems.append(f"{tag}: the store does not open: {type(exc).__name__}: {exc}")
        return Check(problems, False, False, 0, math.nan, 0, 0)
    open_s = time.perf_counter() - t0
    stored_now = 0
    lost_committed = 0
    integrity = ""
    try:
        integrity = store.integrity_check()
        if integrity != "ok":
            problems.append(f"{tag}: integrity_check: {integrity}")
        present = {r.id: r for r in store.list_trials(limit=1000)}
        unknown = sorted(set(present) - set(expected))
        if unknown:
            problems.append(f"{tag}: trials nobody created: {unknown}")
        for tid, want in expected.items():
            record = present.get(tid)
            if record is None:
                if want.created:
                    problems.append(f"{tag}: trial {tid} was reported created and is missing")
                continue
            if record.status != "interrupted":
                problems.append(f"{tag}: trial {tid} is {record.status}, not interrupted")
            seq, cols = store.read_samples(tid)
            n = len(seq)
            if record.n_samples != n:
                problems.append(f"{tag}: trial {tid} n_samples {record.n_samples} != {n} rows")
            if not np.array_equal(seq, np.arange(n)):
                problems.append(f"{tag}: trial {tid} samples not contiguous from 0")
            if n < want.committed:
                lost_committed += want.committed - n
                problems.append(
                    f"{tag}: trial {tid} lost committed samples: {n} stored, "
                    f"{want.committed} reported committed"
                )
            if tid != rnd.trial_id and n != want.stored:
                problems.append(f"{tag}: earlier trial {tid} changed: {want.stored} -> {n} rows")
            ref = sample_values(seq, want.salt, config.rate_hz)
            bad = [c for c in STORED_COLUMNS if not np.array_equal(cols[c], ref[c], equal_nan=True)]
            if bad:
                problems.append(f"{tag}: trial {tid} rows differ in {bad}")
            want.stored = n
            if tid == rnd.trial_id:
                stored_now = n
        generated = result.generated(config)
        if result.report.started and stored_now > generated:
            problems.append(f"{tag}: {stored_now} stored but only {generated} generated")
    finally:
        store.close()
    lost = max(0, result.generated(config) - stored_now) if result.report.started else 0
    ok = integrity == "ok"
    return Check(problems, True, ok, lost_committed, open_s, stored_now, lost)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="Record synthetic samples until killed.")
    parser.add_argument("--data-dir", type=Path, required=True)
    parser.add_argument("--trial", required=True)
    parser.add_argument("--salt", type=int, required=True)
    parser.add_argument("--report", type=Path, required=True)
    parser.add_argument("--continue", dest="resume", action="store_true")
    parser.add_argument("--rate-hz", type=float, default=1000.0)
    parser.add_argument("--forward-s", type=float, default=0.05)
    parser.add_argument("--flush-interval-s", type=float, default=0.25)
    parser.add_argument("--poll-s", type=float, default=0.001)
    parser.add_argument("--checkpoint-s", type=float, default=0.0)
    parser.add_argument("--max-s", type=float, default=30.0)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, stream=sys.stderr)
    record(
        args.data_dir,
        args.trial,
        args.salt,
        args.report,
        resume=args.resume,
        rate_hz=args.rate_hz,
        forward_s=args.forward_s,
        flush_interval_s=args.flush_interval_s,
        poll_s=args.poll_s,
        checkpoint_s=args.checkpoint_s,
        max_s=args.max_s,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
