"""The session with the hand: HELLO handshake, CONFIG, ENABLE, heartbeats and reconnects.

:class:`Session` is the link's state machine (:class:`LinkState`). One link thread owns it
after :meth:`Session.start`: it reads and dispatches frames, sends heartbeats, notices a
silent link (``LOST``) or a vanished port (``RECONNECTING``) and re-handshakes with back-off.
Every handshake leaves the hand in its safe state (torque zero, driver off); the driver is
enabled again only when the host asks (:meth:`Session.request_enable`).
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import StrEnum

import numpy as np
import serial
from numpy.typing import NDArray

from controller.core.feedback import FeedbackParams
from controller.devices.base import HandReading, HandStatus
from controller.devices.serial.link_stats import LinkStats
from controller.devices.serial.onboard import LinkLossParams, block_crc, block_frames
from controller.devices.serial.protocol import (
    PROTOCOL_VERSION,
    Ack,
    AckResult,
    Config,
    CtrlCommit,
    CtrlData,
    Enable,
    Encoder,
    Frame,
    Heartbeat,
    Hello,
    HelloReply,
    Mode,
    ModeMsg,
    OnboardPhase,
    Pong,
    ProtocolError,
    Setpoint,
    State,
    StatusFlags,
    Torque,
    decode_message,
    fault_names,
    require_int,
    torque_from_wire,
    torque_to_wire,
)
from controller.devices.serial.transport import SerialTransport

log = logging.getLogger(__name__)

_HELLO_RETRY_S = 0.1
ENABLE_RETRY_S = 0.05
"""Shortest interval between ENABLE requests while the hand stays disabled, s."""
_LINK_POLL_S = 0.005


class SerialHandError(ConnectionError):
    """The port cannot be opened or the hand does not answer the handshake (names the port)."""


class LinkState(StrEnum):
    """State of the link thread."""

    CLOSED = "closed"
    CONNECTED = "connected"
    LOST = "lost"
    """Port open but no frames within ``link_timeout_s``: re-handshaking."""
    RECONNECTING = "reconnecting"
    """Port gone: retrying to open it with back-off."""


@dataclass(frozen=True)
class SerialHandSettings:
    """Timing and limits of a ``SerialHand``; validated when built.

    Parameters
    ----------
    baudrate : int
        Line rate, baud (1 kHz encoder frames need at least 460800).
    handshake_timeout_s : float
        How long ``open`` waits for HELLO_REPLY and the ACKs, s.
    link_timeout_s : float
        No frame from the hand for longer than this means the link is lost, s.
    write_timeout_s : float
        Serial write timeout on the control thread, s.
    heartbeat_s : float
        Period of HEARTBEAT probes (round-trip time), s.
    rate_hz : int
        Encoder frame rate asked of the hand, Hz.
    watchdog_ms : int
        The hand's torque watchdog, ms.
    torque_limit_nmm : float or None
        Torque limit configured into the hand, N·mm; None keeps the hand's own.
    reconnect_min_s, reconnect_max_s : float
        Back-off bounds between attempts to reopen a vanished port, s.
    idle_s : float
        With no ``write`` for this long, the link thread commands zero torque (with each
        heartbeat) instead of letting the hand's watchdog trip, s (host mode).
    mode : {"host", "onboard"}
        Who runs the controller: the console (TORQUE frames) or the hand (SETPOINT frames;
        docs/serial-protocol.md, "Onboard mode").
    feedback : FeedbackParams
        Onboard: the bio-feedback map the hand runs.
    link_loss : LinkLossParams
        Onboard: what the hand does when the set points stop.
    onboard_period_s : float
        Onboard: the period of the default controller (``myohand design``'s paper design
        until ``set_controller``), a whole number of the hand's 1 ms ticks (1 ms: the
        controller steps every tick, as the console's own loop; firmware/README.md has the
        cycle budget).
    """

    baudrate: int = 1_000_000
    handshake_timeout_s: float = 0.5
    link_timeout_s: float = 0.05
    write_timeout_s: float = 0.002
    heartbeat_s: float = 0.02
    rate_hz: int = 1000
    watchdog_ms: int = 100
    torque_limit_nmm: float | None = None
    reconnect_min_s: float = 0.1
    reconnect_max_s: float = 2.0
    idle_s: float = 0.05
    mode: str = "host"
    feedback: FeedbackParams = field(default_factory=FeedbackParams)
    link_loss: LinkLossParams = field(default_factory=LinkLossParams)
    onboard_period_s: float = 0.001

    def __post_init__(self) -> None:
        if self.mode not in ("host", "onboard"):
            raise ValueError(f"mode must be 'host' or 'onboard', got {self.mode!r}")
        positive = (
            "handshake_timeout_s",
            "link_timeout_s",
            "write_timeout_s",
            "heartbeat_s",
            "reconnect_min_s",
            "reconnect_max_s",
            "idle_s",
        )
        for name in positive:
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
        require_int("baudrate", self.baudrate, 1, 100_000_000)
        require_int("rate_hz", self.rate_hz, 1, 10_000)
        require_int("watchdog_ms", self.watchdog_ms, 10, 5000)
        limit = self.torque_limit_nmm
        if limit is not None and not (math.isfinite(limit) and 0 < limit < 2_000_000):
            raise ValueError(f"torque_limit_nmm must be in (0, 2e6) or None, got {limit!r}")
        if self.reconnect_max_s < self.reconnect_min_s:
            raise ValueError("reconnect_max_s must be >= reconnect_min_s")


SessionMessage = (
    Hello | Enable | Config | Heartbeat | Torque | CtrlData | CtrlCommit | ModeMsg | Setpoint
)


@dataclass(frozen=True, slots=True)
class OnboardSample:
    """The onboard controller's outputs in the hand's last STATE frame."""

    xi_hat_nmm: float
    torque_nmm: float
    alpha_nmm: float
    feedback_level: int
    phase: OnboardPhase


class Session:
    """The handshake and link state machine over one :class:`SerialTransport`.

    Parameters
    ----------
    port_name : str
        pyserial port or URL.
    settings : SerialHandSettings
        Timings and limits.
    clock : callable
        Monotonic clock in s.
    """

    def __init__(
        self,
        port_name: str,
        settings: SerialHandSettings,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.port_name = port_name
        self.settings = settings
        self._clock = clock
        self.stats = LinkStats()
        self.transport = SerialTransport(
            port_name,
            baudrate=settings.baudrate,
            write_timeout_s=settings.write_timeout_s,
            stats=self.stats,
            on_frame=self._dispatch,
        )
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self.state = LinkState.CLOSED
        self.hello: HelloReply | None = None
        self._counts_per_rad = 1.0
        self._acks: dict[tuple[int, int], int] = {}
        self.hand_enabled = False
        """The hand's last ENCODER frame said its driver is on."""
        self.host_enabled = False
        """The host wants the driver on (``open``/``enable``; off after ``disable``)."""
        self._last_enable_tx_s = -math.inf
        self.enable_since_s = math.nan
        """When the current, still unanswered, ENABLE request started (NaN: none)."""
        self.last_write_s = -math.inf
        self.last_rx_s = -math.inf
        self.reading = HandReading(theta_rad=0.0, status=HandStatus.DISCONNECTED)
        self.theta_rad = 0.0
        self._heartbeat_nonce = -1
        self._heartbeat_tx_s = math.nan
        self._next_heartbeat_s = 0.0
        self.onboard = settings.mode == "onboard"
        self.block: NDArray[np.float32] | None = None
        """Onboard: the controller block the hand runs (re-sent at every handshake)."""
        self.block_nz = 0
        self._block_pending = threading.Event()
        self.sample = OnboardSample(math.nan, 0.0, math.nan, 0, OnboardPhase.TRACK)

    # -- lifecycle ------------------------------------------------------------------------

    @property
    def running(self) -> bool:
        return self._thread is not None

    def open(self) -> None:
        """Open the port, shake hands (strict), enable the driver and start the link thread.

        Raises
        ------
        SerialHandError
            The port cannot be opened, the hand does not answer, speaks another protocol
            version, or refuses the configuration or ENABLE.
        """
        self._stop.clear()
        try:
            self.transport.open()
        except (serial.SerialException, OSError, ValueError) as exc:
            raise SerialHandError(f"cannot open serial port {self.port_name}: {exc}") from exc
        try:
            self.handshake(strict=True)
        except (serial.SerialException, OSError) as exc:
            self.transport.close()
            raise SerialHandError(f"serial port {self.port_name} failed: {exc}") from exc
        except SerialHandError:
            self.transport.close()
            raise
        self._thread = threading.Thread(
            target=self._run, name=f"serial-hand {self.port_name}", daemon=True
        )
        self._thread.start()

    def close(self) -> None:
        """Stop the link thread, send the safe state (best effort), close the port."""
        thread, self._thread = self._thread, None
        self._stop.set()
        if thread is not None:
            thread.join(timeout=2.0)
            if thread.is_alive():
                log.warning("serial hand link thread on %s did not stop", self.port_name)
        self.send_safe_state()
        self.transport.close()
        self.state = LinkState.CLOSED

    # -- transmit -------------------------------------------------------------------------

    def send(self, msg: SessionMessage) -> int:
        """Send one message (any thread); returns its sequence number."""
        seq, _ = self.transport.send(msg.encode)
        return seq

    def send_safe_state(self) -> None:
        if not self.transport.is_open:
            return
        if not self.onboard:
            self.send(Torque(0, 0))  # onboard, the hand refuses TORQUE; ENABLE(0) zeroes it
        self.send(Enable(0))

    def set_block(self, block: NDArray[np.float32], nz: int) -> None:
        """Onboard: a new controller block; sent by the link thread (or the next handshake)."""
        self.block, self.block_nz = block, nz
        self._block_pending.set()

    def request_enable(self, now: float) -> None:
        """Send ENABLE (the hand answers with an ACK and ENCODER frames saying ENABLED)."""
        if math.isnan(self.enable_since_s):
            self.enable_since_s = now
        self._last_enable_tx_s = now
        self.stats.count("enable_requests")
        self.send(Enable(1))

    def maybe_reenable(self, now: float) -> None:
        """The host wants the driver on but the hand is off: ask, at most every 50 ms."""
        if now - self._last_enable_tx_s > ENABLE_RETRY_S:
            self.request_enable(now)

    # -- handshake ------------------------------------------------------------------------

    def handshake(self, *, strict: bool) -> bool:
        """HELLO -> HELLO_REPLY, then safe state and CONFIG (ACKed); with ``strict`` also
        ENABLE (``open``). Runs on the link thread (or in ``open`` before it starts).
        ``strict`` raises ``SerialHandError`` on failure; otherwise returns False."""
        timeout_s = self.settings.handshake_timeout_s if strict else _HELLO_RETRY_S * 2
        self.hello = None
        deadline = self._clock() + timeout_s
        while self.hello is None:
            self.send(Hello(PROTOCOL_VERSION))
            if not self._pump_until(lambda: self.hello is not None, _HELLO_RETRY_S, deadline):
                if self._clock() >= deadline:
                    if strict:
                        raise SerialHandError(
                            f"no answer from the hand on {self.port_name} within {timeout_s:g} s"
                            f" (is it powered, and the baud rate {self.settings.baudrate}?)"
                        )
                    return False
        hello = self.hello
        if hello.protocol_version != PROTOCOL_VERSION:
            return self._refuse(
                strict,
                f"the hand on {self.port_name} speaks protocol version"
                f" {hello.protocol_version}, this host speaks {PROTOCOL_VERSION}",
            )
        if hello.counts_per_rev <= 0:
            return self._refuse(strict, f"the hand on {self.port_name} reports 0 counts per rev")
        self._counts_per_rad = hello.counts_per_rad
        self.stats.new_session()
        self.hand_enabled = False
        self.enable_since_s = math.nan
        self.send_safe_state()
        limit_nmm = self.settings.torque_limit_nmm
        limit_mnmm = hello.torque_limit_mnmm if limit_nmm is None else torque_to_wire(limit_nmm)
        config = Config(self.settings.rate_hz, self.settings.watchdog_ms, limit_mnmm)
        result = self.request(config, timeout_s)
        if result != AckResult.OK:
            reason = "no ACK" if result is None else AckResult(result).name
            message = f"the hand on {self.port_name} did not accept {config} ({reason})"
            if strict:
                raise SerialHandError(message)
            log.error("%s", message)
            return False
        if self.onboard:
            if self.block is None:
                return self._refuse(strict, "onboard mode needs a controller block (set_block)")
            self._block_pending.clear()
            message = self._upload_block(timeout_s)
            if message is None:
                result = self.request(ModeMsg(Mode.ONBOARD), timeout_s)
                if result != AckResult.OK:
                    reason = "no ACK" if result is None else AckResult(result).name
                    message = f"the hand on {self.port_name} refused onboard mode ({reason})"
            if message is not None:
                return self._refuse(strict, message)
        if strict:
            # open(): the driver comes up enabled, so the first reading is OK.
            result = self.request(Enable(1), timeout_s)
            if result != AckResult.OK:
                reason = "no ACK" if result is None else AckResult(result).name
                raise SerialHandError(f"the hand on {self.port_name} refused ENABLE ({reason})")
            self.host_enabled = True
            self._last_enable_tx_s = self._clock()
            self._pump_until(lambda: self.hand_enabled, timeout_s, self._clock() + timeout_s)
        self.stats.count("handshakes")
        self.last_rx_s = self._clock()
        self.state = LinkState.CONNECTED
        log.info(
            "serial hand on %s: protocol %d, firmware %d.%d.%d, %d counts/rev",
            self.port_name,
            hello.protocol_version,
            hello.fw_major,
            hello.fw_minor,
            hello.fw_patch,
            hello.counts_per_rev,
        )
        return True

    def _upload_block(self, timeout_s: float) -> str | None:
        """CTRL_DATA (each ACKed), then CTRL_COMMIT; None when the hand took it, else why."""
        block = self.block
        assert block is not None
        for msg in block_frames(block):
            result = self.request(msg, timeout_s)
            if result != AckResult.OK:
                reason = "no ACK" if result is None else AckResult(result).name
                if result == AckResult.UNKNOWN_TYPE:
                    reason += ": this firmware has no onboard mode"
                return f"the hand on {self.port_name} refused the controller block ({reason})"
        result = self.request(CtrlCommit(self.block_nz, block_crc(block)), timeout_s)
        if result != AckResult.OK:
            reason = "no ACK" if result is None else AckResult(result).name
            return f"the hand on {self.port_name} refused the controller block commit ({reason})"
        self.stats.count("blocks_sent")
        return None

    def _refuse(self, strict: bool, message: str) -> bool:
        self.hello = None
        if strict:
            raise SerialHandError(message)
        log.error("%s", message)
        return False

    def request(self, msg: SessionMessage, timeout_s: float) -> int | None:
        """Send an ACKed message and wait (pumping the port) for its ACK result (None: none).

        Only before the link thread runs, or on it.
        """
        seq = self.send(msg)
        key = (int(msg.TYPE), seq)
        self._pump_until(lambda: key in self._acks, timeout_s, self._clock() + timeout_s)
        return self._acks.pop(key, None)

    def _pump_until(self, done: Callable[[], bool], slice_s: float, deadline_s: float) -> bool:
        """Read and dispatch until ``done()``, for at most ``slice_s`` or until ``deadline_s``."""
        end = min(self._clock() + slice_s, deadline_s)
        while not done():
            if self._clock() >= end or self._stop.is_set():
                return False
            self.transport.pump()
        return True

    # -- receive --------------------------------------------------------------------------

    def drain_nowait(self) -> None:
        """The newest frames the OS holds, read on the calling (control) thread."""
        fresh = self._clock() - self.last_rx_s <= self.settings.link_timeout_s / 2
        self.transport.drain_nowait(fresh)

    def _dispatch(self, frame: Frame) -> None:
        now = self._clock()
        self.stats.received(
            frame.seq, now, self.last_rx_s, connected=self.state is LinkState.CONNECTED
        )
        try:
            msg = decode_message(frame)
        except ProtocolError as exc:
            self.stats.count("bad_payloads")
            log.debug("bad frame from %s: %s", self.port_name, exc)
            return
        if isinstance(msg, Encoder | State):
            self._on_encoder(msg, now)
        elif isinstance(msg, HelloReply):
            self.hello = msg
            self.last_rx_s = now
        elif isinstance(msg, Ack):
            self._acks[(msg.acked_type, msg.acked_seq)] = msg.result
            if len(self._acks) > 64:
                self._acks.clear()
            self.last_rx_s = now
        elif isinstance(msg, Pong):
            if msg.nonce == self._heartbeat_nonce:
                self.stats.pong(self._heartbeat_tx_s, now)
            self.last_rx_s = now
        else:
            self.stats.count("bad_payloads")

    def _on_encoder(self, msg: Encoder | State, now: float) -> None:
        self.last_rx_s = now
        theta_rad = msg.counts / self._counts_per_rad
        was_enabled = self.hand_enabled
        self.hand_enabled = bool(msg.status & StatusFlags.ENABLED)
        if self.hand_enabled:
            self.enable_since_s = math.nan
        if was_enabled and msg.status & StatusFlags.WATCHDOG:
            self.stats.count("hand_watchdog_trips")
            log.warning("the hand on %s tripped its torque watchdog", self.port_name)
        faults = fault_names(msg.faults, msg.status)
        if msg.faults:
            status = HandStatus.FAULT
        elif not self.hand_enabled:
            status = HandStatus.DISABLED
        else:
            status = HandStatus.OK
        self.theta_rad = theta_rad
        self.reading = HandReading(theta_rad=theta_rad, status=status, faults=faults)
        self.stats.command_applied(msg.cmd_seq, now)
        self.stats.hand_timestamp(msg.timestamp_us)
        if isinstance(msg, State):
            try:
                phase = OnboardPhase(msg.phase)
            except ValueError:
                phase = OnboardPhase.TRACK
                self.stats.count("bad_payloads")
            self.sample = OnboardSample(
                msg.xi_hat_nmm,
                torque_from_wire(msg.torque_mnmm),
                msg.alpha_nmm,
                msg.feedback_level,
                phase,
            )

    # -- link thread ----------------------------------------------------------------------

    def _run(self) -> None:
        backoff_s = self.settings.reconnect_min_s
        transport = self.transport
        while not self._stop.is_set():
            try:
                if not transport.is_open:
                    try:
                        transport.open()
                    except (serial.SerialException, OSError, ValueError) as exc:
                        log.debug("reopen %s failed: %s", self.port_name, exc)
                        self._stop.wait(backoff_s)
                        backoff_s = min(backoff_s * 2.0, self.settings.reconnect_max_s)
                        continue
                    log.info("serial port %s reopened", self.port_name)
                if self.state is not LinkState.CONNECTED:
                    if self.handshake(strict=False):
                        self.stats.count("reconnects")
                        backoff_s = self.settings.reconnect_min_s
                        log.info("serial hand link on %s resumed", self.port_name)
                    continue
                if transport.has_fd:
                    # Connected, the control thread's read() drains the port every tick;
                    # polling at 200 Hz (not waking per frame) keeps GIL handoffs rare.
                    self._stop.wait(_LINK_POLL_S)
                    transport.pump(0.0)
                else:
                    transport.pump()
                now = self._clock()
                if now - self.last_rx_s > self.settings.link_timeout_s:
                    self._link_lost(LinkState.LOST, "timeouts", "no frames")
                elif self._block_pending.is_set():
                    self._block_pending.clear()
                    message = self._upload_block(self.settings.handshake_timeout_s)
                    if message is not None:
                        log.error("%s", message)
                elif now >= self._next_heartbeat_s:
                    self._heartbeat(now)
            except (serial.SerialException, OSError, ValueError, TypeError) as exc:
                transport.close()
                self._link_lost(LinkState.RECONNECTING, "port_errors", str(exc))
                self._stop.wait(backoff_s)
            except Exception:  # the link thread must survive anything to keep retrying
                log.exception("serial hand link thread on %s", self.port_name)
                transport.close()
                self._link_lost(LinkState.RECONNECTING, "port_errors", "internal error")
                self._stop.wait(backoff_s)

    def _heartbeat(self, now: float) -> None:
        self._next_heartbeat_s = now + self.settings.heartbeat_s
        self._heartbeat_nonce = int(now * 1e6) & 0xFFFFFFFF
        self._heartbeat_tx_s = now
        self.send(Heartbeat(self._heartbeat_nonce))
        if (
            not self.onboard
            and self.host_enabled
            and now - self.last_write_s > self.settings.idle_s
        ):
            # No write() for a while (loop not started, or stalled): command zero torque,
            # so the motor stops pushing but the watchdog stays quiet.
            self.stats.count("idle_zero_frames")
            self.send(Torque(0, 0))

    def _link_lost(self, state: LinkState, counter: str, reason: str) -> None:
        if self.state is LinkState.CONNECTED:
            self.stats.count(counter)
            log.warning("serial hand link on %s lost: %s", self.port_name, reason)
        self.state = state
        self.hand_enabled = False
