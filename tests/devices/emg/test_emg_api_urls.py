"""check_api_url / ApiUrlPolicy (what a client may name in PUT /api/emg/source) and the
script reader's errors, which never quote a file (issue 11, item 6).

The same rules against a running ``myohand serve``: tests/security/test_bounds_and_urls.py.
"""

from __future__ import annotations

import json
import os
import socket
from pathlib import Path
from types import SimpleNamespace

import pytest

from controller.devices.emg.factory import (
    API_MAX_TIMEOUT_S,
    SCRIPT_OUTSIDE,
    ApiUrlPolicy,
    check_api_url,
    is_serial_device,
    make_emg_source,
)
from controller.devices.emg.script import MAX_SCRIPT_BYTES, MAX_STEPS, ScriptedEmg
from controller.sim.scenario import MAX_EMG_STEPS

SECRET = "h7-secret-content-1234"


@pytest.fixture
def folder(tmp_path: Path) -> Path:
    """A script folder with one good script, and a secret file beside it (outside)."""
    scripts = tmp_path / "scripts"
    (scripts / "sub").mkdir(parents=True)
    (scripts / "hold.json").write_text(json.dumps({"steps": [[0, 0.4]]}))
    (scripts / "sub" / "ramp.json").write_text(json.dumps([[0, 0.0], [1, 1.0]]))
    (tmp_path / "secret.json").write_text(json.dumps([[SECRET, 1]]))
    return scripts


def check(url: str, folder: Path | None, handlers: bool = False) -> str:
    return check_api_url(url, script_dir=folder, allow_url_handlers=handlers)


def test_kinds_the_page_offers_pass(folder: Path) -> None:
    assert check("slider", folder) == "slider"
    assert check(" lsl:MyEMG?channel=1 ", folder) == "lsl:MyEMG?channel=1"
    assert check("lsl-type:EMG", folder) == "lsl-type:EMG"
    assert check("brainflow:synthetic?channel=6", folder) == "brainflow:synthetic?channel=6"
    assert check("brainflow:cyton?serial_port=/dev/ttyUSB0", folder)
    devices = [
        "/dev/ttyUSB0", "/dev/ttyACM1", "/dev/ttyS0", "/dev/ttyAMA0", "/dev/tty.usbserial-1410",
        "/dev/serial/by-id/usb-FTDI_FT232R-if00-port0",
        "/dev/serial/by-path/pci-0000:00:14.0-usb-0:2:1.0", "COM3", r"\\.\COM12",
    ]  # fmt: skip
    for device in devices:
        assert is_serial_device(device), device
        assert check(f"serial://{device}?baud=230400", folder) == f"serial://{device}?baud=230400"


def test_script_names_resolve_inside_the_folder(folder: Path) -> None:
    hold = (folder / "hold.json").resolve()
    assert check("script:hold.json", folder) == f"script:{hold}"
    ramp = (folder / "sub" / "ramp.json").resolve()
    assert check("script:./sub/ramp.json", folder) == f"script:{ramp}"
    assert check(f"script:{hold}", folder) == f"script:{hold}"  # absolute, inside
    # what the check hands on builds (the loop's process needs no folder)
    assert isinstance(make_emg_source(check("script:hold.json", folder)), ScriptedEmg)
    os.symlink(folder / "hold.json", folder / "alias.json")  # a symlink inside, to inside
    assert check("script:alias.json", folder) == f"script:{hold}"


def test_script_escapes_get_one_answer_whether_or_not_the_target_exists(
    folder: Path, tmp_path: Path
) -> None:
    os.symlink(tmp_path / "secret.json", folder / "out.json")
    os.symlink(tmp_path / "missing.json", folder / "dangling.json")
    os.symlink("/etc", folder / "etc")
    os.symlink(folder / "loop-b", folder / "loop-a")
    os.symlink(folder / "loop-a", folder / "loop-b")
    escapes = [
        "script:../secret.json", "script:../missing.json",  # ..
        "script:sub/../../secret.json", "script:../../../../etc/passwd",
        "script:/etc/passwd", "script:/etc/no-such-file", f"script:{tmp_path / 'secret.json'}",
        f"script:{folder}/../secret.json",  # lexically inside, then ..
        "script:out.json", "script:dangling.json", "script:etc/passwd",  # symlinks out
        "script:loop-a",  # a symlink loop
        f"script:{folder}", "script:.",  # the folder itself
    ]  # fmt: skip
    for url in escapes:
        with pytest.raises(ValueError) as info:
            check(url, folder)
        assert str(info.value) == SCRIPT_OUTSIDE, url


def test_script_inside_but_missing_or_not_a_file(folder: Path) -> None:
    with pytest.raises(ValueError, match=r"no EMG script 'nope\.json'"):
        check("script:nope.json", folder)
    with pytest.raises(ValueError, match="not a regular file"):
        check("script:sub", folder)
    os.mkfifo(folder / "pipe.json")
    with pytest.raises(ValueError, match="not a regular file"):
        check("script:pipe.json", folder)
    with pytest.raises(ValueError, match="not enabled"):
        check("script:hold.json", None)
    with pytest.raises(ValueError, match="needs a file"):
        check("script:", folder)


@pytest.mark.parametrize(
    "target",
    ["socket://127.0.0.1:9", "rfc2217://127.0.0.1:9", "loop://", "spy://loop://",
     "hwgrep://.*", "alt://loop://", "cp2110://0001:0002:00", "/dev/tty", "/dev/tty1",
     "/dev/pts/0", "/etc/passwd", "/dev/ttyS0/../../etc/passwd", "/dev/serial/by-id/..",
     "/dev/serial/by-id/../../../etc/passwd", "COM0", "tty", "./ttyUSB0", "/dev/sda"],
)  # fmt: skip
def test_serial_takes_device_paths_only(folder: Path, target: str) -> None:
    assert not is_serial_device(target)
    with pytest.raises(ValueError, match="not accepted from the API"):
        check(f"serial://{target}", folder)
    with pytest.raises(ValueError, match="serial_port"):
        check(f"brainflow:cyton?serial_port={target}", folder)
    # the test setting lifts the serial rule
    assert check(f"serial://{target}", folder, handlers=True) == f"serial://{target}"


def test_socket_url_opens_no_connection(folder: Path) -> None:
    """The refusal comes before anything is built: a listener on loopback sees nothing."""
    with socket.socket() as srv:
        srv.bind(("127.0.0.1", 0))
        srv.listen(1)
        srv.settimeout(0.3)
        port = srv.getsockname()[1]
        with pytest.raises(ValueError):
            check(f"serial://socket://127.0.0.1:{port}", folder)
        with pytest.raises(TimeoutError):
            srv.accept()


@pytest.mark.parametrize("param", ["file=/etc/passwd", "ip_address=10.0.0.1", "ip_port=80",
                                   "ip_protocol=1", "other_info=x"])  # fmt: skip
def test_brainflow_file_and_network_parameters_are_refused(folder: Path, param: str) -> None:
    with pytest.raises(ValueError, match="only on the command line"):
        check(f"brainflow:playback_file?{param}&master_board=synthetic", folder)
    # the command line (the administrator) keeps them
    make_emg_source(f"brainflow:playback_file?{param}&master_board=synthetic")


def test_other_refusals(folder: Path) -> None:
    for url, message in [
        ("", "non-empty"),
        ("carrier-pigeon:1", "unknown EMG source"),
        ("COM3", "unknown EMG source"),
        ("slider\n", None),  # stripped: fine
        ("lsl:X\x00", "control characters"),
        (f"lsl:X?timeout={API_MAX_TIMEOUT_S + 1:g}", "timeout must be"),
        ("brainflow:synthetic?timeout=3600", "timeout must be"),
        ("serial://", "needs a device"),
    ]:
        if message is None:
            assert check(url, folder) == url.strip()
            continue
        with pytest.raises(ValueError, match=message):
            check(url, folder)


def test_policy_from_settings(tmp_path: Path) -> None:
    default = ApiUrlPolicy.from_settings(
        SimpleNamespace(emg_script_dir=None, data_dir=tmp_path, allow_serial_url_handlers=False)
    )
    assert default == ApiUrlPolicy(tmp_path / "scripts", False)
    chosen = ApiUrlPolicy.from_settings(
        SimpleNamespace(emg_script_dir=tmp_path / "s", data_dir=tmp_path,
                        allow_serial_url_handlers=True)
    )  # fmt: skip
    assert chosen.check("serial://loop://") == "serial://loop://"


# -- the script reader never quotes the file ---------------------------------------------------


@pytest.mark.parametrize(
    "content",
    [
        f"{SECRET}\n",  # not JSON at all (/etc/passwd-like)
        f'{{"steps": [[0, 0.5]], "{SECRET}": 1}}',  # unknown field
        f'{{"kind": "{SECRET}", "steps": [[0, 0.5]]}}',  # bad kind
        f'[["{SECRET}", 0.5]]',  # a step that is not numbers
        f'[[0, 0.5], ["{SECRET}"]]',
        "[[0, 0.5], [1, 777.25]]",  # a value beyond the cap
        "[[5, 0.5], [1, 0.25]]",
        f'{{"steps": [[0, 0.5]], "loop_s": "{SECRET}"}}',
        '{"steps": [[0, 0.5], [9, 0.2]], "loop_s": 3.5}',
        "[" * 100_000,  # deeper than the parser's recursion
        f'{{"steps": "{SECRET}"}}',
        f'"{SECRET}"',
    ],
)
def test_script_errors_never_quote_the_file(tmp_path: Path, content: str) -> None:
    path = tmp_path / "bad.json"
    path.write_text(content)
    with pytest.raises(ValueError) as info:
        ScriptedEmg.from_file(path)
    message = str(info.value)
    assert SECRET not in message and "777" not in message and "3.5" not in message, message
    assert "'" + str(path) + "'" in message  # it says which file


def test_script_reader_refuses_what_it_must_not_read(tmp_path: Path) -> None:
    binary = tmp_path / "blob.json"
    binary.write_bytes(b"\xff\xfe" + SECRET.encode())
    with pytest.raises(ValueError, match="not UTF-8") as info:
        ScriptedEmg.from_file(binary)
    assert SECRET not in str(info.value)
    big = tmp_path / "big.json"
    big.write_text(" " * (MAX_SCRIPT_BYTES + 1))
    with pytest.raises(ValueError, match="larger than"):
        ScriptedEmg.from_file(big)
    os.mkfifo(tmp_path / "fifo.json")  # opening would wait for a writer: refused at once
    with pytest.raises(ValueError, match="not a regular file"):
        ScriptedEmg.from_file(tmp_path / "fifo.json")
    with pytest.raises(ValueError, match="cannot read EMG script"):
        ScriptedEmg.from_file(tmp_path / "missing.json")
    many = tmp_path / "many.json"
    many.write_text(json.dumps([[i, 0.5] for i in range(MAX_STEPS + 1)]))
    with pytest.raises(ValueError, match=f"at most {MAX_STEPS} steps"):
        ScriptedEmg.from_file(many)
    assert MAX_EMG_STEPS == MAX_STEPS  # a trial document's bound is the same
