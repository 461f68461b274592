"""EMG from a BrainFlow board (brainflow imported when a source is opened).

``BrainFlowEmg(board="synthetic")`` or any :class:`brainflow.board_shim.BoardIds` name
(case-insensitive, ``_BOARD`` optional: ``cyton``, ``ganglion``, ``playback_file``) or its
integer id; ``params`` fills :class:`brainflow.board_shim.BrainFlowInputParams`
(``serial_port``, ``mac_address``, ``ip_address``, ``ip_port``, ``ip_protocol``,
``other_info``, ``serial_number``, ``file``, ``master_board``, ``timeout``).

``channel`` indexes the board's EMG channels (``BoardShim.get_emg_channels``), 0-based; the
samples are raw EMG (the board's units, µV for biosignal boards) processed by
:class:`~controller.core.emg.EmgProcessor` at the board's sampling rate (250 Hz for the
synthetic board, so the band-pass is 20-112.5 Hz).

Clock and dropouts. ``age_s`` comes from the board's timestamp channel (Unix time), mapped to
the source's clock; a jump of the package-number channel (modulo 256) other than +1 counts as
a dropout.

Importing brainflow is lazy; opening the first board sets BrainFlow's (process-wide) board
logger to warnings, so its informational lines do not flood the console.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

from controller.core.emg import Calibration, EmgFilterParams
from controller.devices.emg._stream import Block, EmgSourceError, StreamEmgSource

logger = logging.getLogger(__name__)

READ_PERIOD_S = 0.01
"""Interval between reads of the board's ring buffer, s."""

PARAM_FIELDS: Mapping[str, type] = {
    "serial_port": str,
    "mac_address": str,
    "ip_address": str,
    "ip_port": int,
    "ip_protocol": int,
    "other_info": str,
    "serial_number": str,
    "file": str,
    "master_board": int,
    "timeout": int,
}
"""Fields of ``BrainFlowInputParams`` a source accepts, with their types."""


def _brainflow() -> Any:
    try:
        from brainflow import board_shim
    except ImportError as exc:  # pragma: no cover - brainflow is a declared extra
        raise EmgSourceError(
            "BrainFlow sources need brainflow: pip install 'myohand[devices]'"
        ) from exc
    return board_shim


def board_id(board: str | int) -> int:
    """The BrainFlow board id for a name (``synthetic``, ``CYTON_BOARD``) or an int."""
    if isinstance(board, bool):
        raise ValueError("board must be a name or an int id")
    if isinstance(board, int):
        return board
    text = board.strip()
    try:
        return int(text)
    except ValueError:
        pass
    ids = _brainflow().BoardIds
    key = text.upper().replace("-", "_")
    for candidate in (key, f"{key}_BOARD"):
        if candidate in ids.__members__:
            return int(ids[candidate].value)
    names = ", ".join(sorted(n.lower().removesuffix("_board") for n in ids.__members__))
    raise ValueError(f"unknown BrainFlow board {board!r}; known boards: {names}")


class BrainFlowEmg(StreamEmgSource):
    """Raw EMG from a BrainFlow board; see the module docstring.

    Parameters
    ----------
    board : str or int
        Board name or id.
    params : mapping, optional
        ``BrainFlowInputParams`` fields (:data:`PARAM_FIELDS`); ``master_board`` may be a name.
    channel : int or sequence of int
        Index (0-based) into the board's EMG channels.
    processing, calibration, clock
        As :class:`~controller.devices.emg._stream.StreamEmgSource`.
    """

    kind = "brainflow"

    def __init__(
        self,
        board: str | int = "synthetic",
        *,
        params: Mapping[str, object] | None = None,
        channel: int | Sequence[int] = 0,
        processing: EmgFilterParams | None = None,
        calibration: Calibration | None = None,
        clock: Callable[[], float] = time.perf_counter,
    ) -> None:
        super().__init__(
            channel=channel,
            mode="raw",
            processing=processing,
            calibration=calibration,
            clock=clock,
        )
        self.board_id = board_id(board)
        self.params = self._check_params(params or {})
        self._shim: Any = None
        self._emg_rows: list[int] = []
        self._ts_row = -1
        self._pkg_row = -1
        self._last_pkg = -1

    @staticmethod
    def _check_params(params: Mapping[str, object]) -> dict[str, object]:
        out: dict[str, object] = {}
        for key, value in params.items():
            if key not in PARAM_FIELDS:
                raise ValueError(
                    f"unknown BrainFlow parameter {key!r}; known: {', '.join(PARAM_FIELDS)}"
                )
            kind = PARAM_FIELDS[key]
            if key == "master_board" and isinstance(value, str):
                out[key] = board_id(value)
            elif kind is int:
                try:
                    out[key] = int(str(value))
                except ValueError as exc:
                    raise ValueError(f"BrainFlow parameter {key} must be an int") from exc
            else:
                out[key] = str(value)
        return out

    def _connect(self) -> tuple[float, int]:
        bs = _brainflow()
        shim_cls = bs.BoardShim
        shim_cls.set_log_level(int(bs.LogLevels.LEVEL_WARN.value))
        params = bs.BrainFlowInputParams()
        for key, value in self.params.items():
            setattr(params, key, value)
        # The playback board reports the master board's layout.
        relays = {
            int(bs.BoardIds.PLAYBACK_FILE_BOARD.value),
            int(bs.BoardIds.STREAMING_BOARD.value),
        }
        if self.board_id in relays and "master_board" not in self.params:
            raise EmgSourceError("the playback and streaming boards need master_board")
        master = self.params.get("master_board", self.board_id)
        layout_id = master if isinstance(master, int) else self.board_id
        try:
            rows = list(shim_cls.get_emg_channels(layout_id))
            rate_hz = float(shim_cls.get_sampling_rate(layout_id))
            self._ts_row = int(shim_cls.get_timestamp_channel(layout_id))
            self._pkg_row = int(shim_cls.get_package_num_channel(layout_id))
        except bs.BrainFlowError as exc:
            raise EmgSourceError(
                f"BrainFlow board {self.board_id} has no EMG channels: {exc}"
            ) from exc
        shim = shim_cls(self.board_id, params)
        try:
            shim.prepare_session()
            shim.start_stream(max(45000, round(rate_hz * 60)))
        except bs.BrainFlowError as exc:
            try:
                shim.release_session()
            except bs.BrainFlowError:
                logger.debug("releasing a board that failed to start")
            raise EmgSourceError(f"cannot start BrainFlow board {self.board_id}: {exc}") from exc
        self._shim = shim
        self._emg_rows = rows
        self._last_pkg = -1
        return rate_hz, len(rows)

    def _read(self) -> Block | None:
        shim = self._shim
        if shim is None:
            return None
        self._stop.wait(READ_PERIOD_S)
        data = shim.get_board_data()
        n = data.shape[1] if data.ndim == 2 else 0
        if n == 0:
            return None
        samples = np.ascontiguousarray(data[self._emg_rows].T, dtype=float)
        gaps = 0
        if self._pkg_row >= 0:
            pkg = data[self._pkg_row].astype(np.int64)
            prev = pkg[0] - 1 if self._last_pkg < 0 else self._last_pkg
            steps = np.diff(pkg, prepend=prev) % 256
            gaps = int(np.count_nonzero(steps != 1))
            self._last_pkg = int(pkg[-1])
        t_last = self._clock()
        if self._ts_row >= 0:
            ts_last = float(data[self._ts_row, -1])
            if math.isfinite(ts_last) and ts_last > 0:
                t_last -= max(time.time() - ts_last, 0.0)
        return Block(samples, t_last, gaps)

    def _disconnect(self) -> None:
        shim, self._shim = self._shim, None
        if shim is None:
            return
        for step in (shim.stop_stream, shim.release_session):
            try:
                step()
            except Exception as exc:  # a board that already went away must not fail close()
                logger.debug("BrainFlow %s: %s", step.__name__, exc)

    def _describe(self) -> dict[str, object]:
        return {"board_id": self.board_id, "params": dict(self.params), "emg_rows": self._emg_rows}
