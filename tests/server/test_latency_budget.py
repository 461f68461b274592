"""The latency budget (issue 14, part 2): the clock offset, the page's messages, binary and
pushed frames, and the stages in ``/api/health`` and ``/metrics``.

No timing is asserted (a shared machine); figures must be present, ordered and sane, and
the offset estimate must find an offset injected into the client's clock.
"""

from __future__ import annotations

import asyncio
import itertools
import json
import math
import struct
import time
from typing import Any

import httpx
import numpy as np
import pytest

from controller.runtime.latency import STAGES, LoopLatency, StageWindow, constant_stage
from controller.sim.samples import SAMPLE_COLUMNS
from server.latency import ClockFilter, LatencyBudget, SentFrames, clock_offset
from tests.server.conftest import ws_connect

LiveServer = Any

INJECTED_OFFSET_MS = -123_456.789
"""The test client's clock runs this far from the server's (server minus client)."""


# ---------------------------------------------------------------------- pure parts
def test_clock_offset_from_four_stamps() -> None:
    # Client clock = server clock - 500 ms; 3 ms there, 1 ms in the server, 5 ms back.
    t0 = 1000.0
    t1 = t0 + 500.0 + 3.0
    t2 = t1 + 1.0
    t3 = t0 + 3.0 + 1.0 + 5.0
    offset, rtt = clock_offset(t0, t1, t2, t3)
    assert rtt == pytest.approx(8.0)
    # Asymmetric paths: the error is half the difference, within half the round trip.
    assert offset == pytest.approx(500.0 - 1.0)
    assert abs(offset - 500.0) <= rtt / 2


def test_clock_filter_keeps_the_smallest_round_trip_and_ignores_unknown_answers() -> None:
    f = ClockFilter()
    assert f.complete(1.0, 2.0) is None  # never answered
    for i, (rtt, asym) in enumerate([(20.0, 6.0), (2.0, 0.5), (9.0, -3.0)]):
        t0 = 100.0 * i
        t1 = t0 + 1000.0 + rtt / 2 + asym
        f.echo(t0, t1, t1)
        assert f.complete(t0, t0 + rtt) is not None
    assert f.complete(0.0, 5.0) is None  # each answer counts once
    offset, rtt = f.estimate() or (math.nan, math.nan)
    assert rtt == pytest.approx(2.0)
    assert offset == pytest.approx(1000.5)
    # An impossible round trip (answer before the question) does not count.
    f.echo(900.0, 5000.0, 5000.0)
    assert f.complete(900.0, 800.0) is None


def test_budget_from_reports_and_its_order() -> None:
    budget = LatencyBudget()
    clock, sent = ClockFilter(), SentFrames()
    # The page clock is 2 s behind the server's; frames take 4 ms to arrive, 6 ms to draw.
    clock.echo(0.0, 2000.0 + 0.5, 2000.0 + 0.5)
    clock.complete(0.0, 1.0)
    for seq in range(10):
        sent_s = 3.0 + seq * 0.02
        sent.add(seq, sent_s)
    frames = [(seq, (3.0 + seq * 0.02) * 1e3 - 2000.0 + 4.0, 0.0) for seq in range(10)]
    frames = [(seq, rx, rx + 6.0) for seq, rx, _ in frames]
    assert budget.on_report(clock, sent, [*frames, (999, 1.0, 2.0)]) == 10
    consoles = {"source": {"n": 3, "p50_ms": 1.0, "p95_ms": 2.0}, "processing": constant_stage(7)}
    summary = budget.summary(consoles)
    assert [s["stage"] for s in summary["stages"]] == list(STAGES)
    by = {s["stage"]: s for s in summary["stages"]}
    assert by["network"]["p50_ms"] == pytest.approx(4.0, abs=1e-6)
    assert by["draw"]["p50_ms"] == pytest.approx(6.0, abs=1e-6)
    assert by["processing"]["p95_ms"] == 7.0
    assert by["tick"]["n"] == 0 and math.isnan(by["tick"]["p50_ms"])
    assert summary["total_p50_ms"] == pytest.approx(4.0 + 6.0 + 1.0 + 7.0, abs=1e-6)
    assert summary["clock"]["offset_ms"] == pytest.approx(2000.0)


def test_stage_window_and_the_loop_stages() -> None:
    w = StageWindow(4)
    assert w.summary()["n"] == 0
    for v in (1e-3, 2e-3, 3e-3, 4e-3, 5e-3):  # the oldest falls out
        w.add(v)
    s = w.summary()
    assert s["n"] == 5 and s["p50_ms"] == pytest.approx(3.5) and s["max_ms"] == pytest.approx(5.0)
    loop = LoopLatency()
    loop.on_emg(math.nan, 1.0)  # no sample time: nothing
    loop.on_emg(0.990, 1.0)  # a new sample, used 10 ms after it was made
    loop.on_emg(0.990, 1.001)  # the same sample again: not counted twice
    loop.on_written(1.0, 1.0002)
    out = loop.summary()
    assert out["source"]["n"] == 1 and out["source"]["p50_ms"] == pytest.approx(10.0)
    assert out["tick"]["p50_ms"] == pytest.approx(0.2)


# ---------------------------------------------------------------------- against a server
def _client_ms() -> float:
    """The test client's clock: the server's (perf_counter) shifted by a known offset."""
    return time.perf_counter() * 1e3 - INJECTED_OFFSET_MS


async def _recv_json(ws: Any, kind: str, timeout_s: float = 5.0) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    while True:
        message = await asyncio.wait_for(ws.recv(), max(0.01, deadline - time.monotonic()))
        if isinstance(message, str):
            frame = json.loads(message)
            if frame["type"] == kind:
                return frame


async def test_the_offset_estimate_finds_an_injected_offset(fresh: LiveServer) -> None:
    hub = fresh.app.state.ctx.services["telemetry"]
    async with ws_connect(fresh.ws_url, max_size=2**24) as ws:
        reported: list[tuple[int, float, float]] = []
        clock: list[float] | None = None
        best_rtt = math.inf
        for _ in range(6):
            await ws.send(json.dumps({"type": "clock", "t0": _client_ms()}))
            while True:
                frame = json.loads(await asyncio.wait_for(ws.recv(), 5.0))
                rx = _client_ms()
                if frame["type"] == "samples":
                    last = frame["seq0"] + (frame["n"] - 1) * frame["decimate"]
                    reported.append((last, rx, rx + 1.0))
                elif frame["type"] == "clock":
                    clock = [frame["t0"], rx]
                    t0, t1, t2 = frame["t0"], frame["t1"], frame["t2"]
                    best_rtt = min(best_rtt, (rx - t0) - (t2 - t1))
                    break
            await ws.send(json.dumps({"type": "latency", "clock": clock, "frames": reported[-32:]}))
            reported = []
            await asyncio.sleep(0.15)  # under the report rate limit
        await asyncio.sleep(0.2)
    offset_ms = hub.budget.clock[0]
    rtt_ms = hub.budget.clock[1]
    # NTP's bound: the estimate is within half the round trip of the true offset.
    assert rtt_ms >= 0 and rtt_ms <= best_rtt + 1e-6
    assert abs(offset_ms - INJECTED_OFFSET_MS) <= rtt_ms / 2 + 1e-6
    summary = hub.latency()
    by = {s["stage"]: s for s in summary["stages"]}
    assert by["network"]["n"] > 0 and by["network"]["p50_ms"] >= 0
    assert by["draw"]["p50_ms"] == pytest.approx(1.0, abs=1e-6)


@pytest.mark.parametrize(
    ("message", "expect"),
    [
        ('{"type": "clock"}', "t0"),
        ('{"type": "clock", "t0": "1"}', "t0"),
        ('{"type": "clock", "t0": 1e300}', "t0"),
        ('{"type": "clock", "t0": 1, "x": 2}', "x"),
        ('{"type": "latency", "frames": [[1, 2]]}', "frames"),
        ('{"type": "latency", "frames": [[-1, 2, 3]]}', "frames"),
        ('{"type": "latency", "frames": [[1.5, 2, 3]]}', "frames"),
        ('{"type": "latency", "clock": [1]}', "clock"),
        (
            '{"type": "latency", "frames": ' + json.dumps([[i, 1.0, 2.0] for i in range(33)]) + "}",
            "frames",
        ),
        ('{"type": "subscribe", "format": "xml"}', "format"),
    ],
)
async def test_bad_latency_messages_get_an_error(
    live: LiveServer, message: str, expect: str
) -> None:
    async with ws_connect(live.ws_url) as ws:
        await ws.send(message)
        error = await _recv_json(ws, "error")
        assert expect in error["message"]


async def test_reports_are_rate_limited_and_change_no_state(fresh: LiveServer) -> None:
    console = fresh.console
    before = (console.emg_level(), console.released, console.safety()["tripped"])
    async with ws_connect(fresh.ws_url) as ws:
        for i in range(60):
            await ws.send(json.dumps({"type": "latency", "frames": [[i, 1.0, 2.0]]}))
        error = await _recv_json(ws, "error")
        assert "at most" in error["message"]
        # Observers may report: no lease, no command gate involved; the socket stays open.
        await ws.send(json.dumps({"type": "subscribe", "decimate": 1}))
        await _recv_json(ws, "samples")
    assert (console.emg_level(), console.released, console.safety()["tripped"]) == before


async def test_binary_frames_carry_the_same_samples(live: LiveServer) -> None:
    async with ws_connect(live.ws_url + "?format=binary", max_size=2**24) as binary:
        layout = await _recv_json(binary, "layout")
        assert layout["columns"] == list(SAMPLE_COLUMNS)
        header = struct.Struct(layout["header"])
        frames = []
        while len(frames) < 20:
            message = await asyncio.wait_for(binary.recv(), 5.0)
            if isinstance(message, bytes):
                magic, n_cols, seq0, dropped, n, k = header.unpack_from(message)
                assert magic == b"MHS1" and n_cols == len(SAMPLE_COLUMNS) and k == 1
                cols = np.frombuffer(message, "<f8", offset=header.size).reshape(n_cols, n)
                frames.append((seq0, dropped, n, dict(zip(layout["columns"], cols, strict=True))))
        for (s0, _d0, n0, _), (s1, d1, _n1, _) in itertools.pairwise(frames):
            assert s1 == s0 + n0 + d1  # contiguous, as JSON frames are
        t = np.concatenate([f[3]["t_s"] for f in frames])
        np.testing.assert_allclose(np.diff(t), 1e-3, atol=1e-9)
        # Back to JSON on the same socket.
        await binary.send(json.dumps({"type": "subscribe", "format": "json"}))
        frame = await _recv_json(binary, "samples")
        assert frame["decimate"] == 1 and set(SAMPLE_COLUMNS) <= set(frame)


async def test_a_command_pushes_a_frame_before_the_period(server: Any, settings_for: Any) -> None:
    # A long period (2 Hz): without the push, the new target would wait up to 500 ms.
    with server(settings_for(ws_frame_hz=2.0)) as srv:
        hub = srv.app.state.ctx.services["telemetry"]
        async with ws_connect(srv.ws_url) as ws:
            await _recv_json(ws, "samples")
            pushed0 = hub.frames_pushed
            await ws.send(json.dumps({"type": "emg", "level": 1.0}))
            frame = await _recv_json(ws, "samples")
            while -150.0 not in frame["alpha_nmm"]:
                frame = await _recv_json(ws, "samples")
            assert hub.frames_pushed > pushed0
            assert hub.stats()["frames_pushed"] >= 1
            # A REST command pushes too.
            pushed1 = hub.frames_pushed
            assert httpx.put(srv.base + "/api/emg", json={"level": 0.5}).status_code == 204
            frame = await _recv_json(ws, "samples")
            while -125.0 not in frame["alpha_nmm"]:
                frame = await _recv_json(ws, "samples")
            assert hub.frames_pushed > pushed1


def test_stages_are_present_and_ordered_in_health_and_metrics(fresh: LiveServer) -> None:
    httpx.put(fresh.base + "/api/emg", json={"level": 0.4})
    time.sleep(0.2)
    budget = httpx.get(fresh.base + "/api/health").json()["latency"]
    assert [s["stage"] for s in budget["stages"]] == list(STAGES)
    by = {s["stage"]: s for s in budget["stages"]}
    # The slider's set time is the source's sample time: the tick that used it is counted.
    assert by["source"]["n"] > 0 and by["source"]["p50_ms"] >= 0
    assert by["tick"]["n"] > 0 and 0 <= by["tick"]["p50_ms"] <= by["tick"]["p95_ms"]
    assert by["processing"]["p50_ms"] == 0.0  # the slider has no filters
    for stage in budget["stages"]:
        assert set(stage) >= {"stage", "label", "n", "p50_ms", "p95_ms"}
    text = httpx.get(fresh.base + "/metrics").text
    lines = [ln for ln in text.splitlines() if ln.startswith("myohand_latency_seconds{")]
    stages = []
    for line in lines:
        stage = line.split('stage="', 1)[1].split('"', 1)[0]
        if not stages or stages[-1] != stage:
            stages.append(stage)
    assert stages == list(STAGES)
    assert any('stage="tick"' in ln and 'quantile="0.95"' in ln for ln in lines)
