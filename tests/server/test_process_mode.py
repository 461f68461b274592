"""The default console: the control loop in its own process (``Settings.loop_process``).

The other server tests run the loop as a thread of the server so that they can look at its
objects; these run the product's default through the public surface only (REST, websocket),
plus what is particular to it: the child process, its CPU placement, the EMG service
across the process boundary, and a child that dies.
"""

from __future__ import annotations

import json
import os
import signal
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from websockets.sync.client import connect

from controller.runtime.cpuidle import NO_IDLE, qos_path
from controller.runtime.process import plan_loop_cpu
from tests.server.conftest import LiveServer, make_settings, running_server, wait_for


def _thread_cpus() -> list[set[int]]:
    """The CPU affinity of every thread of this process (the test hosts the server)."""
    out = []
    for tid in os.listdir("/proc/self/task"):
        try:
            out.append(set(os.sched_getaffinity(int(tid))))
        except ProcessLookupError:
            continue
    return out


@pytest.fixture(scope="module")
def proc_live(tmp_path_factory: pytest.TempPathFactory) -> Iterator[LiveServer]:
    settings = make_settings(tmp_path_factory.mktemp("proc"), loop_process=True)
    with running_server(settings) as srv:
        yield srv


def _alpha(srv: LiveServer) -> float:
    return float(httpx.get(srv.base + "/api/state").json()["sample"]["alpha_nmm"])


def test_the_loop_runs_in_a_child_process_on_its_own_cpu(proc_live: LiveServer) -> None:
    health = httpx.get(proc_live.base + "/api/health").json()
    process = health["loop"]["process"]
    assert process["alive"] is True and process["pid"] != os.getpid()
    assert health["loop"]["running"] is True and health["loop"]["ticks"] > 0
    child = set(os.sched_getaffinity(process["pid"]))
    mine = set().union(*_thread_cpus())
    if process["cpu"] is None:  # one CPU: nothing to isolate, the OS places both
        assert len(mine) == 1 and process["server_cpus"] is None
        return
    # "auto": the child alone on the highest CPU, no thread of the server's process there.
    assert plan_loop_cpu("auto", mine | child) == (process["cpu"], True)
    assert child == {process["cpu"]}
    assert process["cpu"] not in mine and set(process["server_cpus"]) == mine
    # ... and kept out of its idle states (the default loop_cpu_idle "poll"), or told why not.
    path = qos_path(process["cpu"])
    if process["cpu_idle"] in ("poll", "preset"):
        assert path.read_text().strip() == NO_IDLE
    else:
        assert process["cpu_idle"] == "refused" and str(path) in process["cpu_idle_reason"]


def test_websocket_samples_are_contiguous_and_an_emg_command_moves_alpha(
    proc_live: LiveServer,
) -> None:
    with connect(proc_live.ws_url, max_size=2**24) as ws:
        status = json.loads(ws.recv(timeout=5))
        assert status["type"] == "status" and status["loop"]["running"] is True
        assert status["emg_settable"] is True and status["controller"]["epsilon"] == 0.00408
        seqs: list[int] = []
        t_end = time.monotonic() + 2.0
        while time.monotonic() < t_end:
            frame = json.loads(ws.recv(timeout=5))
            if frame["type"] == "samples":
                assert frame["dropped"] == 0
                seqs.extend(range(frame["seq0"], frame["seq0"] + frame["n"]))
        assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))
        assert len(seqs) > 1500  # 2 s at 1 kHz, less the start of the first frame
        ws.send(json.dumps({"type": "emg", "level": 0.7}))
        seen: list[float] = []
        while -135.0 not in seen:  # eq. 37: -50 * 0.7 - 100
            frame = json.loads(ws.recv(timeout=5))
            if frame["type"] == "samples":
                seen = frame["alpha_nmm"]
        ws.send(json.dumps({"type": "emg", "level": 7}))
        while True:
            frame = json.loads(ws.recv(timeout=5))
            if frame["type"] == "error":
                assert "level" in frame["message"]
                break
    assert _alpha(proc_live) == -135.0  # the bad level changed nothing


def test_the_emg_service_switches_sources_in_the_control_process(proc_live: LiveServer) -> None:
    base = proc_live.base
    assert httpx.put(base + "/api/emg", json={"level": 1.0}).status_code == 204
    assert wait_for(lambda: _alpha(proc_live) == -150.0)
    sources = httpx.get(base + "/api/emg/sources").json()
    assert sources["active"]["url"] == "slider"
    assert {k["kind"] for k in sources["kinds"]} >= {"slider", "lsl", "brainflow"}

    r = httpx.put(base + "/api/emg/source", json={"url": "brainflow:synthetic"}, timeout=40)
    assert r.status_code == 200, r.text
    assert r.json()["kind"] == "brainflow" and r.json()["calibratable"] is True
    emg = httpx.get(base + "/api/health").json()["emg"]
    assert (emg["kind"], emg["settable"]) == ("brainflow", False)
    refused = httpx.put(base + "/api/emg", json={"level": 0.5})
    assert refused.status_code == 409 and "brainflow" in refused.json()["detail"]
    with connect(proc_live.ws_url) as ws:
        status = json.loads(ws.recv(timeout=5))
        assert status["emg_settable"] is False
    # The calibration runs next to the source, in the child; its errors keep their codes.
    started = httpx.post(
        base + "/api/emg/calibration/start", json={"phase": "rest", "duration_s": 2.0}
    )
    assert started.status_code == 202, started.text
    busy = httpx.put(base + "/api/emg/source", json={"url": "slider"})
    assert busy.status_code == 409 and "calibration" in busy.json()["detail"]
    state = httpx.get(base + "/api/emg/calibration").json()
    assert (state["state"], state["phase"]) == ("recording", "rest"), state
    assert httpx.post(base + "/api/emg/calibration/cancel").status_code == 200
    incomplete = httpx.post(base + "/api/emg/calibration/apply")
    assert incomplete.status_code == 409

    bad = httpx.put(base + "/api/emg/source", json={"url": "carrier-pigeon:1"})
    assert bad.status_code == 422 and bad.json()["detail"][0]["loc"] == ["body", "url"]
    assert httpx.get(base + "/api/health").json()["emg"]["kind"] == "brainflow"

    back = httpx.put(base + "/api/emg/source", json={"url": "slider"})
    assert back.status_code == 200 and back.json()["kind"] == "slider"
    assert httpx.put(base + "/api/emg", json={"level": 0.4}).status_code == 204
    assert wait_for(lambda: _alpha(proc_live) == -120.0)
    assert httpx.get(base + "/api/health").json()["emg"]["settable"] is True


def test_estop_zeroes_the_torque_and_reset_recovers(proc_live: LiveServer) -> None:
    base = proc_live.base
    httpx.put(base + "/api/emg", json={"level": 0.5})
    assert httpx.post(base + "/api/estop").status_code in (200, 204)
    state = httpx.get(base + "/api/state").json()
    assert state["safety"]["tripped"] is True and state["safety"]["cause"] == "estop"
    time.sleep(0.05)
    assert httpx.get(base + "/api/state").json()["sample"]["torque_nmm"] == 0.0
    assert httpx.post(base + "/api/reset").status_code in (200, 204)
    assert wait_for(lambda: httpx.get(base + "/api/state").json()["sample"]["torque_nmm"] != 0.0)


def test_a_killed_loop_process_is_reported_and_the_server_lives_on(tmp_path: Path) -> None:
    settings = make_settings(tmp_path, loop_process=True)
    original = set(os.sched_getaffinity(0))
    with running_server(settings) as srv:
        process = httpx.get(srv.base + "/api/health").json()["loop"]["process"]
        pid, cpu = process["pid"], process["cpu"] if process["cpu"] is not None else 0
        os.kill(pid, signal.SIGKILL)
        assert wait_for(lambda: httpx.get(srv.base + "/api/health").status_code == 503)
        health = httpx.get(srv.base + "/api/health").json()
        assert health["loop"]["running"] is False
        assert health["loop"]["process"]["alive"] is False
        assert health["loop"]["process"]["exitcode"] == -signal.SIGKILL
        # no loop left to keep its CPU awake for: released at once, not at the server's stop
        assert health["loop"]["process"]["cpu_idle"] == "os"
        if process["cpu_idle"] == "poll":  # this server had set it: now put back
            assert qos_path(cpu).read_text().strip() != NO_IDLE
        state = httpx.get(srv.base + "/api/state").json()
        assert state["safety"]["tripped"] is True and state["safety"]["cause"] == "loop_died"
        refused = httpx.put(srv.base + "/api/emg", json={"level": 0.2})
        assert refused.status_code == 503 and "not running" in refused.json()["detail"]
        assert httpx.get(srv.base + "/api/emg/sources").status_code == 503
    # Stopped: every thread of the server's process may use all its CPUs again.
    assert all(cpus == original for cpus in _thread_cpus())
