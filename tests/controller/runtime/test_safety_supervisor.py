"""SafetySupervisor and LoopWatchdog in isolation (loop-level behaviour: test_control_loop)."""

from __future__ import annotations

import math
import threading

import pytest

from controller.runtime.events import EventBus
from controller.runtime.supervisor import LoopWatchdog, SafetyLimits, SafetySupervisor


def _sup(**limits: object) -> tuple[SafetySupervisor, list[dict]]:
    bus = EventBus()
    seen: list[dict] = []
    bus.subscribe(seen.append)
    return SafetySupervisor(SafetyLimits(**limits), bus), seen  # type: ignore[arg-type]


def _events(sup: SafetySupervisor, seen: list[dict]) -> list[tuple[str, str]]:
    sup.events.flush()
    return [(e["kind"], e["cause"]) for e in seen]


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("torque_limit_nmm", 0.0),
        ("torque_limit_nmm", math.nan),
        ("grip_limit_nmm", -1.0),
        ("watchdog_s", math.inf),
        ("emg_timeout_s", True),
        ("joint_margin_rad", -0.1),
        ("theta_max_rad", 0.05),
        ("grip_trip_nmm", 100.0),
        ("emg_stale_action", "panic"),
        ("sensor_margin_rad", 0.0),
        ("sensor_margin_rad", math.nan),
    ],
)
def test_bad_limits_name_the_field(field: str, value: object) -> None:
    with pytest.raises(ValueError, match=field):
        SafetyLimits(**{field: value})  # type: ignore[arg-type]


def test_alpha_is_clamped_and_slew_limited() -> None:
    sup, _ = _sup(grip_limit_nmm=200.0, grip_trip_nmm=300.0, alpha_slew_nmm_per_s=1000.0)
    dt = 0.001
    out = [sup.filter_alpha(-500.0, dt) for _ in range(250)]
    # 1 N·mm per tick, from 0 down to the -200 limit, then held there.
    assert out[0] == pytest.approx(-1.0)
    assert out[99] == pytest.approx(-100.0)
    assert out[199] == pytest.approx(-200.0)
    assert out[-1] == pytest.approx(-200.0)
    assert sup.filter_alpha(math.nan, dt) == pytest.approx(-200.0)  # NaN holds the last value


def test_torque_bounds_taper_near_the_joint_limits() -> None:
    sup, seen = _sup(
        torque_limit_nmm=400.0, theta_min_rad=0.0, theta_max_rad=1.6, joint_margin_rad=0.1
    )
    assert sup.torque_bounds(0.8) == (-400.0, 400.0)
    lo, hi = sup.torque_bounds(1.55)  # halfway into the closing margin
    assert (lo, hi) == (-400.0, pytest.approx(200.0))
    assert sup.torque_bounds(1.7)[1] == 0.0  # beyond the limit: no closing torque at all
    lo, _ = sup.torque_bounds(0.025)
    assert lo == pytest.approx(-100.0)
    assert sup.torque_bounds(math.nan) == (0.0, 0.0)
    assert sup.filter_torque(350.0, 1.55, -10.0) == pytest.approx(200.0)
    assert ("limit", "joint_max") in _events(sup, seen)


def test_torque_limit_clamps_and_counts() -> None:
    sup, _ = _sup(torque_limit_nmm=100.0)
    assert sup.filter_torque(250.0, 0.8, -50.0) == 100.0
    assert sup.filter_torque(-250.0, 0.8, -50.0) == -100.0
    assert sup.filter_torque(math.nan, 0.8, -50.0) == 0.0
    assert sup.torque_limited_ticks == 2


def test_grip_trip_latches_until_reset() -> None:
    sup, seen = _sup(grip_limit_nmm=200.0, grip_trip_nmm=250.0)
    assert sup.filter_torque(50.0, 0.8, -249.0) == 50.0
    assert sup.filter_torque(50.0, 0.8, -251.0) == 0.0
    assert sup.tripped and sup.trip_cause == "grip"
    assert sup.filter_torque(50.0, 0.8, -10.0) == 0.0  # latched: the grip is fine again
    assert sup.reset()
    assert sup.filter_torque(50.0, 0.8, -10.0) == 50.0
    assert _events(sup, seen) == [("trip", "grip"), ("clear", "grip")]


def test_estop_from_another_thread_first_cause_wins() -> None:
    sup, seen = _sup()
    t = threading.Thread(target=sup.estop, args=("test",))
    t.start()
    t.join()
    assert sup.tripped and sup.trip_cause == "estop"
    assert not sup.trip("grip", "later")  # already tripped: not replaced
    assert sup.torque_bounds(0.8) == (0.0, 0.0)
    assert sup.state()["tripped"] is True
    assert not SafetySupervisor(SafetyLimits(), EventBus()).reset()  # nothing to clear
    assert _events(sup, seen) == [("trip", "estop")]


def test_emg_watchdog_holds_the_last_good_level() -> None:
    sup, seen = _sup(emg_timeout_s=0.1, emg_stale_action="hold")
    assert sup.filter_emg(0.7, 0.01) == 0.7
    assert sup.filter_emg(0.2, 0.5) == 0.7  # stale: hold
    assert sup.filter_emg(math.nan, 0.0) == 0.7  # garbage counts as stale
    assert not sup.emg_release
    assert sup.filter_emg(0.3, 0.0) == 0.3
    assert _events(sup, seen) == [("warning", "emg_stale"), ("clear", "emg_stale")]


def test_emg_watchdog_can_release() -> None:
    sup, _ = _sup(emg_timeout_s=0.1, emg_stale_action="release")
    sup.filter_emg(0.7, 0.5)
    assert sup.emg_release
    sup.filter_emg(0.7, 0.0)
    assert not sup.emg_release


def test_watchdog_trips_on_a_stale_heartbeat_with_an_injected_clock() -> None:
    sup, seen = _sup(watchdog_s=0.05)
    disabled: list[bool] = []
    now = [10.0]
    dog = LoopWatchdog(sup, lambda: disabled.append(True), clock=lambda: now[0])
    assert not dog.check()  # not armed before the first heartbeat
    dog.heartbeat(10.0)
    now[0] = 10.049
    assert not dog.check()
    now[0] = 10.051
    assert dog.check()
    assert disabled == [True]
    assert sup.tripped and sup.trip_cause == "watchdog"
    now[0] = 11.0
    assert not dog.check()  # one trip per stall
    assert _events(sup, seen) == [("trip", "watchdog")]


def test_events_are_delivered_on_the_dispatcher_thread_and_listeners_may_fail() -> None:
    bus = EventBus()
    got = threading.Event()
    names: list[str] = []

    def bad(event: dict) -> None:
        raise RuntimeError("listener bug")

    def good(event: dict) -> None:
        names.append(threading.current_thread().name)
        got.set()

    bus.subscribe(bad)
    unsubscribe = bus.subscribe(good)
    bus.start()
    try:
        SafetySupervisor(SafetyLimits(), bus).estop("test")
        assert got.wait(5.0)
    finally:
        bus.stop()
    assert names == ["myohand-events"]
    assert bus.recent()[-1]["cause"] == "estop"
    unsubscribe()
    bus.publish({"type": "event", "kind": "info", "cause": "x", "t_s": 0.0, "message": ""})
    bus.flush()
    assert len(names) == 1


def test_the_loop_watchdog_defaults_to_the_firmware_s_100_ms() -> None:
    # 50 ms tripped spuriously on a loaded 2-core machine (66-88 ms stalls seen); the serial
    # hand's firmware watchdog is 0.1 s too (module docstring).
    assert SafetyLimits().watchdog_s == 0.1


@pytest.mark.parametrize(
    ("theta", "ok"),
    [
        (0.8, True),
        (-0.5, True),  # theta_min - margin: a stop squeezed hard is still physical
        (2.1, True),
        (-0.5000001, False),
        (2.1000001, False),
        (math.nan, False),
        (math.inf, False),
        (-math.inf, False),
    ],
)
def test_sensor_check_trips_on_an_impossible_angle(theta: float, ok: bool) -> None:
    sup, seen = _sup(theta_min_rad=0.0, theta_max_rad=1.6, sensor_margin_rad=0.5)
    assert sup.check_sensor(theta) is ok
    assert sup.tripped is (not ok)
    if not ok:
        assert sup.trip_cause == "sensor"
        assert "sensor fault: measured angle" in str(sup.state()["message"])
        assert _events(sup, seen) == [("trip", "sensor")]
        assert sup.torque_bounds(0.8) == (0.0, 0.0)  # torque off until reset
        assert sup.reset()
        assert sup.check_sensor(0.8)
