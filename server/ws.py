"""``/ws/telemetry``: live samples to every client, and operator commands from them.

One publisher task reads the telemetry ring every ``1 / ws_frame_hz`` s (50 Hz) and encodes
*every* sample since its previous read into one ``samples`` frame (once per decimation in
use, shared by all clients)::

    {"type": "samples", "seq0": int, "n": int, "dropped": int, "decimate": k,
     "t_s": [...], "emg": [...], ..., "xi_true_nmm": [... or null]}

``seq0`` is the sequence number of the first sample; with decimation ``k`` the frame holds the
samples whose ``seq`` is a multiple of ``k``, ``k`` apart. A client that keeps up therefore sees
``seq0 + n * k == next seq0``. Each client has a bounded queue of frames; when it is full the
oldest frame is dropped and its samples are counted in the ``dropped`` of the next frame sent
(``next seq0 == seq0 + (n + dropped) * k``). The control thread never waits for any of this:
it only writes the ring.

Other frames: ``status`` (~2 Hz: loop timing, safety, clients), ``event`` (safety trips, as
published), ``error`` (a bad message; the socket stays open).

Client messages (JSON text, at most ``ws_max_message_bytes``, 4 KiB)::

    {"type": "emg", "level": float}     {"type": "release"}    {"type": "grasp"}
    {"type": "estop"}                   {"type": "reset"}      {"type": "subscribe", "decimate": k}
    {"type": "lease", "lease_id": str}

Malformed JSON, wrong types, unknown types, binary or oversized messages (4 KiB .. 64 KiB) get an
``error`` frame and the socket stays open; uvicorn closes a socket with code 1009 for a
message beyond its ``ws_max_size`` (64 KiB, set by ``myohand serve``). ``?decimate=k`` in the
URL sets the decimation at connect.

Commands (everything but ``subscribe`` and ``lease``) pass the app's one gate,
``server.security.Security.ws_command_error``, exactly as REST state changes do: the per-peer
command rate and the operator lease (a ``lease`` message; ``?lease=`` or the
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
    type: Literal["subscribe"]
    decimate: Annotated[int, Strict(), Field(ge=1, le=MAX_DECIMATE)] = 1


class LeaseMsg(_Msg):
    """Present the operator lease (``lease_id`` of ``POST /api/operator/lease``)."""

    type: Literal["lease"]
    lease_id: Annotated[str, Strict(), Field(min_length=1, max_length=MAX_LEASE_ID_CHARS)]


ClientMessage = Annotated[EmgMsg | SimpleMsg | SubscribeMsg | LeaseMsg, Field(discriminator="type")]
_MESSAGE = TypeAdapter(ClientMessage)
MESSAGE_TYPES = ("emg", "release", "grasp", "estop", "reset", "subscribe", "lease")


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


class _Client:
    """One websocket: its queues and its sender task (runs on the event loop)."""

    def __init__(
        self, ws: WebSocket, decimate: int, max_frames: int, lease_id: str | None = None
    ) -> None:
        self.ws = ws
        self.decimate = decimate
        self.lease_id = lease_id
        self.samples: deque[tuple[str, int, int]] = deque()  # (body, n, dropped before it)
        self.control: deque[str] = deque(maxlen=max_frames)
        self.max_frames = max_frames
        self.pending_dropped = 0
        self.dropped_total = 0
        self.frames_sent = 0
        self.wake = asyncio.Event()

    def push_samples(self, body: str, n: int, dropped: int) -> None:
        if len(self.samples) >= self.max_frames:
            _, old_n, old_dropped = self.samples.popleft()
            self.pending_dropped += old_n + old_dropped
            self.dropped_total += old_n
        self.samples.append((body, n, dropped))
        self.wake.set()

    def push_control(self, text: str) -> None:
        self.control.append(text)
        self.wake.set()

    async def run_sender(self) -> None:
        while True:
            await self.wake.wait()
            self.wake.clear()
            while self.control or self.samples:
                if self.control:
                    text = self.control.popleft()
                else:
                    body, _n, dropped = self.samples.popleft()
                    dropped += self.pending_dropped
                    self.pending_dropped = 0
                    text = f'{{"type":"samples","dropped":{dropped},{body[1:]}'
                await self.ws.send_text(text)
                self.frames_sent += 1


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
    """

    def __init__(
        self,
        console: ConsolePort,
        *,
        frame_hz: float,
        status_hz: float,
        queue_frames: int,
        security: Any = None,
    ) -> None:
        self.console = console
        self.security = security
        self.frame_period_s = 1.0 / frame_hz
        self.status_period_s = 1.0 / status_hz
        self.queue_frames = queue_frames
        self.clients: set[_Client] = set()
        self._tasks: list[asyncio.Task[None]] = []
        self._loop: asyncio.AbstractEventLoop | None = None
        self._unsubscribe: Callable[[], None] | None = None
        self.frames_published = 0
        self.connections_total = 0

    @property
    def client_count(self) -> int:
        return len(self.clients)

    async def start(self) -> None:
        """Start the publisher and status tasks on the running event loop (idempotent)."""
        if self._tasks:
            return
        self._loop = asyncio.get_running_loop()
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
            "dropped_samples": sum(c.dropped_total for c in self.clients),
        }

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

    async def _publish(self) -> None:
        ring = self.console.ring
        next_seq = ring.next_seq
        period = self.frame_period_s
        deadline = time.monotonic()
        while True:
            deadline += period
            delay = deadline - time.monotonic()
            if delay < -period:
                deadline = time.monotonic()  # the event loop was busy: no burst of empty reads
                delay = 0.0
            await asyncio.sleep(max(0.0, delay))
            seq0, columns, _ = ring.read_since(next_seq, max_n=MAX_BATCH)
            n = int(columns["seq"].size)
            prev = next_seq
            next_seq = seq0 + n
            if not self.clients or n == 0:
                continue
            bodies: dict[int, tuple[str, int, int]] = {}
            for client in list(self.clients):
                k = client.decimate
                if k not in bodies:
                    body, n_k = encode_body(seq0, columns, k)
                    bodies[k] = (body, n_k, _multiples_between(prev, seq0, k))
                body, n_k, dropped_k = bodies[k]
                if n_k:
                    client.push_samples(body, n_k, dropped_k)
            self.frames_published += 1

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
        lease_id = ws.query_params.get("lease") or ws.headers.get("x-myohand-lease") or None
        offered = offered_subprotocols(ws.headers)
        await ws.accept(subprotocol=WS_SUBPROTOCOL if WS_SUBPROTOCOL in offered else None)
        client = _Client(ws, decimate, self.queue_frames, lease_id)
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
            if message["type"] == "websocket.disconnect":
                return
            text = message.get("text")
            if text is None:
                client.push_control(_error("binary messages are not accepted; send JSON text"))
                continue
            if len(text.encode("utf-8", "surrogatepass")) > max_bytes:
                client.push_control(_error(f"message larger than {max_bytes} bytes"))
                continue
            # Off the event loop (an RPC with the loop in its own process); awaited, so one
            # client's commands still apply in the order they were sent.
            reply = await asyncio.to_thread(self._handle, client, text)
            if reply is not None:
                client.push_control(reply)

    def _handle(self, client: _Client, text: str) -> str | None:
        """Apply one client message; returns an ``error`` frame or ``None``."""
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
            msg = _MESSAGE.validate_python(raw)
        except ValidationError as exc:
            first = exc.errors()[0]
            where = ".".join(str(p) for p in first.get("loc", ()) if p != kind) or "message"
            return _error(f"{kind}: {where}: {first.get('msg')}")
        if isinstance(msg, SubscribeMsg):
            client.decimate = msg.decimate
            return None
        if isinstance(msg, LeaseMsg):
            client.lease_id = msg.lease_id
            return None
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
