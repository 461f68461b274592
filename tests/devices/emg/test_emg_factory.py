"""make_emg_source: URL forms, options, clear errors, lazy imports; ScriptedEmg files."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from controller.devices.emg.brainflow import BrainFlowEmg
from controller.devices.emg.factory import make_emg_source
from controller.devices.emg.lsl import LslEmg
from controller.devices.emg.script import ScriptedEmg, synthetic_emg
from controller.devices.emg.serial_emg import SerialEmg
from controller.devices.emg.slider import SliderEmg


def test_url_forms(tmp_path: Path) -> None:
    script = tmp_path / "steps.json"
    script.write_text(json.dumps({"kind": "steps", "steps": [[0, 0.0], [2, 1.0]]}))
    assert isinstance(make_emg_source("slider"), SliderEmg)
    assert isinstance(make_emg_source(f"script:{script}"), ScriptedEmg)

    lsl = make_emg_source("lsl:MyEMG?channel=2&notch=50&timeout=1.5&rest=3&max=60")
    assert isinstance(lsl, LslEmg) and lsl.name == "MyEMG" and lsl.channels == (2,)
    assert lsl.resolve_timeout_s == 1.5
    assert lsl._params.notch_hz == 50.0
    assert (lsl._calibration.rest, lsl._calibration.max) == (3.0, 60.0)
    typed = make_emg_source("lsl-type:EMG?channel=0,1&mode=raw")
    assert isinstance(typed, LslEmg) and typed.stream_type == "EMG" and typed.channels == (0, 1)

    bf = make_emg_source("brainflow:synthetic?channel=6&envelope=rms")
    assert isinstance(bf, BrainFlowEmg) and bf.board_id == -1 and bf.channels == (6,)
    assert bf._params.envelope == "rms"
    pb = make_emg_source("brainflow:playback_file?file=/tmp/x.csv&master_board=synthetic")
    assert isinstance(pb, BrainFlowEmg) and pb.params == {"file": "/tmp/x.csv", "master_board": -1}
    assert isinstance(make_emg_source("brainflow:-1"), BrainFlowEmg)

    ser = make_emg_source("serial:///dev/ttyACM0?baud=230400&rate=2000&channels=2&channel=1")
    assert isinstance(ser, SerialEmg)
    assert (ser.device, ser.baud, ser.rate_hz, ser.n_channels, ser.channels) == (
        "/dev/ttyACM0",
        230400,
        2000.0,
        2,
        (1,),
    )
    assert make_emg_source("serial://loop://?mode=level").device == "loop://"  # type: ignore[attr-defined]


@pytest.mark.parametrize(
    ("url", "message"),
    [
        ("", "non-empty"),
        ("emg-o-matic", "unknown EMG source 'emg-o-matic'"),
        ("lsl:", "needs a stream name"),
        ("lsl-type:", "needs a stream type"),
        ("lsl:X?colour=red", "unknown option"),
        ("lsl:X?channel=a", "channel='a' must be an int"),
        ("lsl:X?notch=abc", "notch='abc' must be a number"),
        ("lsl:X?envelope_hz=30", "envelope_cutoff_hz"),
        ("lsl:X?rest=5&max=2", "max"),
        ("lsl:X?channel=1&channel=2", "given twice"),
        ("lsl:X?mode=odd", "mode"),
        ("brainflow:", "needs a board"),
        ("brainflow:toaster", "unknown BrainFlow board"),
        ("serial://", "needs a device"),
        ("serial:///dev/x?baud=fast", "baud='fast' must be an int"),
        ("script:", "needs a file"),
        ("script:/nonexistent/h7.json", "cannot read EMG script"),
    ],
)
def test_bad_urls_raise_value_error(url: str, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        make_emg_source(url)


def test_script_file_errors(tmp_path: Path) -> None:
    bad = tmp_path / "bad.json"
    for doc, message in (
        ("{", "not valid JSON"),
        (json.dumps({"steps": [[0, 0.5]], "speed": 2}), "unknown field"),
        (json.dumps({"kind": "ramp", "steps": [[0, 0.5]]}), "kind must be 'steps'"),
        (json.dumps([[1, 0.5], [0.5, 1.0]]), r"steps\[1\]: t_s must be after"),
        (json.dumps([[0, 3.0]]), r"steps\[0\]: E must be between 0 and 2"),
        (json.dumps([[0]]), r"steps\[0\] must be a pair"),
    ):
        bad.write_text(doc)
        with pytest.raises(ValueError, match=message):
            ScriptedEmg.from_file(bad)


def test_scripted_levels_hold_and_loop() -> None:
    src = ScriptedEmg([[0.5, 0.2], [1.0, 1.0], [2.0, 0.0]], start_s=10.0, loop_s=3.0)
    levels = [src.poll(10.0 + t).level for t in (0.0, 0.49, 0.5, 0.99, 1.0, 1.99, 2.0, 3.6, 4.2)]
    assert levels == [0.0, 0.0, 0.2, 0.2, 1.0, 1.0, 0.0, 0.2, 1.0]
    assert src.poll(11.0).age_s == 0.0
    first_poll = ScriptedEmg([[0.0, 0.3], [1.0, 0.6]])
    assert first_poll.poll(500.0).level == 0.3  # time starts at the first poll
    assert first_poll.poll(501.0).level == 0.6


def test_synthetic_emg_is_deterministic_and_follows_its_profile() -> None:
    a = synthetic_emg([[0, 0.0], [1.0, 1.0]], rate_hz=1000.0, duration_s=2.0, seed=4)
    b = synthetic_emg([[0, 0.0], [1.0, 1.0]], rate_hz=1000.0, duration_s=2.0, seed=4)
    assert (a == b).all() and a.shape == (2000,)
    assert a[:1000].std() == pytest.approx(5.0, rel=0.1)
    assert a[1000:].std() == pytest.approx(100.0, rel=0.1)


def test_building_sources_does_not_import_device_libraries() -> None:
    code = (
        "import sys\n"
        "from controller.devices.emg import make_emg_source\n"
        "make_emg_source('slider'); make_emg_source('lsl:X'); make_emg_source('serial:///dev/x')\n"
        "print('pylsl' in sys.modules, 'brainflow' in sys.modules)\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=60
    )
    assert out.stdout.split() == ["False", "False"]


@pytest.mark.parametrize(
    "url",
    [
        "serial:///dev/ttyS0?baud=99999999999999999999",
        "serial:///dev/ttyS0?baud=0",
        "serial:///dev/ttyS0?channels=100000000",
        "serial:///dev/ttyS0?rate=1e9",
    ],
)
def test_serial_options_are_bounded(url: str) -> None:
    with pytest.raises(ValueError, match="must be in"):
        make_emg_source(url)
