"""The gate's policy (server.security): Host, Origin, token, operator lease and its
hand-over, body, JSON and rate limits, security headers, log redaction.

The gate is tested on a small FastAPI app with stand-in routes (the same paths as the
console's), so these tests pin the policy itself; tests/security attacks a running
``myohand serve`` from outside.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from typing import Annotated, Any

import pytest
from fastapi import Body, FastAPI
from fastapi.testclient import TestClient
from starlette.testclient import WebSocketDenialResponse
from starlette.websockets import WebSocket, WebSocketDisconnect

from server.security import (
    BindRefused,
    HostPolicy,
    LeaseError,
    LeaseManager,
    RateLimit,
    RateLimiter,
    Security,
    SecurityPolicy,
    check_bind_allowed,
    install_security,
    is_loopback_host,
    token_subprotocol,
)
from server.security.redact import RedactSecrets, redact
from server.security.token import subprotocol_token
from server.settings import Settings

LOCAL = ("127.0.0.1", 50001)
REMOTE_A = ("10.0.0.5", 50002)
REMOTE_B = ("10.0.0.6", 50003)
BASE = "http://127.0.0.1:8000"
PAGE = {"Origin": BASE}
"""What a browser page of the console sends."""


class FakeClock:
    def __init__(self) -> None:
        self.t = 1000.0

    def __call__(self) -> float:
        return self.t


def make_app(clock: FakeClock | None = None, **settings: Any) -> tuple[FastAPI, Security]:
    app = FastAPI()
    calls: list[str] = []

    @app.get("/api/state")
    def state() -> dict[str, Any]:
        return {"calls": calls}

    @app.get("/api/health")
    def health() -> dict[str, str]:
        return {"status": "ok"}

    @app.get("/index.html")
    def page() -> dict[str, str]:
        return {"page": "yes"}

    @app.put("/api/emg", status_code=204)
    def put_emg(body: Annotated[dict[str, Any], Body()]) -> None:
        calls.append("emg")

    @app.post("/api/estop")
    def estop() -> dict[str, str]:
        calls.append("estop")
        return {"ok": "stopped"}

    @app.post("/api/reset")
    def reset() -> dict[str, str]:
        calls.append("reset")
        return {"ok": "reset"}

    @app.post("/api/release")
    def release() -> dict[str, str]:
        return {"ok": "released"}

    @app.post("/api/trials", status_code=201)
    def trials(body: Annotated[dict[str, Any], Body()]) -> dict[str, int]:
        return {"keys": len(body)}

    @app.websocket("/ws/telemetry")
    async def telemetry(ws: WebSocket) -> None:
        await ws.accept()
        await ws.send_json({"type": "status"})
        await ws.close()

    # Starlette's websocket test client always sends "Host: testserver".
    values: dict[str, Any] = {"port": 8000, "viser_port": 8080, "allowed_hosts": ("testserver",)}
    values.update(settings)
    security = install_security(app, Settings(**values), clock=clock)
    return app, security


def client(app: FastAPI, addr: tuple[str, int] = LOCAL, **headers: str) -> TestClient:
    return TestClient(app, client=addr, headers=headers, base_url=BASE)


# ---------------------------------------------------------------------------- bind
@pytest.mark.parametrize("host", ["127.0.0.1", "127.1.2.3", "::1", "localhost"])
def test_loopback_bind_needs_no_token(host: str) -> None:
    check_bind_allowed(host, None)
    assert is_loopback_host(host)


@pytest.mark.parametrize("host", ["0.0.0.0", "::", "192.168.1.20", "myhost.lab"])
@pytest.mark.parametrize("token", [None, "", "   "])
def test_non_loopback_bind_without_token_is_refused(host: str, token: str | None) -> None:
    with pytest.raises(BindRefused, match="MYOHAND_TOKEN"):
        check_bind_allowed(host, token)


def test_non_loopback_bind_with_token_is_allowed() -> None:
    check_bind_allowed("0.0.0.0", "s3cret-token-of-lab-7")
    with pytest.raises(BindRefused, match="at least 16"):
        check_bind_allowed("0.0.0.0", "s3cret-token")  # guessable at ~1000/s


# ---------------------------------------------------------------------------- policy, limiter
@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("lease_mode", "sometimes"),
        ("lease_ttl_s", 0.0),
        ("lease_ttl_s", math.nan),
        ("max_body_bytes", 0),
        ("max_trial_body_bytes", True),
    ],
)
def test_policy_refuses_bad_fields_by_name(field: str, value: object) -> None:
    with pytest.raises(ValueError, match=field):
        SecurityPolicy(**{field: value})  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("field", "value"), [("rate_per_s", 0.0), ("rate_per_s", math.inf), ("burst", 0)]
)
def test_rate_limit_refuses_bad_fields_by_name(field: str, value: object) -> None:
    with pytest.raises(ValueError, match=field):
        RateLimit(**{field: value})  # type: ignore[arg-type]


def test_token_bucket_allows_the_burst_then_the_rate() -> None:
    clock = FakeClock()
    limiter = RateLimiter(RateLimit(rate_per_s=2.0, burst=3), clock=clock)
    assert [limiter.check("a") for _ in range(3)] == [0.0, 0.0, 0.0]
    assert limiter.check("a") == pytest.approx(0.5)  # one token needs 1/2 s
    assert limiter.check("b") == 0.0  # buckets are per key
    clock.t += 0.5
    assert limiter.check("a") == 0.0
    assert limiter.check("a") == pytest.approx(0.5)
    clock.t += 100.0  # refill caps at the burst
    assert [limiter.check("a") for _ in range(4)][-1] == pytest.approx(0.5)
    assert limiter.refused == 3


def test_rate_limiter_forgets_the_least_recent_key() -> None:
    limiter = RateLimiter(RateLimit(rate_per_s=1.0, burst=1), max_keys=2, clock=FakeClock())
    for key in ("a", "b", "c"):
        limiter.check(key)
    assert len(limiter) == 2
    assert limiter.check("a") == 0.0  # "a" was forgotten: a fresh, full bucket


# ---------------------------------------------------------------------------- leases
def test_lease_acquire_renew_expire() -> None:
    clock = FakeClock()
    events: list[dict[str, Any]] = []
    leases = LeaseManager(10.0, clock=clock, publish=events.append)
    lease = leases.acquire("page-1")
    assert lease.remaining_s(clock.t) == 10.0
    # The holder presenting its lease id renews it; its (public) client id alone gets nothing.
    assert leases.acquire("page-1", lease.lease_id).lease_id == lease.lease_id
    with pytest.raises(LeaseError, match="held by 'page-1'"):
        leases.acquire("page-1")
    clock.t += 9.0
    assert leases.renew(lease.lease_id).remaining_s(clock.t) == 10.0
    with pytest.raises(LeaseError, match="held by 'page-1'") as err:
        leases.acquire("page-2")
    assert err.value.refusal.status == 409
    clock.t += 10.0
    assert leases.holder() is None
    with pytest.raises(LeaseError, match="expired"):
        leases.renew(lease.lease_id)
    assert [(e["change"], e["client_id"], e["previous_client_id"]) for e in events] == [
        ("acquired", "page-1", None),
        ("expired", None, "page-1"),
    ]


def test_override_notifies_and_invalidates_the_previous_holder() -> None:
    clock = FakeClock()
    events: list[dict[str, Any]] = []
    leases = LeaseManager(10.0, clock=clock, publish=events.append)
    first = leases.acquire("alice")
    second, previous = leases.override("bob")
    assert previous is not None and previous.client_id == "alice"
    assert second.lease_id != first.lease_id
    assert events[-1]["change"] == "override"
    assert events[-1]["client_id"] == "bob" and events[-1]["previous_client_id"] == "alice"
    refusal = leases.authorize(first.lease_id, implicit=True)
    assert refusal is not None and refusal.status == 409
    assert "overridden by the administrator" in refusal.reason
    assert leases.authorize(second.lease_id, implicit=False) is None
    assert leases.overrides == 1
    leases.release(second.lease_id)
    assert leases.holder() is None and events[-1]["change"] == "released"


def test_handover_moves_the_lease_only_when_the_holder_accepts() -> None:
    events: list[dict[str, Any]] = []
    leases = LeaseManager(10.0, handover_timeout_s=5.0, publish=events.append)
    alice = leases.acquire("alice")
    request = leases.request_handover("bob", "10.0.0.6")
    assert events[-1]["change"] == "handover_request"
    assert events[-1]["requester"] == "bob" and events[-1]["peer"] == "10.0.0.6"
    assert events[-1]["client_id"] == "alice"  # still the holder
    with pytest.raises(LeaseError) as busy:
        leases.request_handover("carol", "10.0.0.7")
    assert busy.value.refusal.code == "handover_pending"
    with pytest.raises(LeaseError) as not_holder:  # only the holder answers
        leases.answer_handover("not-the-lease", request.request_id, True)
    assert not_holder.value.refusal.status == 409
    leases.answer_handover(alice.lease_id, request.request_id, True)
    assert leases.wait_handover(request) == "accepted"
    assert request.lease is not None and request.lease.client_id == "bob"
    holder = leases.holder()
    assert holder is not None and holder.lease_id == request.lease.lease_id
    lost = leases.authorize(alice.lease_id, implicit=True)
    assert lost is not None and "handed over to 'bob'" in lost.reason
    assert events[-1]["change"] == "handover" and events[-1]["previous_client_id"] == "alice"


def test_handover_refused_or_unanswered_keeps_the_lease() -> None:
    events: list[dict[str, Any]] = []
    leases = LeaseManager(10.0, handover_timeout_s=0.2, publish=events.append)
    alice = leases.acquire("alice")
    request = leases.request_handover("bob", "10.0.0.6")
    leases.answer_handover(alice.lease_id, request.request_id, False)
    assert leases.wait_handover(request) == "refused"
    assert events[-1]["change"] == "handover_refused"
    again = leases.request_handover("bob", "10.0.0.8")  # 10.0.0.6 waits after its refusal
    t0 = time.monotonic()
    assert leases.wait_handover(again) == "expired"  # no answer = refused
    assert 0.15 < time.monotonic() - t0 < 2.0
    assert events[-1]["change"] == "handover_expired"
    holder = leases.holder()
    assert holder is not None and holder.lease_id == alice.lease_id
    with pytest.raises(LeaseError) as gone:  # an answer after the deadline finds nothing
        leases.answer_handover(alice.lease_id, again.request_id, True)
    assert gone.value.refusal.status == 404
    with pytest.raises(LeaseError) as free:
        leases.release(alice.lease_id)
        leases.request_handover("bob", "10.0.0.9")
    assert free.value.refusal.code == "lease_free"


def test_authorize_without_a_holder_follows_the_implicit_flag() -> None:
    leases = LeaseManager(5.0, clock=FakeClock())
    assert leases.authorize(None, implicit=True) is None
    refusal = leases.authorize(None, implicit=False)
    assert refusal is not None and refusal.status == 403 and refusal.code == "observer"
    stale = leases.authorize("not-a-lease", implicit=True)
    assert stale is not None and stale.status == 409


def test_activity_renews_the_lease() -> None:
    clock = FakeClock()
    leases = LeaseManager(5.0, clock=clock)
    lease = leases.acquire("a")
    for _ in range(10):  # 40 s of activity every 4 s keeps a 5 s lease alive
        clock.t += 4.0
        assert leases.authorize(lease.lease_id, implicit=False) is None
    clock.t += 5.0
    assert leases.holder() is None


# ---------------------------------------------------------------------------- REST gate
def test_loopback_script_is_the_implicit_operator_while_no_lease_is_held() -> None:
    app, _ = make_app()
    with client(app, LOCAL) as c:
        assert c.put("/api/emg", json={"level": 1.0}).status_code == 204
        r = c.post("/api/trials", json={"duration_s": 1.0})
        assert r.status_code == 201


def test_a_browser_page_is_never_the_implicit_operator() -> None:
    app, _ = make_app()
    with client(app, LOCAL, **PAGE) as page:
        r = page.put("/api/emg", json={"level": 1.0})
        assert r.status_code == 403 and r.json()["code"] == "observer"
        lease = page.post("/api/operator/lease", json={"client_id": "page-1"}).json()["lease_id"]
        ok = page.put("/api/emg", json={"level": 1.0}, headers={"X-Myohand-Lease": lease})
        assert ok.status_code == 204
        assert page.post("/api/estop").status_code == 200  # stopping needs no lease


@pytest.mark.parametrize(
    "host",
    ["evil.example:8000", "evil.example", "127.0.0.1.nip.io:8000", "localhost:9999", "", "a b"],
)
def test_a_host_that_is_not_the_consoles_is_refused_before_any_handler(host: str) -> None:
    app, security = make_app()
    with client(app, LOCAL) as c:
        for method, path in (("GET", "/api/state"), ("PUT", "/api/emg"), ("GET", "/index.html")):
            r = c.request(method, path, json={"level": 1.0}, headers={"Host": host})
            assert r.status_code == 421, (method, path, r.status_code)
            assert r.json()["code"] == "host"
        assert c.get("/api/state").json() == {"calls": []}  # the PUT reached nothing
    assert security.refusals["host"] == 3


def test_dns_rebinding_with_a_matching_origin_is_refused() -> None:
    """The attacker chooses both Host and Origin: they are never compared with each other."""
    app, _ = make_app()
    evil = {"Host": "evil.example:8000", "Origin": "http://evil.example:8000"}
    with client(app, LOCAL) as c:
        for path in ("/api/reset", "/api/operator/takeover", "/api/release"):
            assert c.post(path, headers=evil, json={"client_id": "x"}).status_code == 421
        assert c.put("/api/emg", json={"level": 1}, headers=evil).status_code == 421


def test_allowed_hosts_setting_adds_names() -> None:
    app, _ = make_app(allowed_hosts=("lab-pc.local", "proxy.lab:443"))
    with client(app, LOCAL) as c:
        assert c.get("/api/state", headers={"Host": "lab-pc.local:8000"}).status_code == 200
        assert c.get("/api/state", headers={"Host": "proxy.lab:443"}).status_code == 200
        assert c.get("/api/state", headers={"Host": "proxy.lab:8000"}).status_code == 421
    with pytest.raises(ValueError, match="allowed_hosts"):
        make_app(allowed_hosts=("http://lab-pc.local/",))


def test_host_policy_names_ports_and_origins() -> None:
    p = HostPolicy.build(bind_host="127.0.0.1", ports=(8000, 8080))
    assert p.host_allowed("127.0.0.1:8000") and p.host_allowed("[::1]:8080")
    assert p.host_allowed("LOCALHOST.:8000") and p.host_allowed("localhost")
    assert not p.host_allowed("127.0.0.1:9999") and not p.host_allowed(None)
    assert p.origin_allowed(None) and p.origin_allowed("http://localhost:8000")
    assert not p.origin_allowed("http://localhost:3000")  # another program's page
    assert not p.origin_allowed("null") and not p.origin_allowed("http://evil.example:8000")
    assert "http://127.0.0.1:8080" in p.origins_for_port(8080)
    assert "http://127.0.0.1:8000" not in p.origins_for_port(8080)
    named = HostPolicy.build(bind_host="lab-pc.local", ports=(8000,))
    assert named.host_allowed("lab-pc.local:8000")  # derived from --host


def test_remote_client_is_an_observer_until_it_takes_the_lease() -> None:
    app, security = make_app()
    with client(app, REMOTE_A) as a, client(app, REMOTE_B) as b:
        r = a.put("/api/emg", json={"level": 0.5})
        assert r.status_code == 403 and r.json()["code"] == "observer"
        assert "lease" in r.json()["detail"]
        assert a.get("/api/state").status_code == 200  # reads stay open without a token
        grant = a.post("/api/operator/lease", json={"client_id": "bench-a"})
        assert grant.status_code == 200
        lease = grant.json()["lease_id"]
        assert grant.json()["expires_s"] == pytest.approx(15.0, abs=0.5)
        ok = a.put("/api/emg", json={"level": 0.5}, headers={"X-Myohand-Lease": lease})
        assert ok.status_code == 204
        other = b.put("/api/emg", json={"level": 0.9})
        assert other.status_code == 409 and "'bench-a'" in other.json()["detail"]
        assert b.post("/api/reset").status_code == 409
        assert b.post("/api/estop").status_code == 200  # anyone may stop the hand
        me = a.get("/api/operator", headers={"X-Myohand-Lease": lease}).json()
        assert me["you"] == "operator" and me["client_id"] == "bench-a"
        assert b.get("/api/operator").json()["you"] == "observer"
        assert b.post("/api/operator/lease", json={"client_id": "bench-b"}).status_code == 409
        # The holder's client id is public; claiming it gets neither the lease nor its id.
        stolen = b.post("/api/operator/lease", json={"client_id": "bench-a"})
        assert stolen.status_code == 409 and lease not in stolen.text
    assert security.refusals == {"observer": 1, "lease_held": 2}


def test_loopback_client_is_an_observer_while_someone_else_holds_the_lease() -> None:
    app, _ = make_app()
    with client(app, REMOTE_A) as a, client(app, LOCAL) as local:
        a.post("/api/operator/lease", json={"client_id": "remote-op"}).raise_for_status()
        assert local.put("/api/emg", json={"level": 1.0}).status_code == 409


def test_takeover_is_the_administrators_and_needs_a_token() -> None:
    app, _ = make_app()
    with client(app, REMOTE_A) as a, client(app, REMOTE_B) as b:
        old = a.post("/api/operator/lease", json={"client_id": "alice"}).json()["lease_id"]
        took = b.post("/api/operator/takeover", json={"client_id": "bob"})
        assert took.status_code == 403 and "token" in took.json()["detail"]
        assert (
            a.put("/api/emg", json={"level": 0.1}, headers={"X-Myohand-Lease": old}).status_code
            == 204
        )

    app, security = make_app(token="s3cret")
    events: list[dict[str, Any]] = []
    security.bind_events(events.append)
    auth = {"Authorization": "Bearer s3cret"}
    with client(app, REMOTE_A, **auth) as a, client(app, REMOTE_B, **auth) as b:
        old = a.post("/api/operator/lease", json={"client_id": "alice"}).json()["lease_id"]
        took = b.post("/api/operator/takeover", json={"client_id": "admin"})
        assert took.status_code == 200 and took.json()["previous_client_id"] == "alice"
        new = took.json()["lease_id"]
        stale = a.put("/api/emg", json={"level": 0.1}, headers={"X-Myohand-Lease": old})
        assert (
            stale.status_code == 409 and "overridden by the administrator" in stale.json()["detail"]
        )
        assert (
            b.put("/api/emg", json={"level": 0.1}, headers={"X-Myohand-Lease": new}).status_code
            == 204
        )
        assert b.delete("/api/operator/lease", headers={"X-Myohand-Lease": new}).status_code == 204
    assert [e["change"] for e in events] == ["acquired", "override", "released"]


def test_handover_over_rest() -> None:
    app, security = make_app(handover_timeout_s=5.0)
    events: list[dict[str, Any]] = []
    security.bind_events(events.append)
    with client(app, REMOTE_A) as a, client(app, REMOTE_B) as b:
        old = a.post("/api/operator/lease", json={"client_id": "alice"}).json()["lease_id"]
        replies: list[Any] = []
        asker = threading.Thread(
            target=lambda: replies.append(
                b.post("/api/operator/handover", json={"client_id": "bob"})
            )
        )
        asker.start()
        deadline = time.monotonic() + 5.0
        while not any(e["change"] == "handover_request" for e in events):
            assert time.monotonic() < deadline
            time.sleep(0.01)
        request = next(e for e in events if e["change"] == "handover_request")
        state = a.get("/api/operator").json()
        assert state["handover"]["client_id"] == "bob" and state["handover"]["peer"] == "10.0.0.6"
        # Someone who is not the holder cannot answer for them.
        forged = b.post(f"/api/operator/handover/{request['request_id']}", json={"accept": True})
        assert forged.status_code == 409
        ok = a.post(
            f"/api/operator/handover/{request['request_id']}",
            json={"accept": True},
            headers={"X-Myohand-Lease": old},
        )
        assert ok.status_code == 204
        asker.join(10)
        assert replies and replies[0].status_code == 200
        new = replies[0].json()["lease_id"]
        assert (
            b.put("/api/emg", json={"level": 0.1}, headers={"X-Myohand-Lease": new}).status_code
            == 204
        )
        assert (
            a.put("/api/emg", json={"level": 0.1}, headers={"X-Myohand-Lease": old}).status_code
            == 409
        )


def test_unanswered_handover_is_refused_over_rest() -> None:
    app, _ = make_app(handover_timeout_s=0.3)
    with client(app, REMOTE_A) as a, client(app, REMOTE_B) as b:
        a.post("/api/operator/lease", json={"client_id": "alice"}).raise_for_status()
        r = b.post("/api/operator/handover", json={"client_id": "bob"})
        assert r.status_code == 409 and "did not answer" in r.json()["detail"]
        assert a.get("/api/operator").json()["client_id"] == "alice"
    app, _ = make_app()
    with client(app, REMOTE_B) as b:  # a free lease is granted at once
        r = b.post("/api/operator/handover", json={"client_id": "bob"})
        assert r.status_code == 200 and r.json()["client_id"] == "bob"


def test_lease_expires_without_activity() -> None:
    clock = FakeClock()
    app, _ = make_app(clock, lease_ttl_s=2.0)
    with client(app, REMOTE_A) as a:
        lease = a.post("/api/operator/lease", json={"client_id": "a"}).json()["lease_id"]
        clock.t += 1.5
        assert (
            a.put("/api/emg", json={"level": 0.1}, headers={"X-Myohand-Lease": lease}).status_code
            == 204
        )
        clock.t += 1.5  # renewed 1.5 s ago by the PUT: still alive
        assert a.post("/api/reset", headers={"X-Myohand-Lease": lease}).status_code == 200
        clock.t += 2.5
        r = a.post("/api/reset", headers={"X-Myohand-Lease": lease})
        assert r.status_code == 409 and "expired" in r.json()["detail"]


@pytest.mark.parametrize("bad", ["", "x" * 65, "has space", "semi;colon"])
def test_lease_request_validates_client_id(bad: str) -> None:
    app, _ = make_app()
    with client(app, REMOTE_A) as a:
        assert a.post("/api/operator/lease", json={"client_id": bad}).status_code == 422
        assert a.post("/api/operator/lease", json={"client_id": "ok", "x": 1}).status_code == 422


def test_lease_mode_always_and_never() -> None:
    app, _ = make_app(lease_mode="always")
    with client(app, LOCAL) as local:
        assert local.put("/api/emg", json={"level": 0.1}).status_code == 403
    app, _ = make_app(lease_mode="never")
    with client(app, REMOTE_A) as remote:
        assert remote.put("/api/emg", json={"level": 0.1}).status_code == 204


def test_token_is_required_for_every_api_request_but_health_and_estop() -> None:
    app, _ = make_app(token="s3cret")
    with client(app, LOCAL) as c:
        r = c.put("/api/emg", json={"level": 0.1})
        assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer"
        wrong = c.put("/api/emg", json={"level": 0.1}, headers={"Authorization": "Bearer s3cre"})
        assert wrong.status_code == 401
        basic = c.put("/api/emg", json={"level": 0.1}, headers={"Authorization": "Basic s3cret"})
        assert basic.status_code == 401
        assert c.post("/api/operator/lease", json={"client_id": "a"}).status_code == 401
        assert c.get("/api/state").status_code == 401  # reads show grip and trials
        assert c.get("/api/health").status_code == 200
        assert c.get("/index.html").status_code == 200  # the page's files hold no data
        assert c.post("/api/estop").status_code == 200  # anyone may stop the hand
        good = c.put("/api/emg", json={"level": 0.1}, headers={"Authorization": "Bearer s3cret"})
        assert good.status_code == 204
        assert c.get("/api/state", headers={"Authorization": "Bearer s3cret"}).status_code == 200


def test_browser_origin_is_checked_against_the_allowed_origins() -> None:
    app, _ = make_app()
    with client(app, LOCAL) as c:
        evil = c.post("/api/release", headers={"Origin": "http://evil.example"})
        assert evil.status_code == 403 and evil.json()["code"] == "origin"
        other_local = c.get("/api/state", headers={"Origin": "http://127.0.0.1:3000"})
        assert other_local.status_code == 403  # reads too: another local page
        lease = c.post("/api/operator/lease", json={"client_id": "p"}, headers=PAGE).json()
        same = c.post("/api/reset", headers={**PAGE, "X-Myohand-Lease": lease["lease_id"]})
        assert same.status_code == 200
    app, _ = make_app(allowed_origins=("http://lab-display:3000",))
    with client(app, LOCAL) as c:
        assert c.get("/api/state", headers={"Origin": "http://lab-display:3000"}).status_code == 200
        assert c.get("/api/state", headers={"Origin": "http://lab-display:3001"}).status_code == 403


def test_no_cors_headers_by_default() -> None:
    app, _ = make_app()
    with client(app, LOCAL) as c:
        r = c.options(
            "/api/emg",
            headers={"Origin": "http://evil.example", "Access-Control-Request-Method": "PUT"},
        )
        assert "access-control-allow-origin" not in r.headers


def test_body_size_limits() -> None:
    app, security = make_app()
    with client(app, LOCAL) as c:
        big = {"level": 0.1, "pad": "x" * (64 * 1024)}
        r = c.put("/api/emg", json=big)
        assert r.status_code == 413 and "65536" in r.json()["detail"]
        doc = {"duration_s": 1.0, "pad": "x" * (500 * 1024)}  # trial documents may be larger
        assert c.post("/api/trials", json=doc).status_code == 201
        huge = {"duration_s": 1.0, "pad": "x" * (1 << 20)}
        assert c.post("/api/trials", json=huge).status_code == 413

        def chunks() -> Any:  # no Content-Length: the streamed body is counted
            for _ in range(80):
                yield b"x" * 1024

        streamed = c.put("/api/emg", content=chunks(), headers={"Content-Type": "application/json"})
        assert streamed.status_code == 413
    assert security.refusals["too_large"] == 3


@pytest.mark.parametrize("depth", [33, 900, 5000])
def test_deep_json_is_a_400_not_a_500(depth: int) -> None:
    app, _ = make_app()
    with client(app, LOCAL) as c:
        body = "[" * depth + "]" * depth
        r = c.post("/api/trials", content=body, headers={"Content-Type": "application/json"})
        assert r.status_code == 400 and r.json()["code"] == "too_deep"
        ok = c.post("/api/trials", json={"a": [[[{"b": "[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[[["}]]]})
        assert ok.status_code == 201  # brackets inside strings do not count


def test_header_floods_are_refused() -> None:
    app, _ = make_app()
    with client(app, LOCAL) as c:
        many = {f"X-Pad-{i}": "v" for i in range(80)}
        assert c.get("/api/state", headers=many).status_code == 431
        assert c.get("/api/state", headers={"X-Pad": "v" * 20000}).status_code == 431
        long_lease = {"X-Myohand-Lease": "L" * 300}
        assert c.put("/api/emg", json={"level": 0.1}, headers=long_lease).status_code == 431


def test_rate_limit_is_per_peer_whatever_lease_id_is_sent() -> None:
    clock = FakeClock()
    app, _ = make_app(clock, commands_per_s=2.0, commands_burst=5)
    with client(app, LOCAL) as c, client(app, REMOTE_A) as other:
        codes = [c.put("/api/emg", json={"level": 0.1}).status_code for _ in range(6)]
        assert codes == [204] * 5 + [429]
        minted = c.put("/api/emg", json={"level": 0.1}, headers={"X-Myohand-Lease": "fresh-id-1"})
        assert minted.status_code == 409  # a made-up identity is refused, and costs nothing
        assert c.put("/api/emg", json={"level": 0.1}).status_code == 429  # still no new bucket
        r = c.put("/api/emg", json={"level": 0.1})
        assert r.status_code == 429 and r.headers["retry-after"] == "1"
        assert "2/s" in r.json()["detail"]
        assert c.get("/api/state").status_code == 200  # reads are not rate limited
        assert other.post("/api/estop").status_code == 200  # another peer has its own bucket
        clock.t += 0.5
        assert c.put("/api/emg", json={"level": 0.1}).status_code == 204


def test_openapi_documents_the_refusals_of_state_changes() -> None:
    app, _ = make_app()
    schema = app.openapi()
    put = schema["paths"]["/api/emg"]["put"]["responses"]
    assert {"400", "401", "403", "409", "413", "421", "429", "431"} <= set(put)
    get = schema["paths"]["/api/state"]["get"]["responses"]
    assert "429" not in get and {"401", "403", "421", "431"} <= set(get)  # reads meet the gate too
    assert {"/api/operator/lease", "/api/operator/handover"} <= set(schema["paths"])


def test_security_headers_on_page_and_api() -> None:
    app, _ = make_app()
    with client(app, LOCAL) as c:
        for path in ("/index.html", "/api/state"):
            r = c.get(path)
            csp = r.headers["content-security-policy"]
            assert "frame-ancestors 'self'" in csp and "default-src 'self'" in csp
            assert "frame-src" in csp and "http://127.0.0.1:8080" in csp
            assert r.headers["x-frame-options"] == "SAMEORIGIN"
            assert r.headers["x-content-type-options"] == "nosniff"
            assert r.headers["referrer-policy"] == "no-referrer"
        refused = c.get("/api/state", headers={"Host": "evil.example"})
        assert refused.headers["x-frame-options"] == "SAMEORIGIN"


def _ws_refused(c: TestClient, **headers: str) -> int:
    try:
        with c.websocket_connect("/ws/telemetry", headers=headers):
            return 0
    except WebSocketDenialResponse as exc:
        return int(exc.status_code)
    except WebSocketDisconnect as exc:
        return int(exc.code)


def test_websocket_host_origin_and_token_checks() -> None:
    app, security = make_app()
    with client(app, LOCAL) as c:
        with c.websocket_connect("/ws/telemetry") as ws:
            assert ws.receive_json() == {"type": "status"}
        with c.websocket_connect("/ws/telemetry", headers=PAGE) as ws:
            assert ws.receive_json() == {"type": "status"}
        assert _ws_refused(c, Origin="http://evil.example") == 403
        assert _ws_refused(c, Host="evil.example:8000", Origin="http://evil.example:8000") == 421
    assert security.refusals == {"origin": 1, "host": 1}
    app, _ = make_app(token="tok")
    with client(app, LOCAL) as c:
        assert _ws_refused(c) == 401
        with c.websocket_connect("/ws/telemetry", headers={"Authorization": "Bearer tok"}) as ws:
            assert ws.receive_json() == {"type": "status"}
        offer = f"myohand, {token_subprotocol('tok')}"
        with c.websocket_connect("/ws/telemetry", headers={"Sec-WebSocket-Protocol": offer}) as ws:
            assert ws.receive_json() == {"type": "status"}
        assert (
            _ws_refused(c, **{"Sec-WebSocket-Protocol": f"myohand, {token_subprotocol('x')}"})
            == 401
        )


def test_token_subprotocol_round_trip() -> None:
    for token in ("tok", "with space/and+slash=", "ünï"):
        assert subprotocol_token(["myohand", token_subprotocol(token)]) == token
    assert subprotocol_token(["myohand", "myohand.token.!!"]) is None


def test_websocket_connection_caps() -> None:
    app, _ = make_app(ws_connections_per_peer=2, ws_connections_total=3)
    gate = app.state.security.connections
    assert gate.acquire("a") is None and gate.acquire("a") is None
    assert "from a" in str(gate.acquire("a"))
    assert gate.acquire("b") is None
    assert "3 open" in str(gate.acquire("c"))
    gate.release("a")
    assert gate.acquire("c") is None


def test_websocket_commands_go_through_the_same_gate() -> None:
    security = Security(SecurityPolicy(commands=RateLimit(100.0, 200)))
    assert (
        security.ws_command_error("emg", client_host="127.0.0.1", origin=None, lease_id=None)
        is None
    )
    page = security.ws_command_error("emg", client_host="127.0.0.1", origin=BASE, lease_id=None)
    assert page is not None and "observers cannot change state" in page
    lease = security.leases.acquire("page-7")
    assert (
        security.ws_command_error(
            "emg", client_host="10.1.1.1", origin=None, lease_id=lease.lease_id
        )
        is None
    )
    refused = security.ws_command_error(
        "release", client_host="127.0.0.1", origin=None, lease_id=None
    )
    assert refused is not None and "'page-7'" in refused and refused.startswith("release:")
    assert (
        security.ws_command_error("estop", client_host="127.0.0.1", origin=BASE, lease_id=None)
        is None
    )


def test_secrets_are_redacted_from_log_lines() -> None:
    line = "GET /ws/telemetry?decimate=2&token=abc%20d&lease=L1 HTTP/1.1"
    assert redact(line) == "GET /ws/telemetry?decimate=2&token=[redacted]&lease=[redacted] HTTP/1.1"
    assert "s3cret" not in redact("Authorization: Bearer s3cret")
    assert "[redacted]" in redact(token_subprotocol("s3cret"))
    record = logging.LogRecord(
        "uvicorn.access",
        logging.INFO,
        "x",
        1,
        '%s - "%s %s"',
        ("1.2.3.4", "GET", "/x?ticket=T9"),
        None,
    )
    RedactSecrets().filter(record)
    assert "T9" not in record.getMessage()


# ---------------------------------------------------------------------------- review findings
def test_estop_is_never_rate_limited_and_refused_requests_cost_nothing() -> None:
    clock = FakeClock()
    app, _ = make_app(clock, commands_per_s=1.0, commands_burst=3)
    with client(app, REMOTE_A) as holder, client(app, LOCAL) as flooder:
        lease = holder.post("/api/operator/lease", json={"client_id": "op"}).json()["lease_id"]
        me = {"X-Myohand-Lease": lease}
        # Another program floods commands it is refused anyway: they use up nothing.
        assert {flooder.post("/api/reset").status_code for _ in range(50)} == {409}
        assert holder.put("/api/emg", json={"level": 0.1}, headers=me).status_code == 204
        # A peer that exhausted its own bucket still stops the hand.
        codes = [
            flooder.post("/api/operator/lease", json={"client_id": "x"}).status_code
            for _ in range(6)
        ]
        assert codes[-1] == 429
        assert flooder.post("/api/estop").status_code == 200
        assert holder.post("/api/estop", headers=me).status_code == 200


def test_all_of_loopback_is_one_peer_for_the_limits() -> None:
    from server.security.gate import peer_key

    assert peer_key("127.0.0.1") == peer_key("127.0.0.2") == peer_key("::1") == "loopback"
    assert peer_key("10.0.0.5") != peer_key("10.0.0.6")


def test_wrong_token_guesses_meet_the_rate_limit() -> None:
    clock = FakeClock()
    app, _ = make_app(clock, token="s3cret", commands_per_s=1.0, commands_burst=5)
    with client(app, REMOTE_A) as c:
        codes = [
            c.get("/api/state", headers={"Authorization": f"Bearer g{i}"}).status_code
            for i in range(8)
        ]
        assert codes[:5] == [401] * 5 and codes[-1] == 429
        assert c.post("/api/estop").status_code == 200


def test_two_host_headers_name_no_console() -> None:
    import asyncio

    app, _ = make_app()
    sent: list[dict[str, Any]] = []

    async def receive() -> dict[str, Any]:
        return {"type": "http.request", "body": b"", "more_body": False}

    async def send(message: dict[str, Any]) -> None:
        sent.append(message)

    hosts = [(b"host", b"evil.example"), (b"host", b"127.0.0.1:8000")]
    for order in (hosts, hosts[::-1]):
        sent.clear()
        scope = {"type": "http", "method": "GET", "path": "/api/state", "headers": order,
                 "query_string": b"", "client": LOCAL, "app": app}  # fmt: skip
        asyncio.run(app.build_middleware_stack()(scope, receive, send))
        assert sent and sent[0]["status"] == 421


def test_wildcard_origins_are_refused() -> None:
    for bad in (("*",), ("null",), ("http://ok:1", "*")):
        with pytest.raises(ValueError, match="any web page"):
            Settings(allowed_origins=bad)


def test_handover_requests_cannot_pose_as_the_holder_or_keep_asking() -> None:
    leases = LeaseManager(10.0, handover_timeout_s=0.2)
    alice = leases.acquire("alice")
    with pytest.raises(LeaseError) as same:
        leases.request_handover("alice", "10.0.0.6")
    assert same.value.refusal.code == "handover_name"
    first = leases.request_handover("bob", "10.0.0.6")
    leases.answer_handover(alice.lease_id, first.request_id, False)
    with pytest.raises(LeaseError) as again:  # refused: this peer waits before asking again
        leases.request_handover("bob-2", "10.0.0.6")
    assert again.value.refusal.code == "handover_cooldown" and again.value.refusal.status == 429
    other = leases.request_handover("carol", "10.0.0.7")  # another peer may ask meanwhile
    assert leases.wait_handover(other) == "expired"
    time.sleep(0.25)
    assert leases.request_handover("bob", "10.0.0.6").client_id == "bob"


def test_percent_encoded_secret_names_are_redacted() -> None:
    line = "WebSocket /ws/telemetry?%74oken=Tk_7f3a&tok%65n=Tk2&LEASE=L9&decimate=2"
    out = redact(line)
    assert "Tk_7f3a" not in out and "Tk2" not in out and "L9" not in out
    assert "decimate=2" in out
