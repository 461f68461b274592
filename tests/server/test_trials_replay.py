"""``POST /api/trials/{id}/replay`` and ``myohand replay``: over HTTP (status codes, fields,
the gate) and on the command line (local store and --server)."""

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

from controller.sim import PRESETS, SAMPLE_COLUMNS, read_csv
from controller.trials.service import TrialService
from controller.trials.store import TrialStore
from server.routes import trials as trials_routes


@pytest.fixture
def service(tmp_path: Path) -> Iterator[TrialService]:
    store = TrialStore(tmp_path / "data")
    svc = TrialService(store, None, fast_mode="thread")
    svc.start()
    yield svc
    svc.stop()
    store.close()


@pytest.fixture
def client(service: TrialService) -> Iterator[TestClient]:
    app = FastAPI()
    app.state.trials = service
    app.include_router(trials_routes.router)
    with TestClient(app) as c:
        yield c


def _wait(client: TestClient, tid: str, timeout_s: float = 60.0) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    while True:
        body: dict[str, Any] = client.get(f"/api/trials/{tid}").json()
        if body["status"] in ("done", "aborted", "interrupted", "failed") or (
            time.monotonic() > deadline
        ):
            return body
        time.sleep(0.05)


def _source(client: TestClient, **changes: Any) -> dict[str, Any]:
    r = client.post("/api/trials", json={**PRESETS["paper-grasp"], "duration_s": 4.0, **changes})
    assert r.status_code == 201, r.text
    return _wait(client, r.json()["id"])


def test_replay_round_trip(client: TestClient) -> None:
    src = _source(client)
    r = client.post(f"/api/trials/{src['id']}/replay", json={"epsilon": 0.008})
    assert r.status_code == 201, r.text
    assert r.headers["Location"] == f"/api/trials/{r.json()['id']}"
    rep = _wait(client, r.json()["id"])
    assert rep["status"] == "done" and rep["source_id"] == src["id"]
    assert rep["snapshot"]["replay"]["overrides"] == {"epsilon": 0.008}
    comparison = rep["metrics"]["replay"]
    assert comparison["source_id"] == src["id"]
    assert comparison["samples"]["max_abs_diff"]["xi_true_nmm"] > 1.0
    assert {"source", "replay", "diff"} <= set(comparison["summary"]["worst_settling_time_s"])
    # The link is in the list, and the list filters by it.
    listed = client.get("/api/trials").json()["trials"]
    assert {t["id"]: t["source_id"] for t in listed} == {src["id"]: None, rep["id"]: src["id"]}
    only = client.get("/api/trials", params={"source_id": src["id"]}).json()["trials"]
    assert [t["id"] for t in only] == [rep["id"]]
    # No body at all: the unchanged replay, equal to its source.
    same = _wait(client, client.post(f"/api/trials/{src['id']}/replay").json()["id"])
    a = client.get(f"/api/trials/{src['id']}/samples?format=json").json()
    b = client.get(f"/api/trials/{same['id']}/samples?format=json").json()
    for name in SAMPLE_COLUMNS:
        assert a[name] == b[name], name
    # The OpenAPI document shows the body's fields.
    schema = client.get("/openapi.json").json()["paths"]["/api/trials/{trial_id}/replay"]["post"]
    props = schema["requestBody"]["content"]["application/json"]["schema"]["properties"]
    assert {"epsilon", "rho", "gain_nmm", "offset_nmm", "mode", "k_scale", "c_scale"} <= set(props)


def test_replay_errors(client: TestClient, service: TrialService) -> None:
    src = _source(client, duration_s=0.5)
    for body, field in (
        ({"epsilon": -1}, "epsilon"),
        ({"rho": "fast"}, "rho"),
        ({"stiffness_nmm_per_rad": 1e12}, "stiffness_nmm_per_rad"),
        ({"bogus": 1}, "bogus"),
        ({"settle_s": 1000}, "settle_s"),
    ):
        r = client.post(f"/api/trials/{src['id']}/replay", json=body)
        assert r.status_code == 422, r.text
        assert r.json()["detail"][0]["loc"] == ["body", field]
        assert r.json()["message"].startswith(field)
    assert client.post("/api/trials/0123456789ab/replay", json={}).status_code == 404
    queued = service.store.create_trial({"duration_s": 1.0}, pace="fast")
    r = client.post(f"/api/trials/{queued}/replay", json={})
    assert r.status_code == 409 and "queued" in r.json()["detail"]
    service.store.finish_trial(queued, "aborted")
    r = client.post(f"/api/trials/{queued}/replay", json={})
    assert r.status_code == 409 and "no samples" in r.json()["detail"]
    # Nothing was stored for the refused requests, and the source is untouched.
    assert len(client.get("/api/trials").json()["trials"]) == 2
    assert client.get(f"/api/trials/{src['id']}").json()["n_samples"] == 500


def test_replay_passes_the_gate(service: TrialService) -> None:
    from server.security import install_security
    from server.settings import Settings

    store = service.store
    tid = store.create_trial({"duration_s": 1.0}, pace="fast")
    store.finish_trial(tid, "aborted")
    gated = FastAPI()
    gated.state.trials = service
    gated.include_router(trials_routes.router)
    install_security(gated, Settings(token="s3cret", port=8000, viser_port=0))
    auth = {"Authorization": "Bearer s3cret"}
    with TestClient(gated, base_url="http://127.0.0.1:8000", client=("127.0.0.1", 50000)) as c:
        assert c.post(f"/api/trials/{tid}/replay", json={}).status_code == 401
        # With the token it reaches the route (which refuses a source without samples).
        assert c.post(f"/api/trials/{tid}/replay", json={}, headers=auth).status_code == 409
        # A browser page from another origin is refused before the route.
        bad = c.post(f"/api/trials/{tid}/replay", json={},
                     headers={**auth, "Origin": "http://evil.example"})  # fmt: skip
        assert bad.status_code == 403


def test_cli_replay_local_and_remote(
    tmp_path: Path,
    client: TestClient,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    from server.cli import main
    from server.commands import trial as trial_cmd

    data = tmp_path / "local"
    doc = tmp_path / "pg.json"
    doc.write_text(json.dumps({**PRESETS["paper-grasp"], "duration_s": 3.0}))
    assert main(["trial", "run", str(doc), "--data-dir", str(data)]) == 0
    capsys.readouterr()
    with TrialStore(data, recover=False) as store:
        src = store.list_trials()[0].id
    out = tmp_path / "replay.csv"
    assert main(["replay", src, "--epsilon", "0.008", "--out", str(out),
                 "--data-dir", str(data)]) == 0  # fmt: skip
    text = capsys.readouterr().out
    assert f"compared with the source trial {src}" in text
    assert "max |replay - source| xi_true_nmm" in text
    back = read_csv(io.StringIO(out.read_text()))
    assert back["t_s"].shape == (3000,)
    with TrialStore(data, recover=False) as store:
        replay = store.list_trials()[0]
        assert replay.source_id == src and replay.protocol["controller"]["epsilon"] == 0.008
        _, cols = store.read_samples(replay.id)
        np.testing.assert_allclose(back["xi_true_nmm"], cols["xi_true_nmm"], rtol=1e-8, atol=1e-9)
    assert main(["trial", "list", "--data-dir", str(data)]) == 0
    assert f"(replay of {src})" in capsys.readouterr().out
    # Bad input names the flag; an unknown id is bad input.
    assert main(["replay", src, "--epsilon", "0", "--data-dir", str(data)]) == 2
    assert "--epsilon" in capsys.readouterr().err
    assert main(["replay", src, "--mode", "bang", "--data-dir", str(data)]) == 2
    assert "--mode" in capsys.readouterr().err
    assert main(["replay", "0123456789ab", "--data-dir", str(data)]) == 2
    assert "no trial" in capsys.readouterr().err

    # --server: the same through POST /api/trials/{id}/replay.
    monkeypatch.setattr(trial_cmd, "_client", lambda args: _Unclosed(client))
    from server.commands import replay as replay_cmd

    monkeypatch.setattr(replay_cmd, "_client", lambda args: _Unclosed(client))
    remote_src = _source(client, duration_s=1.0)["id"]
    out2 = tmp_path / "remote.csv"
    assert main(["replay", remote_src, "--rho", "0.03", "--server", "http://test",
                 "--out", str(out2)]) == 0  # fmt: skip
    captured = capsys.readouterr()
    assert "done" in captured.err and f"compared with the source trial {remote_src}" in captured.out
    assert read_csv(io.StringIO(out2.read_text()))["t_s"].shape == (1000,)
    assert main(["replay", "0123456789ab", "--server", "http://test"]) == 2


class _Unclosed:
    """The test client as the CLI's ``httpx.Client`` (its ``with`` must not close it)."""

    def __init__(self, client: TestClient) -> None:
        self.client = client

    def __enter__(self) -> TestClient:
        return self.client

    def __exit__(self, *exc: object) -> None:
        return None
