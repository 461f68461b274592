"""``SerialHand``: the real hand over a serial link (the ``Hand`` adapter).

The link is three rooms: :mod:`~controller.devices.serial.transport` (the port, framed
non-blocking writes, parsed reads), :mod:`~controller.devices.serial.session` (handshake,
heartbeats, reconnects: the link thread) and :mod:`~controller.devices.serial.link_stats`.
This module maps them onto the ``Hand`` contract: the control thread only calls ``read``
(the newest reading) and ``write`` (one small frame); neither blocks on the link nor raises.

Safe state: the hand itself zeroes the torque and disables the driver when TORQUE frames
stop for its watchdog time, and on every HELLO. The host sends nothing but the handshake
while the link is down, so a lost link always leaves the motor unpowered; after a
successful re-handshake the driver stays disabled until the host's next ``write`` (or, if
the host called ``disable``, until ``enable``). ``open`` leaves the driver enabled.
While the host has not written for ``idle_s`` (the loop not started yet, or stalled), the
link thread commands zero torque with each heartbeat: the motor stops pushing but the
hand's watchdog stays quiet; only a dead host process lets the watchdog trip.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from urllib.parse import parse_qs, urlsplit

from controller.core.imc import DiscreteForceController
from controller.design.types import ImcDesign
from controller.devices.base import HandReading, HandStatus
from controller.devices.serial.onboard import block_nz, onboard_block
from controller.devices.serial.protocol import HelloReply, Setpoint, Torque, torque_to_wire
from controller.devices.serial.session import (
    LinkState,
    OnboardSample,
    SerialHandError,
    SerialHandSettings,
    Session,
)

__all__ = [
    "LinkState",
    "OnboardSample",
    "SerialHand",
    "SerialHandError",
    "SerialHandSettings",
    "parse_port",
]


def parse_port(url_or_port: str) -> tuple[str, dict[str, str]]:
    """Split ``serial:///dev/pts/3?baudrate=115200&mode=onboard`` into the port and options.

    A plain path (``/dev/ttyUSB0``, ``COM3``) and pyserial URLs (``loop://``,
    ``socket://host:port``, ``rfc2217://...``) pass through unchanged.

    Raises
    ------
    ValueError
        An empty port, or an option other than ``baudrate`` and ``mode``.
    """
    if not isinstance(url_or_port, str) or not url_or_port.strip():
        raise ValueError("port must be a non-empty string such as serial:///dev/ttyUSB0")
    if not url_or_port.startswith("serial://"):
        return url_or_port, {}
    parts = urlsplit(url_or_port)
    port = parts.netloc + parts.path
    if not port:
        raise ValueError(f"no device in {url_or_port!r} (expected serial:///dev/ttyUSB0)")
    options = {key: values[-1] for key, values in parse_qs(parts.query).items()}
    unknown = set(options) - {"baudrate", "mode"}
    if unknown:
        raise ValueError(f"unknown option(s) {sorted(unknown)} in {url_or_port!r}")
    return port, options


class SerialHand:
    """The hand behind a serial port (``Hand`` protocol, ``kind = "serial"``).

    Parameters
    ----------
    url_or_port : str
        ``serial:///dev/pts/3``, ``/dev/pts/3`` or a pyserial URL (``loop://``,
        ``socket://127.0.0.1:7000``). ``serial://...?baudrate=N`` overrides ``baudrate``,
        ``?mode=onboard`` the settings' ``mode`` (the controller runs on the hand).
    baudrate : int
        Line rate, baud.
    timeout_s : float
        Handshake timeout of ``open``, s.
    settings : SerialHandSettings, optional
        The other timings and limits (``baudrate``/``timeout_s`` override its fields).
    clock : callable
        Monotonic clock in s (injected for tests).
    """

    kind = "serial"

    def __init__(
        self,
        url_or_port: str,
        *,
        baudrate: int = 1_000_000,
        timeout_s: float = 0.5,
        settings: SerialHandSettings | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        port, options = parse_port(url_or_port)
        if "baudrate" in options:
            try:
                baudrate = int(options["baudrate"])
            except ValueError:
                raise ValueError(f"baudrate in {url_or_port!r} must be an integer") from None
        base = settings or SerialHandSettings()
        fields: dict[str, object] = {"baudrate": baudrate, "handshake_timeout_s": timeout_s}
        if "mode" in options:
            fields["mode"] = options["mode"]
        self.settings = SerialHandSettings(**{**base.__dict__, **fields})
        self.port_name = port
        self._clock = clock
        self._session = Session(port, self.settings, clock)
        if self.onboard:
            # The paper's design until the console sends its own (set_controller).
            from controller.core.imc import discretise_force_controller
            from controller.design.imc import hand_design

            period_s = self.settings.onboard_period_s
            self.set_controller(discretise_force_controller(hand_design(), period_s))

    # -- lifecycle ------------------------------------------------------------------------

    def open(self) -> None:
        """Open the port, shake hands and start the link thread (no-op if already open).

        Raises
        ------
        SerialHandError
            The port cannot be opened, or the hand does not answer (message names the port),
            or it speaks another protocol version, or refuses the configuration.
        """
        if not self._session.running:
            self._session.open()

    def close(self) -> None:
        """Disable the hand (best effort), stop the link thread and close the port. Idempotent."""
        self._session.close()

    def __enter__(self) -> SerialHand:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- hot path -------------------------------------------------------------------------

    def read(self) -> HandReading:
        """The newest encoder reading; DISCONNECTED when the link is down or silent.

        Runs on the control thread; never blocks, never raises. It first drains the port
        without waiting, so the reading is the newest frame the OS holds.
        """
        session = self._session
        if session.state is LinkState.CONNECTED:
            session.drain_nowait()
        now = self._clock()
        if session.state is LinkState.CONNECTED and (
            now - session.last_rx_s <= self.settings.link_timeout_s
        ):
            reading = session.reading
            if reading.status is HandStatus.FAULT:
                return reading
            if not session.host_enabled:
                if reading.status is HandStatus.OK:
                    return HandReading(
                        reading.theta_rad, math.nan, HandStatus.DISABLED, reading.faults
                    )
                return reading
            if reading.status is HandStatus.DISABLED:
                session.maybe_reenable(now)
                if now - session.enable_since_s <= self.settings.link_timeout_s:
                    # Re-enabling (after open, a handshake or the hand's watchdog): the
                    # hand has not answered yet; it reads DISABLED if it does not in time.
                    return HandReading(reading.theta_rad, math.nan, HandStatus.OK, reading.faults)
            return reading
        return HandReading(
            theta_rad=session.theta_rad,
            status=HandStatus.DISCONNECTED,
            faults=("link_lost",),
        )

    def write(self, torque_nmm: float, feedback_level: int) -> None:
        """Send a torque command (N·mm) and the vibrotactile level.

        Runs on the control thread: one 12-byte TORQUE frame, never blocking; dropped (and
        counted) while the link is down or after ``disable``. A NaN torque is sent as zero.
        If the hand turned itself off (its watchdog, a re-handshake) while the host still
        wants it enabled, ENABLE is re-sent (at most every 50 ms). Never raises. In onboard
        mode the hand runs its own controller: nothing is sent (``bad_commands``).
        """
        session = self._session
        stats = session.stats
        if self.onboard:
            stats.count("bad_commands")
            return
        try:
            torque_mnmm = torque_to_wire(torque_nmm)
        except (TypeError, ValueError):
            stats.count("bad_commands")
            torque_mnmm = 0
        if session.state is not LinkState.CONNECTED or not session.host_enabled:
            stats.count("tx_dropped")
            return
        hello = session.hello
        levels = hello.feedback_levels if hello is not None else 1
        try:
            level = min(max(int(feedback_level), 0), max(levels - 1, 0))
        except (TypeError, ValueError, OverflowError):
            stats.count("bad_commands")
            level = 0
        now = self._clock()
        session.last_write_s = now
        if not session.hand_enabled:
            session.maybe_reenable(now)
        transport = session.transport
        with transport.tx_lock:
            seq = transport.next_seq()
            if transport.write_locked(Torque(torque_mnmm, level).encode(seq)):
                stats.sent_command(seq, now)

    def write_setpoint(self, alpha_nmm: float) -> None:
        """Onboard mode: send this tick's force set point ``alpha`` (N·mm) to the hand.

        Runs on the control thread: one 11-byte SETPOINT frame, never blocking; dropped (and
        counted) while the link is down, after ``disable`` or in host mode. A non-finite
        ``alpha`` is not sent (the hand keeps the last one; ``bad_commands``). Never raises.
        """
        session = self._session
        stats = session.stats
        if (
            not self.onboard
            or not isinstance(alpha_nmm, int | float)
            or not math.isfinite(alpha_nmm)
        ):
            stats.count("bad_commands")
            return
        if session.state is not LinkState.CONNECTED or not session.host_enabled:
            stats.count("tx_dropped")
            return
        now = self._clock()
        session.last_write_s = now
        if not session.hand_enabled:
            session.maybe_reenable(now)
        transport = session.transport
        with transport.tx_lock:
            seq = transport.next_seq()
            if transport.write_locked(Setpoint(float(alpha_nmm)).encode(seq)):
                stats.sent_command(seq, now)

    def set_controller(self, controller: DiscreteForceController) -> None:
        """Onboard mode: run ``controller`` on the hand (checked and packed here, sent by the
        link thread and swapped in bumplessly by the hand at a tick; any thread).

        Raises
        ------
        ValueError
            In host mode, or a controller the hand cannot run (``DesignError`` when unstable:
            nothing is sent).
        """
        if not self.onboard:
            raise ValueError("set_controller needs onboard mode (serial://...?mode=onboard)")
        settings = self.settings
        block = onboard_block(controller, settings.feedback, settings.link_loss)
        self._session.set_block(block, block_nz(block))

    def set_design(self, design: ImcDesign) -> None:
        """Onboard mode: run ``design``'s Fig. 2 controller on the hand, discretised at the
        hand's controller period (``settings.onboard_period_s``); see :meth:`set_controller`.
        """
        from controller.core.imc import discretise_force_controller

        self.set_controller(discretise_force_controller(design, self.settings.onboard_period_s))

    @property
    def onboard(self) -> bool:
        """The controller runs on the hand (``mode="onboard"``)."""
        return self.settings.mode == "onboard"

    @property
    def onboard_sample(self) -> OnboardSample:
        """Onboard: ``xi_hat``, torque, set point, feedback level and phase of the last STATE."""
        return self._session.sample

    def disable(self) -> None:
        """Zero torque and driver off until :meth:`enable` (or a new ``open``).

        Hot path, idempotent, never raises; readings report ``DISABLED`` from now on.
        """
        self._session.host_enabled = False
        self._session.send_safe_state()

    def enable(self) -> None:
        """Leave the safe state: send ENABLE; later writes apply torque again (any thread)."""
        session = self._session
        session.host_enabled = True
        session.enable_since_s = math.nan
        if session.state is LinkState.CONNECTED:
            session.request_enable(self._clock())

    # -- extras ---------------------------------------------------------------------------

    @property
    def state(self) -> LinkState:
        return self._session.state

    @property
    def hello(self) -> HelloReply | None:
        """The hand's answer to the last handshake (versions, encoder resolution)."""
        return self._session.hello

    def stats(self) -> dict[str, object]:
        """Link statistics (any thread): counters, state, round-trip time, latency, jitter."""
        session = self._session
        hello = session.hello
        out: dict[str, object] = {
            "kind": self.kind,
            "port": self.port_name,
            "state": str(session.state),
            "enabled": session.hand_enabled,
            **session.stats.snapshot(),
            **session.transport.parser.stats(),
            "rx_age_ms": (self._clock() - session.last_rx_s) * 1e3,
        }
        out["mode"] = self.settings.mode
        if self.onboard:
            sample = session.sample
            out["onboard_phase"] = sample.phase.name.lower()
            out["onboard_xi_hat_nmm"] = sample.xi_hat_nmm
        if hello is not None:
            out["protocol_version"] = hello.protocol_version
            out["firmware"] = f"{hello.fw_major}.{hello.fw_minor}.{hello.fw_patch}"
            out["counts_per_rad"] = hello.counts_per_rad
            out["torque_limit_nmm"] = hello.torque_limit_mnmm / 1000.0
        return out
