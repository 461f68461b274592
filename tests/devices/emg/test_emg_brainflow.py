"""BrainFlowEmg: the synthetic board streams, and a played-back recording's step shows in E."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from emg_rigs import mean_level, poll, wait_until

from controller.core.emg import Calibration
from controller.devices.emg.brainflow import BrainFlowEmg, board_id


def test_board_names_and_ids() -> None:
    from brainflow.board_shim import BoardIds

    assert board_id("synthetic") == BoardIds.SYNTHETIC_BOARD.value
    assert board_id("SYNTHETIC_BOARD") == BoardIds.SYNTHETIC_BOARD.value
    assert board_id("playback-file") == BoardIds.PLAYBACK_FILE_BOARD.value
    assert board_id("-1") == -1 and board_id(0) == 0
    with pytest.raises(ValueError, match="unknown BrainFlow board 'toaster'"):
        board_id("toaster")
    with pytest.raises(ValueError, match="unknown BrainFlow parameter 'colour'"):
        BrainFlowEmg("synthetic", params={"colour": "red"})


def test_synthetic_board_processes_its_emg_channels(brainflow_rig) -> None:
    """The rig reads EMG channel 6."""
    src = brainflow_rig.source
    src.open()
    from brainflow.board_shim import BoardShim

    stats = src.stats()
    assert stats["emg_rows"] == list(BoardShim.get_emg_channels(-1))
    processing = stats["processing"]
    assert processing["rate_hz"] == 250.0
    assert processing["band_hz"] == [20.0, pytest.approx(112.5)]  # 0.9 x Nyquist of 250 Hz
    assert processing["delay_ms"] < 30.0
    assert wait_until(lambda: math.isfinite(poll(src).rate_hz), timeout_s=3.0)
    # EMG channel 6 of the synthetic board is a 35 Hz sine (std ~80) plus noise: in band.
    # Its envelope is about (2 / pi) x 113 x 0.95 ~ 68, so E ~ 0.34 with max = 200.
    assert wait_until(lambda: 0.2 < poll(src).level < 0.5, timeout_s=3.0)


def _playback_file(path: Path, rest_s: float, burst_s: float) -> Path:
    from brainflow.board_shim import BoardShim
    from brainflow.data_filter import DataFilter

    fs, rows = 250, BoardShim.get_num_rows(-1)
    n_rest, n = round(rest_s * fs), round((rest_s + burst_s) * fs)
    data = np.zeros((rows, n))
    data[BoardShim.get_package_num_channel(-1)] = np.arange(n) % 256
    # BrainFlow paces the playback by the file's timestamps (and stamps samples anew).
    data[BoardShim.get_timestamp_channel(-1)] = 1000.0 + np.arange(n) / fs
    rms = np.where(np.arange(n) < n_rest, 5.0, 100.0)
    emg_row = BoardShim.get_emg_channels(-1)[0]
    data[emg_row] = np.random.default_rng(5).standard_normal(n) * rms
    DataFilter.write_file(data, str(path), "w")
    return path


def test_played_back_burst_raises_the_level_then_the_stream_goes_stale(tmp_path: Path) -> None:
    """A recording with a step from rest to a burst, replayed at 250 Hz by BrainFlow."""
    path = _playback_file(tmp_path / "emg.csv", rest_s=1.5, burst_s=1.5)
    src = BrainFlowEmg(
        "playback_file",
        params={"file": str(path), "master_board": "synthetic"},
        calibration=Calibration(rest=0.0, max=200.0),
    )
    try:
        src.open()
        assert wait_until(lambda: poll(src).age_s < 0.1, timeout_s=3.0)
        rest = mean_level(src, 0.5)
        assert wait_until(lambda: poll(src).level > 5 * rest + 0.05, timeout_s=3.0)
        assert poll(src).dropouts == 0
        # The file ends: no more samples, the age grows (the EMG watchdog's condition).
        assert wait_until(lambda: poll(src).age_s > 0.5, timeout_s=5.0)
    finally:
        src.close()
