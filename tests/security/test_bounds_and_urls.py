"""EMG source URLs and trial bounds against a running ``myohand serve`` (issue 11, items 6, 7).

The console runs as ``make run`` does (loopback, no token, the loop in its own process, so the
URL check must happen in the server's process before the URL crosses to the loop's), with
small bounds from the environment (``MYOHAND_MAX_RECORDING_S``, ``MYOHAND_MAX_QUEUED_TRIALS``)
so that the tests are quick. The client is a script on loopback without ``Origin``: the
operator while nobody holds the lease.

Each attack: the request, and the answer the console must give (it used to read the file and
echo it, or open the socket, or accept the trial). The rules themselves, case by case:
tests/devices/emg/test_emg_api_urls.py and tests/server/test_trials_api.py.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import pytest

from bench._serve import spawn_serve
from controller.devices.emg.factory import SCRIPT_OUTSIDE

pytestmark = pytest.mark.timeout(240)

SECRET = "h7-bounds-secret-5b1e"
"""What the files outside the script folder (and a bad script inside) hold."""
MAX_RECORDING_S = 1.0
MAX_QUEUED = 2


@dataclass
class Served:
    base: str
    data_dir: Path
    log: Path
    outside: Path
    """A directory beside the data directory, with ``secret.json`` in it."""

    def put_source(self, url: str) -> httpx.Response:
        return httpx.put(self.base + "/api/emg/source", json={"url": url}, timeout=30)

    def post_trial(self, body: Any) -> httpx.Response:
        return httpx.post(self.base + "/api/trials", json=body, timeout=30)

    def trial(self, tid: str) -> dict[str, Any]:
        body: dict[str, Any] = httpx.get(f"{self.base}/api/trials/{tid}", timeout=10).json()
        return body


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Served]:
    tmp = tmp_path_factory.mktemp("bounds")
    data = tmp / "data"
    scripts = data / "scripts"  # the default emg_script_dir: <data_dir>/scripts
    scripts.mkdir(parents=True)
    outside = tmp / "outside"
    outside.mkdir()
    (outside / "secret.json").write_text(json.dumps([[SECRET, 1]]))
    (outside / "passwd").write_text(f"root:x:0:0:{SECRET}:/root:/bin/sh\n")
    (scripts / "hold.json").write_text(json.dumps({"steps": [[0.0, 0.4]]}))
    (scripts / "notes.json").write_text(f"{SECRET} is not JSON\n")
    (scripts / "steps-bad.json").write_text(json.dumps([[0, 0.5], [SECRET, 1]]))
    os.symlink(outside / "secret.json", scripts / "link-out.json")
    os.symlink(outside / "nothing-here.json", scripts / "link-dangling.json")
    env = {
        **os.environ,
        "PYTHONUNBUFFERED": "1",
        "MYOHAND_MAX_RECORDING_S": str(MAX_RECORDING_S),
        "MYOHAND_MAX_QUEUED_TRIALS": str(MAX_QUEUED),
    }
    log = tmp / "serve.log"
    proc, base = spawn_serve(data, log, new_session=True, env=env, log_level="info")
    try:
        yield Served(base=base, data_dir=data, log=log, outside=outside)
    finally:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(20.0)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(10.0)
        assert SECRET not in log.read_text(errors="replace"), "a file's content reached the log"


def _refusal(r: httpx.Response) -> str:
    assert r.status_code == 422, (r.status_code, r.text[:300])
    detail = r.json()["detail"]
    assert detail[0]["loc"] == ["body", "url"]
    assert SECRET not in r.text
    return str(detail[0]["msg"])


def _active(served: Served) -> dict[str, Any]:
    active: dict[str, Any] = httpx.get(served.base + "/api/emg/sources", timeout=10).json()[
        "active"
    ]
    return active


# -- item 6: EMG source URLs -------------------------------------------------------------------


def test_script_paths_out_of_the_folder_get_one_answer(served: Served) -> None:
    outside = served.outside
    escapes = [
        "script:../../etc/passwd",  # a real file, via ..
        "script:../../etc/no-such-file",  # a missing one, via ..
        "script:/etc/passwd",  # absolute, elsewhere
        "script:/etc/no-such-file",
        f"script:{outside / 'secret.json'}",
        f"script:{outside / 'passwd'}",
        f"script:{served.data_dir / 'scripts'}/../../outside/secret.json",
        "script:link-out.json",  # a symlink in the folder to a file outside
        "script:link-dangling.json",  # ... to a missing one
    ]
    for url in escapes:
        assert _refusal(served.put_source(url)) == SCRIPT_OUTSIDE, url
    assert _active(served)["kind"] == "slider"


def test_script_errors_inside_the_folder_never_quote_the_file(served: Served) -> None:
    msg = _refusal(served.put_source("script:notes.json"))
    assert "not valid JSON (line 1, column 1)" in msg
    msg = _refusal(served.put_source("script:steps-bad.json"))
    assert "steps[1] must be a pair of numbers" in msg
    assert "no EMG script 'nope.json'" in _refusal(served.put_source("script:nope.json"))
    # a good script inside works, and is shown by its resolved path
    ok = served.put_source("script:hold.json")
    assert ok.status_code == 200, ok.text
    hold = (served.data_dir / "scripts" / "hold.json").resolve()
    assert ok.json()["kind"] == "script" and _active(served)["url"] == f"script:{hold}"
    assert served.put_source("slider").status_code == 200


def test_serial_url_handlers_open_no_connection(served: Served) -> None:
    with socket.socket() as listener:
        listener.bind(("127.0.0.1", 0))
        listener.listen(4)
        port = listener.getsockname()[1]
        for url in (
            f"serial://socket://127.0.0.1:{port}",
            f"serial://rfc2217://127.0.0.1:{port}",
            f"serial://spy://socket://127.0.0.1:{port}",
            f"brainflow:cyton?serial_port=socket://127.0.0.1:{port}",
        ):
            assert "not accepted from the API" in _refusal(served.put_source(url)), url
        listener.settimeout(0.5)
        with pytest.raises(TimeoutError):
            listener.accept()  # nothing reached it
    for url in ("serial://loop://", "serial://hwgrep://.*", "serial:///etc/passwd",
                "serial:///dev/tty", "serial:///dev/ttyS0/../../../etc/passwd"):  # fmt: skip
        assert "not accepted from the API" in _refusal(served.put_source(url)), url
    assert _active(served)["kind"] == "slider"


def test_brainflow_file_and_network_parameters_are_refused(served: Served) -> None:
    secret = served.outside / "secret.json"
    for url in (
        f"brainflow:playback_file?file={secret}&master_board=synthetic",
        "brainflow:streaming_board?ip_address=224.0.0.1&ip_port=6677&master_board=synthetic",
        "brainflow:cyton_wifi?ip_address=10.0.0.7&ip_port=80",
        "brainflow:synthetic?other_info=x",
    ):
        assert "only on the command line" in _refusal(served.put_source(url)), url
    assert "unknown EMG source" in _refusal(served.put_source("carrier-pigeon:1"))
    assert "timeout must be" in _refusal(served.put_source("lsl:X?timeout=100000"))


# -- item 7: bounds on trials and recordings -----------------------------------------------------


def _field(r: httpx.Response) -> tuple[list[Any], str]:
    assert r.status_code == 422, (r.status_code, r.text[:300])
    body = r.json()
    return body["detail"][0]["loc"], str(body["message"])


def test_oversize_trial_documents_are_refused_naming_the_field(served: Served) -> None:
    before = len(httpx.get(served.base + "/api/trials", timeout=10).json()["trials"])
    loc, msg = _field(served.post_trial({"duration_s": 3600, "rate_hz": 10000, "pace": "fast"}))
    assert loc == ["body", "duration_s"] and "36000000 samples" in msg
    loc, _ = _field(served.post_trial({"duration_s": 1, "name": "n" * 900_000}))
    assert loc == ["body", "name"]
    loc, _ = _field(served.post_trial({"kind": "recording", "name": "n" * 201}))
    assert loc == ["body", "name"]
    steps = [[i * 0.001, 0.5] for i in range(10_001)]
    loc, _ = _field(served.post_trial({"duration_s": 1, "emg": {"kind": "steps", "steps": steps}}))
    assert loc == ["body", "emg", "steps"]
    loc, msg = _field(served.post_trial({"kind": "recording", "max_duration_s": 2}))
    assert loc == ["body", "max_duration_s"] and "max_recording_s" in msg
    loc, msg = _field(served.post_trial({"duration_s": 2, "pace": "realtime"}))
    assert loc == ["body", "duration_s"] and "max_recording_s" in msg
    after = len(httpx.get(served.base + "/api/trials", timeout=10).json()["trials"])
    assert after == before  # nothing was stored


def test_a_recording_without_max_duration_stops_by_itself(served: Served) -> None:
    r = served.post_trial({"kind": "recording", "name": "left running"})
    assert r.status_code == 201, r.text
    tid = r.json()["id"]
    assert r.json()["protocol"]["max_duration_s"] == MAX_RECORDING_S
    deadline = time.monotonic() + 30
    while (body := served.trial(tid))["status"] in ("queued", "running"):
        assert time.monotonic() < deadline, body["status"]
        time.sleep(0.1)
    assert body["status"] == "done", body.get("error")
    assert body["n_samples"] == round(MAX_RECORDING_S * 1000)  # 1 kHz loop
    assert [e["kind"] for e in body["events"]] == ["max_duration"]


def test_a_flood_of_fast_trials_is_bounded(served: Served) -> None:
    doc = {"duration_s": 30.0, "pace": "fast"}
    created: list[str] = []
    refused: list[httpx.Response] = []
    try:
        for _ in range(4 * MAX_QUEUED + 2):  # bounded flood
            r = served.post_trial(doc)
            if r.status_code == 201:
                created.append(r.json()["id"])
            else:
                refused.append(r)
        # at most one runs and MAX_QUEUED wait (the worker starts with the first one)
        assert refused, "no trial was refused"
        assert len(created) <= MAX_QUEUED + 2
        assert {r.status_code for r in refused} == {429}
        assert f"max_queued_trials = {MAX_QUEUED}" in refused[0].json()["detail"]
        assert refused[0].headers["retry-after"] == "1"
    finally:
        for tid in created:
            httpx.post(f"{served.base}/api/trials/{tid}/abort", timeout=30)
