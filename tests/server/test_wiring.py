"""The console app as ``create_app`` wires it: EMG manager, trials, LSL outlet, the one
security gate (REST, websocket, EMG routes), error bodies, health sections, console choice."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
from fastapi.testclient import TestClient

from controller.devices.emg.manager import EmgManager
from server.app import create_app
from server.cli import build_parser, main
from server.commands import UsageError
from server.commands.serve import settings_from_args
from server.consoles import build_console, build_process_console, select_console_factory
from server.settings import Settings
from tests.server.conftest import wait_for

LOCAL = ("127.0.0.1", 51001)
REMOTE = ("10.20.30.40", 51002)
MYOHAND = Path(sys.executable).with_name("myohand")


@pytest.fixture
def lsl_on_this_machine(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> str:
    """A unique stream name; LSL kept to this host when liblsl has not been used yet."""
    cfg = tmp_path / "lsl_api.cfg"
    cfg.write_text("[multicast]\nResolveScope = machine\n\n[lab]\nKnownPeers = {127.0.0.1}\n")
    if "LSLAPICFG" not in os.environ:
        monkeypatch.setenv("LSLAPICFG", str(cfg))
    return f"myohand-test-{uuid.uuid4().hex[:10]}"


@pytest.fixture
def wired(settings_for: Any) -> Iterator[tuple[TestClient, TestClient]]:
    """The default app under its lifespan: a loopback client and a remote one (same app)."""
    app = create_app(settings_for())
    with TestClient(app, client=LOCAL) as local:
        # Not entered: it shares the running app (one lifespan, one console).
        remote = TestClient(app, client=REMOTE)
        yield local, remote
        remote.close()


# ---------------------------------------------------------------------------- EMG
def test_the_emg_manager_is_the_loop_source_and_switches_at_run_time(
    server: Any, settings_for: Any
) -> None:
    # Thread mode, to see the objects themselves (in process mode the manager is in the
    # loop's process and the routes get its remote face: tests/controller/runtime).
    with server(settings_for(loop_process=False)) as srv:
        base = srv.base
        console = srv.console
        manager = srv.app.state.emg_manager
        assert isinstance(manager, EmgManager)
        assert console.emg is manager and console.loop.emg is manager

        def alpha() -> float:
            return float(httpx.get(base + "/api/state").json()["sample"]["alpha_nmm"])

        assert httpx.put(base + "/api/emg", json={"level": 1.0}).status_code == 204
        assert wait_for(lambda: alpha() == -150.0)  # eq. 37: -50 * 1.0 - 100
        assert httpx.get(base + "/api/emg/sources").json()["active"]["url"] == "slider"

        r = httpx.put(base + "/api/emg/source", json={"url": "brainflow:synthetic"}, timeout=20)
        assert r.status_code == 200, r.text
        assert r.json()["kind"] == "brainflow"
        emg = httpx.get(base + "/api/health").json()["emg"]
        assert (emg["kind"], emg["url"]) == ("brainflow", "brainflow:synthetic")
        assert emg["settable"] is False
        refused = httpx.put(base + "/api/emg", json={"level": 0.5})
        assert refused.status_code == 409 and "brainflow" in refused.json()["detail"]
        # A realtime trial sets the level, so it needs the slider: refused, the loop untouched.
        doc = {"duration_s": 0.2, "pace": "realtime", "emg": {"kind": "steps", "steps": [[0, 0.3]]}}
        trial = httpx.post(base + "/api/trials", json=doc)
        assert trial.status_code == 409 and "slider" in trial.json()["detail"]

        bad = httpx.put(base + "/api/emg/source", json={"url": "carrier-pigeon:1"})
        assert bad.status_code == 422
        assert bad.json()["detail"][0]["loc"] == ["body", "url"]
        assert manager.kind == "brainflow"  # a refused switch keeps the source

        back = httpx.put(base + "/api/emg/source", json={"url": "slider"})
        assert back.status_code == 200 and back.json()["kind"] == "slider"
        assert httpx.put(base + "/api/emg", json={"level": 0.4}).status_code == 204
        assert wait_for(lambda: alpha() == -120.0)
        assert manager.slider.level == 0.4
        assert httpx.get(base + "/api/health").json()["emg"]["settable"] is True
        # The live trial drives the same slider through the manager.
        doc["emg"] = {"kind": "steps", "steps": [[0, 0.6]]}
        trial = httpx.post(base + "/api/trials", json=doc)
        assert trial.status_code == 201, trial.text
        tid = trial.json()["id"]
        assert wait_for(
            lambda: httpx.get(f"{base}/api/trials/{tid}").json()["status"] == "done", 20.0
        )
        samples = httpx.get(f"{base}/api/trials/{tid}/samples?format=json").json()
        assert samples["n"] == 200 and set(samples["emg"]) == {0.6}
        assert manager.slider.level == 0.4  # restored after the trial


@pytest.mark.parametrize(
    "url",
    ["slider", "lsl:MyEMG", "lsl-type:EMG", "brainflow:synthetic", "serial:///dev/ttyACM0"],
)
def test_serve_accepts_every_emg_source_url(url: str) -> None:
    settings = settings_from_args(build_parser().parse_args(["serve", "--emg", url]))
    assert settings.emg == url
    manager = EmgManager(url)  # what build_console makes of it (built, not opened)
    assert manager.url == url and manager.kind == url.split(":")[0].replace("lsl-type", "lsl")


def test_serve_runs_with_brainflow_emg_an_lsl_outlet_and_json_logs(
    tmp_path: Path, lsl_on_this_machine: str
) -> None:
    import pylsl

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = int(s.getsockname()[1])
    log = tmp_path / "serve.log"
    env = {k: v for k, v in os.environ.items() if k != "MYOHAND_TOKEN"}
    env["MYOHAND_LSL_OUTLET_NAME"] = lsl_on_this_machine
    argv = [str(MYOHAND), "serve", "--port", str(port), "--viser-port", "0",
            "--data-dir", str(tmp_path / "data"), "--emg", "brainflow:synthetic",
            "--lsl-outlet", "--log-format", "json"]  # fmt: skip
    with log.open("wb") as out:
        # Ctrl-C's default disposition even when the tests run in a background job (its shell
        # ignores SIGINT for what it starts, and an ignored signal is inherited).
        proc = subprocess.Popen(
            argv,
            stdout=out,
            stderr=subprocess.STDOUT,
            env=env,
            preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
        )
    try:

        def healthy() -> bool:
            assert proc.poll() is None, log.read_text()[-2000:]
            try:
                return httpx.get(f"http://127.0.0.1:{port}/api/health", timeout=1).is_success
            except httpx.HTTPError:
                return False

        assert wait_for(healthy, 60.0), log.read_text()[-2000:]
        health = httpx.get(f"http://127.0.0.1:{port}/api/health").json()
        assert health["emg"]["kind"] == "brainflow" and health["emg"]["settable"] is False
        assert health["lsl_outlet"]["name"] == lsl_on_this_machine
        found = pylsl.resolve_byprop("name", lsl_on_this_machine, 1, 10.0)
        assert found and found[0].channel_count() == 4
        inlet = pylsl.StreamInlet(found[0])
        chunk: list[list[float]] = []
        deadline = time.monotonic() + 10.0
        while len(chunk) < 50 and time.monotonic() < deadline:
            data, _ = inlet.pull_chunk(timeout=0.2)
            chunk.extend(data)
        assert len(chunk) >= 50
        # Target = -alpha >= 100 N.mm (eq. 37 with E >= 0): the console's set point.
        assert all(row[1] >= 100.0 - 1e-3 for row in chunk)
    finally:
        proc.send_signal(signal.SIGINT)
        code = proc.wait(30)
    # Ctrl-C: uvicorn shuts down cleanly, then re-raises the signal; myohand exits 130.
    assert code == 130, log.read_text()[-2000:]
    lines = [line for line in log.read_text().splitlines() if line.strip()]
    # Every Python log line is one JSON object; liblsl (C++) writes its own few lines.
    records = [json.loads(line) for line in lines if line.startswith("{")]
    assert all(".cpp:" in line for line in lines if not line.startswith("{"))
    assert any("console on http://127.0.0.1" in r["message"] for r in records)
    assert all({"ts", "level", "logger", "message"} <= set(r) for r in records)


def test_the_lsl_outlet_is_a_service_off_by_default(
    server: Any, settings_for: Any, lsl_on_this_machine: str
) -> None:
    import pylsl

    # Off by default: test_health_has_every_section_the_page_and_operators_read (the default
    # app has no lsl_outlet service, and /api/health no such section).
    with server(settings_for(lsl_outlet=True, lsl_outlet_name=lsl_on_this_machine)) as srv:
        found = pylsl.resolve_byprop("name", lsl_on_this_machine, 1, 10.0)
        assert found, "the console's LSL stream was not found"
        inlet = pylsl.StreamInlet(found[0])
        inlet.open_stream(5.0)
        rows: list[list[float]] = []
        deadline = time.monotonic() + 10.0
        while len(rows) < 100 and time.monotonic() < deadline:
            data, _ = inlet.pull_chunk(timeout=0.2)
            rows.extend(data)
        assert len(rows) >= 100
        # Slider at rest: alpha = -100 N.mm, so the target channel reads +100 once the
        # supervisor's slew limit (5000 N.mm/s: 5 N.mm a tick) has ramped it up from 0 at
        # start-up; the outlet sends every sample from the loop's first tick.
        targets = np.array([row[1] for row in rows])
        assert np.all(np.diff(targets) >= -1e-6) and np.all(np.diff(targets) <= 5.0 + 1e-6)
        settled = targets[np.argmax(targets >= 100.0 - 1e-3) :]
        assert targets[-1] == pytest.approx(100.0, abs=1e-3)
        assert np.all(np.abs(settled - 100.0) < 1e-3)
        outlet = httpx.get(srv.base + "/api/health").json()["lsl_outlet"]
        assert outlet["running"] is True and outlet["samples_sent"] >= 100
    assert srv.app.state.ctx is None


# ---------------------------------------------------------------------------- security
def test_a_non_loopback_host_without_a_token_is_refused_with_exit_2(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.delenv("MYOHAND_TOKEN", raising=False)
    assert main(["serve", "--host", "0.0.0.0", "--port", "0", "--viser-port", "0"]) == 2
    err = capsys.readouterr().err
    assert "0.0.0.0" in err and "MYOHAND_TOKEN" in err and "refusing" in err
    short = build_parser().parse_args(["serve", "--host", "0.0.0.0", "--token", "t0k"])
    with pytest.raises(UsageError, match="at least 16"):
        settings_from_args(short)
    token = "k3Q9-lab-token-2026"
    args = build_parser().parse_args(["serve", "--host", "0.0.0.0", "--token", token])
    assert settings_from_args(args).token == token
    # Settings themselves describe; the one refusal is server.security.check_bind_allowed.
    assert Settings(host="0.0.0.0").is_loopback is False


def test_one_gate_for_rest_emg_trials_and_websocket_commands(
    wired: tuple[TestClient, TestClient],
) -> None:
    local, remote = wired
    # Nobody holds the lease: the loopback client operates, the remote one observes.
    assert local.put("/api/emg", json={"level": 0.2}).status_code == 204
    for method, path, body in (
        ("PUT", "/api/emg", {"level": 0.5}),
        ("PUT", "/api/emg/source", {"url": "slider"}),
        ("POST", "/api/emg/calibration/start", {"phase": "rest"}),
        ("POST", "/api/emg/calibration/cancel", None),
        ("POST", "/api/trials", {"duration_s": 0.1, "pace": "fast"}),
        ("DELETE", "/api/trials/nope", None),
        ("PUT", "/api/controller", {"epsilon": 0.004, "rho": 0.02}),
    ):
        r = remote.request(method, path, json=body)
        assert r.status_code == 403 and r.json()["code"] == "observer", (path, r.text)
    assert remote.get("/api/emg/calibration").status_code == 200  # reads stay open

    console = local.app.state.ctx.console  # type: ignore[attr-defined]
    with remote.websocket_connect("/ws/telemetry") as ws:
        ws.send_json({"type": "emg", "level": 0.7})
        assert "observers cannot change state" in _next(ws, "error")["message"]
        lease = remote.post("/api/operator/lease", json={"client_id": "remote-page"}).json()
        ws.send_json({"type": "lease", "lease_id": lease["lease_id"]})
        ws.send_json({"type": "emg", "level": 0.7})
        assert wait_for(lambda: console.emg_level() == 0.7)
    section = local.get("/api/health").json()["security"]
    assert section["lease_holder"] == "remote-page" and section["token_required"] is False
    with local.websocket_connect("/ws/telemetry") as ws:
        ws.send_json({"type": "release"})  # the lease is held by the remote page
        assert "'remote-page'" in _next(ws, "error")["message"]
        ws.send_json({"type": "estop"})  # stopping is never gated by the lease
        assert wait_for(lambda: console.safety()["tripped"] is True)
    with remote.websocket_connect(f"/ws/telemetry?lease={lease['lease_id']}") as ws:
        ws.send_json({"type": "reset"})
        assert wait_for(lambda: console.safety()["tripped"] is False)
    assert console.emg_level() == 0.7
    refusals = local.get("/api/health").json()["security"]["refusals"]
    assert refusals["observer"] == 8 and refusals["lease_held"] == 1
    # The trip was counted from the lifespan on, not from the first scrape.
    metrics = local.get("/metrics").text
    assert 'myohand_safety_trips_by_cause_total{cause="estop"} 1.0' in metrics


def _next(ws: Any, kind: str, limit: int = 500) -> dict[str, Any]:
    for _ in range(limit):
        frame: dict[str, Any] = ws.receive_json()
        if frame.get("type") == kind:
            return frame
    raise AssertionError(f"no {kind} frame in {limit} frames")


def test_cors_is_closed_unless_origins_are_configured(settings_for: Any) -> None:
    preflight = {
        "Origin": "http://lab.example:9000",
        "Access-Control-Request-Method": "DELETE",
        "Access-Control-Request-Headers": "x-myohand-lease",
    }
    closed = TestClient(create_app(settings_for()), client=LOCAL)
    r = closed.options("/api/trials/abc", headers=preflight)
    assert "access-control-allow-origin" not in r.headers
    opened = TestClient(
        create_app(settings_for(allowed_origins=("http://lab.example:9000",))), client=LOCAL
    )
    r = opened.options("/api/trials/abc", headers=preflight)
    assert r.status_code == 200
    assert r.headers["access-control-allow-origin"] == "http://lab.example:9000"
    assert "DELETE" in r.headers["access-control-allow-methods"]
    assert "x-myohand-lease" in r.headers["access-control-allow-headers"].lower()


# ---------------------------------------------------------------------------- error bodies
def test_every_4xx_body_has_its_documented_shape(wired: tuple[TestClient, TestClient]) -> None:
    local, _ = wired
    spec = local.get("/openapi.json").json()
    schemas = spec["components"]["schemas"]

    def detail_type(response: dict[str, Any]) -> str | None:
        ref = response.get("content", {}).get("application/json", {}).get("schema", {})
        if "$ref" not in ref:
            return None
        detail = schemas[ref["$ref"].rsplit("/", 1)[-1]]["properties"]["detail"]
        return str(detail.get("type"))

    declared = 0
    for item in spec["paths"].values():
        for operation in item.values():
            for code, response in operation.get("responses", {}).items():
                kind = detail_type(response) if code.startswith("4") else None
                if kind is None:
                    continue
                declared += 1
                assert kind == ("array" if code == "422" else "string"), (code, operation)
    assert declared > 20

    cases = [
        ("PUT", "/api/plant", {"k_scale": 5e-324}, 422, "k_scale"),
        ("PUT", "/api/plant", {"c_scale": 5.01}, 422, "c_scale"),
        ("PUT", "/api/controller", {"epsilon": 0.00408, "rho": 1e-9}, 422, "rho"),
        ("PUT", "/api/emg/source", {"url": "nope"}, 422, "url"),
        ("POST", "/api/trials", {"duration_s": -1, "pace": "fast"}, 422, "duration_s"),
        ("POST", "/api/emg/calibration/apply", None, 409, None),
        ("GET", "/api/trials/nope", None, 404, None),
    ]
    for method, path, body, status, field in cases:
        r = local.request(method, path, json=body)
        assert r.status_code == status, (path, r.text)
        detail = r.json()["detail"]
        if status == 422:
            assert isinstance(detail, list) and field in detail[0]["loc"], (path, detail)
            assert {"loc", "msg", "type"} <= set(detail[0])
        else:
            assert isinstance(detail, str) and detail
    ok = local.put("/api/plant", json={"k_scale": 5.0, "c_scale": 0.2})
    assert ok.status_code == 200 and ok.json() == {"k_scale": 5.0, "c_scale": 0.2}
    local.put("/api/plant", json={})


# ---------------------------------------------------------------------------- health
def test_health_has_every_section_the_page_and_operators_read(
    wired: tuple[TestClient, TestClient],
) -> None:
    local, _ = wired
    health = local.get("/api/health").json()
    assert health["status"] == "ok"
    assert health["trials"]["running"] is True and health["trials"]["live_trial"] is None
    assert health["emg"]["kind"] == "slider" and health["emg"]["url"] == "slider"
    assert health["scene"] == {"running": False, "port": None}  # --viser-port 0
    security = health["security"]
    assert security["gate"] is True and security["lease_mode"] == "remote"
    assert security["lease_holder"] is None and security["token_required"] is False
    assert "lsl_outlet" not in health
    assert "lsl_outlet" not in local.app.state.ctx.services  # type: ignore[attr-defined]
    console = local.app.state.ctx.console  # type: ignore[attr-defined]
    assert health["hand"]["kind"] == "sim" and console.hand_info()["kind"] == "sim"


# ---------------------------------------------------------------------------- console choice
def test_the_loop_runs_in_its_own_process_unless_told_otherwise() -> None:
    assert select_console_factory(Settings()) is build_process_console
    assert select_console_factory(Settings(loop_process=False)) is build_console
    cpus = sorted(os.sched_getaffinity(0))
    with pytest.raises(ValueError, match=r"loop_cpu 4096 is not one of the CPUs"):
        create_app(Settings(loop_cpu=4096))
    create_app(Settings(loop_cpu=cpus[0]))  # a CPU it may use is accepted
