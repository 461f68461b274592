"""The fast-trial runner's worker process: started by the first trial, reused, replaced."""

from __future__ import annotations

import logging
import multiprocessing
import os
import signal
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from controller.sim import PRESETS, simulate
from controller.trials.fast_runner import FastRunner, FastRunnerStopped
from controller.trials.service import TrialConflict, TrialService
from controller.trials.store import FINAL_STATUSES, TrialRecord, TrialStore


@pytest.fixture
def store(tmp_path: Path) -> Iterator[TrialStore]:
    s = TrialStore(tmp_path / "data")
    yield s
    s.close()


def _doc(duration_s: float, seed: int = 3) -> dict:
    return {**PRESETS["paper-grasp"], "duration_s": duration_s, "seed": seed}


def _children() -> set[int]:
    return {p.pid for p in multiprocessing.active_children() if p.pid is not None}


def _wait_final(store: TrialStore, tid: str, timeout_s: float = 120.0) -> TrialRecord:
    deadline = time.monotonic() + timeout_s
    while True:
        record = store.get_trial(tid)
        if record.status in FINAL_STATUSES or time.monotonic() > deadline:
            return record
        time.sleep(0.02)


def test_start_and_stop_spawn_no_worker(store: TrialStore) -> None:
    before = _children()
    runner = FastRunner(store, mode="process")
    runner.start()
    runner.start()
    assert runner.worker_pid is None and runner.pending() == []
    assert _children() == before
    runner.stop()
    runner.stop()  # idempotent
    with pytest.raises(FastRunnerStopped):
        runner.submit("abc", _doc(0.1))
    service = TrialService(store, None, fast_mode="process")
    with service:
        assert service.fast.worker_pid is None and _children() == before
    with pytest.raises(TrialConflict, match="not running"):
        service.create(_doc(0.1))
    assert store.list_trials() == [] and _children() == before


def test_a_trial_submitted_to_a_stopped_runner_does_not_stay_queued(store: TrialStore) -> None:
    with TrialService(store, None, fast_mode="thread") as service:
        service.fast.stop()  # the runner stopped while the service still took requests
        with pytest.raises(TrialConflict, match="not running"):
            service.create(_doc(0.1))
    (record,) = store.list_trials()
    assert record.status == "interrupted" and record.error == "the trial service stopped"


def test_the_first_trial_starts_one_worker_that_later_trials_reuse(store: TrialStore) -> None:
    before = _children()
    runner = FastRunner(store, mode="process")
    runner.start()
    try:
        seeds = {store.create_trial(_doc(0.3, seed), pace="fast"): seed for seed in (1, 2)}
        barrier = threading.Barrier(2)

        def submit(tid: str, seed: int) -> None:
            barrier.wait()
            runner.submit(tid, _doc(0.3, seed))

        threads = [threading.Thread(target=submit, args=item) for item in seeds.items()]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join(30.0)
        pid = runner.worker_pid
        assert pid is not None and pid != os.getpid()
        assert _children() - before == {pid}  # two trials at once, one worker
        for tid, seed in seeds.items():
            record = _wait_final(store, tid)
            assert record.status == "done", record.error
            _, cols = store.read_samples(tid)
            expected = simulate(_doc(0.3, seed)).columns["xi_hat_nmm"]
            np.testing.assert_array_equal(cols["xi_hat_nmm"], expected)

        # An error inside the worker is reported on its trial and leaves the worker running.
        bad = store.create_trial({}, pace="fast")
        runner.submit(bad, {"duration_s": -1.0})
        record = _wait_final(store, bad)
        assert record.status == "failed"
        assert "ValidationError" in (record.error or "") and "duration_s" in (record.error or "")
        third = store.create_trial(_doc(0.2), pace="fast")
        runner.submit(third, _doc(0.2))
        assert _wait_final(store, third).status == "done"
        assert runner.worker_pid == pid
    finally:
        runner.stop()
    assert runner.worker_pid is None
    assert _children() == before  # the worker was joined


def test_a_killed_worker_fails_its_trial_and_is_replaced(
    store: TrialStore, caplog: pytest.LogCaptureFixture
) -> None:
    caplog.set_level(logging.INFO, logger="controller.trials.fast_runner")
    runner = FastRunner(store, mode="process")
    runner.start()
    try:
        long = store.create_trial(_doc(600.0), pace="fast")
        runner.submit(long, _doc(600.0))
        queued = store.create_trial(_doc(0.2), pace="fast")
        runner.submit(queued, _doc(0.2))
        deadline = time.monotonic() + 120
        while store.get_trial(long).status == "queued" and time.monotonic() < deadline:
            time.sleep(0.02)
        pid = runner.worker_pid
        assert pid is not None and store.get_trial(long).status == "running"
        os.kill(pid, signal.SIGKILL)

        killed = _wait_final(store, long)
        assert killed.status == "failed"
        assert killed.error == (
            f"the fast-trial worker process died during the trial (pid {pid}, killed by SIGKILL)"
        )
        # The trial queued behind it had not started: it runs on a new worker.
        retried = _wait_final(store, queued)
        assert retried.status == "done", retried.error
        assert retried.n_samples == 200
        new_pid = runner.worker_pid
        assert new_pid is not None and new_pid != pid
        assert f"replacing the fast-trial worker that died (pid {pid}, killed by SIGKILL)" in (
            caplog.text
        )
        after = store.create_trial(_doc(0.2), pace="fast")
        runner.submit(after, _doc(0.2))
        assert _wait_final(store, after).status == "done"
        assert runner.worker_pid == new_pid
    finally:
        runner.stop()
    assert store.integrity_check() == "ok"


def test_warm_starts_the_worker_before_the_first_trial(store: TrialStore) -> None:
    before = _children()
    with TrialService(store, None, fast_mode="process", warm_fast_worker=True) as service:
        pid = service.fast.worker_pid
        assert pid is not None and _children() - before == {pid}
        record = service.wait(service.create(_doc(0.2)).id, timeout_s=120)
        assert record.status == "done", record.error
        assert service.fast.worker_pid == pid
    assert _children() == before
