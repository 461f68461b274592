"""The sample columns (:mod:`controller.columns`) in their CSV form.

In memory a run is a dict of equal-length numpy columns; on disk a CSV with a header line.
A NaN (``xi_true_nmm`` on real hardware) is an empty cell; floats are written with ``%.9g``
(nine significant digits: well below the sensors' resolution, and compact), integers as
integers.
"""

from __future__ import annotations

import io
from collections.abc import Mapping, Sequence
from typing import TextIO

import numpy as np
from numpy.typing import NDArray

from controller.columns import SAMPLE_COLUMNS

__all__ = ["SAMPLE_COLUMNS", "read_csv", "samples_to_csv_text", "write_csv"]


def _format_column(values: NDArray[np.generic]) -> list[str]:
    arr = np.asarray(values)
    if arr.dtype.kind in "iub":
        return [str(int(v)) for v in arr]
    arr = arr.astype(float)
    out = np.char.mod("%.9g", arr).astype(object)
    out[np.isnan(arr)] = ""
    return list(out)


def write_csv(
    columns: Mapping[str, NDArray[np.generic]],
    fp: TextIO,
    *,
    names: Sequence[str] | None = None,
) -> int:
    """Write ``columns`` as CSV (header, then one row per sample); return the number of rows.

    Parameters
    ----------
    columns : mapping of name -> 1-D array
        Equal-length columns.
    fp : text file
        Open for writing; ``newline=""`` is not needed (rows end with ``\\n``).
    names : sequence of str, optional
        Column order; default the mapping's order.

    Raises
    ------
    ValueError
        If a named column is missing or the lengths differ.
    """
    order = list(columns) if names is None else list(names)
    missing = [n for n in order if n not in columns]
    if missing:
        raise ValueError(f"missing columns: {', '.join(missing)}")
    lengths = {len(np.asarray(columns[n])) for n in order}
    if len(lengths) > 1:
        raise ValueError(f"columns differ in length: {sorted(lengths)}")
    n_rows = lengths.pop() if lengths else 0
    fp.write(",".join(order) + "\n")
    if n_rows == 0:
        return 0
    cells = [_format_column(np.asarray(columns[n])) for n in order]
    for row in zip(*cells, strict=True):
        fp.write(",".join(row))
        fp.write("\n")
    return n_rows


def samples_to_csv_text(
    columns: Mapping[str, NDArray[np.generic]], *, names: Sequence[str] | None = None
) -> str:
    """:func:`write_csv` into a string."""
    buf = io.StringIO()
    write_csv(columns, buf, names=names)
    return buf.getvalue()


def read_csv(fp: TextIO) -> dict[str, NDArray[np.float64]]:
    """Read a samples CSV back into float columns (empty cells -> NaN)."""
    header = fp.readline().strip()
    if not header:
        raise ValueError("CSV has no header line")
    names = header.split(",")
    rows = [line.rstrip("\n").split(",") for line in fp if line.strip()]
    data = np.full((len(rows), len(names)), np.nan)
    for i, row in enumerate(rows):
        if len(row) != len(names):
            raise ValueError(f"row {i + 1} has {len(row)} cells, header has {len(names)}")
        for j, cell in enumerate(row):
            if cell:
                data[i, j] = float(cell)
    return {name: data[:, j].copy() for j, name in enumerate(names)}
