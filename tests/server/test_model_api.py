"""``/api/model`` and ``myohand identify`` on a live server (the loop in its own process).

The identified spring and damping are checked against the mismatch set on the simulated hand
(``PUT /api/plant``): within 3 % (the figures in docs/identification.md come from here).
"""

from __future__ import annotations

import json
import time
from typing import Any

import httpx
import pytest
from websockets.sync.client import connect

from server.cli import main
from tests.server.conftest import wait_for

K_SCALE, C_SCALE = 1.3, 0.85
MODEL_SPRING, MODEL_DAMPING = 6.0, 27.5


def _wait_identified(base: str, timeout_s: float = 60.0) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    while True:
        ident: dict[str, Any] = httpx.get(base + "/api/model/identification").json()
        if ident["state"] != "running" or time.monotonic() > deadline:
            return ident
        time.sleep(0.2)


def test_identify_apply_and_trust_over_rest(server: Any, settings_for: Any) -> None:
    with server(settings_for()) as live:
        base = live.base
        # Refused with the reason: not confirmed, then an object in the hand.
        r = httpx.post(base + "/api/model/identify", json={"confirm_free": False})
        assert r.status_code == 422 and "confirm" in r.json()["detail"][0]["msg"]
        r = httpx.post(base + "/api/model/identify", json={"confirm_free": True})
        assert r.status_code == 422 and "object" in r.json()["detail"][0]["msg"]
        r = httpx.post(base + "/api/model/apply")
        assert r.status_code == 422 and "no identified model" in r.json()["detail"][0]["msg"]
        before = httpx.get(base + "/api/state").json()["trust"]
        assert before["source"] == "assumed" and before["level"] in ("degraded", "do-not-trust")

        # Held open first: with this little damping the free loop is unstable (docs).
        httpx.post(base + "/api/release")
        assert httpx.put(base + "/api/object", json={"kind": "none"}).status_code == 200
        plant = {"k_scale": K_SCALE, "c_scale": C_SCALE}
        assert httpx.put(base + "/api/plant", json=plant).status_code == 200
        r = httpx.post(base + "/api/model/identify", json={"confirm_free": True, "duration_s": 8})
        assert r.status_code == 200, r.text
        assert r.json()["state"] == "running"
        # A second start while one runs is refused.
        again = httpx.post(base + "/api/model/identify", json={"confirm_free": True})
        assert again.status_code == 422
        ident = _wait_identified(base)
        assert ident["state"] == "done", ident
        fit = ident["fit"]
        assert fit["spring_nmm_per_rad"] == pytest.approx(MODEL_SPRING * K_SCALE, rel=0.03)
        assert fit["damping_nmms_per_rad"] == pytest.approx(MODEL_DAMPING * C_SCALE, rel=0.03)
        assert fit["r2"] > 0.99
        assert not fit["coulomb_used"]
        assert ident["excitation"]["torque_peak_nmm"] <= ident["excitation"]["torque_max_nmm"]
        assert len(ident["plot"]["t_s"]) == len(ident["plot"]["theta_model_rad"]) > 100

        # Identified, not applied: the damping is below the stability limit -> do-not-trust.
        trust = httpx.get(base + "/api/model").json()["trust"]
        assert trust["source"] == "identified"
        assert trust["level"] == "do-not-trust"
        assert any(r["code"] == "damping" for r in trust["reasons"])
        assert trust["critical_damping_ratio"] > C_SCALE

        applied = httpx.post(base + "/api/model/apply")
        assert applied.status_code == 200, applied.text
        assert applied.json()["model"]["source"] == "identified"
        assert applied.json()["design"]["stable"] is True
        assert wait_for(lambda: httpx.get(base + "/api/model").json()["trust"]["level"] == "good")
        assert httpx.get(base + "/api/health").json()["loop"]["running"]

        metrics = httpx.get(base + "/metrics").text
        assert "myohand_trust_level 0.0" in metrics
        assert "myohand_trust_identified 1.0" in metrics

        with connect(live.ws_url) as ws:
            deadline = time.monotonic() + 10
            while time.monotonic() < deadline:
                frame = json.loads(ws.recv(timeout=5))
                if frame.get("type") == "status":
                    assert frame["trust"]["level"] == "good"
                    assert frame["identification"]["state"] == "done"
                    break
            else:
                raise AssertionError("no status frame")


def test_estop_aborts_the_calibration_and_the_cli_reports(
    server: Any, settings_for: Any, capsys: pytest.CaptureFixture[str]
) -> None:
    with server(settings_for()) as live:
        base = live.base
        httpx.put(base + "/api/object", json={"kind": "none"})
        r = httpx.post(base + "/api/model/identify", json={"confirm_free": True, "duration_s": 8})
        assert r.status_code == 200
        time.sleep(1.0)
        httpx.post(base + "/api/estop")
        ident = _wait_identified(base, 10.0)
        assert ident["state"] == "aborted" and "trip" in ident["reason"]
        latest = httpx.get(base + "/api/state").json()["sample"]
        assert latest["torque_nmm"] == 0.0
        httpx.post(base + "/api/reset")
        # Cancel: DELETE ends a run; the controller takes the hand back.
        httpx.post(base + "/api/model/identify", json={"confirm_free": True, "duration_s": 8})
        time.sleep(0.5)
        cancelled = httpx.delete(base + "/api/model/identification").json()
        assert cancelled["state"] == "aborted" and "cancel" in cancelled["reason"]

        httpx.put(base + "/api/plant", json={"k_scale": 0.8, "c_scale": 1.2})
        code = main(["identify", "--server", base, "--yes", "--duration", "6", "--apply"])
        out = capsys.readouterr().out
        assert code == 0, out
        assert "identified" in out and "applied" in out
        ident = httpx.get(base + "/api/model/identification").json()
        assert ident["fit"]["spring_ratio"] == pytest.approx(0.8, rel=0.03)
        assert ident["fit"]["damping_ratio"] == pytest.approx(1.2, rel=0.03)
        assert main(["identify", "--server", base, "--duration", "6"]) == 2  # not confirmed
