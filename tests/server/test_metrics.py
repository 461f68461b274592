"""Prometheus metrics (server.metrics, server.routes.metrics).

A real console is stepped with an injected clock (no loop thread), so tick and overrun
counts are exact; device-specific figures (serial link errors, EMG dropouts) come from stand-in
stats with the keys the serial hand and the stream sources report.
"""

from __future__ import annotations

import logging
from types import SimpleNamespace
from typing import Any

import prometheus_client
import pytest
from fastapi import FastAPI
from fastapi.testclient import TestClient
from prometheus_client.parser import text_string_to_metric_families

from controller.devices.emg.slider import SliderEmg
from controller.devices.simulated import SimulatedHand
from controller.runtime.console import Console, ConsoleConfig
from controller.runtime.events import EventBus
from server.metrics import build_registry, install_metrics
from server.security import Security, SecurityPolicy


class SteppedClock:
    """A clock that advances only when the loop sleeps (deterministic pacing)."""

    def __init__(self) -> None:
        self.t = 0.0

    def __call__(self) -> float:
        return self.t

    def sleep(self, dt_s: float) -> None:
        self.t += max(0.0, dt_s)


def scrape(registry: prometheus_client.CollectorRegistry) -> dict[tuple[str, tuple], float]:
    """``{(sample name, sorted labels): value}`` of one scrape, parsed as Prometheus would."""
    text = prometheus_client.generate_latest(registry).decode()
    out: dict[tuple[str, tuple], float] = {}
    for family in text_string_to_metric_families(text):
        for sample in family.samples:
            out[(sample.name, tuple(sorted(sample.labels.items())))] = sample.value
    return out


@pytest.fixture
def console() -> Any:
    clock = SteppedClock()
    con = Console(
        SimulatedHand(),
        SliderEmg(),
        ConsoleConfig(spin_s=0.0),
        clock=clock,
        sleep=clock.sleep,
    )
    con.open()
    try:
        yield con
    finally:
        con.stop()


def test_scrape_reads_the_live_loop_and_safety_stats(console: Console) -> None:
    hub = SimpleNamespace(
        stats=lambda: {
            "clients": 3,
            "connections_total": 7,
            "frames_published": 120,
            "dropped_samples": 40,
        }
    )
    ctx = SimpleNamespace(console=console, services={"telemetry": hub})
    registry, _ = build_registry(lambda: ctx)
    console.loop.run_ticks(250)
    first = scrape(registry)
    assert first[("myohand_up", ())] == 1.0
    assert first[("myohand_loop_ticks_total", ())] == 250.0
    assert first[("myohand_loop_overruns_total", ())] == 0.0
    assert first[("myohand_loop_lateness_seconds", (("quantile", "0.99"),))] == 0.0
    assert first[("myohand_loop_target_rate_hz", ())] == 1000.0
    assert first[("myohand_ws_clients", ())] == 3.0
    assert first[("myohand_ws_connections_total", ())] == 7.0
    assert first[("myohand_ws_dropped_samples", ())] == 40.0
    assert first[("myohand_safety_tripped", ())] == 0.0
    # Read at scrape time: more ticks and a trip show up in the next scrape.
    console.estop("test")
    console.loop.run_ticks(50)
    console.events.flush()
    second = scrape(registry)
    assert second[("myohand_loop_ticks_total", ())] == 300.0
    assert second[("myohand_safety_tripped", ())] == 1.0
    assert second[("myohand_safety_trips_total", ())] == 1.0
    assert second[("myohand_safety_trips_by_cause_total", (("cause", "estop"),))] == 1.0
    assert second[("myohand_events_published_total", ())] >= 1.0


def test_serial_link_errors_and_emg_dropouts() -> None:
    serial_stats = {
        "kind": "serial",
        "state": "connected",
        "crc_errors": 4,
        "length_errors": 2,
        "timeouts": 1,
        "port_errors": 0,
        "reconnects": 3,
        "frames_rx": 1000,
    }
    console = SimpleNamespace(
        loop_stats=lambda: {"running": True, "ticks": 5, "overruns": 1},
        safety=lambda: {"tripped": False, "trips": 0, "watchdog_trips": 0},
        hand_info=lambda: serial_stats,
        emg_info=lambda: {"kind": "lsl", "dropouts": 9, "errors": 2},
        events=EventBus(),
    )
    registry, _ = build_registry(lambda: SimpleNamespace(console=console, services={}))
    got = scrape(registry)
    link = {k[1][0][1]: v for k, v in got.items() if k[0] == "myohand_hand_link_errors_total"}
    assert link == {
        "crc_errors": 4.0,
        "length_errors": 2.0,
        "timeouts": 1.0,
        "port_errors": 0.0,
        "reconnects": 3.0,
    }
    assert got[("myohand_hand_link_up", ())] == 1.0
    assert got[("myohand_emg_dropouts_total", ())] == 9.0
    assert got[("myohand_emg_errors_total", ())] == 2.0
    assert got[("myohand_loop_overruns_total", ())] == 1.0
    serial_stats["state"] = "reconnecting"
    assert scrape(registry)[("myohand_hand_link_up", ())] == 0.0


def test_no_console_exports_only_up_zero() -> None:
    registry, _ = build_registry(lambda: None)
    assert scrape(registry) == {("myohand_up", ()): 0.0}


def test_a_failing_stats_call_does_not_break_the_scrape(caplog: pytest.LogCaptureFixture) -> None:
    def broken() -> dict[str, Any]:
        raise RuntimeError("stats exploded")

    console = SimpleNamespace(loop_stats=broken, events=EventBus())
    registry, _ = build_registry(lambda: SimpleNamespace(console=console, services={}))
    with caplog.at_level(logging.ERROR, logger="server.metrics"):
        got = scrape(registry)
    assert got[("myohand_up", ())] == 1.0
    assert "stats exploded" in caplog.text


def test_each_app_has_its_own_registry_and_the_global_one_is_untouched() -> None:
    before = {m.name for m in prometheus_client.REGISTRY.collect()}
    apps = [FastAPI() for _ in range(3)]
    for app in apps:
        install_metrics(app)
        app.state.ctx = None
    registries = {id(app.state.metrics_registry) for app in apps}
    assert len(registries) == 3
    after = {m.name for m in prometheus_client.REGISTRY.collect()}
    assert not any(name.startswith("myohand") for name in after - before)


def test_get_metrics_route_serves_text_format() -> None:
    app = FastAPI()
    install_metrics(app)
    app.state.ctx = None
    security = Security(SecurityPolicy())
    app.state.security = security
    security.count("rate_limited")
    security.count("rate_limited")
    security.leases.acquire("page")
    with TestClient(app) as c:
        r = c.get("/metrics")
    assert r.status_code == 200
    assert r.headers["content-type"].startswith("text/plain")
    got = {
        (s.name, tuple(sorted(s.labels.items()))): s.value
        for f in text_string_to_metric_families(r.text)
        for s in f.samples
    }
    assert got[("myohand_security_refusals_total", (("code", "rate_limited"),))] == 2.0
    assert got[("myohand_operator_lease_held", ())] == 1.0
    assert got[("myohand_up", ())] == 0.0
