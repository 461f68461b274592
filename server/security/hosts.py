"""Which ``Host`` and ``Origin`` a request may carry: the defence against DNS rebinding and
cross-site pages.

A web page the operator visits can make its own name resolve to 127.0.0.1 (DNS rebinding):
its requests then reach the console with the attacker's name in ``Host`` and a matching
``Origin``, so neither header may be compared with the other. Both are checked against one
list fixed at start-up instead:

- **Allowed hosts**: the loopback names and addresses (``localhost``, ``127.0.0.1``,
  ``[::1]``), the ``--host`` the server listens on when it is a name or a specific address,
  this machine's host name when it listens on every interface (``0.0.0.0`` / ``::``), and
  whatever ``MYOHAND_ALLOWED_HOSTS`` adds (``name`` or ``name:port``), each with the
  console's ports (the API's and the 3D view's). A request whose ``Host`` is not on the list
  is refused before any handler runs (421 over HTTP, close 1008 on a websocket).
- **Allowed origins**: ``http://`` and ``https://`` with every allowed host and port, plus
  ``MYOHAND_ALLOWED_ORIGINS``. A request without ``Origin`` is not from a browser page;
  one with any other ``Origin`` (including ``null``) is refused.

Pure functions of strings; no I/O after construction.
"""

from __future__ import annotations

import ipaddress
import socket
from collections.abc import Iterable
from dataclasses import dataclass, field
from urllib.parse import urlsplit

LOOPBACK_NAMES = ("localhost", "127.0.0.1", "[::1]")
"""Names and addresses of this machine that every console accepts."""

_WILDCARD = ("0.0.0.0", "::", "[::]", "")


def is_loopback_host(host: str) -> bool:
    """Whether ``host`` (a bind address or a client address) is this machine only."""
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def normalise_host(name: str) -> str:
    """Lower-case ``name`` without a trailing dot; an IPv6 address in brackets."""
    name = name.strip().lower().rstrip(".")
    bare = name.strip("[]")
    try:
        address = ipaddress.ip_address(bare)
    except ValueError:
        return name
    return f"[{address.compressed}]" if address.version == 6 else address.compressed


def split_host_port(value: str) -> tuple[str, int | None]:
    """``("name", port)`` of a ``Host`` header value or an allow-list entry.

    Raises ``ValueError`` for a value that is not ``name``, ``name:port``, ``[v6]`` or
    ``[v6]:port`` with a port in 1..65535.
    """
    value = value.strip()
    if not value or any(c.isspace() for c in value) or "/" in value or "@" in value:
        raise ValueError(f"not a host[:port]: {value!r}")
    if value.startswith("["):
        end = value.find("]")
        if end < 0:
            raise ValueError(f"unclosed IPv6 bracket: {value!r}")
        name, rest = value[: end + 1], value[end + 1 :]
        if rest and not rest.startswith(":"):
            raise ValueError(f"not a host[:port]: {value!r}")
        port_text = rest[1:] if rest else None
    elif value.count(":") > 1:
        name, port_text = f"[{value}]", None  # a bare IPv6 address
    else:
        name, _, port_text_raw = value.partition(":")
        port_text = port_text_raw if ":" in value else None
    port: int | None = None
    if port_text is not None:
        if not port_text.isdigit() or not 1 <= int(port_text) <= 65535:
            raise ValueError(f"bad port in {value!r}")
        port = int(port_text)
    return normalise_host(name), port


@dataclass(frozen=True)
class HostPolicy:
    """The allowed ``Host`` values and browser ``Origin`` s of one console.

    Parameters
    ----------
    hosts : tuple of (str, int or None)
        Allowed ``(name, port)``; ``port`` ``None`` means each of ``ports``.
    ports : tuple of int
        The console's ports (the API's and the 3D view's) that ``hosts`` entries without a
        port stand for.
    extra_origins : tuple of str
        Origins allowed besides those of the hosts (``scheme://host[:port]``); ``"*"``
        allows any (for development only).
    """

    hosts: tuple[tuple[str, int | None], ...]
    ports: tuple[int, ...]
    extra_origins: tuple[str, ...] = ()
    _pairs_cached: frozenset[tuple[str, int]] = field(
        default=frozenset(), init=False, repr=False, compare=False
    )
    _origins_cached: tuple[str, ...] = field(default=(), init=False, repr=False, compare=False)
    _names_cached: frozenset[str] = field(
        default=frozenset(), init=False, repr=False, compare=False
    )

    @classmethod
    def build(
        cls,
        *,
        bind_host: str,
        ports: Iterable[int],
        allowed_hosts: Iterable[str] = (),
        allowed_origins: Iterable[str] = (),
    ) -> HostPolicy:
        """The policy of a console listening on ``bind_host`` at ``ports``.

        Raises ``ValueError`` naming a malformed ``allowed_hosts`` entry.
        """
        entries: list[tuple[str, int | None]] = [(name, None) for name in LOOPBACK_NAMES]
        bind = normalise_host(bind_host)
        if bind in _WILDCARD:
            # Every interface: the names this machine is reached by on the network.
            for name in {socket.gethostname(), socket.getfqdn()}:
                if name:
                    entries.append((normalise_host(name), None))
        else:
            entries.append((bind, None))
        for entry in allowed_hosts:
            try:
                entries.append(split_host_port(entry))
            except ValueError as exc:
                raise ValueError(f"allowed_hosts: {exc}") from None
        usable = tuple(sorted({p for p in ports if p}))
        unique = tuple(dict.fromkeys(entries))
        origins = tuple(o.strip().rstrip("/").lower() for o in allowed_origins if o.strip())
        return cls(hosts=unique, ports=usable, extra_origins=origins)

    def _pairs(self) -> set[tuple[str, int]]:
        pairs: set[tuple[str, int]] = set()
        for name, port in self.hosts:
            for p in (port,) if port is not None else self.ports:
                pairs.add((name, p))
        return pairs

    def host_allowed(self, host_header: str | None) -> bool:
        """Whether a request's ``Host`` names this console (``None``/empty: refused).

        The name decides (DNS rebinding brings a foreign name); a port, when given, must be
        one of the console's (or the entry's own); a ``Host`` without a port is what a
        browser sends through a proxy on the default port.
        """
        if not host_header:
            return False
        try:
            name, port = split_host_port(host_header)
        except ValueError:
            return False
        if port is None:
            return name in self._names_cached
        return (name, port) in self._pairs_cached

    def origin_allowed(self, origin: str | None) -> bool:
        """``None`` (not a browser) or one of :attr:`origins`; ``"null"`` never."""
        if origin is None:
            return True
        origin = origin.strip().rstrip("/").lower()
        if "*" in self.extra_origins and origin != "null":
            return True
        return origin in self.origins

    @property
    def origins(self) -> tuple[str, ...]:
        """Every allowed ``Origin`` (``http``/``https`` × hosts × ports, then the extra ones)."""
        return self._origins_cached

    def origins_for_port(self, port: int) -> tuple[str, ...]:
        """The allowed origins of the console's pages served on ``port``, as
        Content-Security-Policy sources (``frame-src`` / ``frame-ancestors``).

        CSP has no syntax for IPv6 literals (Chromium rejects ``http://[::1]:8080`` as an
        invalid source), so those are left out: a page opened at ``[::1]`` does not embed
        the 3D view; ``localhost`` and ``127.0.0.1`` do.
        """
        out: list[str] = []
        for name, p in sorted(self._pairs_cached):
            if p == port and not name.startswith("["):
                out += [_origin("http", name, p), _origin("https", name, p)]
        return tuple(out)

    def __post_init__(self) -> None:
        pairs = self._pairs()
        object.__setattr__(self, "_pairs_cached", frozenset(pairs))
        object.__setattr__(self, "_names_cached", frozenset(name for name, _ in self.hosts))
        origins: list[str] = []
        for name, port in sorted(pairs):
            origins += [_origin("http", name, port), _origin("https", name, port)]
        origins += [o for o in self.extra_origins if o != "*"]
        object.__setattr__(self, "_origins_cached", tuple(dict.fromkeys(origins)))


def _origin(scheme: str, name: str, port: int) -> str:
    default = 80 if scheme == "http" else 443
    return f"{scheme}://{name}" if port == default else f"{scheme}://{name}:{port}"


def origin_host(origin: str) -> str:
    """The ``host[:port]`` of an ``Origin`` value (for messages)."""
    return urlsplit(origin).netloc
