"""``/api/trials`` over HTTP: create, read, export, bad input, conflicts, restart."""

from __future__ import annotations

import io
import json
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi import FastAPI
from fastapi.testclient import TestClient

from controller.devices.emg.slider import SliderEmg
from controller.devices.simulated import SimulatedHand
from controller.runtime.console import Console
from controller.sim import PRESETS, SAMPLE_COLUMNS, read_csv, samples_to_csv_text, simulate
from controller.trials.service import TrialLimits, TrialService
from controller.trials.store import TrialStore
from server.routes import trials as trials_routes


@pytest.fixture(scope="module")
def console() -> Iterator[Console]:
    c = Console(SimulatedHand(), SliderEmg())
    c.start()
    yield c
    c.stop()


class _App:
    """An app with only the trials router, and a way to restart it on the same data dir."""

    def __init__(
        self, data_dir: Path, console: Console | None, limits: TrialLimits | None = None
    ) -> None:
        self.data_dir = data_dir
        self.console = console
        self.limits = limits
        self.store: TrialStore | None = None
        self.service: TrialService | None = None
        self.client: TestClient | None = None

    def start(self) -> TestClient:
        self.store = TrialStore(self.data_dir)
        self.service = TrialService(self.store, self.console, fast_mode="thread",
                                    flush_interval_s=0.1, limits=self.limits)  # fmt: skip
        self.service.start()
        app = FastAPI()
        app.state.trials = self.service
        app.include_router(trials_routes.router)
        self.client = TestClient(app)
        return self.client

    def stop(self) -> None:
        if self.client is not None:
            self.client.close()
        if self.service is not None:
            self.service.stop()
        if self.store is not None:
            self.store.close()


@pytest.fixture
def app(tmp_path: Path, console: Console) -> Iterator[_App]:
    a = _App(tmp_path / "data", console)
    a.start()
    yield a
    a.stop()


def _wait(client: TestClient, tid: str, timeout_s: float = 60.0) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    while True:
        body: dict[str, Any] = client.get(f"/api/trials/{tid}").json()
        if body["status"] in ("done", "aborted", "interrupted", "failed"):
            return body
        assert time.monotonic() < deadline, f"trial {tid} still {body['status']}"
        time.sleep(0.05)


def test_fast_trial_round_trip(app: _App) -> None:
    client = app.client
    assert client is not None
    doc = {**PRESETS["paper-grasp"], "seed": 5, "pace": "fast", "name": "api-fast"}
    r = client.post("/api/trials", json=doc)
    assert r.status_code == 201, r.text
    tid = r.json()["id"]
    assert r.headers["location"] == f"/api/trials/{tid}"
    body = _wait(client, tid)
    assert body["status"] == "done" and body["progress"] == 100.0
    assert body["protocol"]["emg"]["steps"][1] == [2.0, 0.6]
    assert body["snapshot"]["seed"] == 5 and body["metrics"]["summary"]["n_segments"] == 4

    expected = simulate(doc).columns
    csv = client.get(f"/api/trials/{tid}/samples")
    assert csv.status_code == 200 and csv.headers["content-type"].startswith("text/csv")
    assert csv.text == samples_to_csv_text(expected, names=SAMPLE_COLUMNS)

    js = client.get(f"/api/trials/{tid}/samples", headers={"accept": "application/json"})
    assert js.headers["content-type"] == "application/json"
    data = js.json()
    assert data["n"] == 10_000 and data["seq"][-1] == 9_999
    # JSON carries full precision (CSV has nine significant digits).
    np.testing.assert_array_equal(np.array(data["xi_hat_nmm"]), expected["xi_hat_nmm"])
    back = read_csv(io.StringIO(csv.text))
    np.testing.assert_allclose(back["xi_hat_nmm"], expected["xi_hat_nmm"], rtol=1e-8, atol=1e-12)
    assert client.get(f"/api/trials/{tid}/samples?format=json").json()["n"] == 10_000

    listed = client.get("/api/trials", params={"name": "api-"}).json()["trials"]
    assert [t["id"] for t in listed] == [tid] and listed[0]["summary"]["n_segments"] == 4
    assert client.get("/api/trials", params={"status": "running"}).json()["trials"] == []

    marker = client.post(f"/api/trials/{tid}/markers", json={"label": "touch", "t_s": 2.1})
    assert marker.status_code == 201
    assert client.get(f"/api/trials/{tid}").json()["markers"][0]["label"] == "touch"
    assert client.delete(f"/api/trials/{tid}").status_code == 204
    assert client.get(f"/api/trials/{tid}").status_code == 404


def test_bad_input_and_unknown_ids(app: _App) -> None:
    client = app.client
    assert client is not None
    r = client.post("/api/trials", json={"duration_s": -1})
    assert r.status_code == 422
    assert r.json()["detail"][0]["loc"] == ["body", "duration_s"]
    assert "duration_s" in r.json()["message"]
    r = client.post("/api/trials", json={"duration_s": 1, "object": {"stiffnes": 3}})
    assert r.status_code == 422 and "object.stiffnes" in r.json()["message"]
    r = client.post("/api/trials", json={"duration_s": 1, "pace": "slow"})
    assert r.status_code == 422 and "pace" in r.json()["message"]
    assert client.post("/api/trials", json=[1, 2]).status_code == 422
    assert client.post("/api/trials", content=b"{not json").status_code == 422
    assert client.get("/api/trials", params={"status": "finished"}).status_code == 422
    assert client.get("/api/trials", params={"limit": 0}).status_code == 422
    for method, path in (
        ("get", "/api/trials/nope"),
        ("get", "/api/trials/nope/samples"),
        ("post", "/api/trials/nope/abort"),
        ("post", "/api/trials/nope/stop"),
        ("delete", "/api/trials/nope"),
    ):
        resp = getattr(client, method)(path)
        assert resp.status_code == 404, (method, path, resp.status_code)
        assert "nope" in resp.json()["detail"]
    assert client.post("/api/trials/nope/markers", json={"label": "x"}).status_code == 404
    assert client.get("/api/trials").json()["trials"] == []  # nothing was created


def test_realtime_conflicts_markers_and_abort(app: _App) -> None:
    client = app.client
    assert client is not None
    doc = {"duration_s": 30, "pace": "realtime", "emg": {"kind": "steps", "steps": [[0, 0.5]]}}
    first = client.post("/api/trials", json=doc)
    assert first.status_code == 201
    tid = first.json()["id"]
    second = client.post("/api/trials", json=doc)
    assert second.status_code == 409 and tid in second.json()["detail"]
    assert client.post("/api/trials", json={"kind": "recording"}).status_code == 409
    assert client.delete(f"/api/trials/{tid}").status_code == 409
    time.sleep(0.3)
    m = client.post(f"/api/trials/{tid}/markers", json={"label": "squeeze"})
    assert m.status_code == 201 and m.json()["seq"] > 0
    assert client.post(f"/api/trials/{tid}/markers", json={"label": ""}).status_code == 422
    assert client.post(f"/api/trials/{tid}/stop").status_code == 409  # not a recording
    aborted = client.post(f"/api/trials/{tid}/abort")
    assert aborted.status_code == 200 and aborted.json()["status"] == "aborted"
    assert client.post(f"/api/trials/{tid}/abort").status_code == 409
    seq_csv = client.get(f"/api/trials/{tid}/samples").text.strip().splitlines()
    assert len(seq_csv) - 1 == aborted.json()["n_samples"] > 200
    # The live slot is free again.
    rec = client.post("/api/trials", json={"kind": "recording", "name": "page"})
    assert rec.status_code == 201 and rec.json()["kind"] == "recording"
    time.sleep(0.2)
    stopped = client.post(f"/api/trials/{rec.json()['id']}/stop")
    assert stopped.status_code == 200 and stopped.json()["status"] == "done"


def test_trials_survive_a_restart(tmp_path: Path) -> None:
    a = _App(tmp_path / "data", None)
    client = a.start()
    ids = []
    for seed in (1, 2):
        doc = {**PRESETS["paper-grasp"], "duration_s": 1.0, "seed": seed, "pace": "fast"}
        ids.append(client.post("/api/trials", json=doc).json()["id"])
    before = {tid: _wait(client, tid) for tid in ids}
    samples = {tid: client.get(f"/api/trials/{tid}/samples").text for tid in ids}
    listing = client.get("/api/trials").json()
    a.stop()

    b = _App(tmp_path / "data", None)
    client2 = b.start()
    try:
        assert client2.get("/api/trials").json() == listing
        for tid in ids:
            assert client2.get(f"/api/trials/{tid}").json() == before[tid]
            assert client2.get(f"/api/trials/{tid}/samples").text == samples[tid]
        assert json.loads(json.dumps(before[ids[0]]))["status"] == "done"
    finally:
        b.stop()


def test_realtime_without_a_live_session_is_a_conflict(tmp_path: Path) -> None:
    a = _App(tmp_path / "data", None)
    client = a.start()
    try:
        r = client.post("/api/trials", json={"duration_s": 1, "pace": "realtime"})
        assert r.status_code == 409 and "live" in r.json()["detail"]
    finally:
        a.stop()


def test_no_service_is_503() -> None:
    app = FastAPI()
    app.include_router(trials_routes.router)
    with TestClient(app) as client:
        assert client.get("/api/trials").status_code == 503


def test_state_changes_pass_the_gate_and_documents_may_be_large(app: _App) -> None:
    from server.security import install_security
    from server.settings import Settings

    gated = FastAPI()
    gated.state.trials = app.service
    gated.include_router(trials_routes.router)
    install_security(gated, Settings(token="s3cret", port=8000, viser_port=0))
    doc = {"duration_s": 0.1, "pace": "fast"}
    auth = {"Authorization": "Bearer s3cret"}
    with TestClient(gated, base_url="http://127.0.0.1:8000", client=("127.0.0.1", 50000)) as client:
        assert client.post("/api/trials", json=doc).status_code == 401
        assert client.get("/api/trials").status_code == 401  # reading needs it too
        assert client.get("/api/trials", headers=auth).status_code == 200
        ok = client.post("/api/trials", json=doc, headers=auth)
        assert ok.status_code == 201
        assert client.delete(f"/api/trials/{ok.json()['id']}").status_code == 401
        # A trial document may be up to 1 MiB (other bodies 64 KiB): 200 kB of EMG steps
        # (names are at most 200 characters) pass the gate.
        steps = [[round(i * 0.001234567891, 12), 0.123456789] for i in range(8_000)]
        big_doc = {**doc, "emg": {"kind": "steps", "steps": steps}}
        assert len(json.dumps(big_doc)) > 200_000
        big = client.post("/api/trials", json=big_doc, headers=auth)
        assert big.status_code == 201, big.text[:200]
        assert len(big.json()["protocol"]["emg"]["steps"]) == 8_000
        huge = client.post("/api/trials", json={**doc, "name": "n" * (1 << 20)}, headers=auth)
        assert huge.status_code == 413


def test_cli_runs_a_realtime_trial_on_a_server(
    app: _App, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    from server.cli import main
    from server.commands import trial as trial_cmd

    client = app.client
    assert client is not None
    monkeypatch.setattr(trial_cmd, "_client", lambda args: _Unclosed(client))
    doc = tmp_path / "rt.json"
    steps = {"kind": "steps", "steps": [[0, 0.1], [0.3, 0.5]]}
    doc.write_text(json.dumps({"duration_s": 0.6, "pace": "realtime", "emg": steps}))
    out = tmp_path / "rt.csv"
    assert main(["trial", "run", str(doc), "--server", "http://test", "--out", str(out)]) == 0
    captured = capsys.readouterr()
    assert "100.0%" in captured.err and "done" in captured.err
    assert "done, 600 samples" in captured.out
    back = read_csv(io.StringIO(out.read_text()))
    assert back["t_s"].shape == (600,) and back["emg"][0] == 0.1 and back["emg"][-1] == 0.5
    assert main(["trial", "list", "--server", "http://test"]) == 0
    assert "realtime" in capsys.readouterr().out
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"duration_s": 1, "colour": "red"}))
    assert main(["trial", "run", str(bad), "--server", "http://test"]) == 2
    assert "colour" in capsys.readouterr().err


class _Unclosed:
    """The test client as the CLI's ``httpx.Client`` (its ``with`` must not close it)."""

    def __init__(self, client: TestClient) -> None:
        self.client = client

    def __enter__(self) -> TestClient:
        return self.client

    def __exit__(self, *exc: object) -> None:
        return None


# -- bounds (issue 11, item 7) -------------------------------------------------------------------


def _field_error(r: Any) -> tuple[list[Any], str]:
    assert r.status_code == 422, r.text[:300]
    body = r.json()
    return body["detail"][0]["loc"], body["message"]


def test_document_bounds_name_the_field(app: _App) -> None:
    client = app.client
    assert client is not None
    # samples: 3600 s at 10 kHz = 36 M > the default 20 M
    loc, msg = _field_error(
        client.post("/api/trials", json={"duration_s": 3600, "rate_hz": 10000, "pace": "fast"})
    )
    assert loc == ["body", "duration_s"] and "36000000 samples" in msg
    assert "at most 20000000 (max_trial_samples)" in msg
    # names: at most 200 characters (trials, recordings, markers)
    loc, msg = _field_error(client.post("/api/trials", json={"duration_s": 1, "name": "n" * 201}))
    assert loc == ["body", "name"] and "200" in msg
    loc, _ = _field_error(client.post("/api/trials", json={"kind": "recording", "name": "n" * 201}))
    assert loc == ["body", "name"]
    # EMG steps: at most 10 000
    steps = [[i * 0.01, 0.5] for i in range(10_001)]
    loc, msg = _field_error(
        client.post("/api/trials", json={"duration_s": 1, "emg": {"kind": "steps", "steps": steps}})
    )
    assert loc == ["body", "emg", "steps"] and "10000" in msg
    # a live trial or recording longer than max_recording_s (default 1 h)
    loc, msg = _field_error(
        client.post("/api/trials", json={"kind": "recording", "max_duration_s": 3601})
    )
    assert loc == ["body", "max_duration_s"] and "max_recording_s" in msg
    assert client.get("/api/trials").json()["trials"] == []  # nothing was created
    ok = client.post("/api/trials", json={"duration_s": 1, "name": "n" * 200, "pace": "fast"})
    assert ok.status_code == 201 and ok.json()["name"] == "n" * 200
    assert _wait(client, ok.json()["id"])["status"] == "done"
    label = client.post(f"/api/trials/{ok.json()['id']}/markers", json={"label": "x" * 201})
    assert label.status_code == 422


def test_deployment_limits_come_from_the_service(tmp_path: Path, console: Console) -> None:
    a = _App(tmp_path / "data", console, TrialLimits(max_samples=50_000, max_recording_s=2.0))
    client = a.start()
    try:
        loc, msg = _field_error(
            client.post("/api/trials", json={"duration_s": 6, "rate_hz": 10000, "pace": "fast"})
        )
        assert loc == ["body", "duration_s"] and "60000 samples" in msg
        # a realtime trial counts at the loop's rate (1 kHz here) and is a live trial
        loc, msg = _field_error(
            client.post("/api/trials", json={"duration_s": 3, "pace": "realtime"})
        )
        assert loc == ["body", "duration_s"] and "at most 2 s (max_recording_s)" in msg
        assert client.post("/api/trials", json={"duration_s": 5, "pace": "fast"}).status_code == 201
    finally:
        a.stop()


def test_a_recording_without_max_duration_stops_at_max_recording_s(
    tmp_path: Path, console: Console
) -> None:
    a = _App(tmp_path / "data", console, TrialLimits(max_recording_s=0.5))
    client = a.start()
    try:
        r = client.post("/api/trials", json={"kind": "recording", "name": "forever?"})
        assert r.status_code == 201, r.text
        assert r.json()["protocol"]["max_duration_s"] == 0.5
        body = _wait(client, r.json()["id"], timeout_s=20)
        assert body["status"] == "done" and body["n_samples"] == 500  # 0.5 s at 1 kHz
        assert [e["kind"] for e in body["events"]] == ["max_duration"]
        loc, _ = _field_error(
            client.post("/api/trials", json={"kind": "recording", "max_duration_s": 0.6})
        )
        assert loc == ["body", "max_duration_s"]
    finally:
        a.stop()


def test_queued_trials_are_bounded(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import threading

    from controller.trials import fast_runner

    release = threading.Event()

    def held(data_dir: str, trial_id: str, document: Any) -> int:  # the worker is busy
        release.wait(30)
        return 0

    monkeypatch.setattr(fast_runner, "execute_fast_trial", held)
    a = _App(tmp_path / "data", None, TrialLimits(max_queued=2))
    client = a.start()
    doc = {"duration_s": 1.0, "pace": "fast"}
    try:
        answers = [client.post("/api/trials", json=doc) for _ in range(6)]  # bounded flood
        assert [r.status_code for r in answers] == [201, 201, 429, 429, 429, 429]
        assert all(r.headers["retry-after"] == "1" for r in answers[2:])
        assert "2 fast trials are already waiting" in answers[2].json()["detail"]
        assert "max_queued_trials = 2" in answers[2].json()["detail"]
        assert len(client.get("/api/trials").json()["trials"]) == 2  # none stored
        client.post(f"/api/trials/{answers[0].json()['id']}/abort")
        assert client.post("/api/trials", json=doc).status_code == 201  # room again
    finally:
        release.set()
        a.stop()
