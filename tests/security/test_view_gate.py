"""The 3D view behind the console's gate (issue 11, item 5), against a running ``myohand serve``.

viser listens on 127.0.0.1 at a browser-blocked port; the public 3D-view port is the gate of
``server.view.gate``. Each test is a real request: rebinding ``Host`` names → 421 / refused
handshake; foreign ``Origin`` → refused; an allowed viewer gets the scene; an oversized
client message closes the socket (1009); a GUI update or a share-URL request from one viewer
never reaches viser (another viewer sees nothing, the share handler never runs) — while the
same messages sent straight to the internal port (what a local program can do) show what the
filter stops; with a token: no session → 401/refused, ticket → cookie → websocket, a reused
ticket → 401. One Chromium test: the embedded view renders through the gate, and a page
cannot open the internal port.
"""

from __future__ import annotations

import contextlib
import json
import socket
import sys
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import msgspec
import pytest
import viser
import zstandard
from websockets.exceptions import ConnectionClosed, InvalidStatus
from websockets.sync.client import ClientConnection, connect

from server.security.tickets import ViewTickets
from tests.viser_wire import camera_message

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "web"))

from web_page_tools import CHROMIUM, CHROMIUM_ARGS

pytestmark = pytest.mark.timeout(180)

SUBPROTOCOL = f"viser-v{viser.__version__}"
GRIP = "grip (N·mm)"
"""The label of the scene's grip readout (a GUI number the feeder rewrites at 40 Hz)."""
EVIL_VALUE = 12345.0


@dataclass(frozen=True)
class Served:
    """A console of ``conftest.py`` with the 3D view's ports."""

    base: str
    api_port: int
    view_port: int
    internal_port: int
    log: Path
    token: str | None

    @property
    def view(self) -> str:
        return f"http://127.0.0.1:{self.view_port}"

    @property
    def origin(self) -> str:
        """The console page's origin (what the embedding page's requests carry)."""
        return f"http://127.0.0.1:{self.api_port}"

    def scene_stats(self) -> dict[str, Any]:
        headers = {"Authorization": f"Bearer {self.token}"} if self.token else {}
        health = httpx.get(f"{self.base}/api/health", headers=headers, timeout=5).json()
        stats: dict[str, Any] = health["scene"]
        return stats


def _served(console: Any) -> Served:
    headers = {"Authorization": f"Bearer {console.token}"} if console.token else {}
    scene = httpx.get(f"{console.base}/api/health", headers=headers, timeout=5).json()["scene"]
    assert scene["running"], scene
    return Served(
        base=console.base,
        api_port=console.port,
        view_port=int(scene["port"]),
        internal_port=int(scene["internal_port"]),
        log=console.log,
        token=console.token,
    )


@pytest.fixture(scope="module")
def served(console: Any) -> Served:
    """The token-less console (``conftest.console``)."""
    return _served(console)


@pytest.fixture(scope="module")
def served_token(console_token: Any) -> Served:
    """The console with a token (``conftest.console_token``)."""
    return _served(console_token)


# -- wire helpers ----------------------------------------------------------------------------


def decode_frame(frame: bytes | str) -> list[dict[str, Any]]:
    """The messages of one server→client frame (lengths, zstd msgpack, binary buffers)."""
    assert isinstance(frame, bytes)
    size = int.from_bytes(frame[:8], "little")
    compressed = int.from_bytes(frame[8:16], "little")
    inner = zstandard.ZstdDecompressor().decompress(frame[16 : 16 + compressed], size)
    messages: list[dict[str, Any]] = msgspec.msgpack.decode(inner)["messages"]
    return messages


@contextmanager
def viewer(
    port: int, *, origin: str | None, cookie: str | None = None, hello: bool = True
) -> Iterator[ClientConnection]:
    """A websocket to ``127.0.0.1:port`` as viser's client opens it (subprotocol, Origin)."""
    headers = {"Cookie": cookie} if cookie else None
    ws = connect(
        f"ws://127.0.0.1:{port}/",
        subprotocols=[SUBPROTOCOL],  # type: ignore[list-item]
        origin=origin,  # type: ignore[arg-type]
        additional_headers=headers,
        compression=None,
        max_size=None,
        # Unbounded: a test that does not read the scene's 40 Hz updates for a while would
        # otherwise stop reading at 16 queued frames, and its ping's pong (and the close
        # handshake) would wait behind them until their timeouts.
        max_queue=None,
        open_timeout=10,
    )
    with ws:
        if hello:
            ws.send(camera_message())
        yield ws


def receive_messages(ws: ClientConnection, seconds: float) -> list[dict[str, Any]]:
    """Every message received within ``seconds``."""
    out: list[dict[str, Any]] = []
    deadline = time.monotonic() + seconds
    while (left := deadline - time.monotonic()) > 0:
        try:
            out += decode_frame(ws.recv(timeout=left))
        except TimeoutError:
            break
    return out


def receive_until(
    ws: ClientConnection, done: Callable[[list[dict[str, Any]]], bool], timeout_s: float = 10.0
) -> list[dict[str, Any]]:
    """Every message received until ``done(messages)`` holds, or ``timeout_s`` has passed
    (the caller asserts what it needs; this only stops waiting once it is there)."""
    out: list[dict[str, Any]] = []
    deadline = time.monotonic() + timeout_s
    while not done(out) and (left := deadline - time.monotonic()) > 0:
        try:
            out += decode_frame(ws.recv(timeout=left))
        except TimeoutError:
            break
    return out


def has_readout(label: str, uuid: str | None = None) -> Callable[[list[dict[str, Any]]], bool]:
    """``done`` for :func:`receive_until`: the scene replay has reached the readout ``label``
    (or, with ``uuid``, the GUI number of that id)."""

    def done(messages: list[dict[str, Any]]) -> bool:
        if uuid is not None:
            return any(m["type"] == "GuiNumberMessage" and m["uuid"] == uuid for m in messages)
        return label in gui_numbers(messages)

    return done


def handshake_status(
    port: int, host: str, origin: str | None = None, cookie: str | None = None
) -> int:
    """The HTTP status of a websocket handshake with exactly these headers (101 = accepted)."""
    lines = [
        "GET / HTTP/1.1",
        f"Host: {host}",
        "Upgrade: websocket",
        "Connection: Upgrade",
        "Sec-WebSocket-Key: dGhlIHNhbXBsZSBub25jZQ==",
        "Sec-WebSocket-Version: 13",
        f"Sec-WebSocket-Protocol: {SUBPROTOCOL}",
    ]
    if origin is not None:
        lines.append(f"Origin: {origin}")
    if cookie is not None:
        lines.append(f"Cookie: {cookie}")
    with socket.create_connection(("127.0.0.1", port), timeout=10) as sock:
        sock.sendall(("\r\n".join(lines) + "\r\n\r\n").encode())
        status_line = sock.makefile("rb").readline().decode()
    return int(status_line.split()[1])


def rebinding_hosts(s: Served) -> list[str]:
    """``Host`` values a DNS-rebinding page would send (its own names, any port)."""
    return [
        f"evil.example:{s.view_port}",
        "evil.example",
        f"127.0.0.1.nip.io:{s.view_port}",
        f"localhost.evil.example:{s.view_port}",
        f"attacker.test:{s.api_port}",
        "127.0.0.1:1",
        "",
    ]


def gui_numbers(messages: list[dict[str, Any]]) -> dict[str, str]:
    """Label → uuid of the GUI number readouts in a scene replay."""
    return {m["props"]["label"]: m["uuid"] for m in messages if m["type"] == "GuiNumberMessage"}


def attack_messages(uuid: str) -> list[bytes]:
    """GUI updates overwriting and re-enabling a readout, and the share-URL requests."""
    return [
        msgspec.msgpack.encode(
            {
                "type": "GuiUpdateMessage",
                "uuid": uuid,
                "updates": {"value": EVIL_VALUE},
            }
        ),
        msgspec.msgpack.encode(
            {"type": "GuiUpdateMessage", "uuid": uuid, "updates": {"disabled": False}}
        ),
        msgspec.msgpack.encode({"type": "ShareUrlRequest"}),
        msgspec.msgpack.encode({"type": "ShareUrlDisconnect"}),
    ]


def attack(
    attacker: ClientConnection, bystander: ClientConnection, uuid: str, until_seen: bool = False
) -> list[Any]:
    """Send :func:`attack_messages` 40 times, 50 ms apart (the feeder rewrites the readout at
    40 Hz and viser coalesces updates, so a single one may never be broadcast); return what
    the bystander received meanwhile. ``until_seen``: stop once the bystander saw the evil
    value (a test that expects it to get through needs no more rounds)."""
    seen: list[dict[str, Any]] = []
    for _ in range(40):
        for raw in attack_messages(uuid):
            attacker.send(raw)
        seen += receive_messages(bystander, 0.05)
        if until_seen and saw_evil(seen, uuid):
            break
    return seen


def saw_evil(messages: list[dict[str, Any]], uuid: str) -> bool:
    return any(
        m["type"] == "GuiUpdateMessage"
        and m.get("uuid") == uuid
        and (m.get("updates", {}).get("value") == EVIL_VALUE)
        for m in messages
    )


# -- the ticket store -------------------------------------------------------------------------


class FakeClock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def test_a_ticket_is_single_use_and_expires() -> None:
    clock = FakeClock()
    tickets = ViewTickets(ticket_ttl_s=30.0, session_ttl_s=100.0, clock=clock)
    t1, t2 = tickets.issue(), tickets.issue()
    assert t1 != t2 and len(t1) >= 40
    session = tickets.redeem(t1)
    assert session is not None and session not in (t1, t2)
    assert tickets.redeem(t1) is None  # spent
    clock.t += 30.0
    assert tickets.redeem(t2) is None  # expired
    assert tickets.redeem("") is None and tickets.redeem(None) is None
    assert tickets.redeem("x" * 10_000) is None
    # Sessions slide: each use extends them by session_ttl_s.
    clock.t += 50.0
    assert tickets.session_ok(session)
    clock.t += 50.0
    assert tickets.session_ok(session)
    clock.t += 101.0
    assert not tickets.session_ok(session)
    assert not tickets.session_ok(None) and not tickets.session_ok("forged")


def test_the_ticket_store_is_bounded() -> None:
    tickets = ViewTickets(max_tickets=4, max_sessions=3, clock=FakeClock())
    issued = [tickets.issue() for _ in range(10)]
    assert tickets.stats()["tickets"] == 4
    assert tickets.redeem(issued[0]) is None  # the oldest were dropped
    sessions = [tickets.redeem(t) for t in issued[-4:]]
    assert all(sessions) and tickets.stats() == {"tickets": 0, "sessions": 3}
    assert not tickets.session_ok(sessions[0])
    assert all(tickets.session_ok(x) for x in sessions[1:])
    tickets.end_all()
    assert tickets.stats() == {"tickets": 0, "sessions": 0}


# -- HTTP ------------------------------------------------------------------------------------


def test_the_page_is_served_with_the_gates_headers(served: Served) -> None:
    r = httpx.get(f"{served.view}/", timeout=10)
    assert r.status_code == 200
    assert "<title>Viser</title>" in r.text
    csp = r.headers["content-security-policy"]
    assert csp.startswith("frame-ancestors ")
    assert served.origin in csp.split()
    assert f"http://127.0.0.1:{served.view_port}" not in csp.split()  # only the console page
    assert r.headers["x-content-type-options"] == "nosniff"
    assert r.headers["referrer-policy"] == "no-referrer"
    assert httpx.head(f"{served.view}/", timeout=10).status_code == 200
    refused = httpx.post(f"{served.view}/", content=b"x", timeout=10)
    assert refused.status_code == 405
    assert refused.headers["x-content-type-options"] == "nosniff"


def raw_get_status(port: int, header_lines: list[str]) -> int:
    """The status of ``GET /`` sent with exactly these header lines (httpx refuses two Hosts)."""
    request = "\r\n".join(["GET / HTTP/1.1", *header_lines, "Connection: close"]) + "\r\n\r\n"
    with socket.create_connection(("127.0.0.1", port), timeout=10) as sock:
        sock.sendall(request.encode())
        return int(sock.recv(4096).split(b"\r\n", 1)[0].split()[1])


def test_missing_files_and_two_host_headers_get_plain_answers(served: Served) -> None:
    # A page anywhere may load <img src=http://127.0.0.1:VPORT/x.png> (no Origin is sent):
    # a plain 404, never a traceback in the log.
    for i in range(20):
        r = httpx.get(f"{served.view}/nope-{i}.png", timeout=10)
        assert r.status_code == 404
    assert "Traceback" not in served.log.read_text(errors="replace")
    # Two Host headers name no console (the API's gate reads them the same way).
    here = f"127.0.0.1:{served.view_port}"
    for hosts in ((here, "evil.example"), ("evil.example", here)):
        status = raw_get_status(served.view_port, [f"Host: {h}" for h in hosts])
        assert status == 421, hosts


def test_rebinding_host_names_get_421(served: Served) -> None:
    for host in rebinding_hosts(served):
        r = httpx.get(f"{served.view}/", headers={"Host": host}, timeout=10)
        assert r.status_code == 421, (host, r.status_code)
        assert "Viser" not in r.text
    for host in (f"localhost:{served.view_port}", f"[::1]:{served.view_port}"):
        assert httpx.get(f"{served.view}/", headers={"Host": host}, timeout=10).status_code == 200


def test_rebinding_host_names_cannot_open_the_websocket(served: Served) -> None:
    for host in rebinding_hosts(served):
        origin = f"http://{host}" if host else None
        assert handshake_status(served.view_port, host, origin) == 403, host
        assert handshake_status(served.view_port, host) == 403, host
    assert handshake_status(served.view_port, f"127.0.0.1:{served.view_port}") == 101


def test_a_foreign_origin_is_refused(served: Served) -> None:
    host = f"127.0.0.1:{served.view_port}"
    for origin in (
        "http://evil.example",
        f"http://evil.example:{served.view_port}",
        "null",
        "http://127.0.0.1:1",
        f"https://127.0.0.1.nip.io:{served.api_port}",
    ):
        assert handshake_status(served.view_port, host, origin) == 403, origin
        with pytest.raises(InvalidStatus):
            with viewer(served.view_port, origin=origin):
                pass
        r = httpx.get(f"{served.view}/", headers={"Origin": origin}, timeout=10)
        assert r.status_code == 403, origin


# -- websocket -------------------------------------------------------------------------------


def test_an_allowed_viewer_gets_the_scene(served: Served) -> None:
    before = served.scene_stats()["gate"]["forwarded"]
    with viewer(served.view_port, origin=served.origin) as ws:
        assert ws.subprotocol == SUBPROTOCOL
        wanted = {"FrameMessage", "BoxMessage", "IcosphereMessage", "GuiNumberMessage"}
        messages = receive_until(
            ws,
            lambda ms: (
                wanted <= {m["type"] for m in ms}
                and set(gui_numbers(ms)) >= {"grip (N·mm)", "angle (rad)"}
            ),
        )
        types = {m["type"] for m in messages}
        # The scene's replay: the hand's frames, boxes, the object and the readouts.
        assert wanted <= types
        assert set(gui_numbers(messages)) >= {"grip (N·mm)", "angle (rad)"}
        deadline = time.monotonic() + 10
        while served.scene_stats()["clients"] < 1:  # viser counts a client after its camera
            assert time.monotonic() < deadline, served.scene_stats()
            time.sleep(0.1)
        assert served.scene_stats()["gate"]["forwarded"] >= before + 1
    # The page's own origin (the viser page opens its socket from the view's port) works too.
    with viewer(served.view_port, origin=served.view) as ws:
        assert receive_until(ws, bool)


def test_an_oversized_client_message_closes_the_socket_with_1009(served: Served) -> None:
    with viewer(served.view_port, origin=served.origin) as ws:
        receive_until(ws, has_readout(GRIP))  # the replay is through
        ws.send(b"\x81" + b"x" * (64 * 1024 + 1))
        with pytest.raises(ConnectionClosed) as info:
            while True:
                ws.recv(timeout=10)
        assert info.value.rcvd is not None and info.value.rcvd.code == 1009
    # Just under the cap is only dropped (not a viser message), and the socket stays open.
    with viewer(served.view_port, origin=served.origin) as ws:
        ws.send(b"\x81" + b"x" * (60 * 1024))
        ws.send(camera_message())
        assert ws.ping().wait(5)


def test_gui_updates_and_share_requests_do_not_reach_viser(served: Served) -> None:
    with (
        viewer(served.view_port, origin=served.origin) as attacker,
        viewer(served.view_port, origin=served.origin) as bystander,
    ):
        uuid = gui_numbers(receive_until(attacker, has_readout(GRIP)))[GRIP]
        receive_until(bystander, has_readout(GRIP, uuid))  # its replay
        seen = attack(attacker, bystander, uuid)
        attacker.send(msgspec.msgpack.encode({"type": "FileTransferStartUpload"}))
        attacker.send(b"\xc1 not msgpack")
        assert attacker.ping().wait(5)  # the gate has read everything before the pong
        assert not saw_evil(seen + receive_messages(bystander, 1.0), uuid)
        dropped = served.scene_stats()["gate"]["dropped_types"]
        for kind in ("GuiUpdateMessage", "ShareUrlRequest", "ShareUrlDisconnect", "malformed"):
            assert dropped.get(kind, 0) >= 1, dropped
    # A late viewer's replay has the readout as the server set it (viser's state unchanged).
    with viewer(served.view_port, origin=served.origin) as late:
        replay = receive_until(late, has_readout(GRIP, uuid))
        number = next(m for m in replay if m["type"] == "GuiNumberMessage" and m["uuid"] == uuid)
        assert number["value"] != EVIL_VALUE and number["props"]["disabled"] is True
    log = served.log.read_text()
    assert "share URL" not in log and "Share URL" not in log


def test_a_camera_flood_is_thinned_to_the_rate_limit(served: Served) -> None:
    before = served.scene_stats()["gate"]
    with viewer(served.view_port, origin=served.origin) as ws:
        started = time.monotonic()
        for _ in range(2000):
            ws.send(camera_message())
        assert ws.ping().wait(10)
        elapsed = time.monotonic() - started
    after = served.scene_stats()["gate"]
    forwarded = after["forwarded"] - before["forwarded"]
    # A burst of 2 × 120 plus 120 per second passes; the rest is dropped, not queued.
    assert forwarded <= 241 + 120 * (elapsed + 1.0), (forwarded, elapsed)
    assert after["dropped_types"].get("rate", 0) - before["dropped_types"].get("rate", 0) > 0


def test_viewers_beyond_the_cap_are_closed_with_1013(served: Served) -> None:
    deadline = time.monotonic() + 10
    while served.scene_stats()["gate"]["viewers"] > 0:  # earlier tests' sockets wound down
        assert time.monotonic() < deadline
        time.sleep(0.1)
    with contextlib.ExitStack() as stack:
        for _ in range(16):
            stack.enter_context(viewer(served.view_port, origin=served.origin, hello=False))
        with viewer(served.view_port, origin=served.origin, hello=False) as extra:
            with pytest.raises(ConnectionClosed) as info:
                while True:
                    extra.recv(timeout=10)
            assert info.value.rcvd is not None and info.value.rcvd.code == 1013
    assert served.scene_stats()["gate"]["refused_full"] >= 1


def test_the_same_messages_straight_to_the_internal_port_show_what_the_gate_stops(
    served: Served,
) -> None:
    """A local program can reach viser's internal port (the documented "local program"
    adversary): there the GUI update does reach other viewers — the gate's filter is what
    stops it — while the share-URL request still meets the refusal in ``server.view.scene``."""
    assert served.internal_port in (1719, 1720, 1723, 2049, 3659, 4045, 4190, 5060, 5061, 6000)
    with (
        viewer(served.internal_port, origin=None) as local,
        viewer(served.view_port, origin=served.origin) as bystander,
    ):
        uuid = gui_numbers(receive_until(local, has_readout(GRIP)))[GRIP]
        receive_until(bystander, has_readout(GRIP, uuid))
        assert saw_evil(attack(local, bystander, uuid, until_seen=True), uuid)
    deadline = time.monotonic() + 10
    while "refused a request to open a public share URL" not in served.log.read_text():
        assert time.monotonic() < deadline, served.log.read_text()[-2000:]
        time.sleep(0.1)
    assert "Share URL requested" not in served.log.read_text()


# -- with a token ----------------------------------------------------------------------------


def ticket(s: Served, token: str | None = "") -> httpx.Response:
    """``GET /api/scene/ticket`` with ``token`` (default: the console's; ``None``: none)."""
    token = s.token if token == "" else token
    headers = {"Authorization": f"Bearer {token}"} if token else {}
    return httpx.get(f"{s.base}/api/scene/ticket", headers=headers, timeout=10)


def test_with_a_token_the_view_needs_a_session(served_token: Served) -> None:
    s = served_token
    assert s.scene_stats()["token_required"] is True
    r = httpx.get(f"{s.view}/", timeout=10)
    assert r.status_code == 401 and "Viser" not in r.text
    assert handshake_status(s.view_port, f"127.0.0.1:{s.view_port}", s.view) == 403
    assert (
        handshake_status(s.view_port, f"127.0.0.1:{s.view_port}", s.view, "myohand_view=x") == 403
    )
    bogus = httpx.get(f"{s.view}/", headers={"Cookie": "myohand_view=forged"}, timeout=10)
    assert bogus.status_code == 401
    # The token itself is no session either (and never belongs in a URL).
    assert httpx.get(f"{s.view}/?token={s.token}", timeout=10).status_code == 401


def test_a_ticket_needs_the_token(served_token: Served) -> None:
    assert ticket(served_token, None).status_code == 401
    assert ticket(served_token, "wrong").status_code == 401
    r = ticket(served_token)
    assert r.status_code == 200
    body = r.json()
    assert set(body) == {"ticket", "expires_s"} and 0 < body["expires_s"] <= 60
    assert len(body["ticket"]) >= 32
    assert "no-store" in r.headers.get("cache-control", "")


def test_a_ticket_becomes_a_cookie_once_and_the_cookie_opens_the_view(
    served_token: Served,
) -> None:
    s = served_token
    value = ticket(s).json()["ticket"]
    redeemed = httpx.get(f"{s.view}/?ticket={value}", timeout=10)
    assert redeemed.status_code == 303 and redeemed.headers["location"] == "/"
    set_cookie = redeemed.headers["set-cookie"]
    attributes = {a.strip().lower() for a in set_cookie.split(";")}
    assert {"httponly", "samesite=strict", "path=/"} <= attributes
    cookie = set_cookie.split(";", 1)[0]
    assert value not in cookie and str(s.token) not in cookie
    # The cookie opens the page and the websocket, which gets the scene.
    page = httpx.get(f"{s.view}/", headers={"Cookie": cookie}, timeout=10)
    assert page.status_code == 200 and "<title>Viser</title>" in page.text
    with viewer(s.view_port, origin=s.view, cookie=cookie) as ws:
        frames = receive_until(ws, lambda ms: any(m["type"] == "FrameMessage" for m in ms))
        assert "FrameMessage" in {m["type"] for m in frames}
    # The ticket was single use; the host and origin checks still apply with a cookie.
    assert httpx.get(f"{s.view}/?ticket={value}", timeout=10).status_code == 401
    assert handshake_status(s.view_port, "evil.example", "http://evil.example", cookie) == 403
    with_evil_origin = httpx.get(
        f"{s.view}/", headers={"Cookie": cookie, "Origin": "http://evil.example"}, timeout=10
    )
    assert with_evil_origin.status_code == 403
    log = s.log.read_text()
    assert value not in log and str(s.token) not in log


# -- Chromium --------------------------------------------------------------------------------


@pytest.mark.browser
@pytest.mark.timeout(400)  # software WebGL on a shared 2-core machine
def test_the_embedded_view_renders_and_a_page_cannot_reach_the_internal_port(
    served_token: Served,
) -> None:
    from playwright.sync_api import sync_playwright

    s = served_token
    if not Path(CHROMIUM).exists():
        pytest.fail(f"Chromium not found at {CHROMIUM} (set MYOHAND_CHROMIUM or `make chromium`)")
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            page = browser.new_page()
            console: list[str] = []
            page.on("console", lambda m: console.append(m.text))
            # The page keeps the token in sessionStorage (api.js); set it before its scripts.
            page.add_init_script(f"sessionStorage.setItem('myohand.token', {json.dumps(s.token)});")
            clients_before = s.scene_stats()["clients"]
            page.goto(s.base + "/")
            frame = page.locator("#viser-frame")
            frame.scroll_into_view_if_needed()
            page.wait_for_function(
                "() => (document.querySelector('#viser-frame').src || '').includes('?ticket=')",
                timeout=30_000,
            )
            page.frame_locator("#viser-frame").locator("canvas").first.wait_for(timeout=60_000)
            # viser counts the frame as a client once its camera message passed the gate.
            deadline = time.monotonic() + 60
            while s.scene_stats()["clients"] <= clients_before:
                assert time.monotonic() < deadline, s.scene_stats()
                time.sleep(0.2)
            view_frame = next(f for f in page.frames if f.url.startswith(s.view))
            assert "ticket" not in view_frame.url  # redirected to "/"; the ticket is spent
            page.close()  # its software-rendered WebGL would slow what follows
            # A page served from this machine (as a rebinding page is) cannot open the
            # internal port, though viser listens there: the browser refuses the port itself
            # (ERR_UNSAFE_PORT). Tried from a plain page of the view's origin (the gate's 401
            # page: loopback, no connect-src; the console page's CSP would refuse it anyway).
            probe = browser.new_page()
            probe.on("console", lambda m: console.append(m.text))
            assert probe.goto(f"{s.view}/probe") is not None
            view_frame = probe.main_frame
            outcome = view_frame.evaluate(
                """([port, protocol]) => new Promise((resolve) => {
                    let ws;
                    try { ws = new WebSocket(`ws://127.0.0.1:${port}/`, [protocol]); }
                    catch (e) { resolve('threw ' + e.name); return; }
                    ws.onopen = () => resolve('open');
                    ws.onerror = () => resolve('error');
                    setTimeout(() => resolve('timeout'), 10000);
                })""",
                [s.internal_port, SUBPROTOCOL],
            )
            assert outcome in ("error", "threw SecurityError"), outcome
            fetched = view_frame.evaluate(
                """(port) => fetch(`http://127.0.0.1:${port}/`, {mode: 'no-cors'})
                    .then(() => 'fetched', (e) => 'failed ' + e.name)""",
                s.internal_port,
            )
            assert fetched.startswith("failed"), fetched
            deadline = time.monotonic() + 5
            while sum("ERR_UNSAFE_PORT" in m for m in console) < 2:
                assert time.monotonic() < deadline, console
                time.sleep(0.1)
        finally:
            browser.close()
