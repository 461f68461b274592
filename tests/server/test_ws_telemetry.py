"""/ws/telemetry against a live server: contiguity, slow clients, commands, bad input."""

from __future__ import annotations

import asyncio
import base64
import itertools
import json
import os
import socket
import time
from typing import Any

import httpx
import numpy as np
import pytest
from websockets.exceptions import ConnectionClosed, InvalidStatus

from controller.sim.samples import SAMPLE_COLUMNS
from server.security import token_subprotocol
from server.ws import _Client, _multiples_between, encode_body
from tests.server.conftest import ws_connect

LiveServer = Any  # conftest.LiveServer


async def _next_frame(ws: Any, kind: str, timeout_s: float = 5.0) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    while True:
        left = deadline - time.monotonic()
        if left <= 0:
            raise TimeoutError(f"no {kind} frame in {timeout_s} s")
        frame = json.loads(await asyncio.wait_for(ws.recv(), left))
        if frame["type"] == kind:
            return frame


def _stalled_client(port: int) -> socket.socket:
    """A websocket client that completes the handshake and then never reads."""
    sock = socket.create_connection(("127.0.0.1", port))
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
    key = base64.b64encode(os.urandom(16)).decode()
    sock.sendall(
        (
            "GET /ws/telemetry HTTP/1.1\r\n"
            f"Host: 127.0.0.1:{port}\r\n"
            "Upgrade: websocket\r\nConnection: Upgrade\r\n"
            f"Sec-WebSocket-Key: {key}\r\nSec-WebSocket-Version: 13\r\n\r\n"
        ).encode()
    )
    head = b""
    while b"\r\n\r\n" not in head:
        head += sock.recv(1)
    assert b" 101 " in head.split(b"\r\n", 1)[0]
    return sock


async def test_keeping_up_client_gets_every_sample_despite_a_stalled_one(live: LiveServer) -> None:
    stalled = _stalled_client(live.port)
    try:
        async with ws_connect(live.ws_url, max_size=2**24) as ws:
            first = await _next_frame(ws, "samples")
            ticks0 = live.console.loop_stats()["ticks"]
            frames = [first]
            t0 = time.monotonic()
            while time.monotonic() - t0 < 5.0:
                frames.append(await _next_frame(ws, "samples"))
            ticks1 = live.console.loop_stats()["ticks"]
            health = httpx.get(live.base + "/api/health").json()
            assert health["clients"] == 2
    finally:
        stalled.close()
    gaps = sum(1 for a, b in itertools.pairwise(frames) if b["seq0"] != a["seq0"] + a["n"])
    total = sum(f["n"] for f in frames[1:])
    assert gaps == 0
    assert sum(f["dropped"] for f in frames) == 0
    # Every sample the loop made in the window reached the client (one frame of slack at each
    # end), at the loop's measured rate. On an idle machine that is 1000/s; a shared, loaded
    # one may skip ticks (overruns), which the loop reports, but never the client.
    assert total >= ticks1 - ticks0 - 200
    assert total >= 0.9 * health["loop"]["rate_hz"] * 5
    for frame in frames:
        assert set(SAMPLE_COLUMNS) <= set(frame)
        assert all(len(frame[c]) == frame["n"] for c in SAMPLE_COLUMNS)
    t = np.concatenate([f["t_s"] for f in frames])
    np.testing.assert_allclose(np.diff(t), 1e-3, atol=2e-6)  # sample times contiguous too


async def test_emg_command_changes_alpha_in_the_following_frames(fresh: LiveServer) -> None:
    async with ws_connect(fresh.ws_url) as ws:
        before = await _next_frame(ws, "samples")
        assert before["alpha_nmm"][-1] == pytest.approx(-100.0)
        await ws.send(json.dumps({"type": "emg", "level": 1.0}))
        seen: list[float] = []
        deadline = time.monotonic() + 3.0
        while time.monotonic() < deadline and -150.0 not in seen:
            seen += (await _next_frame(ws, "samples"))["alpha_nmm"]
        assert -150.0 in seen
        after = (await _next_frame(ws, "samples"))["alpha_nmm"]
        assert after == [-150.0] * len(after)
        assert fresh.console.emg_level() == 1.0


@pytest.mark.parametrize(
    ("message", "expect"),
    [
        ("{not json", "malformed JSON"),
        ("[1, 2]", "JSON object"),
        ('"emg"', "JSON object"),
        ('{"level": 0.5}', "unknown message type"),
        ('{"type": "dance"}', "unknown message type"),
        ('{"type": "emg"}', "level"),
        ('{"type": "emg", "level": "0.5"}', "level"),
        ('{"type": "emg", "level": NaN}', "level"),
        ('{"type": "emg", "level": 3.0}', "level"),
        ('{"type": "emg", "level": -1}', "level"),
        ('{"type": "emg", "level": 0.5, "x": 1}', "x"),
        ('{"type": "release", "now": true}', "now"),
        ('{"type": "subscribe", "decimate": 0}', "decimate"),
        ('{"type": "subscribe", "decimate": 1.5}', "decimate"),
        ('{"type": "emg", "level": 0.5, "pad": "' + "x" * 5000 + '"}', "larger than 4096"),
    ],
)
async def test_bad_messages_get_an_error_frame_and_the_socket_stays_open(
    fresh: LiveServer, message: str, expect: str
) -> None:
    fresh.console.set_emg_level(0.2)
    async with ws_connect(fresh.ws_url) as ws:
        ticks = fresh.console.loop_stats()["ticks"]
        await ws.send(message)
        error = await _next_frame(ws, "error")
        assert expect in error["message"]
        # Still open and still streaming; the bad message changed nothing.
        await _next_frame(ws, "samples")
        await ws.send(json.dumps({"type": "emg", "level": 0.3}))
        deadline = time.monotonic() + 3.0
        while fresh.console.emg_level() != 0.3 and time.monotonic() < deadline:
            await asyncio.sleep(0.01)
        assert fresh.console.emg_level() == 0.3
        while fresh.console.loop_stats()["ticks"] <= ticks and time.monotonic() < deadline:
            await asyncio.sleep(0.01)
        assert fresh.console.loop_stats()["ticks"] > ticks


async def test_binary_and_huge_messages(live: LiveServer) -> None:
    async with ws_connect(live.ws_url) as ws:
        await ws.send(b"\x00\x01")
        assert "binary" in (await _next_frame(ws, "error"))["message"]
        await ws.send("x" * 200_000)  # beyond uvicorn's ws_max_size: closed with 1009
        with pytest.raises(ConnectionClosed) as info:
            for _ in range(1000):
                await asyncio.wait_for(ws.recv(), 5.0)
        assert info.value.rcvd is not None and info.value.rcvd.code == 1009
    assert live.console.loop_stats()["running"]
    assert httpx.get(live.base + "/api/health").json()["status"] == "ok"


async def test_decimation_by_query_and_by_subscribe(live: LiveServer) -> None:
    async with ws_connect(live.ws_url + "?decimate=10") as ws:
        frames = [await _next_frame(ws, "samples") for _ in range(10)]
        for a, b in itertools.pairwise(frames):
            assert b["decimate"] == 10 and b["seq0"] % 10 == 0
            assert b["seq0"] == a["seq0"] + 10 * a["n"]
        t = np.concatenate([f["t_s"] for f in frames])
        np.testing.assert_allclose(np.diff(t), 0.01, atol=2e-6)
        await ws.send(json.dumps({"type": "subscribe", "decimate": 1}))
        for _ in range(50):
            frame = await _next_frame(ws, "samples")
            if frame["decimate"] == 1:
                break
        assert frame["decimate"] == 1
    async with ws_connect(live.ws_url + "?decimate=0") as ws:
        with pytest.raises(ConnectionClosed) as info:
            await asyncio.wait_for(ws.recv(), 5.0)
        assert info.value.rcvd is not None and info.value.rcvd.code == 1008


async def test_status_and_event_frames(fresh: LiveServer) -> None:
    async with ws_connect(fresh.ws_url) as ws:
        status = await _next_frame(ws, "status")
        assert status["loop"]["running"] is True and status["clients"] >= 1
        assert status["safety"]["tripped"] is False
        await ws.send(json.dumps({"type": "estop"}))
        event = await _next_frame(ws, "event")
        assert (event["kind"], event["cause"]) == ("trip", "estop")
        deadline = time.monotonic() + 3.0
        while time.monotonic() < deadline:
            frame = await _next_frame(ws, "samples")
            if frame["torque_nmm"][-1] == 0.0:
                break
        assert frame["torque_nmm"][-1] == 0.0
        await ws.send(json.dumps({"type": "reset"}))
        event = await _next_frame(ws, "event")
        assert (event["kind"], event["cause"]) == ("clear", "estop")


async def test_foreign_origin_is_refused(live: LiveServer) -> None:
    with pytest.raises(Exception) as info:
        async with ws_connect(live.ws_url, origin="http://evil.example") as ws:  # type: ignore[arg-type]
            await asyncio.wait_for(ws.recv(), 5.0)
    assert "403" in str(info.value) or "1008" in str(info.value)
    same = f"http://127.0.0.1:{live.port}"
    async with ws_connect(live.ws_url, origin=same) as ws:  # type: ignore[arg-type]
        await _next_frame(ws, "samples")


async def test_the_socket_needs_the_token_when_one_is_set(server: Any, settings_for: Any) -> None:
    with server(settings_for(token="tok")) as srv:
        with pytest.raises(InvalidStatus) as refused:  # watching shows the grip: token too
            async with ws_connect(srv.ws_url):
                pass
        assert refused.value.response.status_code == 401
        async with ws_connect(srv.ws_url, subprotocols=["myohand", token_subprotocol("tok")]) as ws:  # type: ignore[list-item]
            assert ws.subprotocol == "myohand"
            await _next_frame(ws, "samples")
        async with ws_connect(srv.ws_url + "?token=tok") as ws:  # older clients
            await ws.send(json.dumps({"type": "emg", "level": 1.0}))
            deadline = time.monotonic() + 3.0
            while srv.console.emg_level() != 1.0 and time.monotonic() < deadline:
                await asyncio.sleep(0.01)
            assert srv.console.emg_level() == 1.0


async def test_command_flood_is_rate_limited(live: LiveServer) -> None:
    # The flood leaves ~200 unread error frames: the close handshake would wait out the
    # client's full close_timeout (10 s) behind them; the assertions are about the frames.
    async with ws_connect(live.ws_url, close_timeout=0.5) as ws:
        for _ in range(400):
            await ws.send('{"type": "grasp"}')
        error = await _next_frame(ws, "error")
        assert "too many commands" in error["message"]
    assert live.console.loop_stats()["running"]


# ---------------------------------------------------------------- pure parts of the hub
def test_a_full_client_queue_drops_the_oldest_and_counts_it() -> None:
    client = _Client(ws=None, decimate=1, max_frames=3)  # type: ignore[arg-type]
    for i in range(5):
        client.push_samples(f'{{"seq0":{i * 10},"n":10}}', 10, 0)
    # Frames 0 and 1 were dropped: 20 samples owed to the next frame sent.
    assert [body for body, _, _ in client.samples] == [
        '{"seq0":20,"n":10}',
        '{"seq0":30,"n":10}',
        '{"seq0":40,"n":10}',
    ]
    assert client.pending_dropped == 20 and client.dropped_total == 20


def test_encode_body_rounds_decimates_and_nulls_nan() -> None:
    seqs = np.arange(7, 27)
    cols: dict[str, np.ndarray] = {
        name: np.linspace(0.0, 1.0, 20) + 1e-9 for name in SAMPLE_COLUMNS
    }
    cols["xi_true_nmm"] = np.full(20, np.nan)
    cols["seq"] = seqs
    body, n = encode_body(7, cols, 1)
    parsed = json.loads(body)
    assert (parsed["seq0"], parsed["n"], n) == (7, 20, 20)
    assert parsed["xi_true_nmm"] == [None] * 20
    assert parsed["alpha_nmm"][1] == round(1 / 19, 3)
    body, n = encode_body(7, cols, 5)
    parsed = json.loads(body)
    assert (parsed["seq0"], parsed["n"], parsed["decimate"]) == (10, 4, 5)
    assert _multiples_between(7, 27, 5) == 4
    assert _multiples_between(10, 10, 5) == 0
