"""SIGKILL during a realtime trial: the store opens cleanly and keeps what was flushed.

Runs ``myohand serve --data-dir D`` as a subprocess (its own process group, so the kill
takes the fast-trial worker too), starts a realtime trial, kills the group with SIGKILL
after about 2 s, checks the file, restarts the server and reads the trial back.
"""

from __future__ import annotations

import os
import signal
import sqlite3
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest

from bench._serve import free_port

MYOHAND = Path(sys.executable).with_name("myohand")


class _Server:
    def __init__(self, data_dir: Path, log: Path) -> None:
        self.port = free_port()
        self.base = f"http://127.0.0.1:{self.port}/api"
        self.log = log.open("ab")
        self.proc = subprocess.Popen(
            [str(MYOHAND), "serve", "--host", "127.0.0.1", "--port", str(self.port),
             "--viser-port", "0", "--data-dir", str(data_dir), "--log-level", "warning"],
            stdout=self.log, stderr=subprocess.STDOUT, start_new_session=True,
        )  # fmt: skip
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            assert self.proc.poll() is None, log.read_text()[-2000:]
            try:
                if httpx.get(f"{self.base}/health", timeout=1).status_code == 200:
                    return
            except httpx.HTTPError:
                pass
            time.sleep(0.2)
        raise AssertionError(f"server did not start: {log.read_text()[-2000:]}")

    def kill(self, sig: int = signal.SIGKILL) -> None:
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, sig)
        self.proc.wait(20)
        self.log.close()


@pytest.fixture
def servers() -> Iterator[list[_Server]]:
    started: list[_Server] = []
    yield started
    for s in started:
        s.kill()


def test_sigkill_mid_trial_leaves_an_interrupted_trial_and_a_sound_store(
    tmp_path: Path, servers: list[_Server]
) -> None:
    data = tmp_path / "data"
    log = tmp_path / "serve.log"
    first = _Server(data, log)
    servers.append(first)
    doc = {"duration_s": 60, "pace": "realtime", "name": "killed",
           "emg": {"kind": "steps", "steps": [[0, 0.2], [1.0, 0.8]]}}  # fmt: skip
    r = httpx.post(f"{first.base}/trials", json=doc, timeout=10)
    assert r.status_code == 201, r.text
    tid = r.json()["id"]
    time.sleep(2.0)
    ticks_at_kill = httpx.get(f"{first.base}/health", timeout=5).json()["loop"]["ticks"]
    first.kill()

    db = data / "trials.sqlite3"
    conn = sqlite3.connect(db)
    assert conn.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    conn.close()

    second = _Server(data, log)
    servers.append(second)
    body = httpx.get(f"{second.base}/trials/{tid}", timeout=10).json()
    assert body["status"] == "interrupted"
    seq_start = body["snapshot"]["live"]["seq_start"]
    js = httpx.get(f"{second.base}/trials/{tid}/samples?format=json", timeout=30).json()
    seq = js["seq"]
    assert seq == list(range(len(seq)))  # contiguous from the trial's first sample
    # Loop samples after the last stored one, up to the last tick seen before the kill.
    lost = ticks_at_kill - (seq_start + len(seq))
    assert len(seq) > 500 and lost <= 1000, (len(seq), lost)
    assert js["emg"][0] == 0.2
    # The restarted server takes new realtime trials (the live slot is free).
    again = httpx.post(f"{second.base}/trials", json={**doc, "duration_s": 0.5}, timeout=10)
    assert again.status_code == 201
