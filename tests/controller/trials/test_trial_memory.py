"""Memory held while reading and exporting a trial's samples (issue 6: no memory growth).

Finishing a live trial reads all its samples back for the metrics, and an export streams
them: a whole-trial ``fetchall`` (a tuple of Python floats per row, ~0.5 kB) or a large
export chunk made a transient of tens of MiB per trial, most of which the allocator kept
resident. The bounds here are on Python's traced allocations (tracemalloc: deterministic
byte counts of this code's objects), not on time or RSS.
"""

from __future__ import annotations

import math
import tracemalloc
from collections.abc import Callable
from pathlib import Path

import numpy as np

from controller.trials.service import TrialService
from controller.trials.store import READ_BLOCK_ROWS, STORED_COLUMNS, TrialStore

N_ROWS = 30_000
"""30 s of a 1 kHz trial: many read blocks and export chunks."""


def _columns(n: int) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(6)
    cols = {name: rng.normal(size=n) * 100.0 for name in STORED_COLUMNS}
    cols["t_s"] = np.arange(n) / 1000.0
    cols["xi_true_nmm"][::7] = math.nan  # stored as NULL
    return cols


def _store_with_trial(tmp_path: Path, n: int) -> tuple[TrialStore, str, dict[str, np.ndarray]]:
    store = TrialStore(tmp_path)
    tid = store.create_trial({"duration_s": n / 1000.0}, pace="realtime")
    cols = _columns(n)
    store.insert_samples(tid, 0, cols)
    return store, tid, cols


def _peak_bytes(fn: Callable[[], object]) -> int:
    """Peak of the traced allocations while ``fn`` runs, above those at its start, bytes."""
    tracemalloc.start()
    try:
        base, _ = tracemalloc.get_traced_memory()
        fn()
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    return peak - base


def test_read_samples_in_blocks_returns_every_row_in_order(tmp_path: Path) -> None:
    n = 2 * READ_BLOCK_ROWS + 7
    store, tid, cols = _store_with_trial(tmp_path, n)
    with store:
        seq, back = store.read_samples(tid)
        assert seq.dtype == np.int64
        assert seq.tolist() == list(range(n))
        for name in STORED_COLUMNS:
            assert back[name].shape == (n,)
            assert back[name].flags.c_contiguous
            np.testing.assert_array_equal(back[name], cols[name])  # NaN where NULL
        start = READ_BLOCK_ROWS - 3
        seq, part = store.read_samples(tid, start_seq=start, limit=READ_BLOCK_ROWS + 5)
        assert seq.tolist() == list(range(start, start + READ_BLOCK_ROWS + 5))
        np.testing.assert_array_equal(part["emg"], cols["emg"][start : start + READ_BLOCK_ROWS + 5])
        seq, none = store.read_samples(tid, start_seq=n)
        assert seq.shape == (0,)
        assert all(none[name].shape == (0,) for name in STORED_COLUMNS)


def test_read_samples_holds_no_python_object_per_value(tmp_path: Path) -> None:
    store, tid, _ = _store_with_trial(tmp_path, N_ROWS)
    with store:
        out: list[tuple[np.ndarray, dict[str, np.ndarray]]] = []
        peak = _peak_bytes(lambda: out.append(store.read_samples(tid)))
    seq, back = out[0]
    result_bytes = seq.nbytes + sum(a.nbytes for a in back.values())
    # The result, one copy of it while it is assembled, and one block of rows as Python
    # objects: ~2.1x here. A fetchall of every row needs ~6.6x the result (each float a
    # 24-byte object plus its tuple slot), which is what this bound refuses.
    assert peak < 3.0 * result_bytes, (peak, result_bytes)


def test_csv_export_holds_a_small_part_of_the_trial_at_a_time(tmp_path: Path) -> None:
    store, tid, _ = _store_with_trial(tmp_path, N_ROWS)
    with store:
        service = TrialService(store, None)
        sizes: list[int] = []

        def stream() -> None:
            for text in service.samples_csv(tid):
                sizes.append(len(text))  # consumed and dropped, as a response does

        peak = _peak_bytes(stream)
    total = sum(sizes)
    assert len(sizes) > 2
    # ~0.7x the whole CSV here (one chunk being formatted, whatever the trial's length);
    # the former 10k-row chunks peaked at ~3.7x the whole CSV of this trial.
    assert peak < 1.5 * total, (peak, total)
