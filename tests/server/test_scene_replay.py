"""Replay in the 3D view: ``PUT/DELETE /api/scene/replay`` and ``GET /api/scene`` in the whole
console app, the feeder's source switching between a stored trial and the live ring."""

from __future__ import annotations

import io
import math
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient
from scipy.spatial.transform import Rotation

from bench._serve import free_port
from controller.sim import read_csv
from server.app import COMPONENTS, create_app
from server.settings import Settings
from server.view import routes as scene_routes

# A loopback client is the operator while nobody holds the lease (server.security).
CLIENT = ("127.0.0.1", 50000)
# The trial's object differs from the live one (settings: sponge at 0.35 rad), so the test
# can tell which one the view draws.
TRIAL_DOC: dict[str, Any] = {
    "duration_s": 1.0,
    "pace": "fast",
    "name": "scene-replay",
    "seed": 3,
    "object": {"kind": "rigid", "contact_rad": 0.5},
    "emg": {"kind": "steps", "steps": [[0, 0.3], [0.4, 0.9]]},
}


def wait_done(client: TestClient, tid: str) -> dict[str, Any]:
    deadline = time.monotonic() + 60.0
    while True:
        body: dict[str, Any] = client.get(f"/api/trials/{tid}").json()
        if body["status"] not in ("queued", "running"):
            return body
        assert time.monotonic() < deadline, "trial did not finish"
        time.sleep(0.05)


def nearest_row(csv: dict[str, np.ndarray], t_s: float) -> int:
    """Index of the CSV row nearest ``t_s`` (an independent linear scan)."""
    return int(np.argmin(np.abs(csv["t_s"] - t_s)))


@pytest.fixture(scope="module")
def app_client(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[TestClient, str]]:
    """The console app without a 3D view, and one finished fast trial in its store."""
    data = tmp_path_factory.mktemp("scene-replay")
    settings = Settings(
        allowed_hosts=("testserver",), viser_port=0, data_dir=data / "data", web_dir=data / "no-web"
    )
    with TestClient(create_app(settings), client=CLIENT) as client:
        r = client.post("/api/trials", json=TRIAL_DOC)
        assert r.status_code == 201, r.text
        tid = r.json()["id"]
        assert wait_done(client, tid)["status"] == "done"
        yield client, tid


def source_of(client: TestClient) -> scene_routes.SceneSource:
    source = client.app.state.ctx.services["scene_source"]  # type: ignore[attr-defined]
    assert isinstance(source, scene_routes.SceneSource)
    return source


def csv_of(client: TestClient, tid: str) -> dict[str, np.ndarray]:
    r = client.get(f"/api/trials/{tid}/samples")
    assert r.status_code == 200
    return read_csv(io.StringIO(r.text))


def test_the_source_component_precedes_the_scene_and_its_routes_are_served() -> None:
    names = [c.name for c in COMPONENTS]
    assert names.index("scene_source") < names.index("scene")
    (component,) = (c for c in COMPONENTS if c.name == "scene_source")
    assert component.router is scene_routes.router
    assert component.service is scene_routes.make_source


def test_replay_shows_the_stored_sample_nearest_the_cursor(
    app_client: tuple[TestClient, str],
) -> None:
    client, tid = app_client
    source = source_of(client)
    assert client.get("/api/scene").json() == {
        "mode": "live", "trial_id": None, "t_s": None, "port": None,
    }  # fmt: skip
    live = source.latest()
    assert isinstance(live, tuple)  # the ring's (seq, sample)
    assert source.object_info() == ("sponge", 0.35)

    csv = csv_of(client, tid)
    assert len(csv["t_s"]) == 1000
    # 0.6004 s lies between two 1 ms samples, nearer 0.600 (seq 600 is at t = 0.600 s).
    for t_cursor in (0.6004, 0.0, 0.9996, 5.0, -1.0):
        r = client.put("/api/scene/replay", json={"trial_id": tid, "t_s": t_cursor})
        assert r.status_code == 200, r.text
        i = nearest_row(csv, t_cursor)
        body = r.json()
        assert body["mode"] == "replay" and body["trial_id"] == tid and body["port"] is None
        assert body["t_s"] == pytest.approx(csv["t_s"][i], abs=1e-9)
        sample = source.latest()
        assert isinstance(sample, dict)
        # The CSV has nine significant digits; the store holds the full float.
        for column in ("theta_rad", "xi_hat_nmm", "alpha_nmm", "t_s"):
            assert sample[column] == pytest.approx(csv[column][i], rel=1e-8, abs=1e-12)
        assert client.get("/api/scene").json() == body
    assert nearest_row(csv, 0.6004) == 600
    # The trial's object is drawn, not the live one.
    assert source.object_info() == ("rigid", 0.5)
    # The grip was closing at 0.6 s: a sample that could not be mistaken for another.
    client.put("/api/scene/replay", json={"trial_id": tid, "t_s": 0.6004})
    sample = source.latest()
    assert isinstance(sample, dict) and sample["theta_rad"] != csv["theta_rad"][599]

    r = client.delete("/api/scene/replay")
    assert r.status_code == 200
    assert r.json() == {"mode": "live", "trial_id": None, "t_s": None, "port": None}
    assert isinstance(source.latest(), tuple)
    assert source.object_info() == ("sponge", 0.35)
    assert client.delete("/api/scene/replay").status_code == 200  # idempotent


def test_unknown_trial_and_bad_bodies_are_refused(app_client: tuple[TestClient, str]) -> None:
    client, tid = app_client
    client.delete("/api/scene/replay")
    r = client.put("/api/scene/replay", json={"trial_id": "no-such-trial", "t_s": 0.1})
    assert r.status_code == 404 and "no-such-trial" in r.json()["detail"]
    bad: list[Any] = [
        {"trial_id": tid},
        {"t_s": 0.1},
        {"trial_id": tid, "t_s": 0.1, "extra": 1},
        {"trial_id": "", "t_s": 0.1},
        {"trial_id": tid, "t_s": "soon"},
        [tid, 0.1],
    ]
    for doc in bad:
        r = client.put("/api/scene/replay", json=doc)
        assert r.status_code == 422, (doc, r.text)
    for raw in (b'{"trial_id": "%s", "t_s": NaN}', b'{"trial_id": "%s", "t_s": 1e999}'):
        r = client.put(
            "/api/scene/replay",
            content=raw.replace(b"%s", tid.encode()),
            headers={"content-type": "application/json"},
        )
        assert r.status_code == 422, r.text
        assert r.json()["detail"][0]["loc"] == ["body", "t_s"]
    assert client.get("/api/scene").json()["mode"] == "live"


def test_a_remote_observer_cannot_switch_the_view(app_client: tuple[TestClient, str]) -> None:
    client, tid = app_client
    # TestClient's default address is a remote client: the gate refuses it without a lease.
    observer = TestClient(client.app, client=("192.0.2.7", 40000))
    r = observer.put("/api/scene/replay", json={"trial_id": tid, "t_s": 0.5})
    assert r.status_code == 403, r.text
    assert observer.delete("/api/scene/replay").status_code == 403
    assert client.get("/api/scene").json()["mode"] == "live"


def test_the_viser_scene_draws_the_replayed_sample(tmp_path: Path) -> None:
    viser_port = free_port()
    settings = Settings(
        allowed_hosts=("testserver",),
        viser_port=viser_port,
        data_dir=tmp_path / "data",
        web_dir=tmp_path / "w",
    )
    with TestClient(create_app(settings), client=CLIENT) as client:
        tid = client.post("/api/trials", json=TRIAL_DOC).json()["id"]
        assert wait_done(client, tid)["status"] == "done"
        csv = csv_of(client, tid)
        scene_service = client.app.state.ctx.services["scene"]  # type: ignore[attr-defined]
        assert scene_service.source is source_of(client)
        r = client.put("/api/scene/replay", json={"trial_id": tid, "t_s": 0.8})
        assert r.json()["port"] == viser_port and client.get("/api/scene").json()["port"] == (
            viser_port
        )
        scene = scene_service.scene
        theta = float(csv["theta_rad"][nearest_row(csv, 0.8)])
        q1, _, _ = scene.geometry.joint_angles_rad(theta)
        # The proximal joint turns by -q1 about y (server/view/kinematics.py), scalar first.
        x, y, z, w = Rotation.from_euler("y", -q1).as_quat()
        expected = np.array([w, x, y, z])
        # The feeder runs at 40 Hz on its own thread: wait (bounded) for its next frame.
        deadline = time.monotonic() + 20.0
        while True:
            got = np.asarray(scene.joints[0][0].wxyz, dtype=np.float64)
            if np.allclose(got, expected, atol=1e-6) and scene.objects["rigid"].visible:
                break
            assert time.monotonic() < deadline, (got, expected)
            time.sleep(0.02)
        assert not scene.objects["sponge"].visible
        assert math.isclose(float(np.linalg.norm(got)), 1.0, rel_tol=1e-9)
