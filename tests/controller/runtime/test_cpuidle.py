"""CpuIdleHold: the per-CPU resume-latency PM QoS file, on a fake sysfs tree."""

from __future__ import annotations

import json
import logging
import subprocess
import sys
from pathlib import Path

import pytest

from controller.runtime.cpuidle import NO_IDLE, CpuIdleHold, qos_path


def _sysfs(tmp_path: Path, cpu: int, value: str | None) -> Path:
    path = qos_path(cpu, tmp_path / "sys")
    if value is not None:
        path.parent.mkdir(parents=True)
        path.write_text(value + "\n")  # sysfs ends its values with a newline
    return path


def _hold(tmp_path: Path, cpu: int) -> CpuIdleHold:
    return CpuIdleHold(cpu, tmp_path / "sys", tmp_path / "run")


def _dead_pid() -> int:
    child = subprocess.Popen([sys.executable, "-c", "pass"])
    child.wait()
    return child.pid


def test_acquire_allows_no_idle_state_and_release_puts_back_what_it_found(tmp_path: Path) -> None:
    path = _sysfs(tmp_path, 3, "0")
    hold = _hold(tmp_path, 3)
    assert hold.acquire() == "poll" and hold.reason is None
    assert path.read_text() == NO_IDLE
    # what it found, and whose change it is, are on record while it holds
    assert json.loads(hold.record.read_text())["previous"] == "0"
    assert hold.acquire() == "poll"  # idempotent
    hold.release()
    assert path.read_text() == "0" and hold.state == "os"
    assert not hold.record.exists()
    hold.release()  # twice is harmless
    assert path.read_text() == "0"


def test_another_value_is_restored_too(tmp_path: Path) -> None:
    path = _sysfs(tmp_path, 0, "20")
    hold = _hold(tmp_path, 0)
    hold.acquire()
    hold.release()
    assert path.read_text() == "20"


def test_a_cpu_an_administrator_keeps_awake_is_left_as_it_was(tmp_path: Path) -> None:
    path = _sysfs(tmp_path, 1, NO_IDLE)
    hold = _hold(tmp_path, 1)
    assert hold.acquire() == "preset"
    assert hold.reason is not None and "already" in hold.reason
    hold.release()
    assert path.read_text().strip() == NO_IDLE  # not "restored" to a value it never had


def test_a_cpu_kept_awake_where_it_may_not_write_is_reported_as_preset(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A container: ``/sys`` read-only, the host's administrator set ``n/a``."""
    _sysfs(tmp_path, 3, NO_IDLE)
    monkeypatch.setattr("controller.runtime.cpuidle.os.access", lambda *_: False)
    hold = _hold(tmp_path, 3)
    assert hold.acquire() == "preset"


def test_a_killed_run_is_undone_by_the_next_hold(tmp_path: Path) -> None:
    """A run killed while it held the CPU leaves ``n/a`` and its record; the next hold takes
    the CPU over and, at its end, restores the value the killed run had found."""
    path = _sysfs(tmp_path, 1, "0")
    killed = _hold(tmp_path, 1)
    killed.acquire()
    record = json.loads(killed.record.read_text())
    record["pid"] = _dead_pid()  # ... and then its process died without release()
    killed.record.write_text(json.dumps(record))
    assert path.read_text() == NO_IDLE

    nxt = _hold(tmp_path, 1)
    assert nxt.acquire() == "poll"
    assert nxt.reason is not None and f"from process {record['pid']}" in nxt.reason
    assert path.read_text() == NO_IDLE
    assert json.loads(nxt.record.read_text())["pid"] != record["pid"]  # now it is this one's
    nxt.release()
    assert path.read_text() == "0" and not nxt.record.exists()


def test_a_cpu_another_live_console_holds_is_left_to_it(tmp_path: Path) -> None:
    path = _sysfs(tmp_path, 1, "0")
    other = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"])
    try:
        first = _hold(tmp_path, 1)
        first.acquire()
        first.record.write_text(json.dumps({"pid": other.pid, "previous": "0"}))
        second = _hold(tmp_path, 1)
        assert second.acquire() == "preset"
        assert second.reason is not None and f"held by process {other.pid}" in second.reason
        second.release()
        assert path.read_text() == NO_IDLE  # the holder's, not this one's, to restore
    finally:
        other.kill()
        other.wait()


def test_a_malformed_record_is_ignored(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    path = _sysfs(tmp_path, 1, "0")
    hold = _hold(tmp_path, 1)
    hold.record.parent.mkdir(parents=True)
    hold.record.write_text('{"pid": "x"')
    with caplog.at_level(logging.WARNING, logger="controller.runtime.cpuidle"):
        assert hold.acquire() == "poll"
    assert "ignoring an unreadable" in caplog.text
    hold.release()
    assert path.read_text() == "0"


def test_no_file_is_a_refusal_with_the_reason(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    path = _sysfs(tmp_path, 2, None)
    hold = _hold(tmp_path, 2)
    with caplog.at_level(logging.WARNING, logger="controller.runtime.cpuidle"):
        assert hold.acquire() == "refused"
    assert hold.reason is not None and str(path) in hold.reason and "read" in hold.reason
    assert "CPU 2 cannot be kept out of its idle states" in caplog.text
    hold.release()
    assert not path.exists()


def test_a_file_it_may_not_write_is_a_refusal_and_is_untouched(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = _sysfs(tmp_path, 1, "0")
    # (root may write any file; what a user without the right sees, simulated)
    monkeypatch.setattr("controller.runtime.cpuidle.os.access", lambda *_: False)
    hold = _hold(tmp_path, 1)
    assert hold.acquire() == "refused"
    assert hold.reason is not None and "cannot be written (no write permission)" in hold.reason
    hold.release()
    assert path.read_text() == "0\n" and not hold.record.exists()


def test_no_record_no_change(tmp_path: Path) -> None:
    """Where the record cannot be kept, the file is not changed: a killed run could not be
    undone."""
    path = _sysfs(tmp_path, 1, "0")
    (tmp_path / "run").write_text("a file where the directory should be")
    hold = _hold(tmp_path, 1)
    assert hold.acquire() == "refused"
    assert hold.reason is not None and "could not be undone" in hold.reason
    assert path.read_text() == "0\n"


def test_a_failed_restore_is_logged_and_the_record_kept(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    path = _sysfs(tmp_path, 1, "0")
    hold = _hold(tmp_path, 1)
    hold.acquire()
    path.unlink()
    path.parent.rmdir()  # the CPU went away (hot-unplugged)
    with caplog.at_level(logging.ERROR, logger="controller.runtime.cpuidle"):
        hold.release()
    assert "could not restore" in caplog.text and hold.state == "os"
    assert hold.record.exists()  # the value to restore is not lost


@pytest.mark.parametrize("cpu", [-1, 1.0, True, "1"])
def test_a_bad_cpu_is_refused(cpu: object) -> None:
    with pytest.raises(ValueError, match="cpu must be an int"):
        CpuIdleHold(cpu)  # type: ignore[arg-type]
