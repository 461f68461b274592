"""The SQLite trial store: round trips, restart, crash recovery, migrations, integrity."""

from __future__ import annotations

import math
import sqlite3
from pathlib import Path

import numpy as np
import pytest

from controller.trials.store import (
    DB_FILENAME,
    SCHEMA_VERSION,
    STORED_COLUMNS,
    TrialNotFound,
    TrialStateError,
    TrialStore,
    migrate,
    schema_version,
)


def _columns(n: int, *, seed: int = 0, hardware: bool = False) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    cols = {name: rng.normal(size=n) * 100.0 for name in STORED_COLUMNS}
    cols["t_s"] = np.arange(n) / 1000.0
    cols["feedback_level"] = rng.integers(0, 5, size=n).astype(float)
    if hardware:
        cols["xi_true_nmm"] = np.full(n, math.nan)
    return cols


def test_samples_round_trip_exactly_with_nan_for_missing_truth(tmp_path: Path) -> None:
    with TrialStore(tmp_path) as store:
        tid = store.create_trial({"duration_s": 1.0}, pace="realtime", name="hw")
        cols = _columns(2500, hardware=True)
        assert store.insert_samples(tid, 0, cols) == 2500
        seq, back = store.read_samples(tid)
        assert seq.tolist() == list(range(2500))
        for name in STORED_COLUMNS:
            np.testing.assert_array_equal(back[name], cols[name])  # NaN == NaN here
        assert np.isnan(back["xi_true_nmm"]).all()
        chunks = list(store.iter_samples(tid, chunk=1000))
        assert [len(s) for s, _ in chunks] == [1000, 1000, 500]
        np.testing.assert_array_equal(
            np.concatenate([c["torque_nmm"] for _, c in chunks]), cols["torque_nmm"]
        )


def test_list_newest_first_and_filters(tmp_path: Path) -> None:
    with TrialStore(tmp_path) as store:
        ids = [store.create_trial({"i": i}, pace="fast", name=f"grasp-{i % 2}") for i in range(5)]
        store.update_trial(ids[1], status="running")
        assert [r.id for r in store.list_trials()] == ids[::-1]
        assert [r.id for r in store.list_trials(status="running")] == [ids[1]]
        assert [r.id for r in store.list_trials(name="grasp-1")] == [ids[3], ids[1]]
        assert [r.id for r in store.list_trials(limit=2, offset=1)] == [ids[3], ids[2]]


def test_restart_reads_back_identical(tmp_path: Path) -> None:
    cols = _columns(1234, seed=3)
    with TrialStore(tmp_path) as store:
        tid = store.create_trial(
            {"duration_s": 1.234, "emg": {"kind": "steps", "steps": [[0, 0.5]]}},
            pace="fast",
            name="restart",
            snapshot={"seed": 7, "software_version": "x"},
        )
        store.update_trial(tid, status="running", started_at="2026-01-01T00:00:00+00:00")
        store.insert_samples(tid, 0, cols)
        store.add_marker(tid, 0.5, "touch", seq=500)
        store.add_event(tid, 0.7, "trip", {"cause": "torque_limit"})
        store.finish_trial(tid, "done", metrics={"summary": {"n_segments": 1, "x": 1.5}})
        before = store.get_trial(tid)
    with TrialStore(tmp_path) as again:
        after = again.get_trial(tid)
        assert after == before
        assert after.status == "done" and after.progress == 100.0 and after.n_samples == 1234
        _, back = again.read_samples(tid)
        for name in STORED_COLUMNS:
            np.testing.assert_array_equal(back[name], cols[name])
        assert again.markers(tid) == [{"t_s": 0.5, "seq": 500, "label": "touch"}]
        assert again.events(tid) == [
            {"t_s": 0.7, "kind": "trip", "cause": {"cause": "torque_limit"}}
        ]
        assert again.recovered == []


def test_running_trials_are_interrupted_on_reopen(tmp_path: Path) -> None:
    store = TrialStore(tmp_path)
    running = store.create_trial({}, pace="realtime", status="running")
    queued = store.create_trial({}, pace="fast")
    done = store.create_trial({}, pace="fast")
    store.finish_trial(done, "done")
    store.close()
    # A worker process opening a live server's store must not "recover" its trials.
    with TrialStore(tmp_path, recover=False) as worker:
        assert worker.get_trial(running).status == "running"
    with TrialStore(tmp_path) as store2:
        assert sorted(store2.recovered) == sorted([running, queued])
        assert store2.get_trial(running).status == "interrupted"
        assert store2.get_trial(queued).status == "interrupted"
        assert store2.get_trial(done).status == "done"
        assert store2.integrity_check() == "ok"


def test_final_status_is_written_once(tmp_path: Path) -> None:
    with TrialStore(tmp_path) as store:
        tid = store.create_trial({}, pace="realtime", status="running")
        assert store.finish_trial(tid, "aborted", error="operator")
        assert not store.finish_trial(tid, "done")
        assert store.get_trial(tid).status == "aborted"
        with pytest.raises(TrialNotFound):
            store.finish_trial("nope", "done")


def test_delete_refuses_running_and_removes_everything(tmp_path: Path) -> None:
    with TrialStore(tmp_path) as store:
        tid = store.create_trial({}, pace="fast", status="running")
        store.insert_samples(tid, 0, _columns(10))
        store.add_marker(tid, 0.001, "m")
        with pytest.raises(TrialStateError):
            store.delete_trial(tid)
        store.finish_trial(tid, "done")
        store.delete_trial(tid)
        with pytest.raises(TrialNotFound):
            store.get_trial(tid)
        assert store.count_samples(tid) == 0 and store.markers(tid) == []
        with pytest.raises(TrialNotFound):
            store.delete_trial(tid)


def test_bad_values_name_the_field(tmp_path: Path) -> None:
    with TrialStore(tmp_path) as store:
        with pytest.raises(ValueError, match="pace"):
            store.create_trial({}, pace="slow")
        tid = store.create_trial({}, pace="fast")
        with pytest.raises(ValueError, match="status"):
            store.update_trial(tid, status="finished")
        with pytest.raises(ValueError, match="bogus"):
            store.update_trial(tid, bogus=1)
        with pytest.raises(ValueError, match="missing"):
            store.insert_samples(tid, 0, {"t_s": np.zeros(3)})


def test_migrates_a_version_1_file_to_the_newest(tmp_path: Path) -> None:
    path = tmp_path / DB_FILENAME
    conn = sqlite3.connect(path, isolation_level=None)
    assert migrate(conn, target=1) == 1
    conn.execute(
        "INSERT INTO trials (id, name, status, pace, created_at, protocol) "
        "VALUES ('old1', 'v1 trial', 'done', 'fast', '2026-01-01T00:00:00+00:00', '{}')"
    )
    conn.execute("INSERT INTO samples (trial_id, seq, t_s, emg) VALUES ('old1', 0, 0.0, 0.5)")
    columns = [r[1] for r in conn.execute("PRAGMA table_info(trials)")]
    assert "kind" not in columns
    conn.close()

    with TrialStore(tmp_path) as store:
        assert store.schema_version == SCHEMA_VERSION >= 2
        rec = store.get_trial("old1")
        assert (rec.name, rec.kind, rec.status, rec.n_samples) == (
            "v1 trial",
            "scripted",
            "done",
            1,
        )
        assert store.list_trials()[0].id == "old1"
        assert store.integrity_check() == "ok"


def test_a_newer_schema_is_refused(tmp_path: Path) -> None:
    TrialStore(tmp_path).close()
    conn = sqlite3.connect(tmp_path / DB_FILENAME)
    conn.execute(f"PRAGMA user_version = {SCHEMA_VERSION + 1}")
    conn.close()
    with pytest.raises(RuntimeError, match="newer"):
        TrialStore(tmp_path)


def test_wal_mode_and_stored_columns_match_the_sample_schema(tmp_path: Path) -> None:
    from controller.sim.samples import SAMPLE_COLUMNS

    assert tuple(SAMPLE_COLUMNS) == STORED_COLUMNS
    with TrialStore(tmp_path) as store:
        conn = store.open_sample_connection()
        assert conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
        assert conn.execute("PRAGMA synchronous").fetchone()[0] == 1  # NORMAL
        conn.close()
        assert schema_version(store._conn()) == SCHEMA_VERSION


def test_connections_of_ended_threads_are_closed_not_piled_up(tmp_path: Path) -> None:
    """A server's request threads come and go; each used the store once (issue 6: memory)."""
    import threading

    store = TrialStore(tmp_path)
    tid = store.create_trial({"duration_s": 1.0}, pace="fast")
    seen: list[sqlite3.Connection] = []

    def request() -> None:
        assert store.get_trial(tid).id == tid
        seen.append(store._conn())

    for _ in range(30):
        worker = threading.Thread(target=request)
        worker.start()
        worker.join()
        # This thread's connection, and at most the one of the thread that just ended.
        assert store.open_connections <= 2
    store.get_trial(tid)  # this thread reuses its own connection
    assert store.open_connections == 2  # and the last worker's, closed when a thread connects
    with pytest.raises(sqlite3.ProgrammingError, match="closed"):
        seen[0].execute("SELECT 1")
    alive = threading.Thread(target=lambda: store.get_trial(tid))
    alive.start()
    alive.join()
    assert store.open_connections == 2
    store.close()
    assert store.open_connections == 0
