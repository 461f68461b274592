"""docs/serial-protocol.md: every worked hex example and the frame-type table hold."""

from __future__ import annotations

import binascii
import re
import struct
from pathlib import Path

import pytest

from controller.devices.serial.protocol import MESSAGE_TYPES, FrameParser, MsgType, decode_message

DOC = Path(__file__).resolve().parents[3] / "docs" / "serial-protocol.md"
TEXT = DOC.read_text(encoding="utf-8")
EXAMPLES = re.findall(r"```frame\n(\w+) seq=(\d+)((?: \w+=\S+)*)\n([0-9a-f ]+)\n```", TEXT)


def _field(text: str) -> int | float | tuple[float, ...]:
    """``7`` an int, ``-150.0`` a float, ``0.5,-2.0`` a tuple of floats (CTRL_DATA)."""
    if "," in text:
        return tuple(float(v) for v in text.split(","))
    return float(text) if "." in text else int(text)


def test_the_doc_has_an_example_of_every_type() -> None:
    assert {name for name, *_ in EXAMPLES} == {t.name for t in MsgType}


@pytest.mark.parametrize("example", EXAMPLES, ids=lambda e: e[0])
def test_worked_example(example: tuple[str, str, str, str]) -> None:
    name, seq_text, fields_text, hex_text = example
    fields = {k: _field(v) for k, v in re.findall(r"(\w+)=(\S+)", fields_text)}
    frame = bytes.fromhex(hex_text)
    msg_type = MsgType[name]
    # Independent of the encoder: the header, length and CRC as the doc's tables define them.
    assert frame[:2] == b"\xa5\x5a"
    assert frame[2] == len(frame) - 7
    assert frame[3] == msg_type
    assert frame[4] == int(seq_text)
    assert struct.unpack("<H", frame[-2:])[0] == binascii.crc_hqx(frame[2:-2], 0xFFFF)
    msg = MESSAGE_TYPES[msg_type](**fields)
    assert msg.encode(int(seq_text)) == frame
    (parsed,) = FrameParser().feed(frame)
    assert decode_message(parsed) == msg


def test_frame_type_table_lengths() -> None:
    rows = re.findall(r"\| `0x([0-9A-F]{2})` \| (\w+) \| [^|]+ \| (\d+)(?:\.\.(\d+))? \|", TEXT)
    assert len(rows) == len(MsgType)
    for code, name, length, longest in rows:
        assert MsgType[name] == int(code, 16)
        # A variable-length type (CTRL_DATA, "5..29") states its shortest and longest form.
        assert MESSAGE_TYPES[MsgType[name]]._STRUCT.size == int(longest or length)
        if longest:
            msg = MESSAGE_TYPES[MsgType[name]].decode(bytes(int(length)))
            assert len(msg.encode(0)) == int(length) + 7


def test_crc_by_hand_paragraph() -> None:
    assert binascii.crc_hqx(bytes.fromhex("01030301"), 0xFFFF) == 0xEE56
    assert "`0xEE56`, sent low byte first as `56 ee`" in TEXT
