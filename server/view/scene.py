"""The viser 3D view of the hand: three tendon-driven fingers closing on the grasped object.

``HandScene`` owns a ``viser.ViserServer`` (viser runs its own thread and event loop, started
and stopped by :mod:`server.view.viser_server`). viser's share-URL handlers (a public tunnel
through share.viser.studio) are replaced on the instance by a refusal that logs
(:attr:`HandScene.share_url_refusals` counts them).

Its nodes (:mod:`server.view.nodes`) and readouts (:mod:`server.view.gui`) are created once,
at ``start()``; ``update(sample, ...)`` only moves the nine joint frames, rescales/recolours
the object and sets the readouts, so it is cheap enough to call at 30-60 Hz, from the feeder
thread (:mod:`server.view.feeder`). The geometry is :mod:`server.view.kinematics`.
"""

from __future__ import annotations

import logging
import math
import threading
from collections.abc import Mapping
from types import TracebackType

import viser

from controller.plant import HandModel
from controller.plant.contact import CONTACT_KINDS
from controller.validation import require_positive
from server.view.gui import Readouts
from server.view.kinematics import HandGeometry
from server.view.nodes import SceneNodes
from server.view.viser_server import quiet_rich, start_viser, stop_viser

__all__ = ["HandScene"]

logger = logging.getLogger(__name__)

_DEFAULT_HAND = HandModel()
_DEFAULT_GEOMETRY = HandGeometry()


class HandScene:
    """The viser view of the hand, on its own port.

    Parameters
    ----------
    host : str
        Interface viser binds to (the console: 127.0.0.1, behind :mod:`server.view.gate`).
    port : int or None
        viser's HTTP/websocket port; ``None`` (the default): the first free one of
        :data:`~server.view.viser_server.BROWSER_BLOCKED_PORTS`; 0: any free port (see
        ``port`` after ``start``).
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
        self._full_scale_nmm = require_positive("full_scale_grip_nmm", full_scale_grip_nmm)
        self._host = host
        self._requested_port = port
        self._hand = hand
        self._geometry = geometry
        self._lock = threading.Lock()
        self._server: viser.ViserServer | None = None
        self._nodes: SceneNodes | None = None
        self._readouts: Readouts | None = None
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
            server = start_viser(self._host, self._requested_port)
            # The share URL (a public tunnel to this scene) is never opened: viser's
            # ShareUrlRequest/ShareUrlDisconnect handlers look these up on the instance when
            # a message arrives, so replacing them there disarms the handlers.
            setattr(server, "request_share_url", self._refuse_share_url)  # noqa: B010
            setattr(server, "disconnect_share_url", self._refuse_share_disconnect)  # noqa: B010
            try:
                server.gui.configure_theme(show_share_button=False, show_logo=False)
                server.scene.set_up_direction("+z")
                server.initial_camera.position = (0.2, -0.26, 0.2)
                server.initial_camera.look_at = (0.0, 0.0, 0.05)
                self._nodes = SceneNodes.build(server.scene, self._geometry)
                self._readouts = Readouts.build(server.gui)
            except BaseException:
                with quiet_rich():
                    server.stop()
                raise
            self._server = server
            bound = server.get_port()
        logger.info("viser scene serving http://%s:%d/ (internal)", self._host, bound)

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
            server, self._server = self._server, None
            self._nodes = self._readouts = None
        if server is None:
            return
        stop_viser(server, self._host)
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
        if object_kind not in CONTACT_KINDS:
            raise ValueError(f"object_kind must be one of {CONTACT_KINDS}, got {object_kind!r}")
        theta = float(sample.get("theta_rad", math.nan))
        xi_hat = float(sample.get("xi_hat_nmm", math.nan))
        alpha = float(sample.get("alpha_nmm", math.nan))
        grip = -xi_hat if math.isfinite(xi_hat) else 0.0
        with self._lock:
            server, nodes, readouts = self._server, self._nodes, self._readouts
            if server is None or nodes is None or readouts is None:
                return False
            with server.atomic():
                nodes.pose(
                    self._geometry,
                    theta_rad=theta,
                    grip_nmm=grip,
                    object_kind=object_kind,
                    contact_rad=contact_rad,
                    full_scale_nmm=self._full_scale_nmm,
                )
                readouts.show(
                    grip_nmm=grip,
                    alpha_nmm=alpha,
                    theta_rad=theta,
                    r_mm=self._hand.r_mm,
                    full_scale_nmm=self._full_scale_nmm,
                )
        return True
