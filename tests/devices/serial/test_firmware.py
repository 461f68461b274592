"""The reference firmware's C protocol and session code, built with gcc and run on the host.

Differential tests: the C parser against the Python parser on one long random stream, and the
C session logic against the Python emulator on one scripted session, byte for byte.
"""

from __future__ import annotations

import os
import random
import shutil
import subprocess
from collections.abc import Callable
from pathlib import Path

import pytest

from controller.core.feedback import FeedbackParams
from controller.core.imc import discretise_force_controller
from controller.design.imc import hand_design
from controller.devices.serial import Emulator
from controller.devices.serial.onboard import (
    LinkLossParams,
    block_crc,
    block_frames,
    block_nz,
    onboard_block,
)
from controller.devices.serial.protocol import (
    MESSAGE_TYPES,
    PROTOCOL_VERSION,
    Ack,
    AckResult,
    Config,
    CtrlCommit,
    CtrlData,
    Enable,
    Encoder,
    FaultFlags,
    FrameParser,
    Heartbeat,
    Hello,
    HelloReply,
    Message,
    Mode,
    ModeMsg,
    MsgType,
    Setpoint,
    State,
    StatusFlags,
    Torque,
    decode_message,
    encode_frame,
)

FIRMWARE = Path(__file__).resolve().parents[3] / "firmware"


@pytest.fixture(scope="module")
def harness(tmp_path_factory: pytest.TempPathFactory) -> Path:
    gcc = shutil.which("gcc") or shutil.which("cc")
    assert gcc is not None, "the firmware tests need gcc (Debian: apt-get install gcc)"
    exe = tmp_path_factory.mktemp("firmware") / "harness"
    sources = [
        FIRMWARE / "test" / "harness.c",
        *(FIRMWARE / name for name in ("protocol.c", "hand_logic.c", "onboard.c")),
    ]
    flags = ["-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic", "-O2"]
    cmd = [gcc, *flags, "-o", str(exe), *map(str, sources), "-lm"]
    subprocess.run(cmd, check=True, timeout=120)
    return exe


def _run(harness: Path, mode: str, data: bytes) -> str:
    done = subprocess.run(
        [str(harness), mode], input=data, capture_output=True, timeout=60, check=True
    )
    return done.stdout.decode()


def test_selftest(harness: Path) -> None:
    subprocess.run([str(harness), "selftest"], check=True, timeout=60)


def test_c_parser_matches_python_parser(harness: Path) -> None:
    rng = random.Random(20261213)
    parts: list[bytes] = []
    for _ in range(400):
        kind = rng.random()
        # Any payload bytes of the right length decode: a random message of a random type.
        cls = rng.choice(list(MESSAGE_TYPES.values()))
        payload = bytes(rng.randrange(256) for _ in range(cls._STRUCT.size))
        frame = bytearray(cls.decode(payload).encode(rng.randrange(256)))
        if kind < 0.5:
            parts.append(bytes(frame))
        elif kind < 0.65:
            frame[rng.randrange(len(frame))] ^= 1 << rng.randrange(8)  # corrupt one bit
            parts.append(bytes(frame))
        elif kind < 0.75:
            parts.append(bytes(frame[: rng.randrange(1, len(frame))]))  # torn frame
        elif kind < 0.85:
            parts.append(b"\xa5\x5a" + bytes((rng.randrange(33, 256),)))  # bad length
        else:
            parts.append(bytes(rng.randrange(256) for _ in range(rng.randrange(1, 30))))
    stream = b"".join(parts) + bytes(64)
    python = FrameParser()
    expected = [(f.type, f.seq, f.payload.hex()) for f in python.feed(stream)]
    lines = _run(harness, "parse", stream).splitlines()
    got = []
    for line in lines[:-1]:
        _, t, s, *hexes = line.split(" ")
        got.append((int(t), int(s), hexes[0] if hexes else ""))
    assert len(expected) > 150
    assert got == expected
    stats = lines[-1].split()
    assert stats == ["stats", str(python.frames), str(python.crc_errors), str(python.length_errors)]


def _session_script() -> list[tuple[int, bytes, int]]:
    """(time in us, host bytes delivered before that tick, fault bits) per tick."""
    steps: list[tuple[int, bytes, int]] = []
    t_us = 1_000

    def at(data: bytes = b"", faults: int = 0, dt_us: int = 1_000) -> None:
        nonlocal t_us
        steps.append((t_us, data, faults))
        t_us += dt_us

    at(Hello().encode(0))
    at(Config(1000, 700, 600_000).encode(1))  # watchdog 700 ms: refused
    at(Config(400, 50, 200_000).encode(2))  # 400 Hz: every 3rd tick (2.5 rounds up)
    at(Config(1000, 100, 250_000).encode(3))
    at(Enable(1).encode(4))
    at(Torque(120_000, 2).encode(5))
    for _ in range(5):
        at()
    at(Torque(900_000, 9).encode(6))  # clipped to 250 N·mm, level clipped to 3
    at(Heartbeat(0xC0FFEE).encode(7))
    at(b"", dt_us=99_000)
    at()  # 99 ms after the last torque: still on
    at(b"", dt_us=1_500)
    at()  # 101.5 ms: the watchdog trips
    at(Torque(50_000, 1).encode(8))
    at(Enable(1).encode(9), faults=FaultFlags.OVER_CURRENT)  # refused while faulted
    at(Torque(50_000, 1).encode(10), faults=FaultFlags.OVER_CURRENT)
    at(Enable(1).encode(11))
    at(Torque(-75_500, 0).encode(12))
    at(encode_frame(0x42, 13, b"") + encode_frame(0x02, 14, b"\x00"))  # unknown, bad length
    at(Encoder(0, 0, 0, 0, 0, 0).encode(15))  # a hand-to-host type: ignored
    at(Hello().encode(16))  # a new session: safe state
    at()
    return steps


def test_c_session_matches_the_emulator(
    harness: Path,
    make_emulator: Callable[..., Emulator],
    pty_write: Callable[[Emulator, int, bytes], None],
) -> None:
    steps = _session_script()
    # Python: the emulator on a fake clock (t0 = 0), driven through its pty.
    emulator = make_emulator(clock=lambda: 0.0)
    fd = os.open(emulator.open_port(), os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
    python_out: list[bytes] = []
    try:
        for t_us, data, faults in steps:
            if data:
                pty_write(emulator, fd, data)
            emulator.set_faults(faults)
            emulator.tick(t_us / 1e6)
            chunk = b""
            while True:
                try:
                    chunk += os.read(fd, 4096)
                except BlockingIOError:
                    break
            python_out.append(chunk)
    finally:
        os.close(fd)
    # C: the same bytes and times; the encoder counts are the emulator's plant's.
    script = []
    for (t_us, data, faults), out in zip(steps, python_out, strict=True):
        counts = 0
        for frame in FrameParser().feed(out):
            msg = decode_message(frame)
            if isinstance(msg, Encoder):
                counts = msg.counts
        if data:
            script.append(f"rx {t_us} {faults} {data.hex()}")
        script.append(f"tick {t_us} {counts} {faults}")
    lines = _run(harness, "session", ("\n".join(script) + "\n").encode()).splitlines()
    c_out: list[bytes] = []
    chunk = b""
    for line in lines:
        kind, *rest = line.split(" ")
        if kind == "tx":
            chunk += bytes.fromhex(rest[0])
        else:
            if rest[2] != "-":
                chunk += bytes.fromhex(rest[2])
            c_out.append(chunk)
            chunk = b""
    assert len(c_out) == len(python_out)
    for i, (c_bytes, py_bytes) in enumerate(zip(c_out, python_out, strict=True)):
        assert c_bytes == py_bytes, f"tick {i}: C {c_bytes.hex()} != emulator {py_bytes.hex()}"
    # And the session did what the protocol says (checked on the decoded stream).
    messages = [decode_message(f) for f in FrameParser().feed(b"".join(python_out))]
    assert messages[0] == HelloReply(PROTOCOL_VERSION, 0, 1, 0, 65536, 1000, 100, 600_000, 4)
    encoders = [m for m in messages if isinstance(m, Encoder)]
    assert max(e.torque_mnmm for e in encoders) == 250_000
    assert any(e.torque_mnmm == -75_500 for e in encoders)
    assert any(e.status & 0x02 for e in encoders)  # the watchdog tripped once


def _session_lines(harness: Path, lines: list[str]) -> list[Message]:
    """Run the harness session on ``lines``; every frame it sent, decoded, in order."""
    out = _run(harness, "session", ("\n".join(lines) + "\n").encode())
    frames: list[Message] = []
    for line in out.splitlines():
        hexes = line.split()[-1]
        if hexes != "-":
            frames.extend(decode_message(f) for f in FrameParser().feed(bytes.fromhex(hexes)))
    return frames


def test_c_session_onboard_mode_rules(harness: Path) -> None:
    ctrl = discretise_force_controller(hand_design(), 0.001)
    block = onboard_block(ctrl, FeedbackParams(), LinkLossParams())
    seq = iter(range(1, 256))
    lines: list[str] = []

    def rx(msg: Message, t_us: int = 0) -> None:
        lines.append(f"rx {t_us} 0 {msg.encode(next(seq)).hex()}")  # type: ignore[union-attr]

    rx(Hello())
    rx(ModeMsg(Mode.ONBOARD))  # no design yet: refused
    rx(Setpoint(-100.0))  # host mode: refused
    for msg in block_frames(block):
        rx(msg)
    rx(CtrlData(250, (1.0, 2.0)))  # past the largest block: refused
    rx(CtrlCommit(block_nz(block), block_crc(block) ^ 0x8000))  # wrong CRC: refused
    for msg in block_frames(block):  # the bad slice above cancelled nothing committed
        rx(msg)
    rx(CtrlCommit(block_nz(block), block_crc(block)))
    rx(ModeMsg(Mode.ONBOARD))
    rx(Enable(1))
    rx(Torque(50_000, 1))  # onboard: refused
    rx(Setpoint(-100.0), 1000)
    lines.append("tick 1000 0 0")
    lines.append("tick 2000 100 0")
    rx(Hello(), 3000)  # a new session: host mode again, safe
    lines.append("tick 3000 100 0")
    frames = _session_lines(harness, lines)
    acks = [
        (MsgType(a.acked_type).name, AckResult(a.result).name) for a in frames if isinstance(a, Ack)
    ]
    n_data = len(block_frames(block))
    assert acks == [
        ("MODE", "REFUSED"),
        ("SETPOINT", "REFUSED"),
        *[("CTRL_DATA", "OK")] * n_data,
        ("CTRL_DATA", "REFUSED"),
        ("CTRL_COMMIT", "REFUSED"),
        *[("CTRL_DATA", "OK")] * n_data,
        ("CTRL_COMMIT", "OK"),
        ("MODE", "OK"),
        ("ENABLE", "OK"),
        ("TORQUE", "REFUSED"),
    ]
    states = [f for f in frames if isinstance(f, State)]
    assert len(states) == 2
    assert all(s.status & StatusFlags.ONBOARD and s.status & StatusFlags.ENABLED for s in states)
    assert states[0].alpha_nmm == -100.0 and states[1].counts == 100
    assert states[1].torque_mnmm != 0  # the controller pushes toward alpha
    (encoder,) = [f for f in frames if isinstance(f, Encoder)]  # after HELLO: host mode
    assert encoder.torque_mnmm == 0 and not encoder.status & StatusFlags.ENABLED
