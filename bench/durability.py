"""Repeated SIGKILL during recording (``python -m bench durability``; issue 6, durability).

Two procedures on one store file each, every kill checked before the next round starts:

1. **Recorder** (``MYOHAND_DURABILITY_ROUNDS`` rounds, default 100): the recorder child of
   ``tests/controller/trials/sigkill_recorder.py`` (the real ``TrialStore`` and
   ``SampleWriter`` at the live service's pacing: 1 kHz samples forwarded every 50 ms, a
   commit at least every 0.25 s, a WAL checkpoint every 0.2 s) is killed with SIGKILL at a
   seeded random moment (start-up, random, right after a commit, aimed into the next commit,
   during a checkpoint), a new trial per round or, one round in four, the previous trial
   taken up again. After each kill the store is opened with
   its crash recovery and every trial on the file is checked (``check_store``).
2. **Server** (``MYOHAND_DURABILITY_SERVER_ROUNDS`` rounds, default 5; 0 skips): ``myohand
   serve`` in its own process group records the live session (``POST /api/trials
   {"kind": "recording"}``); the bench polls the trial's ``n_samples`` (what a reader sees
   committed), kills the group with SIGKILL after a random 0.5-3 s, then checks the file the
   same way: integrity, every trial ``interrupted``, samples contiguous from 0, at least the
   last ``n_samples`` seen, earlier trials' rows unchanged (SHA-256 of their rows).

``MYOHAND_DURABILITY_SEED`` (default 6) seeds both schedules.

Figures (``durability.<name>``): rounds and kills; kills that landed inside a write
transaction or a checkpoint (SQLite's locks held just before the kill); integrity failures,
open failures and flushed samples lost (all must be 0); the loss window (samples generated but
not stored at a kill: max and p50, in samples and in ms of 1 kHz recording); the store's open
time after a crash, recovery included (p50, max). ``run()`` raises after its figures when any
check failed, so ``python -m bench`` reports the module FAILED.

Loopback only, every wait bounded; every child is killed and waited for.
"""

from __future__ import annotations

import contextlib
import hashlib
import importlib.util
import logging
import os
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from types import ModuleType
from typing import Any

import httpx
import numpy as np

from bench._serve import ROOT, spawn_serve

RECORDER = ROOT / "tests" / "controller" / "trials" / "sigkill_recorder.py"
SEED = 6


def _recorder() -> ModuleType:
    """The recorder child and harness module (it lives with its test; loaded by path)."""
    module = sys.modules.get("sigkill_recorder")
    if module is not None:
        return module
    spec = importlib.util.spec_from_file_location("sigkill_recorder", RECORDER)
    if spec is None or spec.loader is None:
        raise RuntimeError(f"cannot load {RECORDER}")
    module = importlib.util.module_from_spec(spec)
    sys.modules["sigkill_recorder"] = module
    spec.loader.exec_module(module)
    return module


def _env_int(name: str, default: int) -> int:
    value = int(os.environ.get(name, default))
    if value < 0:
        raise ValueError(f"{name} must be >= 0, got {value}")
    return value


@contextlib.contextmanager
def _quiet_recovery() -> Iterator[None]:
    """Silence the store's "marked N trial(s) interrupted" warning: here it is every round."""
    logger = logging.getLogger("controller.trials.store")
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        yield
    finally:
        logger.setLevel(level)


def _ms(values: list[float], q: float) -> float:
    return float(np.percentile(values, q)) * 1e3 if values else float("nan")


def recorder_rounds(n_rounds: int, seed: int = SEED) -> tuple[list[tuple[str, Any]], list[str]]:
    """Run the recorder procedure; returns ``(figures, problems)``."""
    rec = _recorder()
    config = rec.RecorderConfig(
        rate_hz=1000.0, forward_s=0.05, flush_interval_s=0.25, checkpoint_s=0.2
    )
    rounds = rec.make_schedule(seed, n_rounds, config)
    problems: list[str] = []
    kills = in_txn = in_ckpt = not_started = integrity_failures = open_failures = 0
    lost_committed = 0
    loss: list[int] = []
    open_s: list[float] = []
    expected: dict[str, Any] = {}
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="myohand-durability-") as tmp:
        data, work = Path(tmp) / "data", Path(tmp) / "work"
        work.mkdir()
        for rnd in rounds:
            result = rec.run_round(rnd, data, work, config)
            check = rec.check_store(data, expected, rnd, result, config)
            problems.extend(check.problems)
            kills += result.returncode == -signal.SIGKILL
            in_txn += result.in_write_transaction
            in_ckpt += result.in_checkpoint
            not_started += not result.report.started
            integrity_failures += check.opened and not check.integrity_ok
            open_failures += not check.opened
            lost_committed += check.lost_committed
            if result.report.started:
                loss.append(check.lost_unflushed)
            if check.opened:
                open_s.append(check.open_s)
    elapsed = time.perf_counter() - t0
    ms_per_sample = 1e3 / config.rate_hz
    figures: list[tuple[str, Any]] = [
        ("rounds", n_rounds),
        ("kills", kills),
        ("trials", len(expected)),
        ("rounds_resumed", sum(r.resume for r in rounds)),
        ("kills_before_trial_started", not_started),
        ("kills_in_write_transaction", in_txn),
        ("kills_in_checkpoint", in_ckpt),
        ("samples_stored", sum(e.stored for e in expected.values())),
        ("integrity_failures", integrity_failures),
        ("open_failures", open_failures),
        ("flushed_samples_lost", lost_committed),
        ("problems", len(problems)),
        ("loss_window_max_samples", max(loss, default=0)),
        ("loss_window_max_ms", max(loss, default=0) * ms_per_sample),
        ("loss_window_p50_ms", float(np.median(loss)) * ms_per_sample if loss else 0.0),
        ("store_open_after_crash_p50_ms", _ms(open_s, 50)),
        ("store_open_after_crash_max_ms", _ms(open_s, 100)),
        ("elapsed_s", elapsed),
    ]
    return figures, problems


# ---------------------------------------------------------------------------------------------
# Server variant.


def _start_server(data_dir: Path, log_path: Path) -> tuple[subprocess.Popen[bytes], str]:
    # Its own process group: the kill takes the loop process and the fast-trial worker too.
    proc, base = spawn_serve(data_dir, log_path, new_session=True)
    return proc, f"{base}/api"


def _kill_group(proc: subprocess.Popen[bytes]) -> None:
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGKILL)
    proc.wait(20.0)


def _rows_digest(store: Any, trial_id: str) -> str:
    digest = hashlib.sha256()
    for seq, cols in store.iter_samples(trial_id):
        digest.update(seq.tobytes())
        for name in sorted(cols):
            digest.update(cols[name].tobytes())
    return digest.hexdigest()


def server_rounds(n_rounds: int, seed: int = SEED) -> tuple[list[tuple[str, Any]], list[str]]:
    """Run the server procedure; returns ``(figures, problems)``."""
    from controller.trials.store import TrialStore

    rng = np.random.default_rng(seed + 1)
    problems: list[str] = []
    kills = integrity_failures = lost_committed = 0
    loss: list[int] = []
    open_s: list[float] = []
    digests: dict[str, tuple[int, str]] = {}
    with tempfile.TemporaryDirectory(prefix="myohand-durability-serve-") as tmp:
        data, log_path = Path(tmp) / "data", Path(tmp) / "serve.log"
        for i in range(n_rounds):
            tag = f"server round {i}"
            proc, base = _start_server(data, log_path)
            seen = ticks = 0
            tid = None
            try:
                r = httpx.post(
                    f"{base}/trials", json={"kind": "recording", "name": f"kill-{i}"}, timeout=10
                )
                if r.status_code != 201:
                    problems.append(f"{tag}: recording refused {r.status_code}: {r.text}")
                    continue
                tid = r.json()["id"]
                kill_at = time.monotonic() + float(rng.uniform(0.5, 3.0))
                while time.monotonic() < kill_at:
                    # A reader's view of what is committed: the live row count.
                    seen = int(httpx.get(f"{base}/trials/{tid}", timeout=5).json()["n_samples"])
                    time.sleep(0.05)
                ticks = int(httpx.get(f"{base}/health", timeout=5).json()["loop"]["ticks"])
            finally:
                kills += proc.poll() is None
                _kill_group(proc)
            t0 = time.perf_counter()
            try:
                store = TrialStore(data)
            except Exception as exc:
                problems.append(f"{tag}: the store does not open: {type(exc).__name__}: {exc}")
                continue
            open_s.append(time.perf_counter() - t0)
            try:
                integrity = store.integrity_check()
                if integrity != "ok":
                    integrity_failures += 1
                    problems.append(f"{tag}: integrity_check: {integrity}")
                record = store.get_trial(tid)
                if record.status != "interrupted":
                    problems.append(f"{tag}: trial {tid} is {record.status}, not interrupted")
                seq, _ = store.read_samples(tid)
                if not np.array_equal(seq, np.arange(len(seq))):
                    problems.append(f"{tag}: trial {tid} samples not contiguous from 0")
                if len(seq) < seen:
                    lost_committed += seen - len(seq)
                    problems.append(f"{tag}: {len(seq)} stored, {seen} seen committed")
                seq_start = int((record.snapshot or {}).get("live", {}).get("seq_start", 0))
                loss.append(max(0, ticks - (seq_start + len(seq))))
                for old, (n_old, digest) in digests.items():
                    if (store.count_samples(old), _rows_digest(store, old)) != (n_old, digest):
                        problems.append(f"{tag}: earlier trial {old} changed")
                digests[tid] = (len(seq), _rows_digest(store, tid))
            finally:
                store.close()
    figures: list[tuple[str, Any]] = [
        ("server_rounds", n_rounds),
        ("server_kills", kills),
        ("server_samples_stored", sum(n for n, _ in digests.values())),
        ("server_integrity_failures", integrity_failures),
        ("server_flushed_samples_lost", lost_committed),
        ("server_problems", len(problems)),
        # The loop's ticks read just before the kill, minus the samples stored: 1 tick = 1 ms.
        ("server_loss_window_max_ms", float(max(loss, default=0))),
        ("server_loss_window_p50_ms", float(np.median(loss)) if loss else 0.0),
        ("server_store_open_after_crash_max_ms", _ms(open_s, 100)),
    ]
    return figures, problems


def run() -> Iterator[tuple[str, Any]]:
    problems: list[str] = []
    seed = _env_int("MYOHAND_DURABILITY_SEED", SEED)
    with _quiet_recovery():
        figures, found = recorder_rounds(_env_int("MYOHAND_DURABILITY_ROUNDS", 100), seed)
    yield from figures
    problems.extend(found)
    n_server = _env_int("MYOHAND_DURABILITY_SERVER_ROUNDS", 5)
    if n_server:
        with _quiet_recovery():
            figures, found = server_rounds(n_server, seed)
        yield from figures
        problems.extend(found)
    if problems:
        raise RuntimeError("durability checks failed:\n" + "\n".join(problems[:20]))


if __name__ == "__main__":
    for name, value in run():
        text = f"{value:.6g}" if isinstance(value, float) else str(value)
        print(f"durability.{name}: {text}")
