"""The sample writer thread: every submitted sample lands, refusals are counted and visible."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from controller.trials.store import STORED_COLUMNS, TrialStore
from controller.trials.writer import SampleWriter


def _batch(seq0: int, n: int) -> dict[str, np.ndarray]:
    seq = np.arange(seq0, seq0 + n, dtype=float)
    return {name: seq * (i + 1) for i, name in enumerate(STORED_COLUMNS)}


def test_batches_of_two_trials_are_written_contiguously(tmp_path: Path) -> None:
    with TrialStore(tmp_path) as store:
        a = store.create_trial({}, pace="realtime", status="running")
        b = store.create_trial({}, pace="realtime", status="running")
        writer = SampleWriter(store, flush_interval_s=0.05)
        writer.start()
        try:
            for k in range(40):
                assert writer.submit(a, 50 * k, _batch(50 * k, 50))
                assert writer.submit(b, 7 * k, _batch(7 * k, 7))
            assert writer.flush(10.0)
            assert writer.written(a) == 2000 and writer.written(b) == 280
            stats = writer.stats()
            assert stats["rows_written"] == 2280 and stats["refused_samples"] == 0
            assert stats["pending_samples"] == 0
        finally:
            writer.stop()
        seq, cols = store.read_samples(a)
        assert seq.tolist() == list(range(2000))
        np.testing.assert_array_equal(cols["xi_hat_nmm"], np.arange(2000) * 4.0)
        assert store.count_samples(b) == 280
        assert store.get_trial(a).status == "running"


def test_stop_writes_what_is_queued(tmp_path: Path) -> None:
    with TrialStore(tmp_path) as store:
        tid = store.create_trial({}, pace="realtime", status="running")
        writer = SampleWriter(store, flush_interval_s=30.0)
        writer.start()
        for k in range(10):
            writer.submit(tid, 100 * k, _batch(100 * k, 100))
        writer.stop()
        assert store.count_samples(tid) == 1000


def test_a_full_queue_fails_the_trial_with_the_reason(tmp_path: Path) -> None:
    with TrialStore(tmp_path) as store:
        tid = store.create_trial({}, pace="realtime", status="running")
        other = store.create_trial({}, pace="realtime", status="running")
        # A long flush interval holds the first batch pending, so the second overflows.
        writer = SampleWriter(store, flush_interval_s=30.0, max_pending_samples=100)
        writer.start()
        assert writer.submit(tid, 0, _batch(0, 60))
        assert not writer.submit(tid, 60, _batch(60, 60))
        assert not writer.submit(tid, 120, _batch(120, 10))  # later batches refused too
        assert writer.submit(other, 0, _batch(0, 30))
        reason = writer.failure(tid)
        assert reason is not None and "queue full" in reason and "seq 60" in reason
        writer.stop()
        assert writer.stats()["refused_samples"] == 70
        rec = store.get_trial(tid)
        assert rec.status == "failed" and rec.error == reason
        assert store.count_samples(tid) == 60  # a contiguous prefix, nothing silently lost
        assert store.get_trial(other).status == "running"
        assert store.count_samples(other) == 30


def test_a_bad_batch_fails_only_its_trial(tmp_path: Path) -> None:
    with TrialStore(tmp_path) as store:
        a = store.create_trial({}, pace="realtime", status="running")
        b = store.create_trial({}, pace="realtime", status="running")
        writer = SampleWriter(store, flush_interval_s=30.0)
        writer.start()
        writer.submit(a, 0, _batch(0, 10))
        writer.submit(a, 5, _batch(5, 10))  # duplicate sequence numbers 5..9
        writer.submit(b, 0, _batch(0, 10))
        assert writer.flush(10.0)
        writer.stop()
        assert store.get_trial(a).status == "failed"
        assert "seq 5" in (store.get_trial(a).error or "")
        assert store.count_samples(a) == 10
        assert store.count_samples(b) == 10 and store.get_trial(b).status == "running"


def test_submit_to_a_stopped_writer_is_refused_not_lost(tmp_path: Path) -> None:
    with TrialStore(tmp_path) as store:
        tid = store.create_trial({}, pace="realtime", status="running")
        writer = SampleWriter(store)
        assert not writer.submit(tid, 0, _batch(0, 5))
        assert "not running" in (writer.failure(tid) or "")
        assert not writer.flush(0.1)
