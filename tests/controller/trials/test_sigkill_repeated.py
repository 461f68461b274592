"""Repeated SIGKILL of a recorder on one store file: it always opens, stays sound, loses nothing
committed (issue 6, durability).

Each round starts ``sigkill_recorder.py`` (the real ``TrialStore`` and ``SampleWriter``, a
recording fed with synthetic samples) on the same data directory and kills it with SIGKILL at
a seeded random moment: during start-up, at a random time, just after a reported commit,
aimed into the next commit, or during a WAL checkpoint. After every kill the parent opens
the store with its crash recovery and checks every trial ever recorded on the file (see
``sigkill_recorder.check_store``).
"""

from __future__ import annotations

import dataclasses
import importlib.util
import sqlite3
import sys
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np

from controller.trials.store import TrialStore


def _load_recorder() -> ModuleType:
    # tests/ is not a package (pytest's importlib mode): load the sibling module by path.
    path = Path(__file__).with_name("sigkill_recorder.py")
    spec = importlib.util.spec_from_file_location("sigkill_recorder", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("sigkill_recorder", module)
    spec.loader.exec_module(module)
    return module


rec = _load_recorder()

SEED = 6
ROUNDS = 20
# 5x the live rate, so each commit (every 0.25 s, the service's interval) is a longer
# transaction; batches every 5 ms, so the next commit's start is predictable to a few ms and
# the ``near_commit`` kills land inside it often; a WAL checkpoint every 0.2 s (SQLite's own
# comes every 1000 pages) for the ``in_checkpoint`` kills.
CONFIG = rec.RecorderConfig(
    rate_hz=5000.0, forward_s=0.005, flush_interval_s=0.25, checkpoint_s=0.2
)


def test_report_lines_are_whole_and_the_last_commit_wins() -> None:
    text = (
        "T abc 120 5.25\nS 170 5.3\nC 120 0\nS 220 5.35\nC 620 1\nS 270 5.4\nS 320 5.45\n"
        "C 1120 2\nC 16"  # killed mid-line
    )
    report = rec.ChildReport.parse(text)
    assert report.started and report.seq_base == 120 and report.t0_s == 5.25
    assert report.committed == 1120 and report.commits == 2 and report.submitted == 320
    assert report.submitted_after_commit == {0: 5.3, 1: 5.4}
    empty = rec.ChildReport.parse("T abc 0 1.")
    assert not empty.started and empty.committed == 0


def test_sample_values_are_a_function_of_seq_and_salt() -> None:
    seq = np.arange(0, 300, dtype=np.int64)
    a = rec.sample_values(seq, 1, 1000.0)
    np.testing.assert_array_equal(a["t_s"], seq / 1000.0)
    assert np.isnan(a["xi_true_nmm"][[0, 97, 194, 291]]).all()
    assert np.isfinite(a["xi_true_nmm"][1:97]).all()
    b = rec.sample_values(seq[150:], 1, 1000.0)
    np.testing.assert_array_equal(a["alpha_nmm"][150:], b["alpha_nmm"])
    assert not np.array_equal(a["alpha_nmm"], rec.sample_values(seq, 2, 1000.0)["alpha_nmm"])


def test_a_recorder_left_to_finish_reports_exactly_what_it_stored(tmp_path: Path) -> None:
    # The side channel is honest: a child stopping cleanly reports its whole stored prefix.
    data = tmp_path / "data"
    report_path = tmp_path / "report"
    n = rec.record(
        data, "clean", 3, report_path, rate_hz=5000.0, forward_s=0.02, checkpoint_s=0.1, max_s=0.5
    )
    report = rec.ChildReport.parse(report_path.read_text())
    assert report.committed == n and n >= 2500 and report.commits >= 1 and report.checkpoints
    with TrialStore(data) as store:
        record = store.get_trial("clean")
        assert record.status == "done" and record.kind == "recording" and record.n_samples == n
        seq, cols = store.read_samples("clean")
    np.testing.assert_array_equal(seq, np.arange(n))
    np.testing.assert_array_equal(cols["emg"], rec.sample_values(seq, 3, 5000.0)["emg"])


def test_schedule_is_seeded_and_covers_every_kind_of_kill() -> None:
    rounds = rec.make_schedule(SEED, ROUNDS, CONFIG)
    assert rounds == rec.make_schedule(SEED, ROUNDS, CONFIG)
    assert rounds[0].kill == "startup" and not rounds[0].resume
    assert {r.kill for r in rounds} == set(rec.KILL_KINDS)
    assert any(r.resume for r in rounds)
    assert len({r.trial_id for r in rounds}) >= 10  # many trials share the file


def test_repeated_sigkill_keeps_every_committed_sample(tmp_path: Path) -> None:
    data = tmp_path / "data"
    work = tmp_path / "work"
    work.mkdir()
    expected: dict[str, Any] = {}  # trial id -> rec.TrialExpectation
    problems: list[str] = []
    waited_for_commit = 0
    for rnd in rec.make_schedule(SEED, ROUNDS, CONFIG):
        result = rec.run_round(rnd, data, work, CONFIG)
        if rnd.kill in ("after_commit", "near_commit"):
            # These rounds kill only once the child reported the commit they wait for.
            assert result.report.commits >= rnd.commit, (rnd, result.stderr[-2000:])
            waited_for_commit += 1
        check = rec.check_store(data, expected, rnd, result, CONFIG)
        problems.extend(check.problems)
    assert problems == []
    assert waited_for_commit >= 5
    # Kills hit trials holding committed samples, and every trial kept its rows to the end.
    assert sum(1 for e in expected.values() if e.committed > 0) >= 5
    with TrialStore(data) as store:
        assert store.integrity_check() == "ok"
        for tid, want in expected.items():
            if want.created:
                assert store.count_samples(tid) == want.stored >= want.committed


def test_the_check_finds_holes_changed_rows_and_lost_commits(tmp_path: Path) -> None:
    # The parent's check must be able to fail: damage a recorded trial three ways.
    data = tmp_path / "data"
    report_path = tmp_path / "report"
    n = rec.record(data, "t", 5, report_path, rate_hz=5000.0, forward_s=0.02, max_s=0.2)
    report = rec.ChildReport.parse(report_path.read_text())
    rnd = rec.Round(0, "t", 5, False, "random", 0.2, 1)
    killed = rec.KillResult(-9, report, report.t0_s + 10.0, "")
    with TrialStore(data) as store:
        store.update_trial("t", status="interrupted")
        store.recount("t")
    clean = rec.check_store(data, {}, rnd, killed, rec.RecorderConfig(rate_hz=5000.0))
    assert clean.problems == [] and clean.stored == n and clean.integrity_ok

    conn = sqlite3.connect(data / "trials.sqlite3")
    conn.execute("UPDATE samples SET emg = emg + 1e-12 WHERE trial_id = 't' AND seq = 7")
    conn.execute("DELETE FROM samples WHERE trial_id = 't' AND seq = ?", (n // 2,))
    conn.execute("UPDATE trials SET n_samples = n_samples - 1 WHERE id = 't'")
    conn.commit()
    conn.close()
    claimed = dataclasses.replace(report, committed=n + 50)
    damaged = rec.check_store(
        data, {}, rnd, dataclasses.replace(killed, report=claimed), rec.RecorderConfig(5000.0)
    )
    text = "\n".join(damaged.problems)
    assert "not contiguous" in text and "rows differ in ['emg']" in text
    assert "lost committed samples" in text and damaged.lost_committed == 51
