"""Where the control process runs: its CPU, the server's threads kept off it, the CPU awake.

:func:`plan_loop_cpu` turns the ``loop_cpu`` setting into a CPU and whether to isolate it;
:class:`CpuPlacement` applies that plan on the server's side for as long as the console runs
(the child pins itself: :func:`tune_child`).
"""

from __future__ import annotations

import logging
import os

from controller.runtime.cpuidle import CpuIdleHold
from controller.runtime.process.options import ProcessOptions

logger = logging.getLogger(__name__)


def plan_loop_cpu(setting: object, allowed: set[int] | None = None) -> tuple[int | None, bool]:
    """Where the loop process runs: ``(cpu or None, whether the server keeps off it)``.

    Parameters
    ----------
    setting : {"auto", "off"} or int
        ``Settings.loop_cpu``. ``"auto"``: the highest CPU this process may use, isolated,
        when it may use two or more (one CPU: nothing to gain, the OS decides); an int: that
        CPU, isolated when another CPU is left for the server; ``"off"``: the OS decides.
    allowed : set of int, optional
        The CPUs this process may use (default ``os.sched_getaffinity(0)``; where the OS has
        no affinity calls, placement is left to it).

    Raises
    ------
    ValueError
        An int that is not one of ``allowed``, or an unknown setting.
    """
    if allowed is None:
        if not hasattr(os, "sched_getaffinity"):
            return None, False
        allowed = set(os.sched_getaffinity(0))
    if setting == "off" or setting is None:
        return None, False
    if setting == "auto":
        if len(allowed) < 2:
            return None, False
        return max(allowed), True
    if isinstance(setting, bool) or not isinstance(setting, int):
        raise ValueError(f"loop_cpu must be 'auto', 'off' or a CPU number, got {setting!r}")
    if setting not in allowed:
        raise ValueError(
            f"loop_cpu {setting} is not one of the CPUs this process may use: {sorted(allowed)}"
        )
    return setting, len(allowed) >= 2


def set_threads_affinity(cpus: set[int]) -> None:
    """Set the CPU affinity of every thread of this process (Linux: a mask is per thread, and
    a new thread inherits its creator's). A thread that ends meanwhile is skipped."""
    try:
        tids = [int(t) for t in os.listdir("/proc/self/task")]
    except OSError:
        tids = [0]
    for tid in tids:
        try:
            os.sched_setaffinity(tid, cpus)
        except (ProcessLookupError, PermissionError):
            continue


def tune_child(options: ProcessOptions) -> None:
    """Niceness and CPU affinity of the control process (refusals are logged, not fatal)."""
    if options.nice:
        try:
            os.setpriority(os.PRIO_PROCESS, 0, options.nice)
            logger.info("control process: niceness %d", options.nice)
        except (AttributeError, OSError) as exc:
            logger.info("control process: niceness %d refused (%s)", options.nice, exc)
    if options.cpu is not None:
        try:
            os.sched_setaffinity(0, {options.cpu})
            logger.info("control process: pinned to CPU %d", options.cpu)
        except (AttributeError, OSError) as exc:
            logger.warning("control process: CPU %d refused (%s)", options.cpu, exc)


class CpuPlacement:
    """The server's side of the plan: its threads off the loop's CPU (``options.isolate``)
    and that CPU out of its idle states (``options.cpu_idle == "poll"``), until :meth:`undo`.
    """

    def __init__(self, options: ProcessOptions) -> None:
        self.options = options
        self.server_cpus: list[int] | None = None
        """The CPUs this process's threads are kept on (``isolate``), else ``None``."""
        self._affinity_before: set[int] | None = None
        self._cpu_idle: CpuIdleHold | None = None

    def apply(self) -> None:
        """Isolate the loop's CPU and keep it awake, as the options say."""
        cpu = self.options.cpu
        if self.options.isolate and cpu is not None and hasattr(os, "sched_setaffinity"):
            before = set(os.sched_getaffinity(0))
            rest = before - {cpu}
            if not rest:
                logger.info("the server may only use CPU %d: it shares it with the loop", cpu)
            else:
                self._affinity_before = before
                set_threads_affinity(rest)
                self.server_cpus = sorted(rest)
                logger.info(
                    "control loop on CPU %d; the server's threads on CPU %s",
                    cpu,
                    ",".join(str(c) for c in self.server_cpus),
                )
        if self.options.cpu_idle == "poll" and cpu is not None:
            self._cpu_idle = CpuIdleHold(cpu)
            self._cpu_idle.acquire()

    def release_cpu(self) -> None:
        """Let the loop's CPU idle again (the loop is gone or stopped)."""
        hold, self._cpu_idle = self._cpu_idle, None
        if hold is not None:
            hold.release()

    def undo(self) -> None:
        """Everything :meth:`apply` did, undone (idempotent)."""
        self.release_cpu()
        before, self._affinity_before = self._affinity_before, None
        if before is not None:
            set_threads_affinity(before)
            self.server_cpus = None

    def cpu_idle_state(self) -> tuple[str, str | None]:
        """``(state, reason)`` of the idle hold for ``/api/health`` (``"os"`` without one)."""
        hold = self._cpu_idle
        return ("os", None) if hold is None else (hold.state, hold.reason)
