"""ProcessConsole: the console's loop in its own process, driven over RPC and shared memory."""

from __future__ import annotations

import json
import os
import signal
import threading
import time
from collections.abc import Callable, Iterator
from functools import partial
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from controller.design.types import DesignError
from controller.runtime.console import ConsoleConfig, NotSupported
from controller.runtime.cpuidle import NO_IDLE, CpuIdleHold, qos_path
from controller.runtime.factory import ConsoleSpec, console_from_spec
from controller.runtime.process import (
    LoopProcessError,
    ProcessConsole,
    ProcessOptions,
    plan_loop_cpu,
)
from controller.runtime.telemetry import TelemetryRing
from controller.trials.live import LiveLink

FACTORY = console_from_spec
OPTIONS = ProcessOptions(nice=0, ready_timeout_s=120.0)
DT_S = 1.0 / 1000.0


def _wait(predicate: Callable[[], bool], what: str, timeout_s: float = 20.0) -> None:
    """Poll ``predicate`` (a bound against hanging, not a timing assertion)."""
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.005)


def _advance(console: ProcessConsole, n: int) -> int:
    """Wait until ``n`` more samples are in the ring; returns the seq the wait started at."""
    start = console.ring.next_seq
    _wait(lambda: console.ring.next_seq >= start + n, f"{n} samples")
    return start


def _latest(console: ProcessConsole, column: str) -> float | None:
    latest = console.ring.latest()
    return None if latest is None else latest[1][column]


def _alpha_is(console: ProcessConsole, alpha_nmm: float) -> bool:
    return _latest(console, "alpha_nmm") == alpha_nmm


def _shm_names() -> set[str]:
    return {name for name in os.listdir("/dev/shm") if name.startswith(f"myohand-{os.getpid()}-")}


class Recorder:
    """An event listener that keeps what it got (dispatcher thread)."""

    def __init__(self) -> None:
        self.events: list[dict[str, Any]] = []
        self.lock = threading.Lock()

    def __call__(self, event: dict[str, Any]) -> None:
        with self.lock:
            self.events.append(event)

    def causes(self, kind: str) -> list[str]:
        with self.lock:
            return [str(e.get("cause")) for e in self.events if e.get("kind") == kind]


@pytest.fixture(scope="module")
def console() -> Iterator[ProcessConsole]:
    c = ProcessConsole(FACTORY, ConsoleSpec(config=ConsoleConfig(rate_hz=1000.0)), OPTIONS)
    try:
        c.start()
        yield c
    finally:
        c.stop()


def test_the_child_ticks_at_the_loop_rate_into_shared_memory(console: ProcessConsole) -> None:
    start = _advance(console, 300)
    seq0, cols, dropped = console.ring.read_since(start)
    assert (seq0, dropped) == (start, 0)
    seqs = cols["seq"]
    assert seqs.size >= 300
    assert np.array_equal(seqs, np.arange(start, start + seqs.size))
    # The loop stamps t_s = tick * dt: the ring holds every tick, in order, none skipped.
    np.testing.assert_array_equal(cols["t_s"], seqs * DT_S)
    stats = console.loop_stats()
    assert stats["running"] is True
    assert stats["target_rate_hz"] == 1000.0
    assert stats["ticks"] >= start + seqs.size
    assert stats["process"]["alive"] is True and stats["process"]["pid"] != os.getpid()
    assert console.loop_stats()["target_rate_hz"] == 1000.0 and console.config.rate_hz == 1000.0
    assert console.ring.shared_name is not None


def test_emg_level_moves_alpha_in_the_ring(console: ProcessConsole) -> None:
    for level, alpha in ((1.0, -150.0), (0.0, -100.0)):  # eq. 37: -50 E - 100
        console.set_emg_level(level)
        _wait(partial(_alpha_is, console, alpha), f"alpha {alpha}")
        latest = console.ring.latest()
        assert latest is not None and latest[1]["emg"] == level
    assert console.emg_level() == 0.0
    with pytest.raises(ValueError, match="between 0 and 2"):
        console.set_emg_level(5.0)
    _advance(console, 5)  # the refusal did not stop the loop


def test_estop_zeroes_the_torque_and_reset_recovers(console: ProcessConsole) -> None:
    recorder = Recorder()
    unsubscribe = console.events.subscribe(recorder)
    try:
        console.set_emg_level(1.0)
        _advance(console, 50)
        console.estop("test")
        safety = console.safety()
        assert safety["tripped"] is True and safety["cause"] == "estop"
        # The shared flag may latch it a tick before the RPC brings the operator's cause; the
        # first cause wins, and either names who stopped it (ProcessConsole.estop's docstring).
        assert "test" in safety["message"] or "shared flag" in safety["message"]
        start = _advance(console, 30)
        _, cols, _ = console.ring.read_since(start)
        np.testing.assert_array_equal(cols["torque_nmm"], 0.0)
        _wait(lambda: "estop" in recorder.causes("trip"), "the trip event")
        console.reset(wait=True)
        assert console.safety()["tripped"] is False
        _wait(lambda: "estop" in recorder.causes("clear"), "the clear event")
        start = _advance(console, 30)
        _, cols, _ = console.ring.read_since(start)
        assert np.abs(cols["torque_nmm"]).max() > 1.0  # squeezing again
    finally:
        unsubscribe()
        console.set_emg_level(0.0)


def test_estop_flag_alone_latches_at_the_next_tick(console: ProcessConsole) -> None:
    console.estop_nowait()  # shared memory only: no RPC involved
    _wait(lambda: console.safety()["tripped"], "the flag's trip")
    assert "shared flag" in console.safety()["message"]
    console.reset(wait=True)
    assert console.safety()["tripped"] is False


def test_design_refusal_raises_design_error_and_keeps_the_controller(
    console: ProcessConsole,
) -> None:
    before = console.design_report
    with pytest.raises(DesignError, match="epsilon must be a finite number > 0"):
        console.redesign(-1.0, 0.015)
    assert console.design_report == before
    report = console.redesign(0.005, 0.015)
    assert report["epsilon"] == 0.005
    _wait(lambda: console.controller_info()["epsilon"] == 0.005, "the swap")
    assert console.controller_info()["epsilon"] == 0.005
    console.redesign(0.00408, 0.015)


def test_rpc_refuses_private_paths_and_times_out_clearly(console: ProcessConsole) -> None:
    with pytest.raises(AttributeError, match="public"):
        console.rpc("_post")
    with pytest.raises(AttributeError):
        console.rpc_get("no_such_thing")
    timeouts = console.rpc_timeouts
    os.kill(console.pid, signal.SIGSTOP)  # the child cannot answer while stopped
    try:
        with pytest.raises(TimeoutError, match=r"did not answer safety within 0\.2 s"):
            console.rpc("safety", timeout_s=0.2)
    finally:
        os.kill(console.pid, signal.SIGCONT)
    assert console.rpc_timeouts == timeouts + 1
    # The late answer to "safety" is dropped, not given to the next caller.
    assert console.rpc_get("config") == console.config
    console.reset(wait=True)  # the stop may have tripped the child's loop watchdog
    assert console.safety()["tripped"] is False


def test_live_link_drives_the_process_console(console: ProcessConsole) -> None:
    link = LiveLink(console)
    assert link.ring is console.ring and link.rate_hz == 1000.0
    assert link.emg_settable
    link.set_emg(0.5)
    assert link.emg_level() == 0.5
    snap = link.snapshot()
    assert snap["hand_kind"] == "sim" and snap["emg_kind"] == "slider"
    assert snap["design"]["epsilon"] == console.design_report["epsilon"]
    assert snap["setpoint"]["gain_nmm"] == -50.0
    console.set_emg_level(0.0)


def test_stop_joins_the_child_and_frees_the_shared_memory() -> None:
    c = ProcessConsole(FACTORY, ConsoleSpec(), OPTIONS)
    name = c.ring.shared_name
    assert name is not None and name in _shm_names()
    c.start()
    _advance(c, 20)
    c.stop()
    assert c.process_info()["exitcode"] == 0 and not c.alive
    assert name not in _shm_names()
    with pytest.raises(FileNotFoundError):
        TelemetryRing.attach(name)
    latest = c.ring.latest()  # a late reader still gets the last sample
    assert latest is not None and latest[0] >= 19
    c.stop()  # idempotent
    with pytest.raises(LoopProcessError, match="stopped"):
        c.start()


def test_a_dead_child_is_noticed(tmp_path: Path) -> None:
    script = tmp_path / "steps.json"
    script.write_text(json.dumps([[0.0, 0.5]]))
    c = ProcessConsole(FACTORY, ConsoleSpec(emg=f"script:{script}"), OPTIONS)
    recorder = Recorder()
    c.events.subscribe(recorder)
    name = c.ring.shared_name
    try:
        c.start()
        assert not c.emg_settable
        with pytest.raises(NotSupported, match="script"):
            c.set_emg_level(0.3)
        _advance(c, 20)
        os.kill(c.pid, signal.SIGKILL)
        _wait(lambda: "loop_died" in recorder.causes("trip"), "the loop_died event")
        stats = c.loop_stats()
        assert stats["running"] is False and stats["process"]["alive"] is False
        safety = c.safety()
        assert safety["tripped"] is True and safety["cause"] == "loop_died"
        assert str(-signal.SIGKILL) in safety["message"]
        with pytest.raises(LoopProcessError, match="not running"):
            c.release()
        c.estop("after death")  # never raises: the flag is set, the RPC failure logged
    finally:
        c.stop()
    assert name not in _shm_names()


def test_a_failed_build_raises_with_the_childs_exception() -> None:
    before = _shm_names()
    with pytest.raises(LoopProcessError, match="hand must be 'sim'") as info:
        ProcessConsole(FACTORY, ConsoleSpec(hand="bogus"), OPTIONS)
    assert isinstance(info.value.__cause__, ValueError)
    assert _shm_names() == before


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("rpc_timeout_s", 0.0),
        ("ready_timeout_s", float("nan")),
        ("nice", 40),
        ("cpu", -1),
        ("start_method", "fork"),
        ("slow_rpc_timeout_s", -1.0),
        ("isolate", 1),
        ("cpu_idle", "sleep"),
    ],
)
def test_bad_options_are_refused(field: str, value: object) -> None:
    with pytest.raises(ValueError, match=field):
        ProcessOptions(**{field: value})  # type: ignore[arg-type]


def test_isolate_needs_the_cpu_to_keep_off() -> None:
    with pytest.raises(ValueError, match="isolate needs cpu"):
        ProcessOptions(isolate=True)
    with pytest.raises(ValueError, match="cpu_idle 'poll' needs cpu"):
        ProcessOptions(cpu_idle="poll")


@pytest.mark.parametrize(
    ("setting", "allowed", "plan"),
    [
        ("auto", {0, 1}, (1, True)),  # the highest CPU, the server on the rest
        ("auto", {2, 5, 7}, (7, True)),
        ("auto", {3}, (None, False)),  # one CPU: nothing to isolate
        ("off", {0, 1, 2, 3}, (None, False)),
        (2, {0, 1, 2, 3}, (2, True)),
        (0, {0}, (0, False)),  # pinned, but the server has nowhere else to go
    ],
)
def test_the_loop_cpu_plan(setting: object, allowed: set[int], plan: tuple[object, bool]) -> None:
    assert plan_loop_cpu(setting, allowed) == plan


@pytest.mark.parametrize("setting", [4, "fastest", 1.5, True])
def test_a_loop_cpu_this_process_may_not_use_is_refused(setting: object) -> None:
    with pytest.raises(ValueError, match="loop_cpu"):
        plan_loop_cpu(setting, {0, 1})


def test_a_pinned_isolated_child_runs_alone_on_its_cpu() -> None:
    """The child on the highest CPU; this process's threads (the server's) on the others,
    and back on all of them after ``stop``."""
    allowed = set(os.sched_getaffinity(0))
    cpu, isolate = plan_loop_cpu("auto", allowed)
    options = ProcessOptions(nice=0, cpu=cpu, isolate=isolate)
    c = ProcessConsole(FACTORY, ConsoleSpec(), options)
    try:
        c.start()
        info = c.process_info()
        threads = [int(t) for t in os.listdir("/proc/self/task")]
        mine = set().union(*(os.sched_getaffinity(t) for t in threads))
        if cpu is None:  # a one-CPU machine
            assert info["server_cpus"] is None and mine == allowed
        else:
            assert os.sched_getaffinity(c.pid) == {cpu} and info["cpu"] == cpu
            assert mine == allowed - {cpu} and info["server_cpus"] == sorted(mine)
        _advance(c, 50)  # and it ticks
    finally:
        c.stop()
    assert os.sched_getaffinity(0) == allowed


def test_the_loop_cpu_is_kept_awake_while_the_console_runs_and_restored_at_stop() -> None:
    """``cpu_idle="poll"`` on the real sysfs file of the loop's CPU: ``n/a`` while it runs and
    the value found before after ``stop``; where the OS refuses (no root, no cpuidle), the
    console says why and the file is untouched."""
    allowed = set(os.sched_getaffinity(0))
    cpu, _ = plan_loop_cpu("auto", allowed)
    if cpu is None:
        cpu = min(allowed)  # one CPU: it is still the loop's to keep awake
    path = qos_path(cpu)
    before = path.read_text().strip() if path.exists() else None
    record = CpuIdleHold(cpu).record
    if record.exists():  # left by a killed run: the value to restore is the one it found
        before = json.loads(record.read_text())["previous"]
    c = ProcessConsole(FACTORY, ConsoleSpec(), ProcessOptions(nice=0, cpu=cpu, cpu_idle="poll"))
    try:
        c.start()
        info = c.process_info()
        now = path.read_text().strip() if path.exists() else None
        if info["cpu_idle"] == "poll":
            assert now == NO_IDLE and before != NO_IDLE and record.exists()
        elif info["cpu_idle"] == "preset":
            assert now == before == NO_IDLE and "already" in info["cpu_idle_reason"]
        else:
            assert info["cpu_idle"] == "refused" and info["cpu_idle_reason"]
            assert now == before
        _advance(c, 50)
    finally:
        c.stop()
    assert (path.read_text().strip() if path.exists() else None) == before
    assert c.process_info()["cpu_idle"] == "os" and not record.exists()
