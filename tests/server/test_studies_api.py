"""``/api/studies`` on a live server: queue, progress frames on the websocket, results, exports,
cancel, bounds."""

from __future__ import annotations

import asyncio
import io
import json
import time
from typing import Any

import httpx
import pyarrow.parquet as pq
import pytest
import websockets

from controller.sim import PRESETS
from controller.trials.store import TrialStore
from controller.trials.studies import StudyStore
from controller.trials.study import StudySpec, study_points
from controller.trials.sweep import SUMMARY_FIELDS, run_points
from tests.server.conftest import LiveServer, make_settings, running_server

GRID = {"epsilon": [0.004, 0.008], "k_scale": [1.0, 1.3], "stiffness": [100.0, 300.0]}
BASE = {**PRESETS["paper-grasp"], "duration_s": 1.0}


def _wait(base: str, sid: str, timeout_s: float = 120.0) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    while True:
        body: dict[str, Any] = httpx.get(f"{base}/api/studies/{sid}").json()
        if body["status"] not in ("queued", "running"):
            return body
        assert time.monotonic() < deadline, f"study {sid} still {body['status']}"
        time.sleep(0.1)


async def _collect_frames(ws_url: str, base: str, body: dict[str, Any]) -> tuple[str, list[dict]]:
    frames: list[dict] = []
    async with websockets.connect(ws_url, max_size=None) as ws:
        async with httpx.AsyncClient() as client:
            answer = await client.post(f"{base}/api/studies", json=body)
        assert answer.status_code == 201, answer.text
        sid = answer.json()["id"]
        assert answer.headers["location"] == f"/api/studies/{sid}"
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            frame = json.loads(await asyncio.wait_for(ws.recv(), 120))
            if frame.get("type") == "study" and frame["id"] == sid:
                frames.append(frame)
                if frame["status"] not in ("queued", "running"):
                    break
    return sid, frames


@pytest.fixture(scope="module")
def srv(tmp_path_factory: pytest.TempPathFactory) -> Any:
    settings = make_settings(tmp_path_factory.mktemp("studies"), max_study_runs=50)
    with running_server(settings) as s:
        yield s


def test_a_study_runs_with_progress_frames_and_exports(srv: LiveServer) -> None:
    body = {"name": "mismatch", "kind": "grid", "base": BASE, "grid": GRID, "worst": 3}
    sid, frames = asyncio.run(_collect_frames(srv.ws_url, srv.base, body))
    assert frames[0]["status"] == "running" and frames[-1]["status"] == "done"
    assert frames[-1]["done"] == frames[-1]["total"] == 8 and frames[-1]["runs_per_s"] > 0
    done = _wait(srv.base, sid)
    assert done["status"] == "done" and done["n_done"] == 8 and done["name"] == "mismatch"
    worst = done["summary"]["worst"]
    assert len(worst) == 3 and worst[0]["document"]["pace"] == "fast"
    # The stored rows are the rows a local sweep computes.
    expected = run_points(BASE, study_points(StudySpec(base=BASE, grid=GRID)), jobs=1)
    cols = httpx.get(f"{srv.base}/api/studies/{sid}/runs").json()["columns"]
    for k in SUMMARY_FIELDS:
        assert cols[k] == [r[k] for r in expected], k
    csv_text = httpx.get(f"{srv.base}/api/studies/{sid}/runs?format=csv").text
    assert len(csv_text.splitlines()) == 9
    parquet = httpx.get(f"{srv.base}/api/studies/{sid}/runs?format=parquet").content
    assert pq.read_table(io.BytesIO(parquet)).column("k_scale").to_pylist() == cols["k_scale"]
    listing = httpx.get(f"{srv.base}/api/studies").json()["studies"]
    assert sid in [s["id"] for s in listing] and "spec" not in listing[0]
    # Progress frames stay out of the event history of GET /api/state.
    recent = httpx.get(f"{srv.base}/api/state").json().get("events", [])
    assert not any(e.get("type") == "study" for e in recent)
    # The worst run replays as a trial.
    trial = httpx.post(f"{srv.base}/api/trials", json=worst[0]["document"])
    assert trial.status_code == 201, trial.text
    assert httpx.delete(f"{srv.base}/api/studies/{sid}").status_code == 204
    assert httpx.get(f"{srv.base}/api/studies/{sid}").status_code == 404


def test_cancel_bounds_and_bad_input(srv: LiveServer) -> None:
    big = {"kind": "montecarlo", "base": {**BASE, "duration_s": 5.0}, "n": 50, "seed": 1,
           "distributions": {"rho": {"kind": "uniform", "low": 0.01, "high": 0.03}}}  # fmt: skip
    sid = httpx.post(f"{srv.base}/api/studies", json=big).json()["id"]
    cancelled = httpx.post(f"{srv.base}/api/studies/{sid}/cancel")
    assert cancelled.status_code == 200
    end = _wait(srv.base, sid)
    assert end["status"] == "cancelled" and end["n_done"] < 50
    assert httpx.post(f"{srv.base}/api/studies/{sid}/cancel").status_code == 409

    def refused(body: dict[str, Any]) -> list[str]:
        answer = httpx.post(f"{srv.base}/api/studies", json=body)
        assert answer.status_code == 422, answer.text
        return [".".join(str(x) for x in e["loc"]) for e in answer.json()["detail"]]

    assert refused({**big, "n": 51}) == ["body.n"]  # max_study_runs = 50
    assert refused({"grid": {"epsilon": list(range(1, 11)), "rho": list(range(1, 7))}}) == [
        "body.grid"
    ]
    assert refused({"name": "x" * 201, "grid": {}})[0] == "body.name"
    assert refused({"base": {**BASE, "duration_s": -1}})[0] == "body.base.duration_s"
    assert refused({"preset": "nope"}) == ["body.preset"]
    assert refused({"grid": {"gain": [1]}})[0] == "body.grid"


def test_a_study_cut_short_by_the_stop_is_interrupted(tmp_path: Any) -> None:
    from server.routes.studies import MAX_PENDING, StudyService, TooMany

    service = StudyService(tmp_path, None, jobs=1)
    service.start()
    rho = {"rho": {"kind": "uniform", "low": 0.01, "high": 0.03}}
    spec = StudySpec(kind="montecarlo", base={**BASE, "duration_s": 5.0}, n=200, distributions=rho)
    first = service.submit(spec)
    for _ in range(MAX_PENDING - 1):
        service.submit(spec)
    with pytest.raises(TooMany):
        service.submit(spec)  # the route answers 429
    deadline = time.monotonic() + 120
    assert service.studies is not None
    while service.studies.get(first.id).n_done == 0:
        assert time.monotonic() < deadline
        time.sleep(0.1)
    service.stop()
    with TrialStore(tmp_path) as store:
        statuses = [r.status for r in StudyStore(store).list_studies()]
    assert statuses == ["interrupted"] * MAX_PENDING
