"""Framing, messages, CRC and the incremental parser of the serial hand protocol."""

from __future__ import annotations

import binascii
import math
import struct

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from controller.devices.serial.protocol import (
    MAX_FRAME_SIZE,
    MAX_PAYLOAD,
    MESSAGE_TYPES,
    PROTOCOL_VERSION,
    SYNC,
    Ack,
    Config,
    CtrlCommit,
    CtrlData,
    Enable,
    Encoder,
    FaultFlags,
    Frame,
    FrameParser,
    Heartbeat,
    Hello,
    HelloReply,
    Mode,
    ModeMsg,
    MsgType,
    OnboardPhase,
    Pong,
    ProtocolError,
    Setpoint,
    State,
    StatusFlags,
    Torque,
    crc16_ccitt_false,
    decode_message,
    encode_frame,
    fault_names,
    torque_from_wire,
    torque_to_wire,
)

FUZZ = settings(
    max_examples=200,
    derandomize=True,
    deadline=None,
    suppress_health_check=[HealthCheck.too_slow],
)

# One example of every message type, with extreme field values where the type allows.
MESSAGES = [
    Hello(),
    Torque(-(2**31), 0),
    Torque(2**31 - 1, 255),
    Enable(0),
    Enable(1),
    Config(1000, 100, 600_000),
    Heartbeat(0xFFFFFFFF),
    HelloReply(PROTOCOL_VERSION, 0, 1, 0, 65536, 1000, 100, 600_000, 4),
    Encoder(0xFFFFFFFF, -123456, -125_500, 0x07, 0x1F, 255),
    Ack(MsgType.CONFIG, 200, 1),
    Pong(7, 1_000_500),
    CtrlData(0, (0.5,)),
    CtrlData(80, (1.5, -2.0, 0.0, 2.0**-20, -3.25e5, 7.0, 0.125)),
    CtrlCommit(5, 0xBEEF),
    ModeMsg(Mode.ONBOARD),
    Setpoint(-150.0),
    State(0xFFFFFFFF, -123456, -125_500, 0x39, 0x00, 3, -149_500, -150_000, 2, OnboardPhase.RAMP),
]


def test_crc_check_value() -> None:
    assert crc16_ccitt_false(b"123456789") == 0x29B1
    assert crc16_ccitt_false(b"") == 0xFFFF


def _crc_bitwise(data: bytes, crc: int = 0xFFFF) -> int:
    """CRC-16/CCITT-FALSE one bit at a time, straight from its definition (poly 0x1021)."""
    for byte in data:
        crc ^= byte << 8
        for _ in range(8):
            crc = ((crc << 1) ^ 0x1021) if crc & 0x8000 else crc << 1
            crc &= 0xFFFF
    return crc


@FUZZ
@given(st.binary(max_size=64), st.integers(0, 0xFFFF))
def test_crc_matches_its_definition(data: bytes, start: int) -> None:
    # The firmware's table CRC agrees with this one too: test_firmware.py parses the same
    # random stream with the C parser and the Python parser and compares the frames.
    assert crc16_ccitt_false(data, start) == _crc_bitwise(data, start)


def test_every_message_type_has_an_example() -> None:
    assert {type(m) for m in MESSAGES} == set(MESSAGE_TYPES.values())
    assert set(MESSAGE_TYPES) == set(MsgType)


@pytest.mark.parametrize("msg", MESSAGES, ids=lambda m: f"{type(m).__name__}")
def test_round_trip(msg: object) -> None:
    frame_bytes = msg.encode(0x5C)  # type: ignore[attr-defined]
    # Layout checked independently of the encoder: sync, LEN, TYPE, SEQ, CRC over the body.
    assert frame_bytes[:2] == b"\xa5\x5a"
    length = frame_bytes[2]
    assert len(frame_bytes) == 7 + length
    assert frame_bytes[3] == type(msg).TYPE  # type: ignore[attr-defined]
    assert frame_bytes[4] == 0x5C
    (crc,) = struct.unpack("<H", frame_bytes[-2:])
    assert crc == binascii.crc_hqx(frame_bytes[2:-2], 0xFFFF)
    parser = FrameParser()
    frames = parser.feed(frame_bytes)
    assert len(frames) == 1
    assert frames[0].seq == 0x5C
    assert decode_message(frames[0]) == msg
    assert parser.stats() == {
        "frames": 1,
        "crc_errors": 0,
        "length_errors": 0,
        "dropped_bytes": 0,
        "resyncs": 0,
    }


def test_torque_fixed_point() -> None:
    assert torque_to_wire(-125.5) == -125_500
    assert torque_to_wire(0.0004) == 0
    assert torque_to_wire(0.0006) == 1
    assert torque_to_wire(1e12) == 2**31 - 1
    assert torque_to_wire(-math.inf) == -(2**31)
    assert torque_from_wire(-125_500) == -125.5
    with pytest.raises(ValueError, match="NaN"):
        torque_to_wire(math.nan)
    assert Torque.from_nmm(12.25, 2) == Torque(12_250, 2)
    assert Torque(12_250, 2).torque_nmm == 12.25


def test_encode_refuses_bad_fields() -> None:
    with pytest.raises(ValueError, match="payload"):
        encode_frame(MsgType.HELLO, 0, bytes(MAX_PAYLOAD + 1))
    with pytest.raises(ValueError, match="seq"):
        encode_frame(MsgType.HELLO, 256)
    with pytest.raises(ValueError, match="Enable"):
        Enable(256).encode(0)


def test_decode_refuses_wrong_length_and_unknown_type() -> None:
    with pytest.raises(ProtocolError, match="TORQUE payload must be 5 bytes, got 4"):
        decode_message(Frame(MsgType.TORQUE, 0, bytes(4)))
    with pytest.raises(ProtocolError, match="unknown frame type 0x7f"):
        decode_message(Frame(0x7F, 0, b""))


def test_hello_reply_counts_per_rad() -> None:
    reply = HelloReply(PROTOCOL_VERSION, 0, 1, 0, 65536, 1000, 100, 600_000, 4)
    assert reply.counts_per_rad == pytest.approx(65536 / (2 * math.pi))


def test_fault_names() -> None:
    assert fault_names(0) == ()
    assert fault_names(FaultFlags.OVER_CURRENT | FaultFlags.SUPPLY) == ("over_current", "supply")
    assert fault_names(0, StatusFlags.WATCHDOG | StatusFlags.ENABLED) == ("watchdog",)


def test_partial_frames_byte_by_byte() -> None:
    stream = b"".join(m.encode(i) for i, m in enumerate(MESSAGES))
    parser = FrameParser()
    frames: list[Frame] = []
    for i in range(len(stream)):
        frames += parser.feed(stream[i : i + 1])
    assert [decode_message(f) for f in frames] == MESSAGES
    assert [f.seq for f in frames] == list(range(len(MESSAGES)))
    assert parser.dropped_bytes == 0
    assert parser.buffered == 0


def test_garbage_is_dropped_and_counted() -> None:
    frame = Hello().encode(3)
    parser = FrameParser()
    frames = parser.feed(b"\x00\x01\x02" + frame + b"\xff\xfe" + frame)
    assert len(frames) == 2
    assert parser.dropped_bytes == 5
    assert parser.resyncs == 2


def test_crc_error_is_counted_and_the_next_frame_recovered() -> None:
    good = Enable(1).encode(1)
    bad = bytearray(Enable(0).encode(2))
    bad[-1] ^= 0x01
    parser = FrameParser()
    frames = parser.feed(bytes(bad) + good)
    assert [decode_message(f) for f in frames] == [Enable(1)]
    assert parser.crc_errors == 1
    assert parser.dropped_bytes == len(bad)
    assert parser.resyncs == 1


def test_length_error_is_counted() -> None:
    good = Heartbeat(5).encode(9)
    parser = FrameParser()
    frames = parser.feed(SYNC + bytes((MAX_PAYLOAD + 1, 1, 0)) + good)
    assert [decode_message(f) for f in frames] == [Heartbeat(5)]
    assert parser.length_errors == 1
    assert parser.dropped_bytes == 5


def test_frame_inside_a_corrupt_candidate_is_found() -> None:
    # A fake header announcing 32 bytes swallows the real frame; the CRC fails and the
    # scan restarts one byte later, finding the real frame inside.
    real = Torque(1000, 1).encode(4)
    fake_header = SYNC + bytes((MAX_PAYLOAD, 0x02, 0x00))
    stream = fake_header + real + bytes(MAX_FRAME_SIZE)
    parser = FrameParser()
    frames = parser.feed(stream)
    assert [decode_message(f) for f in frames] == [Torque(1000, 1)]
    assert parser.crc_errors == 1


def test_trailing_first_sync_byte_is_kept() -> None:
    frame = Hello().encode(0)
    parser = FrameParser()
    assert parser.feed(b"\x11\x22" + frame[:1]) == []
    assert parser.buffered == 1
    assert len(parser.feed(frame[1:])) == 1
    assert parser.dropped_bytes == 2


def test_buffer_stays_bounded_under_garbage() -> None:
    parser = FrameParser()
    parser.feed(bytes(range(256)) * 400)
    assert parser.buffered <= MAX_FRAME_SIZE
    assert parser.frames == 0


@FUZZ
@given(st.binary(max_size=512))
def test_parser_never_raises(data: bytes) -> None:
    parser = FrameParser()
    frames = parser.feed(data)
    for frame in frames:
        assert 0 <= frame.type <= 255 and len(frame.payload) <= MAX_PAYLOAD
    assert parser.buffered <= max(MAX_FRAME_SIZE, 0)
    stats = parser.stats()
    assert all(value >= 0 for value in stats.values())
    # Every byte is a frame byte, dropped, or still buffered.
    frame_bytes = sum(7 + len(f.payload) for f in frames)
    assert frame_bytes + parser.dropped_bytes + parser.buffered == len(data)


_message_strategy = st.sampled_from(MESSAGES)


@FUZZ
@given(
    st.lists(
        st.tuples(st.binary(max_size=40), _message_strategy, st.integers(0, 255)),
        min_size=1,
        max_size=8,
    ),
    st.lists(st.integers(1, 64), min_size=1, max_size=20),
)
def test_valid_frames_in_garbage_are_recovered(
    parts: list[tuple[bytes, object, int]], chunk_sizes: list[int]
) -> None:
    stream = b"".join(g + m.encode(s) for g, m, s in parts)  # type: ignore[attr-defined]
    # Trailing filler completes any candidate the garbage opened near the end.
    stream += bytes(MAX_FRAME_SIZE)
    parser = FrameParser()
    frames: list[Frame] = []
    pos = 0
    i = 0
    while pos < len(stream):
        size = chunk_sizes[i % len(chunk_sizes)]
        frames += parser.feed(stream[pos : pos + size])
        pos += size
        i += 1
    wanted = [(m, s) for _, m, s in parts]
    got = [(decode_message(f), f.seq) for f in frames]
    # Garbage could in principle contain a CRC-valid frame; the real ones must all be there,
    # in order.
    it = iter(got)
    assert all(any(g == w for g in it) for w in wanted)
