"""TelemetryRing in shared memory: same API, a writer in another process, no torn rows."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from collections.abc import Iterator

import numpy as np
import pytest

from controller.runtime.telemetry import TelemetryRing

COLS = ("t_s", "a", "b", "c")


def _row(seq: int) -> np.ndarray:
    return np.array([seq * 1e-3, 2.0 * seq + 1.0, -float(seq), float(seq) ** 0.5])


def _check(seq0: int, cols: dict[str, np.ndarray]) -> None:
    seqs = cols["seq"]
    assert np.array_equal(seqs, np.arange(seq0, seq0 + seqs.size))
    expected = np.array([_row(int(s)) for s in seqs]).reshape(-1, len(COLS))
    for i, name in enumerate(COLS):
        np.testing.assert_array_equal(cols[name], expected[:, i])


@pytest.fixture
def shared() -> Iterator[TelemetryRing]:
    ring = TelemetryRing.create_shared(COLS, 16)
    yield ring
    ring.unlink()


def test_a_reader_attached_by_name_sees_what_the_writer_appends(shared: TelemetryRing) -> None:
    name = shared.shared_name
    assert name is not None
    reader = TelemetryRing.attach(name)
    try:
        assert (reader.columns, reader.capacity, reader.next_seq) == (COLS, 16, 0)
        assert reader.latest() is None
        for seq in range(40):
            shared.append(_row(seq))
        assert reader.next_seq == 40
        seq0, cols, dropped = reader.read_since(20)
        # As in process memory: the slot the writer fills next (seq 24's) counts as unsafe.
        assert (seq0, dropped) == (25, 5)
        _check(seq0, cols)
        seq, sample = reader.latest()  # type: ignore[misc]
        assert seq == 39 and sample == dict(zip(COLS, _row(39).tolist(), strict=True))
    finally:
        reader.close()


def test_bind_moves_a_ring_with_its_samples_into_the_block(shared: TelemetryRing) -> None:
    ring = TelemetryRing(COLS, 16)
    for seq in range(5):
        ring.append(_row(seq))
    ring.bind(shared.shared_name)  # type: ignore[arg-type]
    assert ring.shared_name == shared.shared_name
    for seq in range(5, 12):
        ring.append(_row(seq))
    seq0, cols, dropped = shared.read_since(0)
    assert (seq0, cols["seq"].size, dropped) == (0, 12, 0)
    _check(seq0, cols)
    with pytest.raises(ValueError, match="already"):
        ring.bind(shared.shared_name)  # type: ignore[arg-type]
    ring.close()


def test_bind_refuses_a_block_of_another_layout(shared: TelemetryRing) -> None:
    with pytest.raises(ValueError, match="capacity"):
        TelemetryRing(COLS, 32).bind(shared.shared_name)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="columns"):
        TelemetryRing(("t_s", "x"), 16).bind(shared.shared_name)  # type: ignore[arg-type]


def test_close_keeps_the_last_samples_and_unlink_removes_the_block() -> None:
    ring = TelemetryRing.create_shared(COLS, 8)
    name = ring.shared_name
    assert name is not None and os.path.exists(f"/dev/shm/{name}")
    for seq in range(10):
        ring.append(_row(seq))
    ring.unlink()
    ring.unlink()  # idempotent
    assert ring.shared_name is None and not os.path.exists(f"/dev/shm/{name}")
    with pytest.raises(FileNotFoundError):
        TelemetryRing.attach(name)
    seq0, cols, _ = ring.read_since(3)
    _check(seq0, cols)
    assert ring.latest()[0] == 9  # type: ignore[index]


def test_attach_refuses_a_block_that_is_not_a_ring() -> None:
    from multiprocessing import shared_memory

    block = shared_memory.SharedMemory(create=True, size=8192)
    try:
        with pytest.raises(ValueError, match="not a telemetry ring"):
            TelemetryRing.attach(block.name)
    finally:
        block.close()
        block.unlink()


WRITER = textwrap.dedent(
    """
    import sys
    from multiprocessing import resource_tracker
    import numpy as np
    from controller.runtime.telemetry import TelemetryRing

    ring = TelemetryRing.attach(sys.argv[1])
    # The test process owns the block: this process's tracker must not unlink it at exit.
    resource_tracker.unregister("/" + sys.argv[1], "shared_memory")
    row = np.empty(len(ring.columns))
    for seq in range(int(sys.argv[2])):
        row[:] = seq  # every column holds the seq: a torn row cannot look whole
        ring.append(row)
    ring.close()
    """
)


def test_a_writer_in_another_process_never_yields_a_torn_row() -> None:
    """The seqlock across processes: readers race a writer on a small ring."""
    total = 200_000
    ring = TelemetryRing.create_shared(COLS, 64)
    name = ring.shared_name
    assert name is not None
    try:
        writer = subprocess.Popen([sys.executable, "-c", WRITER, name, str(total)])
        next_seq, seen, dropped_sum, latest_checked = 0, 0, 0, 0
        while True:
            finished = writer.poll() is not None
            seq0, cols, dropped = ring.read_since(next_seq)
            assert seq0 == next_seq + dropped
            seqs = cols["seq"]
            assert np.array_equal(seqs, np.arange(seq0, seq0 + seqs.size))
            for col in COLS:
                np.testing.assert_array_equal(cols[col], seqs.astype(float))
            latest = ring.latest()
            if latest is not None:
                assert all(v == latest[0] for v in latest[1].values())
                latest_checked += 1
            seen += seqs.size
            dropped_sum += dropped
            next_seq = seq0 + seqs.size
            if finished and next_seq == ring.next_seq:
                break
        assert writer.returncode == 0
        assert ring.next_seq == total and seen + dropped_sum == total
        assert seen > 0 and latest_checked > 0
    finally:
        ring.unlink()
