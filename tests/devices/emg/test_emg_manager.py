"""EmgManager (source switching, calibration flow) and its routes (server/routes/emg.py)."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import pytest
import serial
from emg_rigs import poll, wait_until
from fastapi import FastAPI
from fastapi.testclient import TestClient

from controller.core.emg import EmgFilterParams, EmgProcessor
from controller.devices.emg.factory import ApiUrlPolicy, make_emg_source
from controller.devices.emg.manager import EmgConflictError, EmgManager
from controller.devices.emg.script import synthetic_emg
from controller.devices.emg.serial_emg import SerialEmg, format_line
from server.routes.emg import router

RATE = 1000.0


class LoopFactory:
    """``loop`` (or ``serial://loop://``) -> a raw SerialEmg over pyserial's loop:// (the test
    writes its lines)."""

    def __init__(self) -> None:
        self.port: serial.SerialBase | None = None

    def __call__(self, url: str):
        if url not in ("loop", "serial://loop://"):
            return make_emg_source(url)
        port = serial.serial_for_url("loop://", timeout=0.05)
        self.port = port
        return SerialEmg("loop://", rate_hz=RATE, port_factory=lambda: port)

    def feed(self, x: np.ndarray, t0_us: int = 0) -> None:
        assert self.port is not None
        self.port.write(b"".join(format_line(t0_us + i * 1000, [v]) for i, v in enumerate(x)))


@pytest.fixture
def manager() -> Iterator[tuple[EmgManager, LoopFactory]]:
    factory = LoopFactory()
    mgr = EmgManager(factory=factory)
    mgr.open()
    try:
        yield mgr, factory
    finally:
        mgr.close()


def _record(mgr: EmgManager, factory: LoopFactory, phase: str, x: np.ndarray) -> dict:
    mgr.start_calibration(phase, 2.0)
    factory.feed(x)
    assert wait_until(lambda: phase in mgr.calibration_status()["results"], timeout_s=10.0)
    return mgr.calibration_status()["results"][phase]


def test_calibration_flow_maps_rest_and_max_to_0_and_1(manager) -> None:
    mgr, factory = manager
    mgr.set_source("loop")
    assert mgr.kind == "serial" and mgr.set_level is None  # the slider is not active
    rest_x = synthetic_emg([[0, 0.0]], rate_hz=RATE, duration_s=2.5, seed=1)
    max_x = synthetic_emg([[0, 1.0]], rate_hz=RATE, duration_s=2.5, seed=2)
    rest = _record(mgr, factory, "rest", rest_x)
    top = _record(mgr, factory, "max", max_x)
    assert rest["n_samples"] == 1600  # 2 s at 1 kHz less the first 20 %

    # Independent check: the same samples through a fresh processor, averaged the same way.
    # (The recordings continue the live filter state, so allow 3 % for the start-up.)
    fresh = EmgProcessor(EmgFilterParams())
    expected_rest = float(np.mean(fresh.envelope(rest_x)[400:2000]))
    assert rest["level"] == pytest.approx(expected_rest, rel=0.03)
    assert top["level"] > 10 * rest["level"]

    status = mgr.apply_calibration()
    assert status["applied"] == {"rest": rest["level"], "max": top["level"]}
    proc = mgr.active.processor  # type: ignore[attr-defined]
    assert float(proc.normalise(rest["level"])) == 0.0
    assert float(proc.normalise(top["level"])) == pytest.approx(1.0)
    factory.feed(synthetic_emg([[0, 1.0]], rate_hz=RATE, duration_s=1.0, seed=3), 10**7)
    assert wait_until(lambda: mgr.active.stats()["lines"] >= 6000)  # type: ignore[union-attr]
    assert poll(mgr).level == pytest.approx(1.0, abs=0.3)  # one sample: ripple ~12 %


def test_calibration_refusals(manager) -> None:
    mgr, factory = manager
    with pytest.raises(EmgConflictError, match="does not deliver raw EMG"):
        mgr.start_calibration("rest", 3.0)  # the slider
    with pytest.raises(ValueError, match="phase"):
        mgr.start_calibration("nap", 3.0)
    for bad in (1.0, 6.0, float("nan")):
        with pytest.raises(ValueError, match="duration_s"):
            mgr.start_calibration("rest", bad)
    mgr.set_source("loop")
    with pytest.raises(EmgConflictError, match="record the rest and max phase first"):
        mgr.apply_calibration()
    mgr.start_calibration("rest", 2.0)
    with pytest.raises(EmgConflictError, match="still running"):
        mgr.start_calibration("max", 2.0)
    with pytest.raises(EmgConflictError, match="recording is running"):
        mgr.set_source("slider")
    assert mgr.cancel_calibration()["state"] == "idle"
    # the operator squeezed during "rest" and relaxed during "max"
    _record(mgr, factory, "max", synthetic_emg([[0, 0.0]], rate_hz=RATE, duration_s=2.5))
    _record(mgr, factory, "rest", synthetic_emg([[0, 1.0]], rate_hz=RATE, duration_s=2.5))
    with pytest.raises(EmgConflictError, match="must exceed rest"):
        mgr.apply_calibration()


def test_a_stale_recording_fails() -> None:
    now = [0.0]
    factory = LoopFactory()
    mgr = EmgManager(factory=factory, clock=lambda: now[0])
    mgr.open()
    try:
        mgr.set_source("loop")
        mgr.start_calibration("rest", 2.0)
        assert mgr.calibration_status()["state"] == "recording"
        now[0] = 4.5  # duration + 2.5 s with no samples
        status = mgr.calibration_status()
        assert status["state"] == "failed" and "stale" in status["error"]
    finally:
        mgr.close()


def test_switching_sources_keeps_the_old_one_on_failure(manager) -> None:
    mgr, _ = manager
    mgr.slider.set_level(0.7)
    assert mgr.set_level is not None and poll(mgr).level == 0.7
    with pytest.raises(ValueError, match="unknown EMG source"):
        mgr.set_source("bogus")
    with pytest.raises(ValueError, match="cannot open EMG source"):
        mgr.set_source("lsl:h7-nobody-here?timeout=0.2")
    assert mgr.url == "slider" and poll(mgr).level == 0.7
    info = mgr.set_source("loop")
    assert info["kind"] == "serial" and info["calibratable"] is True
    assert info["processing"]["delay_ms"] < 30.0
    mgr.set_source("slider")
    assert mgr.active is mgr.slider and poll(mgr).level == 0.7


@pytest.fixture
def client(manager) -> Iterator[tuple[TestClient, LoopFactory]]:
    app = FastAPI()
    app.include_router(router)
    app.state.emg_manager = manager[0]
    # the API's URL rules, with pyserial URLs allowed (the test's loop://)
    app.state.emg_url_policy = ApiUrlPolicy(script_dir=None, allow_url_handlers=True)
    with TestClient(app) as c:
        yield c, manager[1]


def test_routes(client) -> None:
    c, factory = client
    body = c.get("/api/emg/sources").json()
    assert {k["kind"] for k in body["kinds"]} == {"slider", "script", "lsl", "brainflow", "serial"}
    assert body["active"]["kind"] == "slider"

    assert c.put("/api/emg/source", json={"url": "bogus"}).status_code == 422
    detail = c.put("/api/emg/source", json={"url": "bogus"}).json()["detail"]
    # 422 answers have FastAPI's shape: a list of errors, each naming its field.
    assert detail[0]["loc"] == ["body", "url"] and "unknown EMG source" in detail[0]["msg"]
    assert c.put("/api/emg/source", json={"url": ""}).status_code == 422
    assert c.put("/api/emg/source", json={"url": "slider", "x": 1}).status_code == 422
    r = c.post("/api/emg/calibration/start", json={"phase": "rest", "duration_s": 2})
    assert r.status_code == 409 and "raw EMG" in r.json()["detail"]

    assert c.put("/api/emg/source", json={"url": "serial://loop://"}).json()["kind"] == "serial"
    for bad in ({"phase": "nap"}, {"phase": "rest", "duration_s": 9}, {"phase": "max", "s": 1}):
        assert c.post("/api/emg/calibration/start", json=bad).status_code == 422
    assert c.post("/api/emg/calibration/apply").status_code == 409

    for phase, level in (("rest", 0.0), ("max", 1.0)):
        r = c.post("/api/emg/calibration/start", json={"phase": phase, "duration_s": 2})
        assert r.status_code == 202 and r.json()["state"] == "recording"
        assert c.put("/api/emg/source", json={"url": "slider"}).status_code == 409
        factory.feed(synthetic_emg([[0, level]], rate_hz=RATE, duration_s=2.2, seed=7))
        assert wait_until(
            lambda p=phase: p in c.get("/api/emg/calibration").json()["results"],  # type: ignore[misc]
            timeout_s=10,
        )
    status = c.get("/api/emg/calibration").json()
    assert status["ready"] is True and status["state"] == "idle"
    applied = c.post("/api/emg/calibration/apply").json()["applied"]
    assert applied["max"] > 10 * applied["rest"] > 0


def test_routes_without_the_service() -> None:
    app = FastAPI()
    app.include_router(router)
    with TestClient(app) as c:
        assert c.get("/api/emg/sources").status_code == 503
