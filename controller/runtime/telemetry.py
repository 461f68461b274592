"""The telemetry ring buffer: the only way samples leave the control thread.

One writer (the control loop) appends one sample per tick into preallocated numpy columns (the
sequence number of a sample is its position in the stream, so it needs no storage);
any number of readers (websocket tasks, the viser feeder, trials, ``GET /api/state``) copy
what they have not seen yet with :meth:`TelemetryRing.read_since`.

Synchronisation is seqlock style and lock free for the writer: the writer fills the slot of
sequence number ``s`` and only then publishes ``head = s + 1``; a reader copies the published
range and re-reads ``head`` afterwards, so any slot the writer may have reused during the copy
(sequence numbers below ``head_after - capacity + 1``) is discarded and counted as dropped.
A reader therefore never returns a torn row: the only slot being written is the one of
sequence number ``head``, which is never part of a published range, and a slot rewritten
during the copy is detected by the second read of ``head``.

The ring lives in process memory (the thread mode) or in a
:class:`multiprocessing.shared_memory.SharedMemory` block (the control loop in its own process,
:mod:`controller.runtime.process`): :meth:`TelemetryRing.create_shared` makes the block,
:meth:`TelemetryRing.attach` opens it in another process, :meth:`TelemetryRing.bind` moves an
existing ring (the one a :class:`~controller.runtime.console.Console` built) into it. The
algorithm is the same in both modes. Within a process CPython makes the ``head`` store atomic
and ordered after the slot writes; across processes the writer and the readers run truly in
parallel and the ordering is the CPU's: ``head`` is one aligned 64-bit word, and x86-64 keeps
stores in program order and loads in program order (TSO), which is what the seqlock needs.
(On a weakly ordered CPU, e.g. ARM, the cross-process mode has no memory barriers; run the
loop as a thread there.)

Each append may carry the wall time the sample was written (the loop passes the time its
torque was written, on its clock): two header words hold it with its sequence number, under a
seqlock of their own, for :meth:`TelemetryRing.latest_stamp` (the latency budget's
``publish`` stage, ``server.latency``).

Shared block layout: eight int64 header words (magic, number of columns, capacity, head,
the stamp's sequence number and its time in ns),
the column names (UTF-8, newline separated, :data:`NAMES_BYTES`), then the float64 columns,
``(n_columns, capacity)`` row major.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from multiprocessing import shared_memory

import numpy as np
from numpy.typing import NDArray

DEFAULT_CAPACITY = 1 << 16
"""Samples kept: 65.5 s at 1 kHz."""

MAGIC = 0x316E_6168_6F79_6D  # b"myohan1" little endian: a block made by this module
HEADER_WORDS = 8
NAMES_BYTES = 4096
"""Room for the column names in a shared block, bytes."""
_H_MAGIC, _H_COLUMNS, _H_CAPACITY, _H_HEAD, _H_STAMP_SEQ, _H_STAMP_NS = 0, 1, 2, 3, 4, 5
_DATA_OFFSET = HEADER_WORDS * 8 + NAMES_BYTES


def shared_size_bytes(n_columns: int, capacity: int) -> int:
    """Size of the shared block of a ring with ``n_columns`` and ``capacity``, bytes."""
    return _DATA_OFFSET + 8 * n_columns * capacity


def _validated(columns: Sequence[str], capacity: int) -> tuple[str, ...]:
    if isinstance(capacity, bool) or not isinstance(capacity, int) or capacity < 2:
        raise ValueError(f"capacity must be an int >= 2, got {capacity!r}")
    names = tuple(columns)
    if not names or len(set(names)) != len(names) or "seq" in names:
        raise ValueError(f"columns must be unique, non-empty and not 'seq', got {names!r}")
    if any(not isinstance(n, str) or not n or "\n" in n for n in names):
        raise ValueError(f"column names must be non-empty strings without newlines: {names!r}")
    if len("\n".join(names).encode()) > NAMES_BYTES:
        raise ValueError(f"column names take more than {NAMES_BYTES} bytes")
    return names


def _buffer(shm: shared_memory.SharedMemory) -> memoryview:
    buf = shm.buf
    if buf is None:
        raise ValueError(f"shared block {shm.name!r} is closed")
    return buf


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
        names = _validated(columns, capacity)
        self.columns: tuple[str, ...] = names
        self.capacity = capacity
        self._index = {name: i for i, name in enumerate(names)}
        self._shm: shared_memory.SharedMemory | None = None
        self._data: NDArray[np.float64] = np.full((len(names), capacity), math.nan)
        # head (sequence number of the next sample) lives in an int64 word, in process memory
        # here and in the shared block once shared; published after the slot is full.
        self._header: memoryview = memoryview(bytearray(8 * HEADER_WORDS)).cast("q")
        self._header[_H_STAMP_SEQ] = -1

    # ------------------------------------------------------------------ shared memory
    @classmethod
    def create_shared(
        cls, columns: Sequence[str], capacity: int = DEFAULT_CAPACITY, *, name: str | None = None
    ) -> TelemetryRing:
        """A new, empty ring in a new shared-memory block (this process owns and unlinks it).

        Parameters
        ----------
        columns, capacity
            As for the constructor.
        name : str, optional
            The block's name (``/dev/shm/NAME`` on Linux); a random one if omitted.
        """
        names = _validated(columns, capacity)
        shm = shared_memory.SharedMemory(
            name=name, create=True, size=shared_size_bytes(len(names), capacity)
        )
        ring = cls(names, capacity)
        encoded = "\n".join(names).encode()
        buf = _buffer(shm)
        buf[HEADER_WORDS * 8 : HEADER_WORDS * 8 + len(encoded)] = encoded
        header = buf[: HEADER_WORDS * 8].cast("q")
        header[_H_COLUMNS] = len(names)
        header[_H_CAPACITY] = capacity
        header[_H_HEAD] = 0
        header[_H_STAMP_SEQ] = -1
        header[_H_MAGIC] = MAGIC  # last: a half-initialised block is refused by attach
        ring._use_block(shm, header)
        ring._data[:] = math.nan
        return ring

    @classmethod
    def attach(cls, name: str) -> TelemetryRing:
        """Open the ring in the shared block ``name`` (made by :meth:`create_shared`).

        Raises ``FileNotFoundError`` if there is no such block and ``ValueError`` if the block
        is not a telemetry ring.
        """
        shm = shared_memory.SharedMemory(name=name)
        try:
            if shm.size < _DATA_OFFSET:
                raise ValueError(f"shared block {name!r} is too small for a telemetry ring")
            buf = _buffer(shm)
            header = buf[: HEADER_WORDS * 8].cast("q")
            try:
                if header[_H_MAGIC] != MAGIC:
                    raise ValueError(f"shared block {name!r} is not a telemetry ring")
                n_columns, capacity = int(header[_H_COLUMNS]), int(header[_H_CAPACITY])
                raw = bytes(buf[HEADER_WORDS * 8 : _DATA_OFFSET]).rstrip(b"\0")
                names = tuple(raw.decode().split("\n"))
                if len(names) != n_columns or shm.size < shared_size_bytes(n_columns, capacity):
                    raise ValueError(f"shared block {name!r} has an inconsistent ring header")
                ring = cls(names, capacity)
            except BaseException:
                header.release()
                raise
        except BaseException:
            shm.close()
            raise
        ring._use_block(shm, header)
        return ring

    def bind(self, name: str) -> None:
        """Move this ring into the shared block ``name`` (same columns and capacity).

        The samples appended so far and the head are copied in, then every later append and
        read goes to the block. Call it before the writer starts (not concurrently with
        :meth:`append`). Raises ``ValueError`` if the block's layout differs.
        """
        if self._shm is not None:
            raise ValueError(f"the ring is already in shared block {self._shm.name!r}")
        other = TelemetryRing.attach(name)
        if other.columns != self.columns or other.capacity != self.capacity:
            layout = (other.columns, other.capacity)
            other.close()
            raise ValueError(
                f"shared block {name!r} holds columns/capacity {layout}, "
                f"this ring {(self.columns, self.capacity)}"
            )
        shm, header, data = other._shm, other._header, other._data
        assert shm is not None
        other._shm = None  # the block now belongs to this ring
        data[:] = self._data
        head = self._header[_H_HEAD]
        self._data, self._shm = data, shm
        self._header = header
        self._header[_H_STAMP_SEQ] = -1
        self._header[_H_HEAD] = head

    def _use_block(self, shm: shared_memory.SharedMemory, header: memoryview) -> None:
        self._shm = shm
        self._header = header
        self._data = np.ndarray(
            (len(self.columns), self.capacity),
            dtype=np.float64,
            buffer=_buffer(shm),
            offset=_DATA_OFFSET,
        )

    @property
    def shared_name(self) -> str | None:
        """Name of the shared block the ring lives in, ``None`` in process memory."""
        return None if self._shm is None else self._shm.name

    def close(self) -> None:
        """Leave the shared block (idempotent; a no-op in process memory).

        The ring keeps a private copy of what the block held, so a late reader still gets the
        last samples. The block itself stays until :meth:`unlink` (and every process closed it).
        """
        shm = self._shm
        if shm is None:
            return
        data = self._data.copy()
        header = memoryview(bytearray(8 * HEADER_WORDS)).cast("q")
        header[_H_HEAD] = self._header[_H_HEAD]
        header[_H_STAMP_SEQ] = -1
        old = self._header
        self._data, self._header, self._shm = data, header, None
        old.release()
        shm.close()

    def unlink(self) -> None:
        """Close, then remove the shared block's name (idempotent; any process may do it)."""
        name = self.shared_name
        self.close()
        if name is None:
            return
        try:
            block = shared_memory.SharedMemory(name=name)
        except FileNotFoundError:
            return
        block.close()
        block.unlink()

    # ------------------------------------------------------------------ the ring
    @property
    def next_seq(self) -> int:
        """Sequence number the next appended sample will get (= samples appended so far)."""
        return int(self._header[_H_HEAD])

    def append(self, row: NDArray[np.float64], stamp_s: float = math.nan) -> int:
        """Append one sample (hot path: control thread only, allocates no arrays).

        Parameters
        ----------
        row : ndarray, shape (n_columns,)
            Values in the order of :attr:`columns`.
        stamp_s : float, optional
            When the sample was made, on the writer's clock (``time.perf_counter``), s;
            :meth:`latest_stamp` returns it. NaN (the default) leaves the last stamp.

        Returns
        -------
        int
            The sample's sequence number.
        """
        header = self._header
        seq = header[_H_HEAD]
        self._data[:, seq % self.capacity] = row
        if stamp_s == stamp_s:  # not NaN
            header[_H_STAMP_SEQ] = -1  # the stamp's own seqlock: invalid while written
            header[_H_STAMP_NS] = int(stamp_s * 1e9)
            header[_H_STAMP_SEQ] = seq
        header[_H_HEAD] = seq + 1  # publish last: readers never see a half-written slot as valid
        return seq

    def read_since(
        self, next_seq: int, max_n: int | None = None
    ) -> tuple[int, dict[str, NDArray[np.float64]], int]:
        """Copy the samples with sequence numbers ``>= next_seq`` (any thread or process).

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
        header = self._header
        first = next_seq
        while True:
            head = header[_H_HEAD]
            start = max(first, head - self.capacity)
            stop = head if max_n is None else min(head, start + max_n)
            block, seqs = self._copy(start, stop)
            head_after = header[_H_HEAD]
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
        header = self._header
        while True:
            head = header[_H_HEAD]
            if head == 0:
                return None
            seq = head - 1
            values = self._data[:, seq % self.capacity].tolist()
            if header[_H_HEAD] - self.capacity < seq:  # slot not reused during the copy
                return seq, dict(zip(self.columns, values, strict=True))

    def latest_stamp(self) -> tuple[int, float] | None:
        """``(seq, stamp_s)`` of the newest sample appended with a stamp, ``None`` before one
        (or while the writer keeps rewriting it: a few tries, never a wait)."""
        header = self._header
        for _ in range(8):
            seq = header[_H_STAMP_SEQ]
            ns = header[_H_STAMP_NS]
            if seq >= 0 and header[_H_STAMP_SEQ] == seq:
                return int(seq), ns * 1e-9
        return None

    def column_index(self, name: str) -> int:
        """Position of column ``name`` in a row passed to :meth:`append`."""
        return self._index[name]
