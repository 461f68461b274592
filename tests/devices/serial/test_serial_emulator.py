"""The emulated firmware, spoken to byte by byte over its pseudo-terminal with a fake clock."""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Iterator

import pytest

from controller.devices.serial import Emulator, EmulatorSettings
from controller.devices.serial.protocol import (
    PROTOCOL_VERSION,
    Ack,
    AckResult,
    Config,
    Enable,
    Encoder,
    FaultFlags,
    FrameParser,
    Heartbeat,
    Hello,
    HelloReply,
    MsgType,
    Pong,
    StatusFlags,
    Torque,
    decode_message,
    encode_frame,
)

DT = 0.001


class Host:
    """The host end of the pty, driven by hand; the emulator ticks on a fake clock."""

    def __init__(
        self, emulator: Emulator, pty_write: Callable[[Emulator, int, bytes], None]
    ) -> None:
        self.emulator = emulator
        self.pty_write = pty_write
        path = emulator.open_port()
        self.fd = os.open(path, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        self.parser = FrameParser()
        self.ticks = 0
        self.seq = 0

    def send(self, msg: object) -> int:
        seq = self.seq
        self.write(msg.encode(seq))  # type: ignore[attr-defined]
        self.seq = (self.seq + 1) & 0xFF
        return seq

    def write(self, data: bytes) -> None:
        self.pty_write(self.emulator, self.fd, data)

    def tick(self, n: int = 1) -> None:
        for _ in range(n):
            self.emulator.tick(self.ticks * DT)
            self.ticks += 1

    def receive(self) -> list[object]:
        data = b""
        while True:
            try:
                chunk = os.read(self.fd, 65536)
            except BlockingIOError:
                break
            if not chunk:
                break
            data += chunk
        return [decode_message(f) for f in self.parser.feed(data)]

    def encoders(self) -> list[Encoder]:
        return [m for m in self.receive() if isinstance(m, Encoder)]

    def close(self) -> None:
        os.close(self.fd)


@pytest.fixture
def host(
    make_emulator: Callable[..., Emulator], pty_write: Callable[[Emulator, int, bytes], None]
) -> Iterator[Host]:
    h = Host(make_emulator(clock=lambda: 0.0), pty_write)
    yield h
    h.close()


def test_hello_reply(host: Host) -> None:
    host.send(Hello())
    host.tick()
    replies = [m for m in host.receive() if isinstance(m, HelloReply)]
    assert replies == [HelloReply(PROTOCOL_VERSION, 0, 1, 0, 65536, 1000, 100, 600_000, 4)]


def test_one_encoder_frame_per_tick_with_timestamps(host: Host) -> None:
    host.tick(5)
    frames = host.encoders()
    assert [f.timestamp_us for f in frames] == [0, 1000, 2000, 3000, 4000]
    assert all(f.status == 0 and f.torque_mnmm == 0 for f in frames)  # disabled at power-up


def test_torque_moves_the_plant_as_the_first_order_model_says(host: Host) -> None:
    host.send(Enable(1))
    for _ in range(200):
        host.send(Torque(30_000, 2))
        host.tick()
    frames = host.encoders()
    last = frames[-1]
    assert last.status & StatusFlags.ENABLED
    assert last.torque_mnmm == 30_000
    assert host.emulator.feedback_level == 2
    # theta' = (tau - 6 theta) / 27.5 from rest, exactly: 200 ticks of 1 ms.
    theta = 30.0 / 6.0 * (1.0 - math.exp(-6.0 / 27.5 * 0.2))
    counts_per_rad = 65536 / (2 * math.pi)
    assert last.counts == round(theta * counts_per_rad)


def test_enable_is_acked_and_refused_while_faulted(host: Host) -> None:
    seq = host.send(Enable(1))
    host.tick()
    assert Ack(MsgType.ENABLE, seq, AckResult.OK) in host.receive()
    host.emulator.set_faults(FaultFlags.OVER_CURRENT)
    host.send(Torque(50_000, 0))
    host.tick()
    frame = host.encoders()[-1]
    assert frame.faults == FaultFlags.OVER_CURRENT
    assert frame.torque_mnmm == 0 and not frame.status & StatusFlags.ENABLED
    seq = host.send(Enable(1))
    host.tick()
    assert Ack(MsgType.ENABLE, seq, AckResult.REFUSED) in host.receive()
    host.emulator.set_faults(0)
    seq = host.send(Enable(1))
    host.tick()
    assert Ack(MsgType.ENABLE, seq, AckResult.OK) in host.receive()


def test_torque_watchdog(host: Host) -> None:
    host.send(Enable(1))
    host.send(Torque(100_000, 0))
    host.tick(100)  # t = 0 .. 0.099 s: within the 100 ms watchdog
    assert host.encoders()[-1].torque_mnmm == 100_000
    host.tick(3)  # t = 0.100, 0.101, 0.102
    frames = host.encoders()
    assert frames[0].status & StatusFlags.ENABLED
    last = frames[-1]
    assert last.torque_mnmm == 0
    assert last.status == StatusFlags.WATCHDOG  # latched, driver off
    assert host.emulator.stats()["watchdog_trips"] == 1
    host.send(Torque(100_000, 0))  # a torque alone does not re-enable
    host.tick()
    assert host.encoders()[-1].torque_mnmm == 0
    host.send(Enable(1))
    host.send(Torque(100_000, 0))
    host.tick()
    last = host.encoders()[-1]
    assert last.torque_mnmm == 100_000 and last.status == StatusFlags.ENABLED


def test_heartbeat_does_not_feed_the_watchdog(host: Host) -> None:
    host.send(Enable(1))
    host.send(Torque(100_000, 0))
    for _ in range(15):
        host.send(Heartbeat(1))
        host.tick(10)
    assert host.encoders()[-1].torque_mnmm == 0
    pongs = [m for m in host.receive() if isinstance(m, Pong)]
    assert pongs == []  # already consumed above; the next heartbeat gets its pong
    host.send(Heartbeat(0xABCD))
    host.tick()
    assert any(isinstance(m, Pong) and m.nonce == 0xABCD for m in host.receive())


def test_hello_puts_the_hand_in_the_safe_state(host: Host) -> None:
    host.send(Enable(1))
    host.send(Torque(100_000, 0))
    host.tick()
    host.send(Hello())
    host.tick()
    assert host.encoders()[-1].torque_mnmm == 0
    assert not host.emulator.enabled


def test_config_is_validated_and_applied(host: Host) -> None:
    seq = host.send(Config(1000, 100, 700_000))  # above the hardware limit
    host.tick()
    assert Ack(MsgType.CONFIG, seq, AckResult.REFUSED) in host.receive()
    seq = host.send(Config(250, 50, 20_000))
    host.tick()
    assert Ack(MsgType.CONFIG, seq, AckResult.OK) in host.receive()
    host.send(Enable(1))
    host.send(Torque(50_000, 0))
    host.tick(8)
    frames = host.encoders()
    assert len(frames) == 2  # 250 Hz: every 4th tick
    assert frames[-1].torque_mnmm == 20_000  # clipped to the new limit
    assert frames[-1].status & StatusFlags.SATURATED


def test_bad_payload_is_nacked(host: Host) -> None:
    host.write(encode_frame(MsgType.TORQUE, 9, b"\x01\x02"))
    host.write(encode_frame(0x40, 10, b""))
    host.tick()
    acks = [m for m in host.receive() if isinstance(m, Ack)]
    assert acks == [
        Ack(MsgType.TORQUE, 9, AckResult.BAD_PAYLOAD),
        Ack(0x40, 10, AckResult.UNKNOWN_TYPE),
    ]
    assert host.emulator.stats()["bad_payloads"] == 2


def test_fault_injection_garbage_crc_split_pause(host: Host) -> None:
    emulator = host.emulator
    emulator.inject_garbage(b"\x00\xa5\x5a\xff\x13")
    emulator.corrupt_crc(2)
    emulator.split_frames(1)
    host.tick(6)
    frames = host.encoders()
    assert [f.timestamp_us for f in frames] == [2000, 3000, 4000, 5000]
    assert host.parser.crc_errors >= 2
    assert host.parser.dropped_bytes >= 5
    emulator.pause()
    host.tick(3)
    assert host.encoders() == []
    emulator.resume()
    host.tick()
    assert [f.timestamp_us for f in host.encoders()] == [9000]


def test_settings_are_validated() -> None:
    with pytest.raises(ValueError, match="tick_rate_hz"):
        EmulatorSettings(tick_rate_hz=0)
    with pytest.raises(ValueError, match="torque_limit_nmm"):
        EmulatorSettings(torque_limit_nmm=math.nan)


def test_link_symlink_is_repointed(make_emulator: Callable[..., Emulator], tmp_path) -> None:  # type: ignore[no-untyped-def]
    link = tmp_path / "hand"
    emulator = make_emulator(link_path=link, clock=lambda: 0.0)
    assert emulator.open_port() == str(link)
    first = emulator.device_path
    assert os.readlink(link) == first
    emulator.close_port()
    assert emulator.device_path is None
    emulator.reopen_port()
    assert os.readlink(link) == emulator.device_path
    emulator.stop()
    assert not link.exists() and not link.is_symlink()
