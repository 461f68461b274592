"""``SerialHand`` against the emulated firmware over real pseudo-terminals."""

from __future__ import annotations

import math
import os
import threading
import tty
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest

from controller.devices.base import HandStatus
from controller.devices.serial import (
    Emulator,
    LinkState,
    SerialHand,
    SerialHandError,
    SerialHandSettings,
    parse_port,
)
from controller.devices.serial.protocol import (
    PROTOCOL_VERSION,
    FaultFlags,
    FrameParser,
    HelloReply,
    MsgType,
)

COUNTS_PER_RAD = 65536 / (2 * math.pi)


@pytest.fixture
def hands() -> Iterator[Callable[..., SerialHand]]:
    made: list[SerialHand] = []

    def make(port: str, **kwargs: object) -> SerialHand:
        hand = SerialHand(port, **kwargs)  # type: ignore[arg-type]
        made.append(hand)
        return hand

    yield make
    for hand in made:
        hand.close()


@pytest.fixture
def running(
    make_emulator: Callable[..., Emulator],
    hands: Callable[..., SerialHand],
    tmp_path: Path,
) -> tuple[Emulator, SerialHand]:
    """An emulator in real time behind a symlink, and an open SerialHand on the link."""
    emulator = make_emulator(link_path=tmp_path / "hand")
    path = emulator.start()
    hand = hands(f"serial://{path}")
    hand.open()
    return emulator, hand


@pytest.fixture
def drive(wait_until: Callable[..., bool]) -> Callable[..., bool]:
    """``drive(hand, torque_nmm, until)``: write every millisecond until ``until()``."""

    def run(hand: SerialHand, torque_nmm: float, until: Callable[[], bool]) -> bool:
        def step() -> bool:
            hand.write(torque_nmm, 1)
            return until()

        return bool(wait_until(step))

    return run


# -- parsing and validation -------------------------------------------------------------------


@pytest.mark.parametrize(
    ("url", "port", "options"),
    [
        ("serial:///dev/pts/3", "/dev/pts/3", {}),
        ("/dev/pts/3", "/dev/pts/3", {}),
        ("serial:///dev/ttyUSB0?baudrate=115200", "/dev/ttyUSB0", {"baudrate": "115200"}),
        ("loop://", "loop://", {}),
        ("socket://127.0.0.1:7000", "socket://127.0.0.1:7000", {}),
        ("COM3", "COM3", {}),
    ],
)
def test_parse_port(url: str, port: str, options: dict[str, str]) -> None:
    assert parse_port(url) == (port, options)


@pytest.mark.parametrize(
    ("url", "match"),
    [("", "non-empty"), ("serial://", "no device"), ("serial:///dev/x?parity=E", "parity")],
)
def test_parse_port_refuses(url: str, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        parse_port(url)


def test_baudrate_from_the_url() -> None:
    hand = SerialHand("serial:///dev/ttyUSB0?baudrate=115200")
    assert hand.settings.baudrate == 115200
    assert hand.port_name == "/dev/ttyUSB0"


@pytest.mark.parametrize(
    ("field", "value"),
    [("link_timeout_s", 0.0), ("heartbeat_s", math.nan), ("rate_hz", 0), ("watchdog_ms", 5)],
)
def test_settings_are_validated(field: str, value: float) -> None:
    with pytest.raises(ValueError, match=field):
        SerialHandSettings(**{field: value})  # type: ignore[arg-type]


# -- handshake --------------------------------------------------------------------------------


def test_open_a_missing_port_names_it(tmp_path: Path) -> None:
    missing = tmp_path / "no-such-tty"
    with pytest.raises(SerialHandError, match=str(missing)):
        SerialHand(f"serial://{missing}").open()


def test_open_a_silent_port_names_it(hands: Callable[..., SerialHand]) -> None:
    master, slave = os.openpty()
    try:
        tty.setraw(slave)
        name = os.ttyname(slave)
        hand = hands(name, timeout_s=0.2)
        with pytest.raises(SerialHandError, match=f"no answer from the hand on {name}"):
            hand.open()
        assert hand.state is LinkState.CLOSED
        assert hand.read().status is HandStatus.DISCONNECTED
    finally:
        os.close(master)
        os.close(slave)


def test_loop_url_is_accepted_but_nothing_answers(hands: Callable[..., SerialHand]) -> None:
    # loop:// echoes the host's own HELLOs back: valid frames, but of a host-to-hand type.
    hand = hands("loop://", timeout_s=0.2)
    with pytest.raises(SerialHandError, match="loop://"):
        hand.open()
    stats = hand.stats()
    assert stats["frames_rx"] >= 2  # type: ignore[operator]  # one HELLO per 100 ms retry
    assert stats["bad_payloads"] == stats["frames_rx"]


def test_protocol_version_mismatch_is_refused(hands: Callable[..., SerialHand]) -> None:
    master, slave = os.openpty()
    tty.setraw(slave)
    name = os.ttyname(slave)
    stop = threading.Event()

    def wrong_firmware() -> None:
        parser = FrameParser()
        os.set_blocking(master, False)
        while not stop.is_set():
            try:
                data = os.read(master, 1024)
            except (BlockingIOError, OSError):
                stop.wait(0.001)
                continue
            for frame in parser.feed(data):
                if frame.type == MsgType.HELLO:
                    reply = HelloReply(PROTOCOL_VERSION + 1, 9, 0, 0, 4096, 1000, 100, 600_000, 2)
                    os.write(master, reply.encode(0))

    thread = threading.Thread(target=wrong_firmware)
    thread.start()
    try:
        with pytest.raises(
            SerialHandError,
            match=f"protocol version {PROTOCOL_VERSION + 1}, this host speaks {PROTOCOL_VERSION}",
        ):
            hands(name, timeout_s=0.5).open()
    finally:
        stop.set()
        thread.join()
        os.close(master)
        os.close(slave)


def test_handshake(running: tuple[Emulator, SerialHand], wait_until: Callable[..., bool]) -> None:
    emulator, hand = running
    assert hand.kind == "serial"
    assert hand.state is LinkState.CONNECTED
    assert hand.read().status is HandStatus.OK
    assert emulator.enabled  # open() leaves the driver enabled
    stats = hand.stats()
    assert stats["firmware"] == "0.1.0"
    assert stats["protocol_version"] == PROTOCOL_VERSION == 2
    assert stats["counts_per_rad"] == pytest.approx(COUNTS_PER_RAD)
    assert stats["torque_limit_nmm"] == 600.0
    assert wait_until(lambda: math.isfinite(hand.stats()["rtt_ms"]))  # type: ignore[arg-type]
    assert math.isnan(hand.read().xi_true_nmm)


# -- the closed loop ---------------------------------------------------------------------------


def test_constant_torque_moves_theta_as_the_plant_says(
    make_emulator: Callable[..., Emulator],
    hands: Callable[..., SerialHand],
    wait_until: Callable[..., bool],
) -> None:
    # The emulator is ticked here, in step with the writes, so the plant sees exactly 300
    # ticks of 30 N·mm; the angle must be the exact first-order response, quantised.
    emulator = make_emulator()
    path = emulator.open_port()
    hand = hands(path)
    opener = threading.Thread(target=hand.open)
    opener.start()
    while opener.is_alive():
        emulator.tick()
        threading.Event().wait(0.001)
    assert hand.state is LinkState.CONNECTED
    for _ in range(300):
        hand.write(30.0, 1)
        emulator.tick()
    plant_theta = emulator.hand.read().theta_rad
    # The host reads the plant's angle, quantised to the encoder's counts (the reading keeps
    # the last angle even once the un-ticked link times out).
    counts = round(plant_theta * COUNTS_PER_RAD)
    assert wait_until(lambda: hand.read().theta_rad == counts / COUNTS_PER_RAD)

    # The plant is the first-order model: theta = tau/6 (1 - exp(-6 t / 27.5)) from rest,
    # after 300 ticks of 30 N·mm (a pty may deliver a write a tick late: allow two).
    def theta(n_ticks: int) -> float:
        return 30.0 / 6.0 * (1.0 - math.exp(-6.0 / 27.5 * n_ticks * 0.001))

    assert theta(298) - 1e-9 <= plant_theta <= theta(300) + 1e-9
    assert emulator.stats()["watchdog_trips"] == 0


def test_torque_reaches_the_plant_and_closes_the_hand(
    running: tuple[Emulator, SerialHand], drive: Callable[..., bool]
) -> None:
    emulator, hand = running
    assert drive(hand, 100.0, lambda: hand.read().theta_rad > 0.3)
    assert emulator.applied_torque_nmm == 100.0
    assert emulator.feedback_level == 1
    sim_theta = emulator.hand.read().theta_rad
    assert abs(hand.read().theta_rad - sim_theta) < 0.05
    stats = hand.stats()
    assert stats["frames_rx"] > 0 and stats["frames_tx"] > 0  # type: ignore[operator]
    assert math.isfinite(stats["latency_ms"])  # type: ignore[arg-type]


def test_torque_is_clipped_by_the_hand(
    running: tuple[Emulator, SerialHand], drive: Callable[..., bool]
) -> None:
    emulator, hand = running
    assert drive(hand, 1e9, lambda: emulator.applied_torque_nmm == 600.0)


def test_nan_torque_is_sent_as_zero(
    running: tuple[Emulator, SerialHand], drive: Callable[..., bool]
) -> None:
    emulator, hand = running
    hand.write(math.nan, 0)
    hand.write(50.0, "x")  # type: ignore[arg-type]
    assert hand.stats()["bad_commands"] == 2
    assert drive(hand, math.nan, lambda: emulator.stats()["frames_rx"] > 20)  # type: ignore[operator]
    assert emulator.applied_torque_nmm == 0.0


# -- enable, disable, faults ------------------------------------------------------------------


def test_disable_latches_until_enable(
    running: tuple[Emulator, SerialHand],
    drive: Callable[..., bool],
    wait_until: Callable[..., bool],
) -> None:
    emulator, hand = running
    assert drive(hand, 80.0, lambda: emulator.applied_torque_nmm == 80.0)
    hand.disable()
    hand.disable()  # idempotent
    assert hand.read().status is HandStatus.DISABLED
    # The emulator turns the driver off when it handles the frame and applies zero at the
    # end of that tick: wait for both (reading between the two raced).
    assert wait_until(lambda: not emulator.enabled and emulator.applied_torque_nmm == 0.0)
    for _ in range(20):
        hand.write(80.0, 1)
    assert hand.read().status is HandStatus.DISABLED
    assert not emulator.enabled
    hand.enable()
    assert hand.read().status is HandStatus.OK
    assert drive(hand, 80.0, lambda: emulator.applied_torque_nmm == 80.0)
    assert hand.read().status is HandStatus.OK


def test_hardware_fault_reads_fault(
    running: tuple[Emulator, SerialHand], drive: Callable[..., bool]
) -> None:
    emulator, hand = running
    emulator.set_faults(FaultFlags.OVER_CURRENT | FaultFlags.LIMIT_SWITCH)
    assert drive(hand, 50.0, lambda: hand.read().status is HandStatus.FAULT)
    assert hand.read().faults == ("over_current", "limit_switch")
    assert emulator.applied_torque_nmm == 0.0
    emulator.set_faults(0)
    assert drive(hand, 50.0, lambda: emulator.applied_torque_nmm == 50.0)
    assert hand.read().status is HandStatus.OK


def test_idle_host_commands_zero_torque_not_a_watchdog_trip(
    running: tuple[Emulator, SerialHand],
    drive: Callable[..., bool],
    wait_until: Callable[..., bool],
) -> None:
    emulator, hand = running
    assert drive(hand, 50.0, lambda: emulator.applied_torque_nmm == 50.0)
    # The host stops writing (a stalled loop): torque goes to zero, the driver stays on.
    assert wait_until(lambda: emulator.applied_torque_nmm == 0.0)
    assert wait_until(lambda: hand.stats()["idle_zero_frames"] >= 10)  # type: ignore[operator]
    assert emulator.enabled
    assert emulator.stats()["watchdog_trips"] == 0
    assert hand.read().status is HandStatus.OK


# -- link faults ------------------------------------------------------------------------------


def test_garbage_crc_errors_and_split_frames_are_survived(
    running: tuple[Emulator, SerialHand], drive: Callable[..., bool]
) -> None:
    emulator, hand = running
    before = hand.stats()
    emulator.inject_garbage(bytes(range(7, 200)))
    emulator.corrupt_crc(5)
    emulator.split_frames(20)
    assert drive(hand, 20.0, lambda: emulator.stats()["frames_tx"] > before["frames_rx"] + 200)  # type: ignore[operator]
    after = hand.stats()
    assert after["crc_errors"] >= 5  # type: ignore[operator]
    assert after["lost_frames"] >= 5  # type: ignore[operator]
    assert after["dropped_bytes"] >= 193  # type: ignore[operator]
    assert after["resyncs"] >= 1  # type: ignore[operator]
    assert after["timeouts"] == 0
    assert hand.state is LinkState.CONNECTED
    assert hand.read().status is HandStatus.OK


def test_silent_hand_disconnects_and_resumes(
    running: tuple[Emulator, SerialHand], drive: Callable[..., bool]
) -> None:
    emulator, hand = running
    assert drive(hand, 80.0, lambda: emulator.applied_torque_nmm == 80.0)
    emulator.pause()
    assert drive(hand, 80.0, lambda: hand.read().status is HandStatus.DISCONNECTED)
    assert hand.read().faults == ("link_lost",)
    # The host sends no torque while the link is down: the hand's watchdog makes it safe.
    assert drive(hand, 80.0, lambda: not emulator.enabled)
    assert emulator.applied_torque_nmm == 0.0
    emulator.resume()
    assert drive(hand, 80.0, lambda: hand.state is LinkState.CONNECTED)
    assert drive(hand, 80.0, lambda: emulator.applied_torque_nmm == 80.0)
    stats = hand.stats()
    assert stats["timeouts"] == 1 and stats["reconnects"] == 1
    assert hand.read().status is HandStatus.OK


def test_pty_closed_mid_run_disconnects_safely_and_resumes(
    running: tuple[Emulator, SerialHand],
    drive: Callable[..., bool],
    wait_until: Callable[..., bool],
) -> None:
    emulator, hand = running
    assert drive(hand, 80.0, lambda: emulator.applied_torque_nmm == 80.0)
    emulator.close_port()
    assert drive(hand, 80.0, lambda: hand.read().status is HandStatus.DISCONNECTED)
    assert hand.state in (LinkState.LOST, LinkState.RECONNECTING)
    for _ in range(100):
        hand.write(80.0, 1)  # never raises while the port is gone
    assert wait_until(lambda: emulator.applied_torque_nmm == 0.0)
    assert not emulator.enabled
    emulator.reopen_port()
    assert drive(hand, 80.0, lambda: emulator.applied_torque_nmm == 80.0)
    assert hand.read().status is HandStatus.OK
    stats = hand.stats()
    assert stats["reconnects"] == 1
    assert stats["port_errors"] + stats["timeouts"] == 1  # type: ignore[operator]
    theta = hand.read().theta_rad
    assert drive(hand, 80.0, lambda: hand.read().theta_rad > theta + 0.05)


# -- lifecycle --------------------------------------------------------------------------------


def test_close_is_idempotent_and_reopen_works(
    running: tuple[Emulator, SerialHand],
    drive: Callable[..., bool],
    wait_until: Callable[..., bool],
) -> None:
    emulator, hand = running
    hand.close()
    hand.close()
    assert hand.state is LinkState.CLOSED
    assert hand.read().status is HandStatus.DISCONNECTED
    hand.write(10.0, 0)
    hand.disable()
    assert wait_until(lambda: not emulator.enabled)
    hand.open()
    assert hand.read().status is HandStatus.OK
    assert drive(hand, 40.0, lambda: emulator.applied_torque_nmm == 40.0)
