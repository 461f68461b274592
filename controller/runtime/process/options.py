"""How the control process is run: :class:`ProcessOptions`, validated at construction."""

from __future__ import annotations

import logging
from typing import Annotated, Literal

from pydantic import ConfigDict, Field, StrictBool, StrictInt, model_validator
from pydantic.dataclasses import dataclass

Seconds = Annotated[float, Field(gt=0, allow_inf_nan=False)]
"""A finite duration > 0, s."""


@dataclass(frozen=True, config=ConfigDict(arbitrary_types_allowed=True))
class ProcessOptions:
    """How the control process is run (a bad value raises ``ValueError`` naming the field).

    Parameters
    ----------
    ready_timeout_s : float
        Longest wait for the child to build its console (imports, numba kernels), s.
    rpc_timeout_s : float
        Longest wait for an answer to a command or status call, s (more than the console's
        own 1 s wait for the loop to apply a command).
    estop_rpc_timeout_s : float
        Longest wait for the e-stop's RPC, s (the shared flag latches it regardless).
    stop_timeout_s : float
        Longest wait for the child to stop its loop and exit before it is terminated, s.
    nice : int
        Niceness the child asks for (negative = more CPU priority; needs CAP_SYS_NICE,
        refused is fine and logged), 0 to leave it.
    switch_interval_s : float
        ``sys.setswitchinterval`` in the child: how long its RPC or event thread may hold the
        GIL while the loop thread waits, s.
    cpu : int, optional
        Pin the child to this CPU (``os.sched_setaffinity``); ``None`` leaves it to the OS.
    isolate : bool
        With ``cpu``: while the console runs, keep every thread of *this* process (the
        server) off that CPU, so the loop has it to itself (restored by ``stop``).
    cpu_idle : {"os", "poll"}
        With ``cpu``: ``"poll"`` keeps that CPU out of its idle states while the console runs
        (:class:`controller.runtime.cpuidle.CpuIdleHold`; refused by the OS: a warning),
        ``"os"`` leaves them to the OS.
    slow_rpc_timeout_s : float
        Longest wait for a call that may open a device (``emg_manager.set_source``), s.
    log_formatter : type of logging.Formatter, optional
        The formatter class of the child's log lines (the server's JSON formatter with
        ``log_format=json``; each record gets ``source="loop process"``); ``None``: text
        lines tagged ``[loop process]``. Passed by reference (a module-level class).
    start_method : {"spawn", "forkserver"}
        ``multiprocessing`` start method (never ``fork``: the server has threads).
    """

    ready_timeout_s: Seconds = 120.0
    rpc_timeout_s: Seconds = 5.0
    estop_rpc_timeout_s: Seconds = 0.5
    stop_timeout_s: Seconds = 5.0
    nice: Annotated[StrictInt, Field(ge=-20, le=19)] = -10
    switch_interval_s: Seconds = 5e-5
    cpu: Annotated[StrictInt, Field(ge=0)] | None = None
    isolate: StrictBool = False
    cpu_idle: Literal["os", "poll"] = "os"
    slow_rpc_timeout_s: Seconds = 30.0
    log_formatter: type[logging.Formatter] | None = None
    start_method: Literal["spawn", "forkserver"] = "spawn"

    @model_validator(mode="after")
    def _placement(self) -> ProcessOptions:
        if self.isolate and self.cpu is None:
            raise ValueError("isolate needs cpu: the CPU to keep the server off")
        if self.cpu_idle == "poll" and self.cpu is None:
            raise ValueError("cpu_idle 'poll' needs cpu: the CPU to keep awake")
        return self
