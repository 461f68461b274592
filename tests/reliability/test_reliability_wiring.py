"""The gate and the metrics on the console app itself (in process, TestClient).

Loopback scripts (the shared contract checks) keep working without a lease or token; a
remote client is an observer until it takes the lease; ``/metrics`` reads the live loop.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from fastapi.testclient import TestClient
from prometheus_client.parser import text_string_to_metric_families

LOCAL = ("127.0.0.1", 40001)
REMOTE = ("10.9.8.7", 40002)


def test_contract_flow_lease_and_metrics_on_the_console(
    tmp_path: Path, build_console_app: Callable[..., Any]
) -> None:
    # A shared, loaded machine can stall any thread for 50 ms: a watchdog trip latched first
    # would hide the e-stop's (first cause wins); the watchdog is tested in
    # tests/controller/runtime. One lifespan: the remote client shares the running app.
    # A token, so that the administrator's override exists; "testserver" is the Host of
    # Starlette's test client.
    app = build_console_app(tmp_path, watchdog_s=2.0, token="t0k", allowed_hosts=("testserver",))
    auth = {"Authorization": "Bearer t0k"}
    with TestClient(app, client=LOCAL, headers=auth) as local:
        remote = TestClient(app, client=REMOTE, headers=auth)  # not entered: no second lifespan
        # A script on loopback with the token and no lease held acts as the operator.
        assert local.put("/api/emg", json={"level": 1.0}).status_code == 204
        # A remote client watches but may not command until it holds the lease.
        assert remote.get("/api/state").status_code == 200
        refused = remote.put("/api/emg", json={"level": 0.2})
        assert refused.status_code == 403 and refused.json()["code"] == "observer"
        lease = remote.post("/api/operator/lease", json={"client_id": "remote-page"}).json()
        headers = {"X-Myohand-Lease": lease["lease_id"]}
        assert remote.put("/api/emg", json={"level": 0.2}, headers=headers).status_code == 204
        assert local.put("/api/emg", json={"level": 1.0}).status_code == 409
        assert local.post("/api/estop").status_code == 200  # anyone may stop
        assert remote.post("/api/reset", headers=headers).status_code == 200
        # The administrator's override reaches the console's event bus (and so every
        # websocket client).
        assert local.post("/api/operator/takeover", json={"client_id": "bench"}).status_code == 200
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline:
            events = local.get("/api/state").json()["events"]
            if any(e.get("cause") == "lease" and e.get("change") == "override" for e in events):
                break
            time.sleep(0.05)
        else:
            raise AssertionError("no lease override event on the console's bus")
        time.sleep(0.2)
        text = local.get("/metrics").text
        remote.close()
    got = {
        (s.name, tuple(sorted(s.labels.items()))): s.value
        for f in text_string_to_metric_families(text)
        for s in f.samples
    }
    assert got[("myohand_up", ())] == 1.0
    assert got[("myohand_loop_ticks_total", ())] > 100
    assert got[("myohand_safety_trips_by_cause_total", (("cause", "estop"),))] == 1.0
    assert got[("myohand_security_refusals_total", (("code", "observer"),))] == 1.0
    assert got[("myohand_security_refusals_total", (("code", "lease_held"),))] == 1.0
    assert got[("myohand_operator_lease_takeovers_total", ())] == 1.0
