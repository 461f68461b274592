"""TelemetryRing: contiguous reads, overwrite accounting, concurrent readers."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from controller.runtime.telemetry import TelemetryRing

COLS = ("t_s", "a", "b")


def _row(seq: int) -> np.ndarray:
    # Each value is a known function of seq, so a torn or misplaced read is detectable.
    return np.array([seq * 1e-3, 2.0 * seq + 1.0, -(float(seq) ** 0.5)])


def _fill(ring: TelemetryRing, n: int) -> None:
    for _ in range(n):
        ring.append(_row(ring.next_seq))


def _check(seq0: int, cols: dict[str, np.ndarray]) -> None:
    seqs = cols["seq"]
    assert np.array_equal(seqs, np.arange(seq0, seq0 + seqs.size))
    expected = np.array([_row(int(s)) for s in seqs]).reshape(-1, 3)
    for i, name in enumerate(COLS):
        np.testing.assert_array_equal(cols[name], expected[:, i])


def test_reads_are_contiguous_and_resume_where_they_stopped() -> None:
    ring = TelemetryRing(COLS, capacity=64)
    _fill(ring, 10)
    seq0, cols, dropped = ring.read_since(0)
    assert (seq0, cols["seq"].size, dropped) == (0, 10, 0)
    _check(seq0, cols)
    _fill(ring, 5)
    seq0, cols, dropped = ring.read_since(10)
    assert (seq0, cols["seq"].size, dropped) == (10, 5, 0)
    _check(seq0, cols)
    seq0, cols, dropped = ring.read_since(15)
    assert (seq0, cols["seq"].size, dropped) == (15, 0, 0)


def test_max_n_returns_the_oldest_first() -> None:
    ring = TelemetryRing(COLS, capacity=64)
    _fill(ring, 30)
    seq0, cols, dropped = ring.read_since(3, max_n=7)
    assert (seq0, cols["seq"].size, dropped) == (3, 7, 0)
    _check(seq0, cols)


def test_wrap_around_and_dropped_count() -> None:
    ring = TelemetryRing(COLS, capacity=16)
    _fill(ring, 50)  # seq 0..49 written; slots hold 34..49
    seq0, cols, dropped = ring.read_since(20)
    # The slot the writer would fill next (seq 34's) counts as unsafe: 35..49 come back.
    assert (seq0, dropped) == (35, 15)
    assert seq0 + cols["seq"].size == 50
    _check(seq0, cols)
    # A reader that is not behind gets a block spanning the physical wrap point intact.
    seq0, cols, dropped = ring.read_since(45)
    assert (seq0, cols["seq"].size, dropped) == (45, 5, 0)
    _check(seq0, cols)


def test_latest_and_empty_ring() -> None:
    ring = TelemetryRing(COLS, capacity=8)
    assert ring.latest() is None
    assert ring.read_since(0)[1]["seq"].size == 0
    _fill(ring, 11)
    seq, sample = ring.latest()  # type: ignore[misc]
    assert seq == 10
    assert sample == dict(zip(COLS, _row(10).tolist(), strict=True))


def test_read_returns_copies() -> None:
    ring = TelemetryRing(COLS, capacity=8)
    _fill(ring, 4)
    _, cols, _ = ring.read_since(0)
    cols["a"][:] = -1.0
    _, again, _ = ring.read_since(0)
    assert again["a"][0] == 1.0


@pytest.mark.parametrize(
    ("columns", "capacity"),
    [((), 8), (("a", "a"), 8), (("seq",), 8), (COLS, 1), (COLS, 2.5)],
)
def test_bad_construction_is_refused(columns: tuple[str, ...], capacity: object) -> None:
    with pytest.raises(ValueError):
        TelemetryRing(columns, capacity=capacity)  # type: ignore[arg-type]


def test_bad_arguments_are_refused() -> None:
    ring = TelemetryRing(COLS, capacity=8)
    with pytest.raises(ValueError, match="next_seq"):
        ring.read_since(-1)
    with pytest.raises(ValueError, match="max_n"):
        ring.read_since(0, max_n=-2)


def test_concurrent_readers_see_every_sample_or_count_it_dropped() -> None:
    """One writer, four readers (two slow): each sample is seen intact or counted as dropped."""
    ring = TelemetryRing(COLS, capacity=256)
    total = 60_000
    errors: list[str] = []
    results: dict[int, tuple[int, int]] = {}
    done = threading.Event()

    def reader(idx: int, slow: bool) -> None:
        next_seq, seen, dropped_sum = 0, 0, 0
        while True:
            finished = done.is_set()
            seq0, cols, dropped = ring.read_since(next_seq)
            n = cols["seq"].size
            if seq0 != next_seq + dropped:
                errors.append(f"reader {idx}: seq0 {seq0} != {next_seq} + {dropped}")
            try:
                _check(seq0, cols)
            except AssertionError as exc:
                errors.append(f"reader {idx}: {exc}")
                return
            seen += n
            dropped_sum += dropped
            next_seq = seq0 + n
            if finished and next_seq == total:
                break
            if slow:
                threading.Event().wait(0.002)
        results[idx] = (seen, dropped_sum)

    threads = [threading.Thread(target=reader, args=(i, i >= 2)) for i in range(4)]
    for t in threads:
        t.start()
    _fill(ring, total)
    done.set()
    for t in threads:
        t.join(30)
    assert not errors, errors[:3]
    assert sorted(results) == [0, 1, 2, 3]
    for seen, dropped in results.values():
        assert seen + dropped == total
