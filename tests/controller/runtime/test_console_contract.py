"""One contract suite over both consoles: ``Console`` (the loop as a thread) and
``ProcessConsole`` (that console in a child process, the server's default).

Everything here goes through :class:`~controller.runtime.port.ConsolePort` only, as the server
and the trials do; the same assertions run on both implementations.
"""

from __future__ import annotations

import inspect
import threading
import time
from collections.abc import Callable, Iterator
from typing import Any

import numpy as np
import pytest

from controller.design.types import DesignError
from controller.plant.contact import ContactParams
from controller.runtime.console import Console, ConsoleConfig
from controller.runtime.factory import ConsoleSpec, console_from_spec
from controller.runtime.port import ConsolePort, NotSupported
from controller.runtime.process import ProcessConsole, ProcessOptions

OPTIONS = ProcessOptions(nice=0)
MODES = ("thread", "process")


def _build(mode: str, spec: ConsoleSpec) -> ConsolePort:
    if mode == "thread":
        return console_from_spec(spec)
    return ProcessConsole(console_from_spec, spec, OPTIONS)


def _wait(predicate: Callable[[], bool], what: str, timeout_s: float = 20.0) -> None:
    """Poll ``predicate`` (a bound against hanging on a loaded machine, not a timing test)."""
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.005)


def _latest(console: ConsolePort, column: str) -> float:
    latest = console.ring.latest()
    assert latest is not None
    return float(latest[1][column])


def _settle(console: ConsolePort, n: int = 30) -> None:
    """Wait until ``n`` more ticks are in the ring (commands posted before are applied)."""
    start = console.ring.next_seq
    _wait(lambda: console.ring.next_seq >= start + n, f"{n} ticks")


@pytest.fixture(scope="module", params=MODES)
def console(request: pytest.FixtureRequest) -> Iterator[ConsolePort]:
    c = _build(request.param, ConsoleSpec(config=ConsoleConfig(rate_hz=1000.0)))
    try:
        c.start()
        yield c
    finally:
        c.stop()


@pytest.fixture(autouse=True)
def _known_state(request: pytest.FixtureRequest) -> Iterator[None]:
    yield
    if "console" in request.fixturenames:
        c: ConsolePort = request.getfixturevalue("console")
        c.reset(wait=True)
        c.grasp(wait=True)
        c.set_emg_level(0.0)


def test_both_implement_the_whole_port_with_the_same_signatures() -> None:
    members = [n for n in dir(ConsolePort) if not n.startswith("_")]
    assert {"start", "stop", "estop", "set_emg_level", "snapshot", "loop_stats"} <= set(members)
    for name in members:
        ours = inspect.getattr_static(ConsolePort, name)
        for cls in (Console, ProcessConsole):
            theirs = inspect.getattr_static(cls, name, None)
            assert theirs is not None, f"{cls.__name__} lacks {name}"
            if inspect.isfunction(ours):
                assert inspect.isfunction(theirs), f"{cls.__name__}.{name} is not a method"
                assert list(inspect.signature(theirs).parameters) == list(
                    inspect.signature(ours).parameters
                ), f"{cls.__name__}.{name}"


def test_is_a_console_port_and_ticks_into_its_ring(console: ConsolePort) -> None:
    assert isinstance(console, ConsolePort)
    ticks0 = console.loop_stats()["ticks"]
    _settle(console, 50)
    stats = console.loop_stats()
    assert stats["running"] is True and stats["ticks"] >= ticks0 + 50
    assert stats["target_rate_hz"] == 1000.0 == console.config.rate_hz
    assert len(console.recent_lateness_s()) > 0
    assert set(console.ring.columns) >= {"t_s", "alpha_nmm", "xi_hat_nmm", "torque_nmm"}


def test_the_emg_level_sets_the_target_by_eq_37(console: ConsolePort) -> None:
    assert console.emg_settable
    console.set_emg_level(1.0)
    _wait(lambda: _latest(console, "alpha_nmm") == -150.0, "alpha at E = 1")  # -50 E - 100
    assert console.emg_level() == 1.0
    with pytest.raises(ValueError):
        console.set_emg_level(float("nan"))
    assert console.emg_level() == 1.0  # refused: the level stays


def test_release_and_grasp(console: ConsolePort) -> None:
    console.set_emg_level(1.0)
    console.release(wait=True)
    assert console.released is True
    _settle(console)
    assert _latest(console, "alpha_nmm") > -150.0
    console.grasp(wait=True)
    assert console.released is False
    _wait(lambda: _latest(console, "alpha_nmm") == -150.0, "alpha back at E = 1")


def test_estop_latches_zero_torque_publishes_and_reset_clears(console: ConsolePort) -> None:
    got: list[dict[str, Any]] = []
    lock = threading.Lock()

    def listener(event: dict[str, Any]) -> None:
        with lock:
            got.append(event)

    unsubscribe = console.events.subscribe(listener)
    try:
        console.set_emg_level(1.0)
        _settle(console, 200)
        assert _latest(console, "torque_nmm") != 0.0
        console.estop("contract")
        safety = console.safety()
        assert safety["tripped"] is True and safety["cause"] == "estop"
        _settle(console)
        start = console.ring.next_seq - 20
        _, cols, _ = console.ring.read_since(start)
        assert np.all(cols["torque_nmm"] == 0.0)

        def tripped() -> bool:
            with lock:
                return any(e.get("kind") == "trip" and e.get("cause") == "estop" for e in got)

        _wait(tripped, "the estop trip event")
        console.reset(wait=True)
        assert console.safety()["tripped"] is False
        assert console.status()["safety"]["tripped"] is False
    finally:
        unsubscribe()


def test_a_refused_design_keeps_the_controller(console: ConsolePort) -> None:
    before = console.design_report
    with pytest.raises(DesignError, match="epsilon must be a finite number > 0"):
        console.redesign(-1.0, 0.015)
    assert console.design_report == before
    report = console.redesign(0.005, 0.015)
    assert report["epsilon"] == 0.005 and console.design_report["epsilon"] == 0.005
    assert console.controller_info()["epsilon"] == 0.005
    console.redesign(0.00408, 0.015)


def test_simulation_changes_reach_the_simulated_hand(console: ConsolePort) -> None:
    assert console.simulated is True
    rigid = ContactParams(kind="rigid", contact_rad=0.2)
    console.set_object(rigid)
    assert console.plant.contact == rigid
    params = console.set_plant(1.5, 0.9)
    assert (params.k_scale, params.c_scale) == (1.5, 0.9)
    assert console.plant.k_scale == 1.5
    console.set_plant(1.0, 1.0)
    console.set_object(ContactParams())


def test_status_and_snapshot_say_the_same_things(console: ConsolePort) -> None:
    status = console.status()
    assert set(status) >= {"loop", "safety", "released", "controller", "emg_settable", "simulated"}
    assert status["simulated"] is True and status["emg_settable"] is True
    snap = console.snapshot()
    assert snap["hand_kind"] == "sim" and snap["emg_kind"] == "slider" and snap["seed"] == 0
    assert snap["rate_hz"] == 1000.0
    assert snap["design"]["epsilon"] == console.design_report["epsilon"]
    assert snap["setpoint"]["gain_nmm"] == -50.0 and snap["object"]["kind"] == "sponge"
    assert console.hand_info()["kind"] == "sim"
    assert console.emg_info()["kind"] == "slider" and console.emg_info()["settable"] is True
    assert console.emg_manager is None  # a fixed source (the server's has a manager)


def test_calibration_identifies_the_set_mismatch_and_reports_trust(console: ConsolePort) -> None:
    with pytest.raises(ValueError, match="confirm"):
        console.start_identification(False)
    with pytest.raises(ValueError, match="object"):
        console.start_identification(True)  # the fixture's hand holds a sponge
    assert console.identification()["state"] in ("none", "done")
    # Held open; more damping than the model's (with less the free loop is unstable: the
    # server and page tests calibrate such a hand on a fresh console).
    console.release(wait=True)
    console.set_object(ContactParams(kind="none"))
    console.set_plant(1.3, 1.15)
    # A trip the previous tests may have left is cleared explicitly (this test is about the
    # calibration): the first reset can re-trip at once, the estimate still holding the
    # object just removed, so the hand is reset until it has opened untripped.
    for _ in range(5):
        console.reset(wait=True)
        _wait(lambda: _latest(console, "theta_rad") < 0.05, "the hand open")
        time.sleep(0.2)
        if not console.safety()["tripped"]:
            break
    try:
        assert not console.safety()["tripped"], console.safety()
        assert console.start_identification(True, 5.0)["state"] == "running"
        assert console.status()["identification"]["state"] == "running"
        assert console.trust()["calibrating"] is True
        _wait(lambda: console.identification()["state"] != "running", "the calibration", 40.0)
        ident = console.identification()
        assert ident["state"] == "done", ident
        assert ident["fit"]["spring_ratio"] == pytest.approx(1.3, rel=0.03)
        assert ident["fit"]["damping_ratio"] == pytest.approx(1.15, rel=0.03)
        trust = console.status()["trust"]
        assert trust["source"] == "identified"
        assert trust["damping_ratio"] == pytest.approx(1.15, rel=0.03)
        assert console.snapshot()["model_belief"]["source"] == "identified"
        assert console.hand_model()["source"] == "nominal"  # identified, not applied
        # The controller has the hand back: still released, it opens to the stop.
        _wait(lambda: _latest(console, "theta_rad") < 0.05, "the hand opening after the run")
        assert console.safety()["tripped"] is False
    finally:
        console.set_plant(1.0, 1.0)
        console.set_object(ContactParams())


@pytest.mark.parametrize("mode", MODES)
def test_simulation_changes_are_not_supported_on_hardware(mode: str) -> None:
    # A serial hand, built and never opened: the console refuses before the loop is asked.
    console = _build(mode, ConsoleSpec(hand="serial://loop://"))
    try:
        assert console.simulated is False
        with pytest.raises(NotSupported):
            console.set_object(ContactParams())
        with pytest.raises(NotSupported):
            console.set_plant(1.2, 1.0)
        assert console.snapshot()["hand_kind"] == "serial"
        assert "plant" not in console.snapshot()
    finally:
        console.stop()


def test_the_rpc_reaches_the_port_and_nothing_behind_it() -> None:
    from controller.runtime.process.wire import resolve_member
    from server.consoles import build_console
    from server.settings import Settings

    console = build_console(Settings())  # built, not opened; its EMG source is a manager
    assert callable(resolve_member(console, "safety"))
    assert callable(resolve_member(console, "emg_manager.sources"))
    for name in ("loop", "supervisor", "hand", "mailbox", "_post", "loop.hand",
                 "emg_manager.slider", "emg_manager._source", "safety.__call__"):  # fmt: skip
        with pytest.raises(AttributeError):
            resolve_member(console, name)


def test_latency_stages_of_the_budget(console: ConsolePort) -> None:
    console.set_emg_level(0.3)
    _settle(console)
    stages = console.latency()
    assert list(stages) == ["source", "processing", "tick"]
    # The slider's set time is its sample time: the tick that used it is counted.
    assert stages["source"]["n"] >= 1 and stages["source"]["p50_ms"] >= 0
    assert stages["tick"]["n"] > 0 and 0 <= stages["tick"]["p50_ms"] <= stages["tick"]["p95_ms"]
    assert stages["processing"]["p50_ms"] == 0.0  # the slider has no filters
    assert console.status()["latency"]["tick"]["n"] > 0
    stamp = console.ring.latest_stamp()
    assert stamp is not None and stamp[0] <= console.ring.next_seq
