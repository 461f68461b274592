"""The telemetry ring buffer: the only way samples leave the control thread.

One writer (the control loop) appends one sample per tick into preallocated numpy columns (the
sequence number of a sample is its position in the stream, so it needs no storage);
any number of readers (websocket tasks, the viser feeder, trials, ``GET /api/state``) copy
what they have not seen yet with :meth:`TelemetryRing.read_since`.

Synchronisation is seqlock style and lock free for the writer: the writer fills the slot of
sequence number ``s`` and only then publishes ``head = s + 1``; a reader copies the published
range and re-reads ``head`` afterwards, so any slot the writer may have reused during the copy
(sequence numbers below ``head_after - capacity + 1``) is discarded and counted as dropped.
Under CPython the attribute store of ``head`` is atomic and ordered after the slot writes.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

DEFAULT_CAPACITY = 1 << 16
"""Samples kept: 65.5 s at 1 kHz."""


class TelemetryRing:
    """Preallocated float64 columns with a sequence number per sample.

    Parameters
    ----------
    columns : sequence of str
        Column names, in the order :meth:`append` takes values.
    capacity : int
        Number of samples kept (a power of two is not required).
    """

    def __init__(self, columns: Sequence[str], capacity: int = DEFAULT_CAPACITY) -> None:
        if isinstance(capacity, bool) or not isinstance(capacity, int) or capacity < 2:
            raise ValueError(f"capacity must be an int >= 2, got {capacity!r}")
        names = tuple(columns)
        if not names or len(set(names)) != len(names) or "seq" in names:
            raise ValueError(f"columns must be unique, non-empty and not 'seq', got {names!r}")
        self.columns: tuple[str, ...] = names
        self.capacity = capacity
        self._data: NDArray[np.float64] = np.full((len(names), capacity), math.nan)
        self._index = {name: i for i, name in enumerate(names)}
        self._head = 0  # sequence number of the next sample; published after the slot is full

    @property
    def next_seq(self) -> int:
        """Sequence number the next appended sample will get (= samples appended so far)."""
        return self._head

    def append(self, row: NDArray[np.float64]) -> int:
        """Append one sample (hot path: control thread only, allocates no arrays).

        Parameters
        ----------
        row : ndarray, shape (n_columns,)
            Values in the order of :attr:`columns`.

        Returns
        -------
        int
            The sample's sequence number.
        """
        seq = self._head
        slot = seq % self.capacity
        self._data[:, slot] = row
        self._head = seq + 1  # publish last: readers never see a half-written slot as valid
        return seq

    def read_since(
        self, next_seq: int, max_n: int | None = None
    ) -> tuple[int, dict[str, NDArray[np.float64]], int]:
        """Copy the samples with sequence numbers ``>= next_seq`` (any thread).

        Parameters
        ----------
        next_seq : int
            First sequence number the reader has not seen (0 for everything kept).
        max_n : int, optional
            Return at most this many samples, the *oldest* first; the rest stay for the next call.

        Returns
        -------
        seq0 : int
            Sequence number of the first returned sample (the next ``next_seq`` is ``seq0 + n``).
        columns : dict of str to ndarray, shape (n,)
            Copies, one per column, plus ``"seq"`` (int64).
        dropped : int
            Samples after ``next_seq`` that were overwritten before this read (``seq0 - next_seq``
            when positive, else 0).
        """
        if next_seq < 0:
            raise ValueError(f"next_seq must be >= 0, got {next_seq}")
        if max_n is not None and max_n < 0:
            raise ValueError(f"max_n must be >= 0, got {max_n}")
        first = next_seq
        while True:
            head = self._head
            start = max(first, head - self.capacity)
            stop = head if max_n is None else min(head, start + max_n)
            block, seqs = self._copy(start, stop)
            head_after = self._head
            # Slots of seq < head_after - capacity + 1 may have been rewritten during the copy.
            oldest_safe = head_after - self.capacity + 1
            if start >= oldest_safe:
                break
            if stop <= oldest_safe:
                # Everything we copied went stale; start again from what is safe now.
                first = max(first, oldest_safe)
                continue
            cut = oldest_safe - start
            block, seqs, start = block[:, cut:], seqs[cut:], oldest_safe
            break
        out = {name: block[i] for i, name in enumerate(self.columns)}
        out["seq"] = seqs
        return start, out, max(0, start - next_seq)

    def _copy(self, start: int, stop: int) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
        n = max(0, stop - start)
        if n == 0:
            return np.empty((len(self.columns), 0)), np.empty(0, dtype=np.int64)
        a = start % self.capacity
        b = a + n
        if b <= self.capacity:
            return self._data[:, a:b].copy(), np.arange(start, stop, dtype=np.int64)
        first = self.capacity - a
        block = np.empty((len(self.columns), n))
        block[:, :first] = self._data[:, a:]
        block[:, first:] = self._data[:, : n - first]
        return block, np.arange(start, stop, dtype=np.int64)

    def latest(self) -> tuple[int, dict[str, float]] | None:
        """The newest sample as ``(seq, {column: value})``, or ``None`` before the first one."""
        while True:
            head = self._head
            if head == 0:
                return None
            seq = head - 1
            values = self._data[:, seq % self.capacity].tolist()
            if self._head - self.capacity < seq:  # slot not reused during the copy
                return seq, dict(zip(self.columns, values, strict=True))

    def column_index(self, name: str) -> int:
        """Position of column ``name`` in a row passed to :meth:`append`."""
        return self._index[name]
