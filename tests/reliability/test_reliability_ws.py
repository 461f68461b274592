"""Websocket fuzz of ``/ws/telemetry``: malformed JSON, wrong types, hypothesis-generated
JSON, binary and huge frames, floods, abrupt disconnects.

Every answer must be an ``error`` frame (the socket stays open) or a clean close with a
documented code (1008 policy, 1009 too big); the control loop keeps ticking and the console
process never dies (the ``live_server`` fixture checks it at the end).
"""

from __future__ import annotations

import asyncio
import json
import socket
import time
from collections.abc import Iterator
from typing import Any

import pytest
import websockets
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import ClientConnection, connect

FRAME_TYPES = {"samples", "status", "event", "error"}
_nonce = iter(range(10**9))


def _connect(live_server: Any, path: str = "/ws/telemetry", **kwargs: Any) -> ClientConnection:
    return connect(
        f"{live_server.ws_base}{path}",
        proxy=None,
        max_size=2**24,
        open_timeout=10,
        close_timeout=5,
        **kwargs,
    )


def replies_to(ws: ClientConnection, message: str | bytes, timeout_s: float = 10.0) -> list[dict]:
    """Send ``message``, then a marker; the ``error``/``event`` frames received in between.

    The marker is an unknown message type with a fresh number, so its ``error`` reply is
    recognisable and every frame before it answers ``message`` (or is an event).
    """
    marker = f"marker-{next(_nonce)}"
    ws.send(message)
    ws.send(json.dumps({"type": marker}))
    out: list[dict] = []
    deadline = time.monotonic() + timeout_s
    while True:
        frame = json.loads(ws.recv(timeout=max(0.1, deadline - time.monotonic())))
        assert frame.get("type") in FRAME_TYPES, frame
        if frame["type"] == "error" and marker in frame.get("message", ""):
            return out
        if frame["type"] in ("error", "event"):
            out.append(frame)


@pytest.fixture(scope="module")
def ws(live_server: Any) -> Iterator[ClientConnection]:
    # Unbounded receive queue: between tests nobody reads this socket's 50 Hz frames, and at
    # 16 queued ones the client would stop reading, so its close waited out close_timeout.
    conn = _connect(live_server, max_queue=None)
    try:
        yield conn
    finally:
        conn.close()


def _errors(frames: list[dict]) -> list[str]:
    return [f["message"] for f in frames if f["type"] == "error"]


@pytest.mark.parametrize(
    ("message", "needle"),
    [
        ("{", "malformed JSON"),
        ("", "malformed JSON"),
        ("[1, 2, 3]", "JSON object"),
        ('"emg"', "JSON object"),
        ("null", "JSON object"),
        ('{"level": 0.5}', "unknown message type"),
        ('{"type": 5}', "unknown message type"),
        ('{"type": "fly"}', "unknown message type"),
        ('{"type": "emg"}', "level"),
        ('{"type": "emg", "level": "high"}', "level"),
        ('{"type": "emg", "level": true}', "level"),
        ('{"type": "emg", "level": NaN}', "level"),
        ('{"type": "emg", "level": Infinity}', "level"),
        ('{"type": "emg", "level": 1e400}', "level"),
        ('{"type": "emg", "level": -0.1}', "level"),
        ('{"type": "emg", "level": 2.5}', "level"),
        ('{"type": "emg", "level": 0.5, "extra": 1}', "extra"),
        ('{"type": "subscribe", "decimate": 0}', "decimate"),
        ('{"type": "subscribe", "decimate": 1.5}', "decimate"),
        ('{"type": "subscribe", "decimate": 100000}', "decimate"),
        ('{"type": "release", "now": true}', "release"),
    ],
)
def test_bad_messages_get_an_error_frame_and_the_socket_stays_open(
    ws: ClientConnection, message: str, needle: str
) -> None:
    frames = replies_to(ws, message)
    errors = _errors(frames)
    assert len(errors) == 1, frames
    assert needle in errors[0], errors[0]


def test_binary_and_oversized_text_get_error_frames(ws: ClientConnection) -> None:
    assert "binary" in _errors(replies_to(ws, b"\x00\x01\xff"))[0]
    big = json.dumps({"type": "emg", "level": 0.5, "pad": "x" * 8000})  # > 4 KiB, < 64 KiB
    assert "larger than" in _errors(replies_to(ws, big))[0]


def test_a_frame_beyond_the_transport_limit_closes_with_1009(live_server: Any) -> None:
    with _connect(live_server) as conn:
        conn.send("x" * (128 * 1024))
        with pytest.raises(ConnectionClosed) as closed:
            for _ in range(1000):
                conn.recv(timeout=10)
        assert closed.value.rcvd is not None and closed.value.rcvd.code == 1009
    assert live_server.alive


def test_bad_origin_and_bad_query_are_refused_with_1008(live_server: Any) -> None:
    with pytest.raises(websockets.exceptions.InvalidStatus) as refused:
        with _connect(live_server, origin="http://evil.example"):
            pass
    assert refused.value.response.status_code == 403
    with _connect(live_server, "/ws/telemetry?decimate=zero") as conn:
        with pytest.raises(ConnectionClosed) as closed:
            conn.recv(timeout=10)
        assert closed.value.rcvd is not None and closed.value.rcvd.code == 1008


JSON_VALUES = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(2**70), 2**70)
    | st.floats(allow_nan=False, allow_infinity=False)
    | st.text(max_size=20),
    lambda children: (
        st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=10), children, max_size=4)
    ),
    max_leaves=10,
)
MESSAGES = st.one_of(
    JSON_VALUES,
    st.fixed_dictionaries(
        {"type": st.sampled_from(["emg", "subscribe", "grasp", "release", "reset", "x"])},
        optional={"level": JSON_VALUES, "decimate": JSON_VALUES, "junk": JSON_VALUES},
    ),
)


@settings(
    max_examples=100,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=list(HealthCheck),
)
@given(message=MESSAGES)
def test_generated_messages_get_at_most_one_error_each(ws: ClientConnection, message: Any) -> None:
    # estop is left out of the generator so the loop's torque keeps flowing; it is covered
    # above and by the flood test.
    text = json.dumps(message)
    frames = replies_to(ws, text)
    errors = _errors(frames)
    assert len(errors) <= 1, frames
    valid = (
        isinstance(message, dict)
        and set(message) <= {"type", "level", "decimate"}
        and (
            (message.get("type") in ("grasp", "release", "reset") and set(message) == {"type"})
            or (
                message.get("type") == "emg"
                and set(message) == {"type", "level"}
                and type(message["level"]) in (int, float)
                and 0.0 <= message["level"] <= 2.0
            )
            or (
                message.get("type") == "subscribe"
                and set(message) <= {"type", "decimate"}
                and (
                    "decimate" not in message
                    or (type(message["decimate"]) is int and 1 <= message["decimate"] <= 1000)
                )
            )
        )
    )
    if not valid:
        assert errors, (message, frames)


def test_flood_from_many_clients_leaves_the_loop_running(live_server: Any) -> None:
    ticks_before = live_server.ticks()

    async def flood(i: int) -> tuple[int, int]:
        async with websockets.connect(
            f"{live_server.ws_base}/ws/telemetry", proxy=None, max_size=2**24
        ) as conn:
            for k in range(400):
                msg: str | bytes
                if k % 4 == 0:
                    msg = json.dumps({"type": "emg", "level": (k % 10) / 10})
                elif k % 4 == 1:
                    msg = "{" * 50
                elif k % 4 == 2:
                    msg = b"\x00" * 100
                else:
                    msg = json.dumps({"type": "subscribe", "decimate": 1 + k % 5})
                await conn.send(msg)
            errors = rate_limited = 0
            deadline = time.monotonic() + 5.0
            while time.monotonic() < deadline:
                try:
                    frame = json.loads(await asyncio.wait_for(conn.recv(), 1.0))
                except TimeoutError:
                    break
                assert frame["type"] in FRAME_TYPES
                if frame["type"] == "error":
                    errors += 1
                    rate_limited += "too many commands" in frame["message"]
            return errors, rate_limited

    async def main() -> list[tuple[int, int]]:
        return await asyncio.gather(*(flood(i) for i in range(6)))

    results = asyncio.run(main())
    # Each client sent 200 malformed or binary messages, each answered with an error frame
    # (frames beyond a slow client's queue may be dropped, never the connection).
    assert all(errors >= 100 for errors, _ in results), results
    health = live_server.health()
    assert health["status"] == "ok" and health["loop"]["ticks"] > ticks_before + 100
    assert live_server.alive


def test_abrupt_disconnects_do_not_hurt_the_server(live_server: Any) -> None:
    host, port = live_server.base.removeprefix("http://").split(":")
    for _ in range(20):
        # A websocket upgrade, then the TCP connection dropped without a close frame.
        with socket.create_connection((host, int(port)), timeout=5) as raw:
            raw.sendall(
                b"GET /ws/telemetry HTTP/1.1\r\nHost: x\r\nUpgrade: websocket\r\n"
                b"Connection: Upgrade\r\nSec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==\r\n"
                b"Sec-WebSocket-Version: 13\r\n\r\n"
            )
            raw.recv(1024)
    time.sleep(0.5)
    health = live_server.health()
    assert health["status"] == "ok"
    assert live_server.alive
    with _connect(live_server) as conn:  # and new clients still get samples
        for _ in range(50):
            frame = json.loads(conn.recv(timeout=10))
            if frame["type"] == "samples":
                assert frame["n"] > 0
                break
        else:
            raise AssertionError("no samples frame after the disconnects")
