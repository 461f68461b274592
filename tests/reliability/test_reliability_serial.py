"""Property tests of the serial frame parser (controller.devices.serial.protocol.FrameParser):
arbitrary bytes never raise and never grow the buffer; valid frames survive any garbage
between them and any split of the stream into reads.
"""

from __future__ import annotations

import binascii
import struct

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from controller.devices.serial.protocol import (
    MAX_FRAME_SIZE,
    MAX_PAYLOAD,
    SYNC,
    Frame,
    FrameParser,
    ProtocolError,
    decode_message,
    encode_frame,
)

PROPERTY = settings(
    max_examples=200,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow],
)

FRAME = st.tuples(
    st.integers(0, 255), st.integers(0, 255), st.binary(min_size=0, max_size=MAX_PAYLOAD)
)
# Garbage biased towards the bytes that confuse a parser: sync bytes and short lengths.
GARBAGE = st.lists(
    st.one_of(st.sampled_from([0xA5, 0x5A, 0x00, 0x01, 0x20, 0xFF]), st.integers(0, 255)),
    max_size=60,
).map(bytes)


def _split(data: bytes, cuts: list[int]) -> list[bytes]:
    points = sorted({c % (len(data) + 1) for c in cuts})
    out, prev = [], 0
    for p in points:
        out.append(data[prev:p])
        prev = p
    out.append(data[prev:])
    return out


def _is_subsequence(needle: list[Frame], haystack: list[Frame]) -> bool:
    it = iter(haystack)
    return all(any(frame == got for got in it) for frame in needle)


@PROPERTY
@given(chunks=st.lists(st.binary(max_size=300), max_size=30), last=FRAME)
def test_arbitrary_bytes_never_raise_and_never_grow_the_buffer(
    chunks: list[bytes], last: tuple[int, int, bytes]
) -> None:
    # The arbitrary bytes end with one frame built here, after a frame's worth of zeros
    # (they end any candidate the garbage left waiting): at least that frame comes out.
    msg_type, seq, payload = last
    body = bytes((len(payload), msg_type, seq)) + payload
    chunks = [
        *chunks,
        bytes(MAX_FRAME_SIZE),
        SYNC + body + struct.pack("<H", binascii.crc_hqx(body, 0xFFFF)),
    ]
    parser = FrameParser()
    n_frames = frame_bytes = 0
    frames: list[Frame] = []
    for chunk in chunks:
        frames = parser.feed(chunk)
        assert parser.buffered <= MAX_FRAME_SIZE
        for frame in frames:
            # Whatever comes out re-encodes to a frame whose CRC-16/CCITT-FALSE (computed
            # here, not by the module) covers length, type, sequence and payload.
            assert len(frame.payload) <= MAX_PAYLOAD
            body = bytes((len(frame.payload), frame.type, frame.seq)) + frame.payload
            crc = struct.pack("<H", binascii.crc_hqx(body, 0xFFFF))
            encoded = encode_frame(frame.type, frame.seq, frame.payload)
            assert encoded == SYNC + body + crc
            n_frames += 1
            frame_bytes += len(encoded)
            try:
                decode_message(frame)
            except ProtocolError:
                pass  # a clear refusal; anything else would propagate and fail
    assert frames[-1:] == [Frame(msg_type, seq, payload)]
    stats = parser.stats()
    # Every byte fed is in a frame, counted as dropped, or still buffered.
    assert stats["frames"] == n_frames
    assert frame_bytes + stats["dropped_bytes"] + parser.buffered == sum(map(len, chunks))
    assert stats["crc_errors"] + stats["length_errors"] <= stats["dropped_bytes"]
    assert stats["resyncs"] <= stats["dropped_bytes"]


@PROPERTY
@given(
    frames=st.lists(FRAME, min_size=1, max_size=12),
    garbage=st.lists(GARBAGE, min_size=13, max_size=13),
    cuts=st.lists(st.integers(0, 10_000), max_size=20),
)
def test_frames_in_garbage_are_recovered_in_order(
    frames: list[tuple[int, int, bytes]], garbage: list[bytes], cuts: list[int]
) -> None:
    stream = bytearray()
    for (msg_type, seq, payload), junk in zip(frames, garbage, strict=False):
        stream += junk + encode_frame(msg_type, seq, payload)
    # A sync pair in the garbage with a plausible LEN makes the parser wait for that many
    # bytes before it can reject the candidate; a live link keeps sending, so the stream goes
    # on with one frame's worth of bytes that hold no sync pair.
    stream += garbage[-1] + bytes(MAX_FRAME_SIZE)
    expected = [Frame(t, s, p) for t, s, p in frames]
    parser = FrameParser()
    got: list[Frame] = []
    for chunk in _split(bytes(stream), cuts):
        got += parser.feed(chunk)
        assert parser.buffered <= MAX_FRAME_SIZE
    # Garbage may (rarely) hold a CRC-valid frame of its own; every real one must be there.
    assert _is_subsequence(expected, got), (expected, got)
    assert parser.stats()["frames"] == len(got)


@PROPERTY
@given(frames=st.lists(FRAME, min_size=1, max_size=20), cuts=st.lists(st.integers(0, 10_000)))
def test_clean_stream_parses_exactly_however_it_is_split(
    frames: list[tuple[int, int, bytes]], cuts: list[int]
) -> None:
    stream = b"".join(encode_frame(t, s, p) for t, s, p in frames)
    parser = FrameParser()
    got: list[Frame] = []
    for chunk in _split(stream, cuts):
        got += parser.feed(chunk)
    assert got == [Frame(t, s, p) for t, s, p in frames]
    stats = parser.stats()
    assert stats["crc_errors"] == 0 and stats["dropped_bytes"] == 0 and stats["resyncs"] == 0
    assert parser.buffered == 0


@PROPERTY
@given(frame=FRAME, flip=st.integers(2, 10_000), bit=st.integers(0, 7))
def test_a_corrupted_frame_is_counted_and_the_next_one_survives(
    frame: tuple[int, int, bytes], flip: int, bit: int
) -> None:
    msg_type, seq, payload = frame
    bad = bytearray(encode_frame(msg_type, seq, payload))
    i = 2 + flip % (len(bad) - 2)  # keep the sync pair: corrupt LEN, TYPE, SEQ, payload or CRC
    bad[i] ^= 1 << bit
    good = encode_frame(0x10, 7, b"\x01\x02\x03")
    # A corrupted LEN may make the parser wait for bytes that belong to later frames: the
    # stream goes on (as a live link does) with enough frames to settle it.
    filler = encode_frame(0x11, 8, b"")
    n_fill = MAX_FRAME_SIZE // len(filler) + 1
    parser = FrameParser()
    got = parser.feed(bytes(bad) + good + filler * n_fill)
    # A single-bit error never passes CRC-16, so only the good frames come out.
    assert got == [Frame(0x10, 7, b"\x01\x02\x03")] + [Frame(0x11, 8, b"")] * n_fill
    stats = parser.stats()
    assert stats["crc_errors"] + stats["length_errors"] >= 1
    assert parser.buffered == 0
