"""Keep the loop's CPU out of its idle states while the console runs (per-CPU PM QoS).

Between two ticks the loop sleeps about 0.8 ms, and a CPU with nothing else to run goes idle.
Waking it for the next tick costs the idle state's exit latency: tens of microseconds on a lab
PC's deep C-states, and in a virtual machine whatever the host takes to schedule a halted vCPU
again, several milliseconds at times (the measurements are in docs/RELIABILITY.md §3).

The kernel's per-CPU resume-latency PM QoS request, the file
``/sys/devices/system/cpu/cpuN/power/pm_qos_resume_latency_us`` (Linux
Documentation/admin-guide/pm/cpuidle.rst), is the targeted remedy: ``n/a`` ("no resume latency
allowed") leaves the cpuidle governor only the polling state on that CPU, and the other CPUs
keep their idle states (``/dev/cpu_dma_latency`` would hold every CPU awake; DPDK's
``rte_power_qos`` uses this same file for its polling cores). The price is one CPU that spins
when it has nothing to do, the CPU the loop already has to itself.

:class:`CpuIdleHold` writes it for one CPU and puts back what it found. It needs write access to
sysfs (root, or a file an administrator has made writable); where that is refused, or the file
is absent (no cpuidle, not Linux, a container's read-only ``/sys``), it says why and changes
nothing. Before it changes the file it records the value it found, and its pid, in
``/run/myohand/cpuN-idle.json`` (``/run`` is emptied at boot, as the sysfs file is reset): a
run that is killed before it can put the value back leaves that record, and the next hold on
the CPU finds its owner dead, keeps the CPU awake in its turn and restores the recorded value
when it ends. No record, no change: a hold that cannot write one refuses. ``n/a`` found with
no record is an administrator's, and is left as it is.
"""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path
from typing import Literal

logger = logging.getLogger(__name__)

CPU_ROOT = Path("/sys/devices/system/cpu")
"""Where the kernel lists the CPUs."""

NO_IDLE = "n/a"
"""The resume-latency value that allows no idle state but polling."""

STATE_DIR = Path("/run/myohand")
"""Where a hold records what it changed (see the module docstring)."""

CpuIdleState = Literal["os", "poll", "preset", "refused"]
"""``os``: not asked, the CPU idles as the OS decides; ``poll``: held awake by this hold,
restored by :meth:`CpuIdleHold.release`; ``preset``: found already at ``n/a`` (by an
administrator, or held by another live console) and left so;
``refused``: asked, but the file is absent or not writable (see ``reason``)."""


def qos_path(cpu: int, root: Path = CPU_ROOT) -> Path:
    """The resume-latency PM QoS file of ``cpu``."""
    return root / f"cpu{cpu}" / "power" / "pm_qos_resume_latency_us"


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True  # someone else's live process
    return True


class CpuIdleHold:
    """Hold one CPU out of its idle states (see the module docstring).

    Parameters
    ----------
    cpu : int
        The CPU (the loop process's).
    root : Path
        The sysfs CPU directory (tests pass a fake one).
    state_dir : Path
        Where the record of the value found is kept (tests pass a temporary one).

    Attributes
    ----------
    state : CpuIdleState
        Where the hold stands.
    reason : str or None
        Why it was refused, what was found (``preset``), or whose leftover it took over.
    """

    def __init__(self, cpu: int, root: Path = CPU_ROOT, state_dir: Path = STATE_DIR) -> None:
        if isinstance(cpu, bool) or not isinstance(cpu, int) or cpu < 0:
            raise ValueError(f"cpu must be an int >= 0, got {cpu!r}")
        self.cpu = cpu
        self.path = qos_path(cpu, root)
        self.record = state_dir / f"cpu{cpu}-idle.json"
        self.state: CpuIdleState = "os"
        self.reason: str | None = None
        self._previous: str | None = None

    def acquire(self) -> CpuIdleState:
        """Keep the CPU awake; idempotent. Never raises for a refusal: see :attr:`state`."""
        if self.state != "os":
            return self.state
        try:
            found = self.path.read_text().strip()
        except OSError as exc:
            return self._refuse(f"{self.path} cannot be read ({exc.strerror or exc})")
        record = self._read_record()
        if record is not None and record[0] != os.getpid() and _alive(record[0]):
            return self._preset(f"{self.path} is held by process {record[0]} ({self.record})")
        if record is None and found == NO_IDLE:  # (set on the host of a container, say)
            return self._preset(f"{self.path} was already {NO_IDLE!r}: left as it is at stop")
        if not os.access(self.path, os.W_OK):
            return self._refuse(f"{self.path} cannot be written (no write permission)")
        previous = found
        if record is not None:  # a killed run's change: put back what it found, in its turn
            previous = record[1]
            self.reason = (
                f"took over {self.path} from process {record[0]}, which ended without "
                f"restoring it to {previous!r}"
            )
            logger.warning("CPU %d: %s", self.cpu, self.reason)
        try:
            self._write_record(previous)
        except OSError as exc:
            return self._refuse(
                f"{self.record} cannot be written ({exc.strerror or exc}); without it a "
                f"killed run could not be undone"
            )
        try:
            self.path.write_text(NO_IDLE)
        except OSError as exc:
            if record is None:  # (a killed run's record stays: it still has the value to restore)
                self._drop_record()
            return self._refuse(f"{self.path} cannot be written ({exc.strerror or exc})")
        self._previous = previous
        self.state = "poll"
        logger.info(
            "CPU %d kept out of its idle states while the loop runs (%s: %r -> %r)",
            self.cpu,
            self.path,
            previous,
            NO_IDLE,
        )
        return self.state

    def release(self) -> None:
        """Put back the value found by :meth:`acquire` (only if this hold changed it)."""
        previous, self._previous = self._previous, None
        if self.state == "poll" and previous is not None:
            try:
                self.path.write_text(previous)
            except OSError as exc:
                logger.error(
                    "could not restore %s to %r (%s): CPU %d stays out of its idle states",
                    self.path,
                    previous,
                    exc.strerror or exc,
                    self.cpu,
                )
            else:
                self._drop_record()
        self.state = "os"
        self.reason = None

    # ------------------------------------------------------------------ the record
    def _read_record(self) -> tuple[int, str] | None:
        """``(pid, previous)`` of the record, if there is a well-formed one."""
        try:
            data = json.loads(self.record.read_text())
        except FileNotFoundError:
            return None
        except (OSError, ValueError) as exc:
            logger.warning("ignoring an unreadable %s (%s)", self.record, exc)
            return None
        if not (
            isinstance(data, dict)
            and isinstance(data.get("pid"), int)
            and isinstance(data.get("previous"), str)
            and data["previous"] != NO_IDLE
        ):
            logger.warning("ignoring a malformed %s: %r", self.record, data)
            return None
        return int(data["pid"]), str(data["previous"])

    def _write_record(self, previous: str) -> None:
        self.record.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.record.with_suffix(f".{os.getpid()}.tmp")
        tmp.write_text(
            json.dumps({"pid": os.getpid(), "previous": previous, "path": str(self.path)})
        )
        os.replace(tmp, self.record)

    def _drop_record(self) -> None:
        try:
            self.record.unlink()
        except FileNotFoundError:
            pass
        except OSError as exc:
            logger.warning("could not remove %s (%s)", self.record, exc)

    def _preset(self, reason: str) -> CpuIdleState:
        self.state = "preset"
        self.reason = reason
        logger.info("CPU %d is already kept out of its idle states: %s", self.cpu, reason)
        return self.state

    def _refuse(self, reason: str) -> CpuIdleState:
        self.state = "refused"
        self.reason = reason
        logger.warning(
            "CPU %d cannot be kept out of its idle states: %s; the loop may wake late "
            "(MYOHAND_LOOP_CPU_IDLE=os silences this)",
            self.cpu,
            reason,
        )
        return self.state
