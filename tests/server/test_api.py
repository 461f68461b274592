"""REST API against a live server: health, state, commands, design; every bad input is a 4xx."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Any

import httpx
import pytest

from tests.server.conftest import wait_for

LiveServer = Any  # conftest.LiveServer


def test_health_reports_the_loop_devices_and_safety(live: LiveServer) -> None:
    assert wait_for(lambda: live.ticks() > 200)
    r = httpx.get(live.base + "/api/health")
    assert r.status_code == 200
    body = r.json()
    assert body["status"] == "ok"
    loop = body["loop"]
    for key in ("rate_hz", "ticks", "overruns", "lateness_p50_ms", "lateness_p99_ms"):
        assert key in loop
    assert 500.0 < loop["rate_hz"] < 1500.0
    assert body["hand"]["kind"] == "sim"
    assert body["emg"]["kind"] == "slider" and body["emg"]["settable"] is True
    assert body["safety"]["tripped"] is False
    assert body["clients"] == 0


def test_state_has_the_latest_sample(live: LiveServer) -> None:
    body = httpx.get(live.base + "/api/state").json()
    assert body["seq"] > 0
    assert set(body["sample"]) >= {"t_s", "alpha_nmm", "xi_hat_nmm", "theta_rad", "torque_nmm"}
    assert body["controller"]["epsilon"] == pytest.approx(0.00408)
    assert body["safety"]["tripped"] is False


def test_emg_level_sets_the_target(fresh: LiveServer) -> None:
    r = httpx.put(fresh.base + "/api/emg", json={"level": 1.0})
    assert r.status_code == 204
    assert wait_for(
        lambda: httpx.get(fresh.base + "/api/state").json()["sample"]["alpha_nmm"] == -150.0
    )


@pytest.mark.parametrize(
    "content",
    [
        '{"level": NaN}',
        '{"level": Infinity}',
        '{"level": "0.5"}',
        '{"level": true}',
        '{"level": -0.1}',
        '{"level": 2.5}',
        '{"level": 0.5, "extra": 1}',
        "{}",
        "[0.5]",
        "not json",
    ],
)
def test_bad_emg_levels_are_422_and_change_nothing(fresh: LiveServer, content: str) -> None:
    httpx.put(fresh.base + "/api/emg", json={"level": 0.4})
    ticks = fresh.ticks()
    r = httpx.put(
        fresh.base + "/api/emg", content=content, headers={"content-type": "application/json"}
    )
    assert r.status_code == 422, r.text
    assert "detail" in r.json()
    assert fresh.console.emg_level() == 0.4
    assert wait_for(lambda: fresh.ticks() > ticks + 20)


def test_release_estop_reset(fresh: LiveServer) -> None:
    base = fresh.base
    assert httpx.post(base + "/api/release").json() == {"released": True}
    assert wait_for(lambda: httpx.get(base + "/api/state").json()["sample"]["alpha_nmm"] > 0)
    assert httpx.post(base + "/api/grasp").json() == {"released": False}
    r = httpx.post(base + "/api/estop")
    assert r.status_code == 200 and r.json()["tripped"] is True and r.json()["cause"] == "estop"
    assert wait_for(lambda: httpx.get(base + "/api/state").json()["sample"]["torque_nmm"] == 0.0)
    time.sleep(0.05)
    assert httpx.get(base + "/api/state").json()["sample"]["torque_nmm"] == 0.0  # latched
    events = httpx.get(base + "/api/state").json()["events"]
    assert any(e["kind"] == "trip" and e["cause"] == "estop" for e in events)
    r = httpx.post(base + "/api/reset")
    assert r.status_code == 200 and r.json()["tripped"] is False
    assert wait_for(
        lambda: abs(httpx.get(base + "/api/state").json()["sample"]["torque_nmm"]) > 1.0
    )


def test_object_and_plant(fresh: LiveServer) -> None:
    base = fresh.base
    r = httpx.put(base + "/api/object", json={"kind": "rigid", "contact_rad": 0.5})
    assert r.status_code == 200 and r.json()["kind"] == "rigid"
    assert wait_for(
        lambda: abs(httpx.get(base + "/api/state").json()["sample"]["theta_rad"] - 0.5) < 0.01
    )
    r = httpx.put(base + "/api/plant", json={"k_scale": 1.3, "c_scale": 0.9})
    assert r.status_code == 200
    assert httpx.get(base + "/api/health").json()["hand"]["plant"]["k_scale"] == 1.3
    for bad in (
        {"kind": "glass"},
        {"contact_rad": -1},
        {"stiffness_nmm_per_rad": 0},
        {"damping_nmms_per_rad": "x"},
        {"colour": "red"},
    ):
        assert httpx.put(base + "/api/object", json=bad).status_code == 422, bad
    for bad_plant in ({"k_scale": 0}, {"c_scale": -1}, {"k_scale": 1e9}, {"mass": 1}):
        assert httpx.put(base + "/api/plant", json=bad_plant).status_code == 422, bad_plant
    httpx.put(base + "/api/object", json={"kind": "sponge"})
    httpx.put(base + "/api/plant", json={})


def test_design_and_controller_swap(fresh: LiveServer) -> None:
    base = fresh.base
    design = httpx.get(base + "/api/design").json()
    assert design["F_eps"] == [[pytest.approx(-239.17, abs=0.01)]]
    assert design["stable"] is True
    r = httpx.put(base + "/api/controller", json={"epsilon": 0.01, "rho": 0.03})
    assert r.status_code == 200, r.text
    assert r.json()["stable"] is True
    assert httpx.get(base + "/api/state").json()["controller"]["rho"] == 0.03
    assert httpx.get(base + "/api/design").json()["F_eps"] == r.json()["F_eps"]
    for bad in (
        {"epsilon": 0, "rho": 0.015},
        {"epsilon": 0.004},
        {"epsilon": "a", "rho": 0.015},
        {"epsilon": 0.004, "rho": 0.015, "gain": 1},
        {"epsilon": 0.004, "rho": 1e6},
    ):
        r = httpx.put(base + "/api/controller", json=bad)
        assert r.status_code == 422, (bad, r.text)
    assert httpx.get(base + "/api/state").json()["controller"]["rho"] == 0.03
    httpx.put(base + "/api/controller", json={"epsilon": 0.00408, "rho": 0.015})


def test_oversized_body_is_413(live: LiveServer) -> None:
    r = httpx.put(
        live.base + "/api/emg",
        content=b'{"level": 0.1, "pad": "' + b"x" * 100_000 + b'"}',
        headers={"content-type": "application/json"},
    )
    assert r.status_code == 413


def test_openapi_and_missing_page(live: LiveServer) -> None:
    paths = httpx.get(live.base + "/openapi.json").json()["paths"]
    for path in ("/api/health", "/api/state", "/api/emg", "/api/controller", "/api/design"):
        assert path in paths
    assert httpx.get(live.base + "/docs").status_code == 200
    r = httpx.get(live.base + "/")
    assert r.status_code == 503 and "make web" in r.text and "<html" in r.text


def test_token_guards_every_request_but_health_the_page_and_estop(
    tmp_path: Path, server: Any, settings_for: Any
) -> None:
    web = tmp_path / "web"
    web.mkdir()
    (web / "index.html").write_text("<!doctype html><html><body>page</body></html>")
    with server(settings_for(token="s3cret", web_dir=web)) as srv:
        assert httpx.get(srv.base + "/api/health").status_code == 200
        assert httpx.get(srv.base + "/api/design").status_code == 401
        assert "page" in httpx.get(srv.base + "/").text
        assert httpx.put(srv.base + "/api/emg", json={"level": 0.5}).status_code == 401
        assert httpx.post(srv.base + "/api/estop").status_code == 200  # stopping is everyone's
        wrong = {"authorization": "Bearer nope"}
        assert httpx.post(srv.base + "/api/release", headers=wrong).status_code == 401
        ok = {"authorization": "Bearer s3cret"}
        assert httpx.get(srv.base + "/api/design", headers=ok).status_code == 200
        assert httpx.post(srv.base + "/api/reset", headers=ok).status_code == 200
        assert httpx.put(srv.base + "/api/emg", json={"level": 0.5}, headers=ok).status_code == 204
        r = httpx.put(
            srv.base + "/api/controller", json={"epsilon": 0.004, "rho": 0.02}, headers=wrong
        )
        assert r.status_code == 401


def test_a_serial_like_hand_refuses_simulation_changes(server: Any, settings_for: Any) -> None:
    from controller.devices.base import HandReading
    from controller.devices.emg.slider import SliderEmg
    from controller.runtime.console import Console
    from server.consoles import console_config

    class StillHand:
        kind = "serial"

        def open(self) -> None: ...

        def close(self) -> None: ...

        def read(self) -> HandReading:
            return HandReading(theta_rad=0.0)

        def write(self, torque_nmm: float, feedback_level: int) -> None: ...

        def disable(self) -> None: ...

        def enable(self) -> None: ...

        def stats(self) -> dict[str, object]:
            return {"link": "fake"}

    with server(
        settings_for(),
        console_factory=lambda s: Console(StillHand(), SliderEmg(), console_config(s)),
    ) as srv:
        r = httpx.put(srv.base + "/api/plant", json={"k_scale": 2})
        assert r.status_code == 409 and "simulated" in r.json()["detail"]
        assert httpx.put(srv.base + "/api/object", json={"kind": "none"}).status_code == 409
        assert httpx.get(srv.base + "/api/state").json()["sample"]["xi_true_nmm"] is None
