"""Wire protocol between the host and the hand's microcontroller (``docs/serial-protocol.md``).

Every frame is::

    A5 5A | LEN | TYPE | SEQ | PAYLOAD (LEN bytes) | CRC16 (2 bytes, little-endian)

``LEN`` counts the payload only (0..``MAX_PAYLOAD``); the CRC is CRC-16/CCITT-FALSE
(poly 0x1021, init 0xFFFF, no reflection, no final xor) over ``LEN TYPE SEQ PAYLOAD``.
Multi-byte payload fields are little-endian; torques are int32 in mN·mm (0.001 N·mm).

Messages are frozen dataclasses with ``encode(seq) -> bytes``; ``decode_message(frame)``
turns a parsed :class:`Frame` into its message. :class:`FrameParser` is the incremental,
never-raising byte-stream parser both ends use.
"""

from __future__ import annotations

import binascii
import math
import struct
from dataclasses import dataclass
from enum import IntEnum, IntFlag
from typing import ClassVar

SYNC = b"\xa5\x5a"
"""The two sync bytes that start every frame."""
HEADER_SIZE = 5
"""Sync (2) + LEN + TYPE + SEQ."""
CRC_SIZE = 2
MAX_PAYLOAD = 32
"""Largest payload a valid frame carries; a larger LEN is a length error."""
MAX_FRAME_SIZE = HEADER_SIZE + MAX_PAYLOAD + CRC_SIZE
PROTOCOL_VERSION = 2
"""Version the host speaks; a hand answering HELLO with another version is refused (2: STATE
carries ``xi_hat`` and ``alpha`` as int32 mN·mm, not float32)."""
TORQUE_SCALE_MNMM_PER_NMM = 1000
"""Fixed-point scale of torques on the wire: int32 counts of 0.001 N·mm."""
INT32_MIN = -(2**31)
INT32_MAX = 2**31 - 1


def require_int(name: str, value: object, lo: int, hi: int) -> None:
    """Raise ``ValueError`` naming ``name`` unless ``value`` is an int in ``lo..hi``."""
    if isinstance(value, bool) or not isinstance(value, int) or not lo <= value <= hi:
        raise ValueError(f"{name} must be an integer in {lo}..{hi}, got {value!r}")


def crc16_ccitt_false(data: bytes | bytearray | memoryview, crc: int = 0xFFFF) -> int:
    """CRC-16/CCITT-FALSE of ``data`` (MSB first; ``binascii.crc_hqx``).

    The firmware computes the same CRC from a 256-entry table (``firmware/protocol.c``);
    ``tests/devices/serial/test_serial_protocol.py`` checks the two agree.

    Parameters
    ----------
    data : bytes-like
        The bytes to check.
    crc : int
        Running value to continue from (``0xFFFF`` to start).

    Returns
    -------
    int
        The 16-bit CRC; ``crc16_ccitt_false(b"123456789") == 0x29B1``.
    """
    return binascii.crc_hqx(data, crc)


class MsgType(IntEnum):
    """Frame types. Host to hand below 0x80, hand to host from 0x80."""

    HELLO = 0x01
    TORQUE = 0x02
    ENABLE = 0x03
    CONFIG = 0x04
    HEARTBEAT = 0x05
    CTRL_DATA = 0x06
    CTRL_COMMIT = 0x07
    MODE = 0x08
    SETPOINT = 0x09
    HELLO_REPLY = 0x81
    ENCODER = 0x82
    ACK = 0x83
    PONG = 0x84
    STATE = 0x85


class StatusFlags(IntFlag):
    """Driver state bits in every ENCODER frame."""

    ENABLED = 0x01
    WATCHDOG = 0x02
    """The hand's command watchdog tripped (latched until the next ENABLE or HELLO)."""
    SATURATED = 0x04
    """The torque command exceeded the hand's limit this tick and was clipped."""
    ONBOARD = 0x08
    """The controller runs on the hand (onboard mode)."""
    HOLD = 0x10
    """Onboard, the host's set points stopped: holding the last one."""
    RAMP = 0x20
    """Onboard, still silent after the hold: ramping the set point to release."""


class Mode(IntEnum):
    """Who runs the controller (MODE frame)."""

    HOST = 0
    ONBOARD = 1


class OnboardPhase(IntEnum):
    """The onboard controller's set-point source (STATE frame)."""

    TRACK = 0
    """Following the host's SETPOINT frames."""
    HOLD = 1
    RAMP = 2
    OFF = 3
    """The ramp to release ended with the host still silent: the watchdog disabled the driver."""


class FaultFlags(IntFlag):
    """Hardware fault bits in every ENCODER frame; any of them forces torque zero, disabled."""

    OVER_CURRENT = 0x01
    LIMIT_SWITCH = 0x02
    ENCODER = 0x04
    OVER_TEMPERATURE = 0x08
    SUPPLY = 0x10


FAULT_NAMES: dict[int, str] = {
    FaultFlags.OVER_CURRENT: "over_current",
    FaultFlags.LIMIT_SWITCH: "limit_switch",
    FaultFlags.ENCODER: "encoder",
    FaultFlags.OVER_TEMPERATURE: "over_temperature",
    FaultFlags.SUPPLY: "supply",
}


def fault_names(faults: int, status: int = 0) -> tuple[str, ...]:
    """Names of the fault bits set in ``faults`` (plus ``"watchdog"`` from ``status``)."""
    names = tuple(name for bit, name in FAULT_NAMES.items() if faults & bit)
    if status & StatusFlags.WATCHDOG:
        names += ("watchdog",)
    return names


class AckResult(IntEnum):
    """Result code of an ACK frame."""

    OK = 0
    REFUSED = 1
    """Understood but not done (ENABLE while a fault is active, CONFIG out of range)."""
    BAD_PAYLOAD = 2
    UNKNOWN_TYPE = 3


class ProtocolError(ValueError):
    """A frame whose payload does not decode (wrong length for its type, unknown type)."""


@dataclass(frozen=True, slots=True)
class Frame:
    """One CRC-checked frame: its type byte, sequence number and raw payload."""

    type: int
    seq: int
    payload: bytes


def encode_frame(msg_type: int, seq: int, payload: bytes = b"") -> bytes:
    """Frame ``payload`` with sync, length, type, sequence number and CRC.

    Raises
    ------
    ValueError
        If ``payload`` is longer than ``MAX_PAYLOAD`` or ``msg_type``/``seq`` is not a byte.
    """
    if len(payload) > MAX_PAYLOAD:
        raise ValueError(f"payload must be at most {MAX_PAYLOAD} bytes, got {len(payload)}")
    if not 0 <= msg_type <= 0xFF:
        raise ValueError(f"msg_type must be 0..255, got {msg_type}")
    if not 0 <= seq <= 0xFF:
        raise ValueError(f"seq must be 0..255, got {seq}")
    body = bytes((len(payload), msg_type, seq)) + payload
    return SYNC + body + struct.pack("<H", crc16_ccitt_false(body))


def torque_to_wire(torque_nmm: float) -> int:
    """N·mm to the int32 mN·mm of the wire, rounded and clipped; NaN is refused."""
    if not math.isfinite(torque_nmm):
        if math.isnan(torque_nmm):
            raise ValueError("torque_nmm must not be NaN")
        return INT32_MAX if torque_nmm > 0 else INT32_MIN
    value = round(torque_nmm * TORQUE_SCALE_MNMM_PER_NMM)
    return min(max(value, INT32_MIN), INT32_MAX)


def torque_from_wire(torque_mnmm: int) -> float:
    """int32 mN·mm from the wire to N·mm."""
    return torque_mnmm / TORQUE_SCALE_MNMM_PER_NMM


class _Message:
    """Shared packing: a subclass sets ``TYPE`` and ``_STRUCT`` and lists its fields in order."""

    TYPE: ClassVar[MsgType]
    _STRUCT: ClassVar[struct.Struct]

    def _fields(self) -> tuple[int, ...]:
        return tuple(getattr(self, name) for name in self.__slots__)  # type: ignore[attr-defined]

    def encode(self, seq: int) -> bytes:
        """This message as one complete frame with sequence number ``seq`` (0..255)."""
        try:
            payload = self._STRUCT.pack(*self._fields())
        except struct.error as exc:
            raise ValueError(f"{type(self).__name__}: {exc}") from exc
        return encode_frame(self.TYPE, seq, payload)

    @classmethod
    def decode(cls, payload: bytes) -> _Message:
        if len(payload) != cls._STRUCT.size:
            raise ProtocolError(
                f"{cls.TYPE.name} payload must be {cls._STRUCT.size} bytes, got {len(payload)}"
            )
        return cls(*cls._STRUCT.unpack(payload))


@dataclass(frozen=True, slots=True)
class Hello(_Message):
    """Host -> hand: open a session; the hand answers HELLO_REPLY and goes to the safe state."""

    TYPE: ClassVar[MsgType] = MsgType.HELLO
    _STRUCT: ClassVar[struct.Struct] = struct.Struct("<B")
    protocol_version: int = PROTOCOL_VERSION


@dataclass(frozen=True, slots=True)
class Torque(_Message):
    """Host -> hand: motor torque (int32 mN·mm) and vibrotactile level (0..levels-1).

    Only TORQUE frames feed the hand's torque watchdog.
    """

    TYPE: ClassVar[MsgType] = MsgType.TORQUE
    _STRUCT: ClassVar[struct.Struct] = struct.Struct("<iB")
    torque_mnmm: int
    feedback_level: int = 0

    @classmethod
    def from_nmm(cls, torque_nmm: float, feedback_level: int = 0) -> Torque:
        """The command for ``torque_nmm`` N·mm (rounded to 0.001 N·mm)."""
        return cls(torque_to_wire(torque_nmm), feedback_level)

    @property
    def torque_nmm(self) -> float:
        return torque_from_wire(self.torque_mnmm)


@dataclass(frozen=True, slots=True)
class Enable(_Message):
    """Host -> hand: 1 enables the driver, 0 disables it (torque zero). ACKed."""

    TYPE: ClassVar[MsgType] = MsgType.ENABLE
    _STRUCT: ClassVar[struct.Struct] = struct.Struct("<B")
    enable: int


@dataclass(frozen=True, slots=True)
class Config(_Message):
    """Host -> hand: encoder frame rate (Hz), watchdog (ms), torque limit (mN·mm). ACKed."""

    TYPE: ClassVar[MsgType] = MsgType.CONFIG
    _STRUCT: ClassVar[struct.Struct] = struct.Struct("<HHi")
    rate_hz: int
    watchdog_ms: int
    torque_limit_mnmm: int


@dataclass(frozen=True, slots=True)
class Heartbeat(_Message):
    """Host -> hand: link probe; the hand echoes ``nonce`` in a PONG (round-trip time)."""

    TYPE: ClassVar[MsgType] = MsgType.HEARTBEAT
    _STRUCT: ClassVar[struct.Struct] = struct.Struct("<I")
    nonce: int


@dataclass(frozen=True, slots=True)
class HelloReply(_Message):
    """Hand -> host: versions, encoder resolution and the hand's current settings."""

    TYPE: ClassVar[MsgType] = MsgType.HELLO_REPLY
    _STRUCT: ClassVar[struct.Struct] = struct.Struct("<BBBBIHHiB")
    protocol_version: int
    fw_major: int
    fw_minor: int
    fw_patch: int
    counts_per_rev: int
    rate_hz: int
    watchdog_ms: int
    torque_limit_mnmm: int
    feedback_levels: int

    @property
    def counts_per_rad(self) -> float:
        return self.counts_per_rev / (2.0 * math.pi)


@dataclass(frozen=True, slots=True)
class Encoder(_Message):
    """Hand -> host, once per tick: timestamp (us, wraps at 2^32), encoder counts,
    the torque actually applied (mN·mm), status and fault bits, and the sequence number of
    the last TORQUE frame applied (for latency)."""

    TYPE: ClassVar[MsgType] = MsgType.ENCODER
    _STRUCT: ClassVar[struct.Struct] = struct.Struct("<IiiBBB")
    timestamp_us: int
    counts: int
    torque_mnmm: int
    status: int
    faults: int
    cmd_seq: int


@dataclass(frozen=True, slots=True)
class Ack(_Message):
    """Hand -> host: the result of the ENABLE or CONFIG frame ``(acked_type, acked_seq)``."""

    TYPE: ClassVar[MsgType] = MsgType.ACK
    _STRUCT: ClassVar[struct.Struct] = struct.Struct("<BBB")
    acked_type: int
    acked_seq: int
    result: int


@dataclass(frozen=True, slots=True)
class Pong(_Message):
    """Hand -> host: the HEARTBEAT's ``nonce`` and the hand's timestamp (us)."""

    TYPE: ClassVar[MsgType] = MsgType.PONG
    _STRUCT: ClassVar[struct.Struct] = struct.Struct("<II")
    nonce: int
    timestamp_us: int


CTRL_DATA_MAX_FLOATS = (MAX_PAYLOAD - 1) // 4
"""Floats one CTRL_DATA frame carries at most (7)."""


@dataclass(frozen=True, slots=True)
class CtrlData(_Message):
    """Host -> hand (onboard mode): ``values`` (float32) at float ``offset`` of the staged
    controller block. ACKed (REFUSED beyond the block's largest size).

    Variable length: 1 + 4 k bytes, k = 1 .. 7.
    """

    TYPE: ClassVar[MsgType] = MsgType.CTRL_DATA
    _STRUCT: ClassVar[struct.Struct] = struct.Struct("<B7f")
    """The longest form (7 values); shorter frames carry fewer."""
    offset: int
    values: tuple[float, ...]

    def encode(self, seq: int) -> bytes:
        if not 1 <= len(self.values) <= CTRL_DATA_MAX_FLOATS:
            raise ValueError(
                f"CtrlData carries 1..{CTRL_DATA_MAX_FLOATS} values, got {len(self.values)}"
            )
        try:
            payload = struct.pack(f"<B{len(self.values)}f", self.offset, *self.values)
        except struct.error as exc:
            raise ValueError(f"CtrlData: {exc}") from exc
        return encode_frame(self.TYPE, seq, payload)

    @classmethod
    def decode(cls, payload: bytes) -> CtrlData:
        k, rest = divmod(len(payload) - 1, 4)
        if rest or not 1 <= k <= CTRL_DATA_MAX_FLOATS:
            raise ProtocolError(
                f"CTRL_DATA payload must be 1 + 4k bytes (k 1..7), got {len(payload)}"
            )
        offset, *values = struct.unpack(f"<B{k}f", payload)
        return cls(offset, tuple(values))


@dataclass(frozen=True, slots=True)
class CtrlCommit(_Message):
    """Host -> hand: check the staged block of order ``nz`` against ``crc`` (CRC-16 of its
    float32 bytes as sent) and swap it in at the next tick. ACKed (REFUSED: bad CRC,
    ``nz``, a non-finite or out-of-range entry)."""

    TYPE: ClassVar[MsgType] = MsgType.CTRL_COMMIT
    _STRUCT: ClassVar[struct.Struct] = struct.Struct("<BH")
    nz: int
    crc: int


@dataclass(frozen=True, slots=True)
class ModeMsg(_Message):
    """Host -> hand: who runs the controller (:class:`Mode`). ACKed (REFUSED: onboard with no
    design committed). A change of mode disables the driver."""

    TYPE: ClassVar[MsgType] = MsgType.MODE
    _STRUCT: ClassVar[struct.Struct] = struct.Struct("<B")
    mode: int


@dataclass(frozen=True, slots=True)
class Setpoint(_Message):
    """Host -> hand (onboard mode): the force set point ``alpha`` (N·mm, float32).

    Feeds the hand's command watchdog, as TORQUE does in host mode.
    """

    TYPE: ClassVar[MsgType] = MsgType.SETPOINT
    _STRUCT: ClassVar[struct.Struct] = struct.Struct("<f")
    alpha_nmm: float


@dataclass(frozen=True, slots=True)
class State(_Message):
    """Hand -> host, once per tick in onboard mode: ENCODER's fields, then the controller's
    estimate ``xi_hat`` and the set point it used (int32 mN·mm: the hand's own integers, no
    float conversion on the hand), the vibrotactile level it drives and its
    :class:`OnboardPhase`."""

    TYPE: ClassVar[MsgType] = MsgType.STATE
    _STRUCT: ClassVar[struct.Struct] = struct.Struct("<IiiBBBiiBB")
    timestamp_us: int
    counts: int
    torque_mnmm: int
    status: int
    faults: int
    cmd_seq: int
    xi_hat_mnmm: int
    alpha_mnmm: int
    feedback_level: int
    phase: int

    @property
    def xi_hat_nmm(self) -> float:
        """``xi_hat``, N·mm."""
        return self.xi_hat_mnmm / TORQUE_SCALE_MNMM_PER_NMM

    @property
    def alpha_nmm(self) -> float:
        """The set point the hand used, N·mm."""
        return self.alpha_mnmm / TORQUE_SCALE_MNMM_PER_NMM


Message = (
    Hello
    | Torque
    | Enable
    | Config
    | Heartbeat
    | CtrlData
    | CtrlCommit
    | ModeMsg
    | Setpoint
    | HelloReply
    | Encoder
    | Ack
    | Pong
    | State
)

_ALL = (
    Hello,
    Torque,
    Enable,
    Config,
    Heartbeat,
    CtrlData,
    CtrlCommit,
    ModeMsg,
    Setpoint,
    HelloReply,
    Encoder,
    Ack,
    Pong,
    State,
)
MESSAGE_TYPES: dict[int, type[_Message]] = {cls.TYPE: cls for cls in _ALL}


def decode_message(frame: Frame) -> Message:
    """The message a CRC-valid frame carries.

    Raises
    ------
    ProtocolError
        Unknown type, or a payload of the wrong length for its type.
    """
    cls = MESSAGE_TYPES.get(frame.type)
    if cls is None:
        raise ProtocolError(f"unknown frame type 0x{frame.type:02x}")
    return cls.decode(frame.payload)  # type: ignore[return-value]


class FrameParser:
    """Incremental parser: bytes in, CRC-checked frames out, never raises.

    Bytes before a sync pair are dropped (``dropped_bytes``; each skip is a ``resyncs``).
    A candidate with ``LEN > MAX_PAYLOAD`` (``length_errors``) or a wrong CRC
    (``crc_errors``) loses only its first byte, so a real frame starting inside it is
    still found. ``resyncs`` counts losses of sync (a garbage run and the bad candidates
    in it count once). Partial frames wait for the next ``feed``. The buffer never holds more
    than one frame's worth of bytes between calls.
    """

    def __init__(self) -> None:
        self._buf = bytearray()
        self.frames = 0
        self.crc_errors = 0
        self.length_errors = 0
        self.dropped_bytes = 0
        self.resyncs = 0
        self._in_sync = True

    def reset(self) -> None:
        """Forget buffered bytes (after a reconnect); the counters are kept."""
        self._buf.clear()

    @property
    def buffered(self) -> int:
        """Bytes held while waiting for the rest of a frame."""
        return len(self._buf)

    def feed(self, data: bytes | bytearray | memoryview) -> list[Frame]:
        """Add ``data`` to the stream and return every complete valid frame in order."""
        buf = self._buf
        buf += data
        frames: list[Frame] = []
        pos = 0
        n = len(buf)
        while True:
            start = buf.find(SYNC, pos)
            if start < 0:
                # Keep a trailing first sync byte: its partner may come in the next feed.
                keep = 1 if n > pos and buf[n - 1] == SYNC[0] else 0
                self._drop(n - keep - pos)
                pos = n - keep
                break
            self._drop(start - pos)
            pos = start
            if n - pos < HEADER_SIZE:
                break
            length = buf[pos + 2]
            if length > MAX_PAYLOAD:
                self.length_errors += 1
                self._drop(1)
                pos += 1
                continue
            end = pos + HEADER_SIZE + length + CRC_SIZE
            if end > n:
                break
            body = memoryview(buf)[pos + 2 : end - CRC_SIZE]
            crc_ok = crc16_ccitt_false(body) == buf[end - 2] | (buf[end - 1] << 8)
            body.release()
            if not crc_ok:
                self.crc_errors += 1
                self._drop(1)
                pos += 1
                continue
            frames.append(
                Frame(buf[pos + 3], buf[pos + 4], bytes(buf[pos + HEADER_SIZE : end - CRC_SIZE]))
            )
            self.frames += 1
            self._in_sync = True
            pos = end
        del buf[:pos]
        return frames

    def _drop(self, count: int) -> None:
        # One resync per loss of sync, however many bytes and bad candidates it spans.
        if count > 0:
            self.dropped_bytes += count
            if self._in_sync:
                self.resyncs += 1
                self._in_sync = False

    def stats(self) -> dict[str, int]:
        """Counters since construction."""
        return {
            "frames": self.frames,
            "crc_errors": self.crc_errors,
            "length_errors": self.length_errors,
            "dropped_bytes": self.dropped_bytes,
            "resyncs": self.resyncs,
        }
