"""The trials component inside the whole console app (lifespan, loop, websocket page)."""

from __future__ import annotations

import time
from pathlib import Path

from fastapi.testclient import TestClient

from server.app import COMPONENTS, create_app
from server.routes import trials as trials_routes
from server.settings import Settings


def test_realtime_trial_records_every_sample_while_the_page_streams(tmp_path: Path) -> None:
    settings = Settings(allowed_hosts=("testserver",), viser_port=0, data_dir=tmp_path / "data")
    # The console's own component list carries the trials service (one line).
    (trials,) = (c for c in COMPONENTS if c.name == "trials")
    assert trials.router is trials_routes.router and trials.service is trials_routes.make_service
    app = create_app(settings)
    # A loopback client: the operator while nobody holds the lease (TestClient's default
    # address, "testclient", is a remote observer to the gate).
    with TestClient(app, client=("127.0.0.1", 50000)) as client:
        doc = {"duration_s": 1.0, "pace": "realtime", "name": "with-page",
               "emg": {"kind": "steps", "steps": [[0, 0.4], [0.5, 0.9]]}}  # fmt: skip
        with client.websocket_connect("/ws/telemetry") as ws:
            r = client.post("/api/trials", json=doc)
            assert r.status_code == 201, r.text
            tid = r.json()["id"]
            frames = 0
            deadline = time.monotonic() + 30
            while client.get(f"/api/trials/{tid}").json()["status"] in ("queued", "running"):
                assert time.monotonic() < deadline
                frame = ws.receive_json()
                frames += frame.get("type") == "samples"
        body = client.get(f"/api/trials/{tid}").json()
        assert body["status"] == "done", body["error"]
        assert frames > 0
        js = client.get(f"/api/trials/{tid}/samples?format=json").json()
        assert js["seq"] == list(range(1000))  # every loop sample, contiguous
        assert js["emg"][0] == 0.4 and js["emg"][-1] == 0.9
        assert body["snapshot"]["hand_kind"] == "sim"
        assert body["snapshot"]["design"]["F_eps"] is not None
