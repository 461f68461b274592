"""Token, operator lease, Origin, body-size and rate limits (server.security, server.ratelimit).

The gate is tested on a small FastAPI app with stand-in routes (the same paths as the
console's), so these tests pin the policy itself; the console app is covered in
tests/reliability.
"""

from __future__ import annotations

import math
from types import SimpleNamespace
from typing import Annotated, Any

import pytest
from fastapi import Body, FastAPI
from fastapi.testclient import TestClient
from starlette.websockets import WebSocket, WebSocketDisconnect

from server.ratelimit import RateLimit, RateLimiter
from server.security import (
    BindRefused,
    LeaseError,
    LeaseManager,
    Security,
    SecurityPolicy,
    check_bind_allowed,
    install_security,
    is_loopback_host,
    origin_allowed,
)

LOCAL = ("127.0.0.1", 50001)
REMOTE_A = ("10.0.0.5", 50002)
REMOTE_B = ("10.0.0.6", 50003)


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

    @app.post("/api/trials", status_code=201)
    def trials(body: Annotated[dict[str, Any], Body()]) -> dict[str, int]:
        return {"keys": len(body)}

    @app.websocket("/ws/telemetry")
    async def telemetry(ws: WebSocket) -> None:
        await ws.accept()
        await ws.send_json({"type": "status"})
        await ws.close()

    security = install_security(app, SimpleNamespace(**settings), clock=clock)
    return app, security


def client(app: FastAPI, addr: tuple[str, int] = LOCAL, **headers: str) -> TestClient:
    return TestClient(app, client=addr, headers=headers)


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
    check_bind_allowed("0.0.0.0", "s3cret-token")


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
    assert leases.acquire("page-1").lease_id == lease.lease_id  # idempotent for the holder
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


def test_takeover_notifies_and_invalidates_the_previous_holder() -> None:
    clock = FakeClock()
    events: list[dict[str, Any]] = []
    leases = LeaseManager(10.0, clock=clock, publish=events.append)
    first = leases.acquire("alice")
    second, previous = leases.takeover("bob")
    assert previous is not None and previous.client_id == "alice"
    assert second.lease_id != first.lease_id
    assert events[-1]["change"] == "takeover"
    assert events[-1]["client_id"] == "bob" and events[-1]["previous_client_id"] == "alice"
    refusal = leases.authorize(first.lease_id, implicit=True)
    assert refusal is not None and refusal.status == 409
    assert "taken over by 'bob'" in refusal.reason
    assert leases.authorize(second.lease_id, implicit=False) is None
    assert leases.takeovers == 1
    leases.release(second.lease_id)
    assert leases.holder() is None and events[-1]["change"] == "released"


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
def test_loopback_client_is_the_implicit_operator_while_no_lease_is_held() -> None:
    app, _ = make_app()
    with client(app, LOCAL) as c:
        assert c.put("/api/emg", json={"level": 1.0}).status_code == 204
        r = c.post("/api/trials", json={"duration_s": 1.0})
        assert r.status_code == 201


def test_remote_client_is_an_observer_until_it_takes_the_lease() -> None:
    app, security = make_app()
    with client(app, REMOTE_A) as a, client(app, REMOTE_B) as b:
        r = a.put("/api/emg", json={"level": 0.5})
        assert r.status_code == 403 and r.json()["code"] == "observer"
        assert "lease" in r.json()["detail"]
        assert a.get("/api/state").status_code == 200  # reads stay open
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
    assert security.refusals == {"observer": 1, "lease_held": 2}


def test_loopback_client_is_an_observer_while_someone_else_holds_the_lease() -> None:
    app, _ = make_app()
    with client(app, REMOTE_A) as a, client(app, LOCAL) as local:
        a.post("/api/operator/lease", json={"client_id": "remote-op"}).raise_for_status()
        assert local.put("/api/emg", json={"level": 1.0}).status_code == 409


def test_takeover_over_rest() -> None:
    app, security = make_app()
    events: list[dict[str, Any]] = []
    security.bind_events(events.append)
    with client(app, REMOTE_A) as a, client(app, REMOTE_B) as b:
        old = a.post("/api/operator/lease", json={"client_id": "alice"}).json()["lease_id"]
        took = b.post("/api/operator/takeover", json={"client_id": "bob"})
        assert took.status_code == 200 and took.json()["previous_client_id"] == "alice"
        new = took.json()["lease_id"]
        stale = a.put("/api/emg", json={"level": 0.1}, headers={"X-Myohand-Lease": old})
        assert stale.status_code == 409 and "taken over by 'bob'" in stale.json()["detail"]
        assert (
            b.put("/api/emg", json={"level": 0.1}, headers={"X-Myohand-Lease": new}).status_code
            == 204
        )
        assert b.put("/api/operator/lease", headers={"X-Myohand-Lease": new}).status_code == 200
        assert a.delete("/api/operator/lease", headers={"X-Myohand-Lease": old}).status_code == 409
        assert b.delete("/api/operator/lease", headers={"X-Myohand-Lease": new}).status_code == 204
    assert [e["change"] for e in events] == ["acquired", "takeover", "released"]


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


def test_token_is_required_for_state_changes_but_not_for_reads() -> None:
    app, _ = make_app(token="s3cret")
    with client(app, LOCAL) as c:
        r = c.put("/api/emg", json={"level": 0.1})
        assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer"
        wrong = c.put("/api/emg", json={"level": 0.1}, headers={"Authorization": "Bearer s3cre"})
        assert wrong.status_code == 401
        basic = c.put("/api/emg", json={"level": 0.1}, headers={"Authorization": "Basic s3cret"})
        assert basic.status_code == 401
        assert c.post("/api/estop").status_code == 401  # ungated by the lease, not by the token
        assert c.post("/api/operator/lease", json={"client_id": "a"}).status_code == 401
        good = c.put("/api/emg", json={"level": 0.1}, headers={"Authorization": "Bearer s3cret"})
        assert good.status_code == 204
        assert c.get("/api/state").status_code == 200


def test_browser_origin_must_match_for_state_changes() -> None:
    app, _ = make_app()
    with client(app, LOCAL) as c:
        evil = c.post("/api/release", headers={"Origin": "http://evil.example"})
        assert evil.status_code == 403 and evil.json()["code"] == "origin"
        same = c.post("/api/reset", headers={"Origin": "http://testserver"})
        assert same.status_code == 200
    app, _ = make_app(allowed_origins=("http://lab-display:3000",))
    with client(app, LOCAL) as c:
        assert (
            c.post("/api/reset", headers={"Origin": "http://lab-display:3000"}).status_code == 200
        )
        assert (
            c.post("/api/reset", headers={"Origin": "http://lab-display:3001"}).status_code == 403
        )


def test_origin_allowed_rules() -> None:
    assert origin_allowed(None, "h:1", ())
    assert origin_allowed("http://h:1", "h:1", ())
    assert not origin_allowed("http://h:2", "h:1", ())
    assert not origin_allowed("http://h:1", None, ())
    assert origin_allowed("http://x", "h:1", ("*",))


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


def test_rate_limit_answers_429_with_retry_after() -> None:
    clock = FakeClock()
    app, _ = make_app(clock, commands_per_s=2.0, commands_burst=5)
    with client(app, LOCAL) as c, client(app, REMOTE_A) as other:
        codes = [c.put("/api/emg", json={"level": 0.1}).status_code for _ in range(6)]
        assert codes == [204] * 5 + [429]
        r = c.put("/api/emg", json={"level": 0.1})
        assert r.status_code == 429 and r.headers["retry-after"] == "1"
        assert "2/s" in r.json()["detail"]
        assert c.get("/api/state").status_code == 200  # reads are not rate limited
        assert other.post("/api/estop").status_code == 200  # another client has its own bucket
        clock.t += 0.5
        assert c.put("/api/emg", json={"level": 0.1}).status_code == 204


def test_openapi_documents_the_refusals_of_state_changes() -> None:
    app, _ = make_app()
    schema = app.openapi()
    put = schema["paths"]["/api/emg"]["put"]["responses"]
    assert {"401", "403", "409", "413", "429"} <= set(put)
    assert "429" not in schema["paths"]["/api/state"]["get"]["responses"]
    assert "/api/operator/lease" in schema["paths"]


def test_websocket_origin_check() -> None:
    app, security = make_app()
    with client(app, LOCAL) as c:
        with c.websocket_connect("/ws/telemetry") as ws:
            assert ws.receive_json() == {"type": "status"}
        with c.websocket_connect("/ws/telemetry", headers={"Origin": "http://testserver"}) as ws:
            assert ws.receive_json() == {"type": "status"}
        with (
            pytest.raises(WebSocketDisconnect) as refused,
            c.websocket_connect("/ws/telemetry", headers={"Origin": "http://evil.example"}),
        ):
            pass
        assert refused.value.code == 1008
    assert security.refusals == {"origin": 1}


def _fake_ws(host: str, query: dict[str, str] | None = None, **headers: str) -> Any:
    return SimpleNamespace(
        headers={k.replace("_", "-"): v for k, v in headers.items()},
        query_params=query or {},
        client=SimpleNamespace(host=host, port=1),
    )


def test_websocket_commands_go_through_the_same_gate() -> None:
    security = Security(SecurityPolicy(token="tok", commands=RateLimit(100.0, 200)))
    local = _fake_ws("127.0.0.1", {"token": "tok"})
    assert security.ws_command_error(local, "emg", None) is None
    no_token = _fake_ws("127.0.0.1")
    assert "Bearer" in str(security.ws_command_error(no_token, "emg", None))
    lease = security.leases.acquire("page-7")
    remote = _fake_ws("10.1.1.1", authorization="Bearer tok")
    assert security.ws_command_error(remote, "emg", lease.lease_id) is None
    refused = security.ws_command_error(local, "release", None)
    assert refused is not None and "'page-7'" in refused and refused.startswith("release:")
    assert security.ws_command_error(local, "estop", None) is None
