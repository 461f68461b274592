"""``/ws/telemetry``: live samples to every client, and operator commands from them.

One publisher task reads the telemetry ring every ``1 / ws_frame_hz`` s (50 Hz) and encodes
*every* sample since its previous read into one ``samples`` frame (once per decimation and
format in use, shared by all clients)::

    {"type": "samples", "seq0": int, "n": int, "dropped": int, "decimate": k,
     "t_s": [...], "emg": [...], ..., "xi_true_nmm": [... or null]}

``seq0`` is the sequence number of the first sample; with decimation ``k`` the frame holds the
samples whose ``seq`` is a multiple of ``k``, ``k`` apart. A client that keeps up therefore sees
``seq0 + n * k == next seq0``. Each client has a bounded queue of frames; when it is full the
oldest frame is dropped and its samples are counted in the ``dropped`` of the next frame sent
(``next seq0 == seq0 + (n + dropped) * k``). The control thread never waits for any of this:
it only writes the ring.

Push on command (``ws_push_on_command``, on by default): once a client's command has been
applied (or a REST command: ``server.routes.commands``), the publisher does not wait for its
next period: it publishes as soon as the tick
that used the command is in the ring and its effect has settled there (the set point
``alpha`` moves at the supervisor's slew limit: the frame is pushed when two successive
samples have the same ``alpha``, at most :data:`PUSH_WAIT_S` after the command; periodic
frames go on meanwhile), then starts a new period. Frames keep
their format and contiguity; a push comes at least :data:`MIN_PUSH_GAP_S` (and at most a
quarter period) after the frame before, so a dragged slider cannot raise the frame rate
much, and no client has to ask for them.

Binary frames (opt-in, for clients that decode them: the bench, a page): ``?format=binary``
in the URL or ``{"type": "subscribe", "format": "binary"}``. The server first sends a
``layout`` text frame ``{"type": "layout", "format": "binary", "columns": [...],
"header": "<4sIqqII"}``, then each ``samples`` frame as one binary message: a 32-byte
little-endian header (magic ``b"MHS1"``, number of columns ``u32``, ``seq0`` ``i64``,
``dropped`` ``i64``, ``n`` ``u32``, ``decimate`` ``u32``) followed by the columns, in the
layout's order, each ``n`` float64 (NaN where JSON has ``null``). Same samples, same
``seq0``/``dropped`` arithmetic; no rounding; the body is encoded once for all clients.
``{"type": "subscribe", "format": "json"}`` goes back to JSON frames.

Other frames: ``status`` (~2 Hz: loop timing, safety, clients, the latency budget
``latency``), ``event`` (safety trips, as published), ``error`` (a bad message; the socket
stays open), ``clock`` (the answer to a ``clock`` message), ``layout`` (above).

Client messages (JSON text, at most ``ws_max_message_bytes``, 4 KiB)::

    {"type": "emg", "level": float}     {"type": "release"}    {"type": "grasp"}
    {"type": "estop"}                   {"type": "reset"}
    {"type": "subscribe", "decimate": k, "format": "json" | "binary"}   (both optional)
    {"type": "lease", "lease_id": str}
    {"type": "clock", "t0": ms}
    {"type": "latency", "clock": [t0, t3] | null, "frames": [[last_seq, rx_ms, drawn_ms], ...]}

``clock`` and ``latency`` are the page's part of the latency budget (``server.latency``):
``clock`` is answered ``{"type": "clock", "t0", "t1", "t2"}`` (the server's receive and
send times, ms) for an NTP-style clock offset; ``latency`` reports when frames (named by the
``seq`` of their last sample, ``seq0 + (n - 1) * k``) arrived and were drawn, at most
``server.latency.MAX_REPORT_FRAMES`` per message. Both are bounded, at most
:data:`MAX_REPORTS_PER_S` per second per socket together (beyond: an ``error`` frame), and
change no state: they only add figures to the budget's windows.

Malformed JSON, wrong types, unknown types, binary or oversized messages (4 KiB .. 64 KiB) get an
``error`` frame and the socket stays open; uvicorn closes a socket with code 1009 for a
message beyond its ``ws_max_size`` (64 KiB, set by ``myohand serve``). ``?decimate=k`` in the
URL sets the decimation at connect, ``?format=binary`` the format.

Commands (everything but ``subscribe``, ``lease``, ``clock`` and ``latency``) pass the app's
one gate, ``server.security.Security.ws_command_error``, exactly as REST state changes do: the
per-peer command rate and the operator lease (a ``lease`` message; ``?lease=`` or the
``X-Myohand-Lease`` header from older clients). A script on loopback (no ``Origin``) acts as
the operator while nobody holds the lease, by default; a browser page never does. A refused
command gets an ``error`` frame; watching needs nothing more than the handshake. The
handshake itself has passed the gate's middleware (Host, Origin, the token when one is
configured — ``Authorization: Bearer``, or the subprotocol ``myohand.token.<base64url>``
offered beside ``myohand``, which the server then selects — and the connection caps).
JSON nested deeper than ``server.security.limits.MAX_JSON_DEPTH`` gets an ``error`` frame.
"""

from __future__ import annotations

import asyncio
import json
import logging
import math
import struct
import time
from collections import deque
from collections.abc import Callable
from typing import Annotated, Any, Literal

import numpy as np
from fastapi import APIRouter, WebSocket, WebSocketDisconnect
from pydantic import BaseModel, ConfigDict, Field, Strict, TypeAdapter, ValidationError
from starlette.websockets import WebSocketState

from controller.devices.emg.slider import MAX_LEVEL
from controller.runtime.port import ConsolePort, NotSupported
from server.deps import AppContext, jsonable, websocket_context
from server.latency import MAX_REPORT_FRAMES, ClockFilter, LatencyBudget, SentFrames
from server.security import WS_SUBPROTOCOL
from server.security.limits import MAX_JSON_DEPTH, json_depth
from server.security.token import offered_subprotocols

logger = logging.getLogger(__name__)

router = APIRouter()

MAX_DECIMATE = 1000
MAX_BATCH = 20000
"""Most samples one publish reads (20 s at 1 kHz); more stay in the ring for the next one."""

DECIMALS = {
    "t_s": 6,
    "emg": 4,
    "alpha_nmm": 3,
    "xi_hat_nmm": 3,
    "xi_true_nmm": 3,
    "theta_rad": 6,
    "torque_nmm": 3,
    "feedback_level": 4,
}
"""Rounding per column in frames (well below each signal's resolution); others get 6."""

MAX_LEASE_ID_CHARS = 128
"""Longest lease id a ``lease`` message may carry (the gate's ids are 24 characters)."""

FORMATS = ("json", "binary")
BINARY_MAGIC = b"MHS1"
BINARY_HEADER = struct.Struct("<4sIqqII")
"""Header of a binary ``samples`` frame: magic, columns, ``seq0``, ``dropped``, ``n``, ``k``."""

MAX_REPORTS_PER_S = 10.0
"""``clock`` and ``latency`` messages per second and socket (a burst of twice that)."""

MIN_PUSH_GAP_S = 0.005
"""Shortest time between a pushed frame and the one before (at most a quarter period), s."""

PUSH_WAIT_S = 0.05
"""Longest a push waits for the command's effect to settle in the ring, s (a full-range set
point step takes 20 ms at the default slew limit of 5000 N·mm/s)."""

# ---------------------------------------------------------------------- client messages
Level = Annotated[float, Strict(), Field(ge=0.0, le=MAX_LEVEL, allow_inf_nan=False)]


class _Msg(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class EmgMsg(_Msg):
    type: Literal["emg"]
    level: Level


class SimpleMsg(_Msg):
    type: Literal["release", "grasp", "estop", "reset"]


class SubscribeMsg(_Msg):
    """Decimation and frame format; a bare ``subscribe`` means decimation 1 (as it always
    did), one naming only the format keeps the decimation."""

    type: Literal["subscribe"]
    decimate: Annotated[int, Strict(), Field(ge=1, le=MAX_DECIMATE)] | None = None
    format: Literal["json", "binary"] | None = None


class LeaseMsg(_Msg):
    """Present the operator lease (``lease_id`` of ``POST /api/operator/lease``)."""

    type: Literal["lease"]
    lease_id: Annotated[str, Strict(), Field(min_length=1, max_length=MAX_LEASE_ID_CHARS)]


Stamp = Annotated[float, Strict(), Field(ge=-1e13, le=1e13, allow_inf_nan=False)]
"""A page's time stamp, ms on its own clock."""
Seq = Annotated[int, Strict(), Field(ge=0, le=1 << 62)]


class ClockMsg(_Msg):
    """The page's send time, for the clock offset (answered with a ``clock`` frame)."""

    type: Literal["clock"]
    t0: Stamp


class LatencyMsg(_Msg):
    """The page's part of the budget: a clock answer's arrival and frames' arrival and draw."""

    type: Literal["latency"]
    clock: tuple[Stamp, Stamp] | None = None
    frames: Annotated[list[tuple[Seq, Stamp, Stamp]], Field(max_length=MAX_REPORT_FRAMES)] = []


ClientMessage = Annotated[
    EmgMsg | SimpleMsg | SubscribeMsg | LeaseMsg | ClockMsg | LatencyMsg,
    Field(discriminator="type"),
]
_MESSAGE = TypeAdapter(ClientMessage)
MESSAGE_TYPES = (
    "emg",
    "release",
    "grasp",
    "estop",
    "reset",
    "subscribe",
    "lease",
    "clock",
    "latency",
)
OBSERVER_MESSAGES = (SubscribeMsg, LeaseMsg, ClockMsg, LatencyMsg)
"""Messages that change nothing on the console (handled on the event loop, no gate)."""


def _multiples_between(a: int, b: int, k: int) -> int:
    """Number of multiples of ``k`` in ``[a, b)``."""
    return max(0, -(-b // k) - -(-a // k))


def encode_body(seq0: int, columns: dict[str, np.ndarray], decimate: int) -> tuple[str, int]:
    """The shared part of a samples frame, as ``'{...}'`` without ``type``/``dropped``.

    Returns the JSON text and the number of samples in it.
    """
    seqs = columns["seq"]
    if decimate > 1:
        sel = seqs % decimate == 0
        seqs = seqs[sel]
        picked = {name: col[sel] for name, col in columns.items() if name != "seq"}
    else:
        picked = {name: col for name, col in columns.items() if name != "seq"}
    n = int(seqs.size)
    first = int(seqs[0]) if n else seq0
    parts: dict[str, Any] = {"seq0": first, "n": n, "decimate": decimate}
    for name, col in picked.items():
        values = np.round(col, DECIMALS.get(name, 6))
        if np.isnan(values).any():
            parts[name] = [None if math.isnan(v) else v for v in values.tolist()]
        else:
            parts[name] = values.tolist()
    return json.dumps(parts, separators=(",", ":"), allow_nan=False), n


def encode_binary_body(columns: dict[str, np.ndarray], decimate: int) -> tuple[bytes, int, int]:
    """The columns of a binary samples frame (float64, the ring's column order, ``seq``
    left out); returns the bytes, the number of samples and the first sample's ``seq``
    (``-1`` when empty)."""
    seqs = columns["seq"]
    names = [name for name in columns if name != "seq"]
    if decimate > 1:
        sel = seqs % decimate == 0
        seqs = seqs[sel]
        block = np.stack([columns[name][sel] for name in names]) if names else np.empty((0, 0))
    else:
        block = np.stack([columns[name] for name in names]) if names else np.empty((0, 0))
    n = int(seqs.size)
    body = np.ascontiguousarray(block, dtype="<f8").tobytes()
    return body, n, int(seqs[0]) if n else -1


def binary_layout(columns: list[str]) -> str:
    """The ``layout`` frame announcing binary samples frames and their columns."""
    return json.dumps(
        {"type": "layout", "format": "binary", "columns": columns, "header": BINARY_HEADER.format},
        separators=(",", ":"),
    )


class _Frame:
    """One published batch for one decimation: its encodings (shared by every client) and
    what the latency budget needs (the newest sample's write time, the span)."""

    __slots__ = (
        "binary_body",
        "binary_zero",
        "decimate",
        "dropped_before",
        "json_body",
        "json_zero",
        "last_seq",
        "n",
        "n_columns",
        "seq0",
        "span_s",
        "write_s",
    )

    def __init__(self, seq0: int, n: int, decimate: int, dropped_before: int) -> None:
        self.seq0 = seq0
        self.n = n
        self.decimate = decimate
        self.dropped_before = dropped_before
        self.last_seq = seq0 + (n - 1) * decimate
        self.json_body: str | None = None
        self.json_zero: str | None = None
        self.binary_body: bytes | None = None
        self.binary_zero: bytes | None = None
        self.n_columns = 0
        self.write_s = math.nan
        self.span_s = 0.0

    def json_text(self, dropped: int) -> str:
        body = self.json_body
        assert body is not None
        if dropped == 0:
            if self.json_zero is None:
                self.json_zero = f'{{"type":"samples","dropped":0,{body[1:]}'
            return self.json_zero
        return f'{{"type":"samples","dropped":{dropped},{body[1:]}'

    def binary(self, dropped: int) -> bytes:
        body = self.binary_body
        assert body is not None
        if dropped == 0 and self.binary_zero is not None:
            return self.binary_zero
        header = BINARY_HEADER.pack(
            BINARY_MAGIC, self.n_columns, self.seq0, dropped, self.n, self.decimate
        )
        out = header + body
        if dropped == 0:
            self.binary_zero = out
        return out


class _ClockEcho:
    """A ``clock`` answer, stamped ``t2`` by the sender just before it goes out."""

    __slots__ = ("t0_ms", "t1_ms")

    def __init__(self, t0_ms: float, t1_ms: float) -> None:
        self.t0_ms = t0_ms
        self.t1_ms = t1_ms


class _Client:
    """One websocket: its queues and its sender task (runs on the event loop)."""

    def __init__(
        self,
        ws: WebSocket,
        decimate: int,
        max_frames: int,
        lease_id: str | None = None,
        *,
        fmt: str = "json",
        on_sent: Callable[[_Client, _Frame, float], None] | None = None,
    ) -> None:
        self.ws = ws
        self.decimate = decimate
        self.lease_id = lease_id
        self.fmt = fmt
        self.samples: deque[tuple[Any, int, int]] = deque()  # (frame, n, dropped before it)
        self.control: deque[str | _ClockEcho] = deque(maxlen=max_frames)
        self.max_frames = max_frames
        self.pending_dropped = 0
        self.dropped_total = 0
        self.frames_sent = 0
        self.wake = asyncio.Event()
        self.on_sent = on_sent
        self.clock = ClockFilter()
        self.sent = SentFrames()
        self.reporting = False
        """Whether the peer reports its receive times (then send times are remembered)."""
        self._bucket = 2 * MAX_REPORTS_PER_S
        self._bucket_t = time.monotonic()

    def push_samples(self, frame: Any, n: int, dropped: int) -> None:
        """Queue a frame (a :class:`_Frame`, or a JSON body string: tests and old callers)."""
        if len(self.samples) >= self.max_frames:
            _, old_n, old_dropped = self.samples.popleft()
            self.pending_dropped += old_n + old_dropped
            self.dropped_total += old_n
        self.samples.append((frame, n, dropped))
        self.wake.set()

    def push_control(self, item: str | _ClockEcho) -> None:
        self.control.append(item)
        self.wake.set()

    def switch_format(self, fmt: str) -> None:
        """Send ``fmt`` frames from now on; frames queued in the old one count as dropped."""
        while self.samples:
            _, old_n, old_dropped = self.samples.popleft()
            self.pending_dropped += old_n + old_dropped
            self.dropped_total += old_n
        self.fmt = fmt

    def report_allowed(self) -> bool:
        """One ``clock`` or ``latency`` message may be handled (token bucket)."""
        now = time.monotonic()
        cap = 2 * MAX_REPORTS_PER_S
        self._bucket = min(cap, self._bucket + (now - self._bucket_t) * MAX_REPORTS_PER_S)
        self._bucket_t = now
        if self._bucket < 1.0:
            return False
        self._bucket -= 1.0
        return True

    async def run_sender(self) -> None:
        ws = self.ws
        while True:
            await self.wake.wait()
            self.wake.clear()
            while self.control or self.samples:
                if self.control:
                    item = self.control.popleft()
                    if isinstance(item, _ClockEcho):
                        t2 = time.perf_counter() * 1e3
                        self.clock.echo(item.t0_ms, item.t1_ms, t2)
                        item = json.dumps(
                            {"type": "clock", "t0": item.t0_ms, "t1": item.t1_ms, "t2": t2},
                            separators=(",", ":"),
                        )
                    await ws.send_text(item)
                    self.frames_sent += 1
                    continue
                frame, _n, dropped = self.samples.popleft()
                dropped += self.pending_dropped
                self.pending_dropped = 0
                if isinstance(frame, str):  # a bare JSON body
                    await ws.send_text(f'{{"type":"samples","dropped":{dropped},{frame[1:]}')
                elif self.fmt == "binary" and frame.binary_body is not None:
                    await ws.send_bytes(frame.binary(dropped))
                else:
                    await ws.send_text(frame.json_text(dropped))
                self.frames_sent += 1
                if self.on_sent is not None and not isinstance(frame, str):
                    self.on_sent(self, frame, time.perf_counter())


class TelemetryHub:
    """Publisher, status and event fan-out for every telemetry client (event-loop side).

    Parameters
    ----------
    console : ConsolePort
        Source of samples, status and events.
    frame_hz, status_hz : float
        Rates of samples and status frames, Hz.
    queue_frames : int
        Per-client queue length in frames (drop-oldest beyond it).
    security : server.security.Security, optional
        The app's gate for commands; ``None`` (an app assembled without one) lets every
        command through, as its REST routes would.
    push_on_command : bool
        Publish as soon as an applied command's tick is in the ring (module docstring).
    """

    def __init__(
        self,
        console: ConsolePort,
        *,
        frame_hz: float,
        status_hz: float,
        queue_frames: int,
        security: Any = None,
        push_on_command: bool = True,
    ) -> None:
        self.console = console
        self.security = security
        self.frame_period_s = 1.0 / frame_hz
        self.status_period_s = 1.0 / status_hz
        self.queue_frames = queue_frames
        self.push_on_command = push_on_command
        self.clients: set[_Client] = set()
        self._tasks: list[asyncio.Task[None]] = []
        self._loop: asyncio.AbstractEventLoop | None = None
        self._unsubscribe: Callable[[], None] | None = None
        self._wake: asyncio.Event | None = None
        self._push_seq: int | None = None
        self._push_until = 0.0
        self.frames_published = 0
        self.frames_pushed = 0
        self.connections_total = 0
        self.budget = LatencyBudget()
        try:
            self._tick_s = float(console.config.dt_s)
        except AttributeError:
            self._tick_s = 1e-3
        self._columns = [name for name in console.ring.columns if name != "seq"]

    @property
    def client_count(self) -> int:
        return len(self.clients)

    async def start(self) -> None:
        """Start the publisher and status tasks on the running event loop (idempotent)."""
        if self._tasks:
            return
        self._loop = asyncio.get_running_loop()
        self._wake = asyncio.Event()
        self._tasks = [
            asyncio.create_task(self._publish(), name="telemetry-publisher"),
            asyncio.create_task(self._status(), name="telemetry-status"),
        ]
        self._unsubscribe = self.console.events.subscribe(self._on_event)

    async def stop(self) -> None:
        """Cancel the tasks and forget the clients (idempotent)."""
        if self._unsubscribe is not None:
            self._unsubscribe()
            self._unsubscribe = None
        for task in self._tasks:
            task.cancel()
        for task in self._tasks:
            try:
                await task
            except asyncio.CancelledError:
                pass
        self._tasks = []

    def stats(self) -> dict[str, Any]:
        return {
            "clients": len(self.clients),
            "connections_total": self.connections_total,
            "frames_published": self.frames_published,
            "frames_pushed": self.frames_pushed,
            "push_on_command": self.push_on_command,
            "binary_clients": sum(1 for c in self.clients if c.fmt == "binary"),
            "dropped_samples": sum(c.dropped_total for c in self.clients),
        }

    def latency(self, console_stages: dict[str, Any] | None = None) -> dict[str, Any]:
        """The whole latency budget (``server.latency``); ``console_stages`` from a status
        already read, else one call to ``console.latency()`` (blocking: an RPC)."""
        if console_stages is None:
            try:
                console_stages = self.console.latency()
            except Exception as exc:  # the loop process gone: the server's stages still count
                logger.debug("latency stages of the console unavailable: %s", exc)
                console_stages = {}
        return self.budget.summary(console_stages)

    # -------------------------------------------------------------- fan-out
    def _on_event(self, event: dict[str, Any]) -> None:
        """Event-bus listener (dispatcher thread): hand the event to the event loop."""
        loop = self._loop
        if loop is None or loop.is_closed():
            return
        text = json.dumps(jsonable(event), separators=(",", ":"))
        try:
            loop.call_soon_threadsafe(self._broadcast, text)
        except RuntimeError:  # loop closing
            pass

    def _broadcast(self, text: str) -> None:
        for client in self.clients:
            client.push_control(text)

    def kick(self) -> None:
        """A command was applied: publish once the tick that used it is in the ring."""
        if not self.push_on_command or self._wake is None:
            return
        # The tick running now may have polled before the command: the next one surely not.
        target = self.console.ring.next_seq + 1
        self._push_seq = target if self._push_seq is None else max(self._push_seq, target)
        self._push_until = time.monotonic() + PUSH_WAIT_S
        self._wake.set()

    def kick_threadsafe(self) -> None:
        """:meth:`kick` from any thread (a REST command, applied in the threadpool)."""
        loop = self._loop
        if loop is None or loop.is_closed() or not self.push_on_command:
            return
        try:
            loop.call_soon_threadsafe(self.kick)
        except RuntimeError:  # loop closing
            pass

    def _on_sent(self, client: _Client, frame: _Frame, sent_s: float) -> None:
        """A sender finished a samples frame: the ``publish`` stage, and the send time for
        the page's report."""
        if frame.write_s == frame.write_s:
            self.budget.add("publish", max(0.0, sent_s - frame.write_s + frame.span_s / 2.0))
        if client.reporting:
            client.sent.add(frame.last_seq, sent_s)

    async def _wait(self, delay_s: float) -> None:
        """Sleep ``delay_s`` or until :meth:`kick`."""
        wake = self._wake
        assert wake is not None and self._loop is not None
        if self._push_seq is not None:
            return
        wake.clear()
        handle = self._loop.call_later(max(0.0, delay_s), wake.set)
        try:
            await wake.wait()
        finally:
            handle.cancel()

    async def _publish(self) -> None:
        ring = self.console.ring
        next_seq = ring.next_seq
        period = self.frame_period_s
        min_gap = min(period / 4.0, MIN_PUSH_GAP_S)
        deadline = time.monotonic()
        last_publish = -math.inf
        while True:
            deadline += period
            delay = deadline - time.monotonic()
            if delay < -period:
                deadline = time.monotonic()  # the event loop was busy: no burst of empty reads
                delay = 0.0
            await self._wait(delay)
            target = self._push_seq
            pushed = False
            if target is not None:
                # Pushed: wait until the command's tick is in the ring and its effect has
                # settled (the set point moves at the supervisor's slew limit), polling each
                # tick or so, but never past the period's deadline (the periodic frame goes
                # out and the watch goes on) nor past the push's own time limit.
                while True:
                    now = time.monotonic()
                    in_ring = ring.next_seq > target
                    if in_ring and (now >= self._push_until or _settled(ring)):
                        pushed = True
                        break
                    if not in_ring and now >= self._push_until:
                        self._push_seq = None  # the loop stopped ticking: no push
                        break
                    if now >= deadline:
                        break
                    await asyncio.sleep(0.001)  # about a tick (the event loop's timers: ms)
                if pushed:
                    gap = last_publish + min_gap - time.monotonic()
                    if gap > 0:
                        await asyncio.sleep(gap)
                    if self._push_seq == target:
                        self._push_seq = None
                    deadline = time.monotonic()
            last_publish = time.monotonic()
            seq0, columns, _ = ring.read_since(next_seq, max_n=MAX_BATCH)
            n = int(columns["seq"].size)
            prev = next_seq
            next_seq = seq0 + n
            if not self.clients or n == 0:
                continue
            stamp = ring.latest_stamp()
            frames: dict[int, _Frame | None] = {}
            for client in list(self.clients):
                k = client.decimate
                if k not in frames:
                    frames[k] = self._frame(seq0, prev, columns, k, stamp)
                frame = frames[k]
                if frame is None:
                    continue
                if client.fmt == "binary" and frame.binary_body is None:
                    frame.binary_body, _n, _first = encode_binary_body(columns, k)
                    frame.n_columns = len(self._columns)
                elif client.fmt == "json" and frame.json_body is None:
                    frame.json_body, _n = encode_body(seq0, columns, k)
                client.push_samples(frame, frame.n, frame.dropped_before)
            self.frames_published += 1
            if pushed:
                self.frames_pushed += 1

    def _frame(
        self,
        seq0: int,
        prev: int,
        columns: dict[str, np.ndarray],
        k: int,
        stamp: tuple[int, float] | None,
    ) -> _Frame | None:
        """The frame of decimation ``k`` (not encoded yet), ``None`` when it has no sample."""
        seqs = columns["seq"]
        first = -(-int(seqs[0]) // k) * k
        last = (int(seqs[-1]) // k) * k
        if last < first:
            return None
        n = (last - first) // k + 1
        frame = _Frame(first, n, k, _multiples_between(prev, seq0, k))
        if stamp is not None:
            stamp_seq, stamp_s = stamp
            frame.write_s = stamp_s - (stamp_seq - last) * self._tick_s
            frame.span_s = (last - first) * self._tick_s
        return frame

    def status_frame(self) -> str:
        """The ``status`` frame (blocking: one RPC when the loop runs in its own process)."""
        console = self.console
        status = console.status()
        loop = status.get("loop", {})
        safety = status.get("safety", {})
        frame = {
            "type": "status",
            "loop": {
                key: loop.get(key)
                for key in (
                    "running",
                    "rate_hz",
                    "ticks",
                    "overruns",
                    "lateness_p50_ms",
                    "lateness_p99_ms",
                    "lateness_max_ms",
                    "t_s",
                )
            },
            "safety": {
                key: safety.get(key)
                for key in ("tripped", "cause", "message", "emg_stale", "active_limits")
            },
            "released": status.get("released"),
            "controller": status.get("controller"),
            "clients": len(self.clients),
            "emg_settable": status.get("emg_settable"),
            "simulated": status.get("simulated"),
            "latency": self.latency(status.get("latency") or {}),
            "trust": _trust_brief(status.get("trust")),
            "identification": status.get("identification"),
        }
        return json.dumps(jsonable(frame), separators=(",", ":"))

    async def _status(self) -> None:
        while True:
            await asyncio.sleep(self.status_period_s)
            if self.clients:
                # Off the event loop: with the loop in its own process this is an RPC.
                self._broadcast(await asyncio.to_thread(self.status_frame))

    # -------------------------------------------------------------- one connection
    async def serve(self, ws: WebSocket, ctx: AppContext) -> None:
        """Run one client connection until it closes."""
        settings = ctx.settings
        decimate = _int_param(ws.query_params.get("decimate"), 1)
        if decimate is None or not 1 <= decimate <= MAX_DECIMATE:
            await ws.accept()
            await ws.close(code=1008, reason=f"decimate must be an integer in 1..{MAX_DECIMATE}")
            return
        fmt = ws.query_params.get("format") or "json"
        if fmt not in FORMATS:
            await ws.accept()
            await ws.close(code=1008, reason=f"format must be one of {list(FORMATS)}")
            return
        lease_id = ws.query_params.get("lease") or ws.headers.get("x-myohand-lease") or None
        offered = offered_subprotocols(ws.headers)
        await ws.accept(subprotocol=WS_SUBPROTOCOL if WS_SUBPROTOCOL in offered else None)
        client = _Client(ws, decimate, self.queue_frames, lease_id, fmt=fmt, on_sent=self._on_sent)
        if fmt == "binary":
            client.push_control(binary_layout(self._columns))
        self.clients.add(client)
        self.connections_total += 1
        client.push_control(await asyncio.to_thread(self.status_frame))
        sender = asyncio.create_task(client.run_sender(), name="telemetry-sender")
        try:
            await self._receive(client, settings.ws_max_message_bytes, sender)
        finally:
            self.clients.discard(client)
            sender.cancel()
            try:
                await sender
            except (asyncio.CancelledError, Exception):
                pass
            if ws.client_state is WebSocketState.CONNECTED:
                try:
                    await ws.close()
                except Exception:
                    pass

    async def _receive(self, client: _Client, max_bytes: int, sender: asyncio.Task[None]) -> None:
        ws = client.ws
        while True:
            receive = asyncio.ensure_future(ws.receive())
            done, _ = await asyncio.wait({receive, sender}, return_when=asyncio.FIRST_COMPLETED)
            if sender in done:  # the send side failed (peer gone): stop reading too
                receive.cancel()
                return
            message = receive.result()
            received_s = time.perf_counter()
            if message["type"] == "websocket.disconnect":
                return
            text = message.get("text")
            if text is None:
                client.push_control(_error("binary messages are not accepted; send JSON text"))
                continue
            if len(text.encode("utf-8", "surrogatepass")) > max_bytes:
                client.push_control(_error(f"message larger than {max_bytes} bytes"))
                continue
            msg = _parse(text)
            if isinstance(msg, str):
                client.push_control(msg)
                continue
            if isinstance(msg, OBSERVER_MESSAGES):
                reply = self._observe(client, msg, received_s)
            else:
                # Off the event loop (an RPC with the loop in its own process); awaited, so
                # one client's commands still apply in the order they were sent.
                reply = await asyncio.to_thread(self._command, client, msg)
                if reply is None:
                    self.budget.add("command", time.perf_counter() - received_s)
                    self.kick()
            if reply is not None:
                client.push_control(reply)

    def _handle(self, client: _Client, text: str) -> str | None:
        """Apply one client message; returns an ``error`` frame or ``None`` (blocking)."""
        msg = _parse(text)
        if isinstance(msg, str):
            return msg
        if isinstance(msg, OBSERVER_MESSAGES):
            return self._observe(client, msg, time.perf_counter())
        return self._command(client, msg)

    def _observe(self, client: _Client, msg: Any, received_s: float) -> str | None:
        """A message that changes nothing on the console (event loop, no gate)."""
        if isinstance(msg, SubscribeMsg):
            if msg.decimate is not None or msg.format is None:
                client.decimate = 1 if msg.decimate is None else msg.decimate
            if msg.format is not None and msg.format != client.fmt:
                client.switch_format(msg.format)
                if msg.format == "binary":
                    client.push_control(binary_layout(self._columns))
            return None
        if isinstance(msg, LeaseMsg):
            client.lease_id = msg.lease_id
            return None
        if not client.report_allowed():
            return _error(
                f"{msg.type}: at most {MAX_REPORTS_PER_S:g} clock and latency messages a second"
            )
        client.reporting = True
        if isinstance(msg, ClockMsg):
            client.push_control(_ClockEcho(msg.t0, received_s * 1e3))
            return None
        if msg.clock is not None:
            client.clock.complete(msg.clock[0], msg.clock[1])
        self.budget.on_report(client.clock, client.sent, list(msg.frames))
        return None

    def _command(self, client: _Client, msg: Any) -> str | None:
        """Apply one command (blocking: an RPC in process mode); an ``error`` frame or None."""
        kind = msg.type
        if self.security is not None:
            security = self.security
            peer = client.ws.client
            refused: str | None = security.ws_command_error(
                msg.type,
                client_host=peer.host if peer is not None else None,
                origin=client.ws.headers.get("origin"),
                lease_id=client.lease_id,
            )
            if refused is not None:
                return _error(refused)
        console = self.console
        try:
            if isinstance(msg, EmgMsg):
                console.set_emg_level(msg.level)
            elif msg.type == "release":
                console.release()
            elif msg.type == "grasp":
                console.grasp()
            elif msg.type == "estop":
                console.estop("operator (websocket)")
            elif msg.type == "reset":
                console.reset(wait=False)
        except (NotSupported, ValueError, OverflowError) as exc:
            return _error(f"{kind}: {exc}")
        except (TimeoutError, RuntimeError) as exc:  # the loop stalled, stopping, or gone
            logger.warning("%s command not applied: %s", kind, exc)
            return _error(f"{kind}: not applied: {exc}")
        return None


def _settled(ring: Any) -> bool:
    """Whether the set point ``alpha`` of the ring's two newest samples is the same."""
    head = ring.next_seq
    if head < 2:
        return True
    _, columns, _ = ring.read_since(head - 2, max_n=2)
    alpha = columns.get("alpha_nmm")
    return alpha is None or alpha.size < 2 or bool(alpha[-1] == alpha[-2])


def _parse(text: str) -> Any:
    """A validated client message, or the ``error`` frame (a str) saying what is wrong."""
    if json_depth(text) > MAX_JSON_DEPTH:
        return _error(f"JSON nested deeper than {MAX_JSON_DEPTH} levels")
    try:
        raw = json.loads(text)
    except (ValueError, RecursionError) as exc:
        return _error(f"malformed JSON: {exc}")
    if not isinstance(raw, dict):
        return _error("a message must be a JSON object with a 'type'")
    kind = raw.get("type")
    if kind not in MESSAGE_TYPES:
        return _error(f"unknown message type {kind!r}; expected one of {list(MESSAGE_TYPES)}")
    try:
        return _MESSAGE.validate_python(raw)
    except ValidationError as exc:
        first = exc.errors()[0]
        where = ".".join(str(p) for p in first.get("loc", ()) if p != kind) or "message"
        return _error(f"{kind}: {where}: {first.get('msg')}")


def _error(message: str) -> str:
    return json.dumps({"type": "error", "message": message}, separators=(",", ":"))


def _int_param(value: str | None, default: int) -> int | None:
    if value is None:
        return default
    try:
        return int(value)
    except ValueError:
        return None


@router.websocket("/ws/telemetry")
async def telemetry(websocket: WebSocket) -> None:
    """Live samples, status and events; operator commands (see the module docstring)."""
    ctx = websocket_context(websocket)
    hub: TelemetryHub | None = ctx.services.get("telemetry") if ctx is not None else None
    if ctx is None or hub is None:
        await websocket.close(code=1013, reason="console not running")
        return
    try:
        await hub.serve(websocket, ctx)
    except WebSocketDisconnect:
        pass


def make_hub(ctx: AppContext) -> TelemetryHub:
    """The telemetry service of the app (started by the lifespan)."""
    s = ctx.settings
    return TelemetryHub(
        ctx.console,
        frame_hz=s.ws_frame_hz,
        status_hz=s.ws_status_hz,
        queue_frames=s.ws_queue_frames,
        security=ctx.security,
        push_on_command=s.ws_push_on_command,
    )


TRUST_FRAME_KEYS = (
    "level",
    "reason",
    "reasons",
    "source",
    "band_low_nmm",
    "band_high_nmm",
    "bias_nmm",
    "band_halfwidth_nmm",
    "damping_ratio",
    "critical_damping_ratio",
    "free_residual_rms_nmm",
    "calibrating",
    "t_s",
    "spring_delta_nmm_per_rad",
    "damping_delta_nmms_per_rad",
    "coulomb_nmm",
    "spring_se",
    "damping_se",
    "coulomb_se",
    "still_speed_rad_s",
    "lag_s",
)
"""What a ``status`` frame says about the estimate's trust (``/api/model`` has it all)."""


def _trust_brief(trust: Any) -> dict[str, Any] | None:
    if not isinstance(trust, dict):
        return None
    return {key: trust.get(key) for key in TRUST_FRAME_KEYS}
