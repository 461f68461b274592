"""Attacks on the console's port of a running ``myohand serve``, as a web page the operator
visits, a peer, or a script would make them (docs/SECURITY.md lists each with its defence).

Every request here is a real one over loopback: DNS rebinding is a request with a foreign
``Host`` (and a matching ``Origin``), a cross-site websocket one with a foreign ``Origin``.
"""

from __future__ import annotations

import base64
import json
import os
import socket
import threading
import time
from collections.abc import Iterator
from typing import Any

import httpx
import pytest
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import ClientConnection, connect

from server.security import token_subprotocol
from tests.security.conftest import HANDOVER_TIMEOUT_S, TOKEN, Console

REBOUND_NAMES = ["evil.example", "127.0.0.1.nip.io", "attacker.localhost.evil", "localhost.evil"]


def _handshake(port: int, host: str, origin: str | None = None, **headers: str) -> int:
    """The HTTP status of a websocket handshake with exactly these headers (101 = accepted)."""
    key = base64.b64encode(os.urandom(16)).decode()
    lines = [
        "GET /ws/telemetry HTTP/1.1",
        f"Host: {host}",
        "Upgrade: websocket",
        "Connection: Upgrade",
        f"Sec-WebSocket-Key: {key}",
        "Sec-WebSocket-Version: 13",
        *([f"Origin: {origin}"] if origin else []),
        *(f"{k.replace('_', '-')}: {v}" for k, v in headers.items()),
    ]
    with socket.create_connection(("127.0.0.1", port), timeout=5) as sock:
        sock.sendall(("\r\n".join(lines) + "\r\n\r\n").encode())
        status = sock.recv(4096).split(b"\r\n", 1)[0]
    return int(status.split()[1])


def _recv_json(ws: ClientConnection, kind: str, timeout_s: float = 5.0) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        frame = json.loads(ws.recv(timeout=max(0.01, deadline - time.monotonic())))
        if frame.get("type") == kind:
            return dict(frame)
    raise AssertionError(f"no {kind} frame within {timeout_s} s")


@pytest.fixture
def released(console: Console) -> Iterator[Console]:
    """The console with no lease held and the hand reset after the test."""
    yield console
    state = httpx.get(console.base + "/api/operator").json()
    deadline = time.monotonic() + 20
    while state["held"] and time.monotonic() < deadline:  # leases of the test expire
        time.sleep(0.25)
        state = httpx.get(console.base + "/api/operator").json()
    httpx.post(console.base + "/api/reset")


@pytest.fixture
def token_console(console_token: Console) -> Console:
    """``console_token`` with no lease held: the console is shared with test_view_gate, whose
    page may have taken the lease; the administrator's override frees it at once."""
    c = console_token
    auth = {"Authorization": f"Bearer {TOKEN}"}
    if httpx.get(c.base + "/api/operator", headers=auth).json()["held"]:
        took = httpx.post(
            c.base + "/api/operator/takeover", json={"client_id": "cleanup"}, headers=auth
        )
        assert took.status_code == 200, took.text
        mine = {"X-Myohand-Lease": took.json()["lease_id"], **auth}
        assert httpx.delete(c.base + "/api/operator/lease", headers=mine).status_code in (200, 204)
    assert not httpx.get(c.base + "/api/operator", headers=auth).json()["held"]
    return c


# ---------------------------------------------------------------------------- DNS rebinding
@pytest.mark.parametrize("name", REBOUND_NAMES)
def test_dns_rebinding_reaches_no_route(console: Console, name: str) -> None:
    for port in (console.port, 80, 8000):
        evil = {"Host": f"{name}:{port}", "Origin": f"http://{name}:{port}"}
        for method, path, body in (
            ("GET", "/api/state", None),
            ("GET", "/api/trials", None),
            ("PUT", "/api/emg", {"level": 1.0}),
            ("POST", "/api/reset", None),
            ("PUT", "/api/controller", {"epsilon": 0.004, "rho": 0.015}),
            ("POST", "/api/operator/takeover", {"client_id": "evil"}),
            ("GET", "/api/studies", None),
            ("POST", "/api/studies", {"grid": {"epsilon": [0.004]}, "duration_s": 1.0}),
            ("GET", "/", None),
        ):
            r = httpx.request(method, console.base + path, json=body, headers=evil)
            assert r.status_code == 421, (name, port, method, path, r.status_code)
        assert _handshake(console.port, f"{name}:{port}", f"http://{name}:{port}") == 421
    emg = httpx.get(console.base + "/api/state").json()["sample"]["emg"]
    assert emg == 0.0  # the rebinding PUTs moved nothing


def test_the_consoles_own_names_pass(console: Console) -> None:
    for host in (f"127.0.0.1:{console.port}", f"localhost:{console.port}"):
        assert httpx.get(console.base + "/api/health", headers={"Host": host}).status_code == 200
        assert _handshake(console.port, host) == 101


# ---------------------------------------------------------------------------- cross-site pages
def test_cross_origin_websocket_and_requests_are_refused(console: Console) -> None:
    host = f"127.0.0.1:{console.port}"
    for origin in ("http://evil.example", "http://127.0.0.1:3000", "null", "http://localhost"):
        assert _handshake(console.port, host, origin) == 403, origin
        r = httpx.put(console.base + "/api/emg", json={"level": 1.0}, headers={"Origin": origin})
        assert r.status_code == 403 and r.json()["code"] == "origin"
        r = httpx.get(console.base + "/api/state", headers={"Origin": origin})
        assert r.status_code == 403
        r = httpx.post(console.base + "/api/studies", json={}, headers={"Origin": origin})
        assert r.status_code == 403 and r.json()["code"] == "origin"
    assert _handshake(console.port, host, f"http://127.0.0.1:{console.port}") == 101


def test_a_page_of_the_console_must_take_the_lease(released: Console) -> None:
    c = released
    origin = f"http://127.0.0.1:{c.port}"
    with connect(c.ws, origin=origin, open_timeout=10) as ws:  # type: ignore[arg-type]
        ws.send(json.dumps({"type": "emg", "level": 1.0}))
        error = _recv_json(ws, "error")
        assert "observers cannot change state" in error["message"]
        page = {"Origin": origin}
        assert httpx.post(c.base + "/api/reset", headers=page).status_code == 403
        grant = httpx.post(
            c.base + "/api/operator/lease", json={"client_id": "page-t"}, headers=page
        )
        lease = grant.json()["lease_id"]
        ws.send(json.dumps({"type": "lease", "lease_id": lease}))
        ws.send(json.dumps({"type": "emg", "level": 0.4}))
        deadline = time.monotonic() + 5
        level = None
        while time.monotonic() < deadline and level != 0.4:
            level = httpx.get(c.base + "/api/state").json()["sample"]["emg"]
        assert level == 0.4
        ws.send(json.dumps({"type": "emg", "level": 0.0}))
        httpx.delete(c.base + "/api/operator/lease", headers={**page, "X-Myohand-Lease": lease})


def test_framing_and_sniffing_headers(console: Console) -> None:
    r = httpx.get(console.base + "/")
    assert r.status_code == 200
    csp = r.headers["content-security-policy"]
    assert "frame-ancestors 'self'" in csp and "script-src 'self'" in csp
    assert f"http://127.0.0.1:{console.viser_port}" in csp  # the embedded 3D view
    assert r.headers["x-frame-options"] == "SAMEORIGIN"
    assert r.headers["x-content-type-options"] == "nosniff"
    assert r.headers["referrer-policy"] == "no-referrer"
    assert httpx.get(console.base + "/api/state").headers["x-frame-options"] == "SAMEORIGIN"


# ---------------------------------------------------------------------------- the lease
def test_a_live_lease_cannot_be_stolen(released: Console) -> None:
    c = released
    holder = httpx.post(c.base + "/api/operator/lease", json={"client_id": "alice"}).json()
    lease = holder["lease_id"]
    me = {"X-Myohand-Lease": lease}
    try:
        # Another script on this machine, with the holder's public client id.
        assert httpx.put(c.base + "/api/emg", json={"level": 1.0}).status_code == 409
        stolen = httpx.post(c.base + "/api/operator/lease", json={"client_id": "alice"})
        assert stolen.status_code == 409 and lease not in stolen.text
        took = httpx.post(c.base + "/api/operator/takeover", json={"client_id": "mallory"})
        assert took.status_code == 403  # no administrator without a token
        assert httpx.post(c.base + "/api/reset").status_code == 409  # reset needs the lease
        assert httpx.post(c.base + "/api/estop").status_code == 200  # e-stop is everyone's
        assert httpx.get(c.base + "/api/state").json()["safety"]["tripped"]
        assert httpx.post(c.base + "/api/reset", headers=me).status_code == 200
        assert httpx.get(c.base + "/api/operator").json()["client_id"] == "alice"
    finally:
        httpx.delete(c.base + "/api/operator/lease", headers=me)


def test_handover_needs_the_holders_yes(released: Console) -> None:
    c = released
    lease = httpx.post(c.base + "/api/operator/lease", json={"client_id": "alice"}).json()[
        "lease_id"
    ]
    with connect(c.ws, open_timeout=10) as ws:
        # No answer: refused after the timeout, the lease stays.
        t0 = time.monotonic()
        r = httpx.post(c.base + "/api/operator/handover", json={"client_id": "bob"}, timeout=30)
        waited = time.monotonic() - t0
        assert r.status_code == 409 and "did not answer" in r.json()["detail"]
        assert 0.5 < waited < 15
        assert httpx.get(c.base + "/api/operator").json()["client_id"] == "alice"
        while _recv_json(ws, "event").get("change") != "handover_expired":
            pass  # the first request's events
        # Unanswered: this address waits before asking again.
        again = httpx.post(c.base + "/api/operator/handover", json={"client_id": "bob"})
        assert again.status_code == 429 and "ask again" in again.json()["detail"]
        time.sleep(HANDOVER_TIMEOUT_S + 0.2)
        # The holder (seeing the request on its socket) accepts.
        replies: list[httpx.Response] = []
        asker = threading.Thread(
            target=lambda: replies.append(
                httpx.post(c.base + "/api/operator/handover", json={"client_id": "bob"}, timeout=30)
            )
        )
        asker.start()
        deadline = time.monotonic() + 10
        request: dict[str, Any] = {}
        while time.monotonic() < deadline:
            frame = _recv_json(ws, "event")
            if frame.get("change") == "handover_request":
                request = frame
                break
        assert request["requester"] == "bob" and request["peer"] == "127.0.0.1"
        answer = httpx.post(
            c.base + f"/api/operator/handover/{request['request_id']}",
            json={"accept": True},
            headers={"X-Myohand-Lease": lease},
        )
        assert answer.status_code == 204
        asker.join(20)
        assert replies and replies[0].status_code == 200
        bob = replies[0].json()["lease_id"]
    assert httpx.get(c.base + "/api/operator").json()["client_id"] == "bob"
    assert httpx.post(c.base + "/api/reset", headers={"X-Myohand-Lease": lease}).status_code == 409
    httpx.delete(c.base + "/api/operator/lease", headers={"X-Myohand-Lease": bob})


# ---------------------------------------------------------------------------- bounds
def test_deep_json_oversize_and_header_floods(console: Console) -> None:
    b = console.base
    log_start = len(console.log_text())  # the console is shared: this test's lines only
    deep = "[" * 2000 + "]" * 2000
    r = httpx.post(b + "/api/trials", content=deep, headers={"Content-Type": "application/json"})
    assert r.status_code == 400 and r.json()["code"] == "too_deep"
    r = httpx.put(b + "/api/emg", content=deep, headers={"Content-Type": "application/json"})
    assert r.status_code == 400
    big = httpx.put(b + "/api/emg", json={"level": 0.1, "pad": "x" * 70000})
    assert big.status_code == 413
    flood = {f"X-Pad-{i}": "v" * 100 for i in range(90)}
    assert httpx.get(b + "/api/state", headers=flood).status_code == 431
    with connect(console.ws, open_timeout=10) as ws:
        ws.send("[" * 1500 + "]" * 1500)  # under the 4 KiB message cap
        assert "nested deeper" in _recv_json(ws, "error")["message"]
        ws.send(json.dumps({"type": "subscribe", "decimate": 10}))
        # The socket is still usable: the subscription takes effect (a frame published
        # before it was applied may still be on its way).
        frames = [_recv_json(ws, "samples") for _ in range(3)]
        assert frames[-1]["decimate"] == 10, [f["decimate"] for f in frames]
    assert "Traceback" not in console.log_text()[log_start:]


def test_websocket_connections_are_capped(console: Console) -> None:
    opened: list[ClientConnection] = []
    codes: list[int] = []
    try:
        for _ in range(20):  # the cap per peer is 16; 20 tries at most
            ws = connect(console.ws, open_timeout=10)
            opened.append(ws)
            try:
                ws.recv(timeout=2.0)
            except ConnectionClosed as exc:
                codes.append(exc.rcvd.code if exc.rcvd else 0)
                break
            except TimeoutError:
                pass
    finally:
        for ws in opened:
            ws.close()
    assert codes == [1013]
    assert len(opened) == 17
    with connect(console.ws, open_timeout=10) as ws:  # slots come back when sockets close
        assert _recv_json(ws, "status")


def test_rate_limit_cannot_be_escaped_with_new_identities(released: Console) -> None:
    b = released.base
    codes = []
    granted: list[str] = []
    with httpx.Client() as c:
        for i in range(400):  # burst 60, 20/s (conftest): a flood must meet 429
            # A new lease id and a forged X-Forwarded-For per request: neither is a new peer.
            forged = {"X-Myohand-Lease": f"id-{i}", "X-Forwarded-For": f"10.9.{i // 250}.{i % 250}"}
            r = c.post(b + "/api/operator/lease", json={"client_id": f"c{i}"}, headers=forged)
            codes.append(r.status_code)
            if r.status_code == 200:
                granted.append(r.json()["lease_id"])
            if r.status_code == 429:
                break
    assert codes[-1] == 429
    assert httpx.post(b + "/api/estop").status_code == 200  # stopping is never rate limited
    # Give back the flood's one lease (else ``released`` waits out its 15 s lifetime); the
    # bucket refills at 20/s, so the release meets 429 for a moment.
    assert len(granted) <= 1
    mine = {"X-Myohand-Lease": granted[0]} if granted else {}
    deadline = time.monotonic() + 10
    while (r := httpx.post(b + "/api/reset", headers=mine)).status_code == 429:
        assert time.monotonic() < deadline
        time.sleep(0.05)
    assert r.status_code == 200, r.text
    if granted:
        while (r := httpx.delete(b + "/api/operator/lease", headers=mine)).status_code == 429:
            assert time.monotonic() < deadline
            time.sleep(0.05)
        assert r.status_code in (200, 204), r.text


# ---------------------------------------------------------------------------- the token
def test_with_a_token_nothing_is_read_or_moved_without_it(token_console: Console) -> None:
    c = token_console
    auth = {"Authorization": f"Bearer {TOKEN}"}
    # Liveness for monitors, without the live hand (torque, angle, EMG level).
    assert httpx.get(c.base + "/api/health").json() == {"status": "ok"}
    assert "hand" in httpx.get(c.base + "/api/health", headers=auth).json()
    for method, path in (("GET", "/api/state"), ("GET", "/api/trials"), ("PUT", "/api/emg")):
        r = httpx.request(method, c.base + path, json={"level": 0.2})
        assert r.status_code == 401, path
    assert httpx.get(c.base + "/api/state", headers=auth).status_code == 200
    host = f"127.0.0.1:{c.port}"
    assert _handshake(c.port, host) == 401
    good = f"myohand, {token_subprotocol(TOKEN)}"
    assert _handshake(c.port, host, **{"Sec-WebSocket-Protocol": good}) == 101
    bad = f"myohand, {token_subprotocol('guess')}"
    assert _handshake(c.port, host, **{"Sec-WebSocket-Protocol": bad}) == 401
    with connect(c.ws, subprotocols=["myohand", token_subprotocol(TOKEN)], open_timeout=10) as ws:  # type: ignore[list-item]
        assert ws.subprotocol == "myohand"
        assert _recv_json(ws, "status")
    assert httpx.post(c.base + "/api/estop").status_code == 200  # stopping needs nothing
    assert httpx.post(c.base + "/api/reset").status_code == 401
    assert httpx.post(c.base + "/api/reset", headers=auth).status_code == 200


def test_administrator_override_with_the_token_is_logged(token_console: Console) -> None:
    c = token_console
    auth = {"Authorization": f"Bearer {TOKEN}"}
    lease = httpx.post(c.base + "/api/operator/lease", json={"client_id": "alice"}, headers=auth)
    took = httpx.post(c.base + "/api/operator/takeover", json={"client_id": "admin"}, headers=auth)
    assert took.status_code == 200 and took.json()["previous_client_id"] == "alice"
    assert "overridden by the administrator" in c.log_text()
    old = {"X-Myohand-Lease": lease.json()["lease_id"], **auth}
    assert httpx.post(c.base + "/api/reset", headers=old).status_code == 409
    httpx.delete(
        c.base + "/api/operator/lease", headers={"X-Myohand-Lease": took.json()["lease_id"], **auth}
    )


def test_no_secret_reaches_the_log(token_console: Console) -> None:
    c = token_console
    auth = {"Authorization": f"Bearer {TOKEN}"}
    lease = httpx.post(c.base + "/api/operator/lease", json={"client_id": "logcheck"}, headers=auth)
    lease_id = lease.json()["lease_id"]
    # An older client puts both in the URL; the access log writes request lines.
    with connect(f"{c.ws}?token={TOKEN}&lease={lease_id}", open_timeout=10) as ws:
        assert _recv_json(ws, "status")
    with connect(f"{c.ws}?%74oken={TOKEN}", open_timeout=10) as ws:  # the server decodes names
        assert _recv_json(ws, "status")
    httpx.get(c.base + f"/api/state?token={TOKEN}&lease={lease_id}", headers=auth)
    httpx.put(
        c.base + "/api/emg", json={"level": 0.0}, headers={"X-Myohand-Lease": "wrong", **auth}
    )
    httpx.delete(c.base + "/api/operator/lease", headers={"X-Myohand-Lease": lease_id, **auth})
    time.sleep(0.5)
    log = c.log_text()
    # The access log is on (the 3D view's gate, started before, must not switch it off).
    assert "/ws/telemetry" in log and '"GET /api/state' in log
    assert TOKEN not in log
    assert lease_id not in log


def test_the_motor_driving_and_replay_routes_meet_the_gate(released: Console) -> None:
    """Issue 14's state changes: the calibration drives the motor by itself, so a rebound
    name, a foreign page and a page of the console without the lease must all be refused,
    and nothing may have started."""
    c = released
    routes = (
        ("POST", "/api/model/identify", {"confirm_free": True, "duration_s": 5}),
        ("POST", "/api/model/apply", {}),
        ("DELETE", "/api/model/identification", None),
        ("POST", "/api/trials/nope/replay", {"epsilon": 0.008}),
    )
    own = f"http://127.0.0.1:{c.port}"
    for method, path, body in routes:
        rebound = {"Host": f"evil.example:{c.port}", "Origin": f"http://evil.example:{c.port}"}
        r = httpx.request(method, c.base + path, json=body, headers=rebound)
        assert r.status_code == 421, (path, r.status_code)
        r = httpx.request(
            method, c.base + path, json=body, headers={"Origin": "http://evil.example"}
        )
        assert r.status_code == 403 and r.json()["code"] == "origin", (path, r.text)
        r = httpx.request(method, c.base + path, json=body, headers={"Origin": own})
        assert r.status_code == 403 and r.json()["code"] == "observer", (path, r.text)
    assert httpx.get(c.base + "/api/model/identification").json()["state"] == "none"
    assert httpx.get(c.base + "/api/state").json()["safety"]["tripped"] is False
