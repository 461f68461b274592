"""The viser 3D view of the hand: three tendon-driven fingers closing on the grasped object.

``HandScene`` owns a ``viser.ViserServer`` (viser runs its own thread and event loop). In the
console it listens **internally**: on 127.0.0.1, on the first free port of the Fetch
standard's "bad ports" (:data:`BROWSER_BLOCKED_PORTS`), which no browser connects to over
http or ws whatever a page's DNS says. Browsers reach the view only through the gate of
:mod:`server.scene_gate` (Host, Origin, token, message filter) on the public 3D-view port.
viser's share-URL handlers (a public tunnel through share.viser.studio) are replaced on the
instance by a refusal that logs (:attr:`HandScene.share_url_refusals` counts them).

Its nodes are created once, at ``start()``; ``update(sample, ...)`` only moves the nine joint
frames and rescales/recolours the object, so it is cheap enough to call at
30-60 Hz. ``SceneFeeder`` is the daemon thread that calls ``update`` from the latest
telemetry sample, so the control thread never touches viser.

Geometry (metres in the scene, z up). Each finger is a chain of three phalanges in its own
radial plane; the single motor angle ``theta`` (rad, 0 = open, closing positive) is shared
over the joints as a tendon would: ``q = q_open + theta * flex_gain * coupling`` with
coupling ``(0.45, 0.35, 0.20)``. The object sits where the finger pads are at
``theta = contact_rad``, so the pads touch it exactly at first contact; beyond contact it
is compressed radially (the squeeze axis of three opposed fingers) by
``1 - depth / size`` with ``depth`` the pad's travel past contact and ``size`` its radius,
and coloured from blue (no grip) to red (``grip_nmm = -xi_hat_nmm`` at full scale).
"""

from __future__ import annotations

import collections
import contextlib
import errno
import logging
import math
import socket
import threading
import time
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from types import TracebackType
from typing import Protocol

import viser

from controller.plant import HandModel

__all__ = [
    "BROWSER_BLOCKED_PORTS",
    "OBJECT_KINDS",
    "HandGeometry",
    "HandScene",
    "SceneFeeder",
    "ScenePortInUseError",
    "grip_color",
    "squeeze_scale",
]

logger = logging.getLogger(__name__)

OBJECT_KINDS = ("none", "sponge", "rigid")
"""Object kinds the scene can show (the contact models' ``kind``); ``none`` hides it."""

_BLUE = (40, 90, 255)
_RED = (235, 40, 30)
_FINGER_RGB = (200, 200, 210)
_KNUCKLE_RGB = (120, 120, 135)
_PALM_RGB = (90, 95, 110)
# Radial compression is floored so a wildly over-closed sample never renders a flat disc.
_MIN_SQUEEZE = 0.05

# rich's global console prints viser's banner and "Server stopped" unconditionally
# (``verbose=False`` only silences per-connection lines); it is muted around those calls.
_rich_lock = threading.Lock()


class ScenePortInUseError(OSError):
    """The viser port is already taken (viser itself would silently move to the next port)."""


def _validate_positive(name: str, value: float) -> None:
    if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}")


@dataclass(frozen=True)
class HandGeometry:
    """Shape of the drawn hand and the tendon coupling from motor angle to joint angles.

    Parameters
    ----------
    palm_radius_m : float
        Distance of each finger's base joint from the hand's axis, m.
    phalanx_lengths_m : tuple of 3 float
        Proximal, middle and distal phalanx lengths, m.
    phalanx_width_m : float
        Square cross-section of a phalanx, m; the pad is half of it inside the bone axis.
    coupling : tuple of 3 float
        Share of the tendon's flexion taken by each joint (proximal, middle, distal).
    flex_gain : float
        Total joint flexion per rad of motor angle; the defaults bring the pads to ~5 mm
        from the axis at ``theta_max_rad``.
    open_offset_rad : float
        Proximal joint angle at ``theta = 0`` (negative = splayed outwards).
    theta_max_rad : float
        Closing stop, rad; angles are clipped to ``[0, theta_max_rad]`` for display.
    """

    palm_radius_m: float = 0.05
    phalanx_lengths_m: tuple[float, float, float] = (0.035, 0.025, 0.020)
    phalanx_width_m: float = 0.012
    coupling: tuple[float, float, float] = (0.45, 0.35, 0.20)
    flex_gain: float = 1.34
    open_offset_rad: float = -0.6
    theta_max_rad: float = 1.6

    def __post_init__(self) -> None:
        for name in ("palm_radius_m", "phalanx_width_m", "flex_gain", "theta_max_rad"):
            _validate_positive(name, getattr(self, name))
        for name in ("phalanx_lengths_m", "coupling"):
            values = getattr(self, name)
            if len(values) != 3:
                raise ValueError(f"{name} must have 3 entries, got {values!r}")
            for value in values:
                _validate_positive(name, value)
        if not math.isfinite(self.open_offset_rad):
            raise ValueError(f"open_offset_rad must be finite, got {self.open_offset_rad!r}")

    def joint_angles_rad(self, theta_rad: float) -> tuple[float, float, float]:
        """Joint flexions (proximal, middle, distal) in rad for a motor angle, clipped to range."""
        theta = min(max(theta_rad, 0.0), self.theta_max_rad)
        c1, c2, c3 = self.coupling
        g = self.flex_gain * theta
        return (self.open_offset_rad + g * c1, g * c2, g * c3)

    def pad_rz_m(self, theta_rad: float) -> tuple[float, float]:
        """Finger pad (inner face, middle of the distal phalanx) in the finger's plane.

        Returns ``(r, z)`` in m: distance from the hand's axis and height above the palm.
        """
        q1, q2, q3 = self.joint_angles_rad(theta_rad)
        l1, l2, l3 = self.phalanx_lengths_m
        p1 = q1
        p2 = p1 + q2
        p3 = p2 + q3
        # A phalanx at cumulative flexion p points along (-sin p, cos p) in (r, z).
        r = self.palm_radius_m - l1 * math.sin(p1) - l2 * math.sin(p2) - 0.5 * l3 * math.sin(p3)
        z = l1 * math.cos(p1) + l2 * math.cos(p2) + 0.5 * l3 * math.cos(p3)
        # Inner normal of the distal phalanx is (-cos p3, -sin p3).
        half_w = 0.5 * self.phalanx_width_m
        return (r - half_w * math.cos(p3), z - half_w * math.sin(p3))


def squeeze_scale(geometry: HandGeometry, theta_rad: float, contact_rad: float) -> float:
    """Radial scale of the object, ``1 - depth / size``, for a motor angle past contact.

    ``size`` is the pad's distance from the axis at ``contact_rad`` and ``depth`` how much
    nearer it is at ``theta_rad``; 1 when not touching, floored at 0.05.
    """
    if not theta_rad > contact_rad:
        return 1.0
    size_m = geometry.pad_rz_m(contact_rad)[0]
    depth_m = size_m - geometry.pad_rz_m(theta_rad)[0]
    if size_m <= 0.0:
        return _MIN_SQUEEZE
    return min(1.0, max(_MIN_SQUEEZE, 1.0 - depth_m / size_m))


def grip_color(grip_nmm: float, full_scale_nmm: float) -> tuple[int, int, int]:
    """RGB (0-255) from blue at no grip to red at ``full_scale_nmm``; NaN counts as no grip."""
    frac = grip_nmm / full_scale_nmm if math.isfinite(grip_nmm) else 0.0
    frac = min(max(frac, 0.0), 1.0)
    return (
        round(_BLUE[0] + frac * (_RED[0] - _BLUE[0])),
        round(_BLUE[1] + frac * (_RED[1] - _BLUE[1])),
        round(_BLUE[2] + frac * (_RED[2] - _BLUE[2])),
    )


def _quat_y(angle_rad: float) -> tuple[float, float, float, float]:
    """Unit quaternion (w, x, y, z) of a rotation by ``angle_rad`` about +y."""
    return (math.cos(0.5 * angle_rad), 0.0, math.sin(0.5 * angle_rad), 0.0)


def _quat_z(angle_rad: float) -> tuple[float, float, float, float]:
    """Unit quaternion (w, x, y, z) of a rotation by ``angle_rad`` about +z."""
    return (math.cos(0.5 * angle_rad), 0.0, 0.0, math.sin(0.5 * angle_rad))


@contextlib.contextmanager
def _quiet_rich() -> Iterator[None]:
    """Mute rich's global console (viser's banner) for the duration of the block."""
    import rich

    with _rich_lock:
        console = rich.get_console()
        was_quiet = console.quiet
        console.quiet = True
        try:
            yield
        finally:
            console.quiet = was_quiet


def _check_port_free(host: str, port: int) -> None:
    """Raise ``ScenePortInUseError`` if ``host:port`` cannot be bound as a server would."""
    if port == 0:
        return
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM, flags=socket.AI_PASSIVE)
    except socket.gaierror as exc:
        raise OSError(f"viser host {host!r} does not resolve: {exc}") from exc
    family, socktype, proto, _, address = infos[0]
    with socket.socket(family, socktype, proto) as probe:
        # asyncio (and so viser) binds with SO_REUSEADDR; probing without it would refuse a
        # port that only has TIME_WAIT leftovers from a previous run.
        probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            probe.bind(address)
        except OSError as exc:
            raise ScenePortInUseError(
                errno.EADDRINUSE, f"viser port {host}:{port} is already in use ({exc.strerror})"
            ) from exc


class _ValueHandle(Protocol):
    """A GUI readout: number inputs and the progress bar."""

    @property
    def value(self) -> float: ...


def _set_value(handle: _ValueHandle, value: float) -> None:
    """Assign a GUI readout (viser's setter is wider than its getter; mypy sees read-only)."""
    setattr(handle, "value", value)  # noqa: B010


@dataclass
class _Nodes:
    """Handles of the nodes ``update`` touches (everything else is static)."""

    bases: list[viser.FrameHandle]
    joints: list[tuple[viser.FrameHandle, viser.FrameHandle, viser.FrameHandle]]
    objects: dict[str, viser.IcosphereHandle]
    grip: _ValueHandle
    target: _ValueHandle
    tension: _ValueHandle
    angle: _ValueHandle
    level: _ValueHandle
    contact_rad: float = field(default=math.nan)


BROWSER_BLOCKED_PORTS = (
    1719, 1720, 1723, 2049, 3659, 4045, 4190, 5060, 5061, 6000, 6566,
    6665, 6666, 6667, 6668, 6669, 6679, 6697, 10080,
)  # fmt: skip
"""The unprivileged ports of https://fetch.spec.whatwg.org/#port-blocking: a browser refuses
to fetch or open a websocket to them (Chromium: ``ERR_UNSAFE_PORT``), so no web page can
reach a server listening there, DNS rebinding or not. Only local programs can."""

_DEFAULT_HAND = HandModel()
_DEFAULT_GEOMETRY = HandGeometry()


class HandScene:
    """The viser view of the hand, on its own port.

    Parameters
    ----------
    host : str
        Interface viser binds to (the console: 127.0.0.1, behind :mod:`server.scene_gate`).
    port : int or None
        viser's HTTP/websocket port; ``None`` (the default): the first free one of
        :data:`BROWSER_BLOCKED_PORTS`; 0: any free port (see ``port`` after ``start``).
    hand : HandModel
        The hand's model; its pulley radius turns grip (N·mm) into tendon tension (N).
    geometry : HandGeometry
        Drawn shape and tendon coupling.
    full_scale_grip_nmm : float
        Grip (N·mm) drawn fully red.

    Construction is cheap and opens nothing; ``start()`` binds the port.
    """

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int | None = None,
        *,
        hand: HandModel = _DEFAULT_HAND,
        geometry: HandGeometry = _DEFAULT_GEOMETRY,
        full_scale_grip_nmm: float = 200.0,
    ) -> None:
        if port is not None and (not isinstance(port, int) or not 0 <= port <= 65535):
            raise ValueError(f"port must be None or an int in 0..65535, got {port!r}")
        _validate_positive("full_scale_grip_nmm", full_scale_grip_nmm)
        self._host = host
        self._requested_port = port
        self._hand = hand
        self._geometry = geometry
        self._full_scale_nmm = float(full_scale_grip_nmm)
        self._lock = threading.Lock()
        self._server: viser.ViserServer | None = None
        self._nodes: _Nodes | None = None
        self._share_refusals = 0

    # -- lifecycle --------------------------------------------------------------------

    def start(self) -> None:
        """Bind the port, start viser's thread and build the scene; idempotent.

        Raises
        ------
        ScenePortInUseError
            If the port is taken (with ``port=None``: every browser-blocked port is), an
            ``OSError`` with ``errno.EADDRINUSE``.
        """
        with self._lock:
            if self._server is not None:
                return
            candidates = (
                BROWSER_BLOCKED_PORTS if self._requested_port is None else (self._requested_port,)
            )
            server: viser.ViserServer | None = None
            for candidate in candidates:
                server = self._start_on(candidate, last=candidate == candidates[-1])
                if server is not None:
                    break
            assert server is not None
            # The share URL (a public tunnel to this scene) is never opened: viser's
            # ShareUrlRequest/ShareUrlDisconnect handlers look these up on the instance when
            # a message arrives, so replacing them there disarms the handlers.
            setattr(server, "request_share_url", self._refuse_share_url)  # noqa: B010
            setattr(server, "disconnect_share_url", self._refuse_share_disconnect)  # noqa: B010
            try:
                self._nodes = self._build(server)
            except BaseException:
                with _quiet_rich():
                    server.stop()
                raise
            self._server = server
            bound = server.get_port()
        logger.info("viser scene serving http://%s:%d/ (internal)", self._host, bound)

    def _start_on(self, port: int, *, last: bool) -> viser.ViserServer | None:
        """viser on ``port``, or ``None`` if it is taken and other candidates remain."""
        try:
            _check_port_free(self._host, port)
        except ScenePortInUseError:
            if last:
                raise
            return None
        with _quiet_rich():
            server = viser.ViserServer(host=self._host, port=port, label="myohand", verbose=False)
        bound = server.get_port()
        if port != 0 and bound != port:
            # Lost a race for the port after the probe: viser moved on to the next one
            # (which may not be a blocked port).
            with _quiet_rich():
                server.stop()
            if last:
                raise ScenePortInUseError(
                    errno.EADDRINUSE, f"viser port {self._host}:{port} is already in use"
                )
            return None
        return server

    def _refuse_share_url(self, verbose: bool = True) -> None:
        self._share_refusals += 1
        logger.warning("refused a request to open a public share URL of the 3D view")

    def _refuse_share_disconnect(self) -> None:
        self._share_refusals += 1
        logger.warning("refused a share-URL disconnect request (no share URL is ever open)")

    @property
    def share_url_refusals(self) -> int:
        """How many share-URL requests (open or disconnect) reached viser and were refused."""
        return self._share_refusals

    def stop(self) -> None:
        """Stop viser and free the port; idempotent."""
        with self._lock:
            server, self._server, self._nodes = self._server, None, None
        if server is None:
            return
        with _quiet_rich():
            server.stop()
        thread = getattr(server._websock_server, "_server_thread", None)
        if thread is not None and thread.is_alive():
            # A client stalled mid-download of the page keeps viser's loop from closing.
            logger.warning("viser server thread still running after stop; port may stay bound")
        logger.info("viser scene stopped")

    def __enter__(self) -> HandScene:
        self.start()
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stop()

    # -- state ------------------------------------------------------------------------

    @property
    def running(self) -> bool:
        """Whether the viser server is up."""
        return self._server is not None

    @property
    def host(self) -> str:
        """Interface viser binds to."""
        return self._host

    @property
    def port(self) -> int | None:
        """The bound port while running, else the requested one (``None``: a blocked port)."""
        server = self._server
        return server.get_port() if server is not None else self._requested_port

    @property
    def server(self) -> viser.ViserServer | None:
        """The underlying ``viser.ViserServer`` while running (for extra nodes or tests)."""
        return self._server

    @property
    def geometry(self) -> HandGeometry:
        """Drawn shape and tendon coupling."""
        return self._geometry

    @property
    def finger_bases(self) -> tuple[viser.FrameHandle, ...]:
        """Per finger, the static frame at its base joint (local x radially out); empty when
        stopped."""
        nodes = self._nodes
        return tuple(nodes.bases) if nodes is not None else ()

    @property
    def joints(self) -> tuple[tuple[viser.FrameHandle, ...], ...]:
        """Per finger, the (proximal, middle, distal) joint frames; empty when stopped."""
        nodes = self._nodes
        return tuple(nodes.joints) if nodes is not None else ()

    @property
    def objects(self) -> Mapping[str, viser.IcosphereHandle]:
        """The object node per kind (``sponge``, ``rigid``); empty when stopped."""
        nodes = self._nodes
        return dict(nodes.objects) if nodes is not None else {}

    def clients(self) -> int:
        """Number of connected browser clients (0 when stopped)."""
        server = self._server
        return len(server.get_clients()) if server is not None else 0

    def stats(self) -> dict[str, object]:
        """``{"running", "port", "clients"}`` for ``/api/health``."""
        return {"running": self.running, "port": self.port, "clients": self.clients()}

    # -- per frame --------------------------------------------------------------------

    def update(self, sample: Mapping[str, float], *, object_kind: str, contact_rad: float) -> bool:
        """Pose the fingers and the object from one telemetry sample.

        Parameters
        ----------
        sample : mapping
            A sample with the telemetry columns; uses ``theta_rad``, ``xi_hat_nmm``,
            ``alpha_nmm`` (missing or NaN values leave that part unchanged / read as zero).
        object_kind : str
            ``none`` (object hidden), ``sponge`` or ``rigid``.
        contact_rad : float
            Motor angle at first contact, rad; sets the object's size and position.

        Returns
        -------
        bool
            False (and nothing done) when the scene is not running.

        Only assigns transforms, scales, colours and GUI values of existing nodes (viser
        sends nothing for unchanged values). Call from one feeder thread, not the control
        thread.
        """
        if object_kind not in OBJECT_KINDS:
            raise ValueError(f"object_kind must be one of {OBJECT_KINDS}, got {object_kind!r}")
        theta = float(sample.get("theta_rad", math.nan))
        xi_hat = float(sample.get("xi_hat_nmm", math.nan))
        alpha = float(sample.get("alpha_nmm", math.nan))
        grip = -xi_hat if math.isfinite(xi_hat) else 0.0
        with self._lock:
            server, nodes = self._server, self._nodes
            if server is None or nodes is None:
                return False
            geo = self._geometry
            with server.atomic():
                if math.isfinite(theta):
                    q1, q2, q3 = geo.joint_angles_rad(theta)
                    # Flexion curls the finger towards the axis, a rotation of -q about y.
                    w1, w2, w3 = _quat_y(-q1), _quat_y(-q2), _quat_y(-q3)
                    for j1, j2, j3 in nodes.joints:
                        j1.wxyz = w1
                        j2.wxyz = w2
                        j3.wxyz = w3
                self._update_object(nodes, object_kind, contact_rad, theta, grip)
                _set_value(nodes.grip, round(grip, 1))
                _set_value(nodes.target, round(-alpha, 1) if math.isfinite(alpha) else 0.0)
                _set_value(nodes.tension, round(grip / self._hand.r_mm, 2))
                if math.isfinite(theta):
                    _set_value(nodes.angle, round(theta, 3))
                _set_value(
                    nodes.level, round(100.0 * min(max(grip / self._full_scale_nmm, 0.0), 1.0))
                )
        return True

    def _update_object(
        self, nodes: _Nodes, kind: str, contact_rad: float, theta: float, grip: float
    ) -> None:
        geo = self._geometry
        for name, handle in nodes.objects.items():
            handle.visible = name == kind
        node = nodes.objects.get(kind)
        if node is None or not math.isfinite(contact_rad):
            return
        contact = min(max(contact_rad, 0.0), geo.theta_max_rad)
        if contact != nodes.contact_rad:
            # The object is as big as the pads' ring at first contact; recomputed only when
            # the object changes, not every frame.
            for handle in nodes.objects.values():
                handle.position = (0.0, 0.0, geo.pad_rz_m(contact)[1])
            nodes.contact_rad = contact
        size_m, centre_z_m = geo.pad_rz_m(contact)
        size_m = max(size_m, 1e-3)
        # A large object (early contact) is drawn as an ellipsoid that stops short of the palm.
        half_height_m = max(min(size_m, 0.95 * centre_z_m), 1e-3)
        squeeze = squeeze_scale(geo, theta, contact) if math.isfinite(theta) else 1.0
        node.scale = (size_m * squeeze, size_m * squeeze, half_height_m)
        node.color = grip_color(grip, self._full_scale_nmm)

    # -- construction -----------------------------------------------------------------

    def _build(self, server: viser.ViserServer) -> _Nodes:
        """Create every node once; ``update`` only touches the handles returned."""
        geo = self._geometry
        server.gui.configure_theme(show_share_button=False, show_logo=False)
        server.scene.set_up_direction("+z")
        server.initial_camera.position = (0.2, -0.26, 0.2)
        server.initial_camera.look_at = (0.0, 0.0, 0.05)
        scene = server.scene
        scene.add_grid("/grid", width=0.4, height=0.4, cell_size=0.02, position=(0, 0, -0.02))
        span = 2.6 * geo.palm_radius_m
        scene.add_box(
            "/hand/palm",
            color=_PALM_RGB,
            dimensions=(span, span, 0.02),
            position=(0.0, 0.0, -0.01),
        )
        l1, l2, l3 = geo.phalanx_lengths_m
        width = geo.phalanx_width_m
        bases: list[viser.FrameHandle] = []
        joints: list[tuple[viser.FrameHandle, viser.FrameHandle, viser.FrameHandle]] = []
        q_open = geo.joint_angles_rad(0.0)
        for i in range(3):
            azimuth = math.pi / 2 + 2.0 * math.pi * i / 3.0
            base = f"/hand/finger{i}"
            # Local x of a finger points radially outwards, so flexion is about local y.
            bases.append(
                scene.add_frame(
                    base,
                    show_axes=False,
                    wxyz=_quat_z(azimuth),
                    position=(
                        geo.palm_radius_m * math.cos(azimuth),
                        geo.palm_radius_m * math.sin(azimuth),
                        0.0,
                    ),
                )
            )
            chain: list[viser.FrameHandle] = []
            parent = base
            offset = 0.0
            for k, length in enumerate((l1, l2, l3)):
                name = f"{parent}/j{k + 1}"
                chain.append(
                    scene.add_frame(
                        name, show_axes=False, wxyz=_quat_y(-q_open[k]), position=(0, 0, offset)
                    )
                )
                scene.add_icosphere(
                    f"{name}/knuckle", radius=0.6 * width, color=_KNUCKLE_RGB, subdivisions=2
                )
                scene.add_box(
                    f"{name}/phalanx",
                    color=_FINGER_RGB,
                    dimensions=(width, width, length),
                    position=(0.0, 0.0, 0.5 * length),
                )
                parent, offset = name, length
            joints.append((chain[0], chain[1], chain[2]))
        contact0 = 0.5 * geo.theta_max_rad
        size0 = geo.pad_rz_m(contact0)[0]
        z0 = geo.pad_rz_m(contact0)[1]
        objects = {
            # A faceted ball reads as a soft sponge, a smooth one as a rigid object.
            "sponge": scene.add_icosphere(
                "/object/sponge",
                radius=1.0,
                color=_BLUE,
                subdivisions=2,
                flat_shading=True,
                scale=(size0, size0, size0),
                position=(0.0, 0.0, z0),
                visible=False,
            ),
            "rigid": scene.add_icosphere(
                "/object/rigid",
                radius=1.0,
                color=_BLUE,
                subdivisions=3,
                scale=(size0, size0, size0),
                position=(0.0, 0.0, z0),
                visible=False,
            ),
        }
        gui = server.gui
        with gui.add_folder("Grip"):
            level = gui.add_progress_bar(0.0, color="red")
            grip = gui.add_number("grip (N·mm)", 0.0, disabled=True, step=0.1)
            target = gui.add_number("target (N·mm)", 0.0, disabled=True, step=0.1)
            tension = gui.add_number("tendon (N)", 0.0, disabled=True, step=0.01)
            angle = gui.add_number("angle (rad)", 0.0, disabled=True, step=0.001)
        return _Nodes(
            bases=bases,
            joints=joints,
            objects=objects,
            grip=grip,
            target=target,
            tension=tension,
            angle=angle,
            level=level,
        )


class SceneFeeder:
    """Daemon thread that feeds ``HandScene.update`` from the latest telemetry sample.

    Parameters
    ----------
    scene : HandScene
        The scene to update.
    latest : callable
        Returns the latest sample (column name -> value), or ``(seq, sample)`` as
        ``TelemetryRing.latest`` does, or None before the first one; must not block.
    object_info : callable
        Returns ``(object_kind, contact_rad)`` of the simulated object.
    rate_hz : float
        Update rate, Hz (deadlines advance by the period; late frames are skipped).
    clock : callable
        Monotonic time in s (injected for tests).
    """

    def __init__(
        self,
        scene: HandScene,
        latest: Callable[[], Mapping[str, float] | tuple[int, Mapping[str, float]] | None],
        object_info: Callable[[], tuple[str, float]],
        rate_hz: float = 40.0,
        *,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        _validate_positive("rate_hz", rate_hz)
        self._scene = scene
        self._latest = latest
        self._object_info = object_info
        self._period_s = 1.0 / rate_hz
        self._rate_hz = float(rate_hz)
        self._clock = clock
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._updates = 0
        self._errors = 0
        self._last_error_log_s = -math.inf
        # Times of the updates in the last second, for the achieved rate.
        self._stamps: collections.deque[float] = collections.deque(maxlen=4 * int(rate_hz) + 8)

    def start(self) -> None:
        """Start the thread; idempotent."""
        if self._thread is not None and self._thread.is_alive():
            return
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="myohand-scene-feeder", daemon=True)
        self._thread.start()

    def stop(self, timeout_s: float = 2.0) -> None:
        """Stop the thread and join it (at most ``timeout_s``); idempotent."""
        self._stop.set()
        thread = self._thread
        if thread is None:
            return
        thread.join(timeout_s)
        if thread.is_alive():
            logger.warning("scene feeder did not stop within %.1f s", timeout_s)
        else:
            self._thread = None

    @property
    def running(self) -> bool:
        """Whether the feeder thread is alive."""
        return self._thread is not None and self._thread.is_alive()

    @property
    def updates(self) -> int:
        """Number of ``update`` calls that reached a running scene."""
        return self._updates

    def update_hz(self) -> float:
        """Achieved update rate over the last second, Hz (0 when idle)."""
        stamps = tuple(self._stamps)
        now = self._clock()
        recent = [t for t in stamps if now - t <= 1.0]
        if len(recent) < 2:
            return 0.0
        span = recent[-1] - recent[0]
        return (len(recent) - 1) / span if span > 0 else 0.0

    def stats(self) -> dict[str, object]:
        """``{"port", "clients", "update_hz", "updates", "errors", "rate_hz"}`` for health."""
        return {
            "port": self._scene.port,
            "clients": self._scene.clients(),
            "update_hz": round(self.update_hz(), 1),
            "updates": self._updates,
            "errors": self._errors,
            "rate_hz": self._rate_hz,
        }

    def _run(self) -> None:
        next_s = self._clock()
        while not self._stop.is_set():
            self._tick()
            next_s += self._period_s
            now = self._clock()
            if next_s < now:
                # Fell behind (scene busy, machine loaded): skip missed frames, no burst.
                next_s = now + self._period_s
            self._stop.wait(next_s - now)

    def _tick(self) -> None:
        try:
            item = self._latest()
            if item is None:
                return
            sample = item[1] if isinstance(item, tuple) else item
            kind, contact_rad = self._object_info()
            if self._scene.update(sample, object_kind=kind, contact_rad=contact_rad):
                self._updates += 1
                self._stamps.append(self._clock())
        except Exception:
            self._errors += 1
            now = self._clock()
            if now - self._last_error_log_s > 5.0:
                self._last_error_log_s = now
                logger.exception("scene update failed (%d so far)", self._errors)
