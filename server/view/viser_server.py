"""viser's lifecycle for the 3D view: start on a browser-blocked port, refuse share URLs,
stop and free the port.

In the console viser listens **internally**: on 127.0.0.1, on the first free port of the
Fetch standard's "bad ports" (:data:`BROWSER_BLOCKED_PORTS`), which no browser connects to
over http or ws whatever a page's DNS says. Browsers reach the view only through the gate of
:mod:`server.view.gate` (Host, Origin, token, message filter) on the public 3D-view port.
"""

from __future__ import annotations

import contextlib
import errno
import logging
import socket
import threading
from collections.abc import Iterator

import viser

__all__ = [
    "BROWSER_BLOCKED_PORTS",
    "ScenePortInUseError",
    "port_is_free",
    "quiet_rich",
    "start_viser",
    "stop_viser",
]

logger = logging.getLogger(__name__)

BROWSER_BLOCKED_PORTS = (
    1719, 1720, 1723, 2049, 3659, 4045, 4190, 5060, 5061, 6000, 6566,
    6665, 6666, 6667, 6668, 6669, 6679, 6697, 10080,
)  # fmt: skip
"""The unprivileged ports of https://fetch.spec.whatwg.org/#port-blocking: a browser refuses
to fetch or open a websocket to them (Chromium: ``ERR_UNSAFE_PORT``), so no web page can
reach a server listening there, DNS rebinding or not. Only local programs can."""

# rich's global console prints viser's banner and "Server stopped" unconditionally
# (``verbose=False`` only silences per-connection lines); it is muted around those calls.
_rich_lock = threading.Lock()


class ScenePortInUseError(OSError):
    """The viser port is already taken (viser itself would silently move to the next port)."""


@contextlib.contextmanager
def quiet_rich() -> Iterator[None]:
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


def check_port_free(host: str, port: int) -> None:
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


def port_is_free(host: str, port: int) -> bool:
    """Whether ``host:port`` could be bound now (see :func:`check_port_free`)."""
    try:
        check_port_free(host, port)
    except OSError:
        return False
    return True


def start_viser(host: str, port: int | None) -> viser.ViserServer:
    """A running ``viser.ViserServer`` on ``port`` (0: any free one; ``None``: the first
    free one of :data:`BROWSER_BLOCKED_PORTS`).

    Raises
    ------
    ScenePortInUseError
        If the port is taken (with ``port=None``: every browser-blocked port is), an
        ``OSError`` with ``errno.EADDRINUSE``.
    """
    candidates = BROWSER_BLOCKED_PORTS if port is None else (port,)
    for candidate in candidates:
        server = _start_on(host, candidate, last=candidate == candidates[-1])
        if server is not None:
            return server
    raise AssertionError("unreachable: the last candidate raises")  # pragma: no cover


def _start_on(host: str, port: int, *, last: bool) -> viser.ViserServer | None:
    """viser on ``port``, or ``None`` if it is taken and other candidates remain."""
    try:
        check_port_free(host, port)
    except ScenePortInUseError:
        if last:
            raise
        return None
    with quiet_rich():
        server = viser.ViserServer(host=host, port=port, label="myohand", verbose=False)
    bound = server.get_port()
    if port != 0 and bound != port:
        # Lost a race for the port after the probe: viser moved on to the next one
        # (which may not be a blocked port).
        with quiet_rich():
            server.stop()
        if last:
            raise ScenePortInUseError(
                errno.EADDRINUSE, f"viser port {host}:{port} is already in use"
            )
        return None
    return server


def stop_viser(server: viser.ViserServer, host: str) -> None:
    """Stop viser (its ``stop`` joins its loop thread, boundedly) and say so when the port
    is still bound after it (a client stalled mid-download of the page keeps viser's loop
    from closing)."""
    port = server.get_port()
    with quiet_rich():
        server.stop()
    if not port_is_free(host, port):
        logger.warning("viser server thread still running after stop; port may stay bound")
