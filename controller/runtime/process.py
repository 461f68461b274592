"""The control loop in its own process: the server's GIL can no longer stall a tick.

In thread mode the 1 kHz loop shares the interpreter lock with the web server: websocket JSON
encoding, viser and asyncio delay ticks (p99 lateness 1.7 ms with 20 clients, a 66 ms stall
with 50). Here the real :class:`~controller.runtime.console.Console` (hand, EMG source,
controller, supervisor, loop watchdog) runs in a child process, and the server gets a
:class:`ProcessConsole` with the surface the server code uses:

- ``ring``: the telemetry ring in shared memory (:mod:`controller.runtime.telemetry`); the
  child's loop is its single writer, readers in the server copy from it without any IPC;
- ``events``: a local :class:`~controller.runtime.events.EventBus` fed by a reader thread from
  the child's bus (trips, clears, limits, controller swaps);
- every command and status call (``set_emg_level``, ``release``, ``redesign``, ``safety()``,
  ``loop.stats()``, ...): one generic RPC, a request/response over a
  :func:`multiprocessing.Pipe`, answered in the child by its main thread (never the loop
  thread). An exception raised in the child is pickled and re-raised in the server with its
  type (``DesignError``, ``ValueError``, ``NotSupported``, ...), so routes keep their 4xx
  mapping; an answer that does not come within ``rpc_timeout_s`` raises ``TimeoutError``.

E-stop does not depend on the RPC: :meth:`ProcessConsole.estop` first bumps a request counter
in shared memory, which the loop checks at the start of every tick (through a thin wrapper
around the hand's ``read``) and latches the supervisor's emergency stop, so the torque is
zero at the next tick even while the child's RPC thread is busy; the RPC then latches it at
once with the operator's cause and makes the trip visible to the ``safety()`` that follows.

Lifecycle: the constructor spawns the child (``spawn`` start method: a fresh interpreter,
nothing of the server's state is inherited), which builds the console with ``factory(arg)``
(for the server: ``server.app.build_console(settings)``, so both modes build the very same
console), sets its niceness, warms the numba kernels (the loop's constructor does),
freezes the start-up objects out of the garbage collector, and reports ``ready``. Nothing is
opened yet, as with a thread-mode console; :meth:`ProcessConsole.start` opens the devices and
starts the loop in the child. :meth:`ProcessConsole.stop` asks the child to stop the loop (the
hand disabled) and close the devices, joins it, terminates it if it does not exit, and unlinks
the shared memory. A stopped process console cannot be started again.

If the child dies (a crash, ``SIGKILL``, the OOM killer), the reader thread sees its end of
the pipe close at once: ``loop.stats()`` reports ``running: false`` (``/api/health`` answers
503), ``safety()`` reports the trip ``loop_died``, the ``loop_died`` trip event is published,
and commands raise :class:`LoopProcessError`. Nothing drives the hand any more: a serial hand's
firmware watchdog (100 ms without a torque frame) switches the motor off by itself; the
simulated hand simply stops. If the server dies, the child sees the pipe close, stops the loop
(hand disabled) and exits.

Log records of the child go to its standard error (inherited from the server), tagged
``[loop process]``.
"""

from __future__ import annotations

import concurrent.futures as cf
import ctypes
import gc
import importlib
import itertools
import logging
import math
import multiprocessing
import os
import pickle
import secrets
import signal
import sys
import threading
import time
import traceback
from dataclasses import dataclass, field
from multiprocessing.connection import Connection
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray

from controller.core.feedback import FeedbackParams
from controller.core.setpoint import SetpointParams
from controller.design.types import ImcDesign
from controller.devices.base import HandReading
from controller.plant.contact import ContactParams
from controller.plant.true_plant import TruePlantParams
from controller.runtime.console import Console, ConsoleConfig
from controller.runtime.cpuidle import CpuIdleHold
from controller.runtime.events import EventBus, make_event
from controller.runtime.mailbox import Command
from controller.runtime.supervisor import SafetyLimits, SafetySupervisor
from controller.runtime.telemetry import TelemetryRing

logger = logging.getLogger(__name__)

SERVER_FACTORY = "server.app:build_console"
"""The console factory the server uses in thread mode; the child calls it with the settings."""

SLOW_CALLS = frozenset({"emg.set_source"})
"""Calls that may block for seconds (opening a device): the child answers them on a lane of
their own, so commands and status calls are answered meanwhile (in order among themselves)."""

JSON_LOG_FORMATTER = "server.logging_setup:JsonFormatter"
"""The child's formatter when the server logs JSON lines."""

_C_ESTOP = 0
"""Control word: e-stop requests (written by the server, read by the loop every tick)."""
_CONTROL_WORDS = 4


class LoopProcessError(RuntimeError):
    """The control process did not start, has died, or has been stopped."""


@dataclass(frozen=True)
class ProcessOptions:
    """How the control process is run; validated at construction (errors name the field).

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
        server) off that CPU, so the loop has it to itself (restored by :meth:`stop`).
    cpu_idle : {"os", "poll"}
        With ``cpu``: ``"poll"`` keeps that CPU out of its idle states while the console runs
        (:class:`controller.runtime.cpuidle.CpuIdleHold`; refused by the OS: a warning),
        ``"os"`` leaves them to the OS.
    slow_rpc_timeout_s : float
        Longest wait for a call that may open a device (``emg.set_source``), s.
    log_formatter : str, optional
        ``"module:Class"`` of the :class:`logging.Formatter` for the child's log lines (the
        server's JSON formatter with ``log_format=json``; each record gets
        ``source="loop process"``); ``None``: text lines tagged ``[loop process]``.
    start_method : {"spawn", "forkserver"}
        ``multiprocessing`` start method (never ``fork``: the server has threads).
    """

    ready_timeout_s: float = 120.0
    rpc_timeout_s: float = 5.0
    estop_rpc_timeout_s: float = 0.5
    stop_timeout_s: float = 5.0
    nice: int = -10
    switch_interval_s: float = 5e-5
    cpu: int | None = None
    isolate: bool = False
    cpu_idle: Literal["os", "poll"] = "os"
    slow_rpc_timeout_s: float = 30.0
    log_formatter: str | None = None
    start_method: Literal["spawn", "forkserver"] = "spawn"

    def __post_init__(self) -> None:
        for name in (
            "ready_timeout_s",
            "rpc_timeout_s",
            "estop_rpc_timeout_s",
            "stop_timeout_s",
            "switch_interval_s",
            "slow_rpc_timeout_s",
        ):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise ValueError(f"{name} must be a number, got {value!r}")
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
        if (
            isinstance(self.nice, bool)
            or not isinstance(self.nice, int)
            or not -20 <= self.nice <= 19
        ):
            raise ValueError(f"nice must be an int in -20..19, got {self.nice!r}")
        if self.cpu is not None and (
            isinstance(self.cpu, bool) or not isinstance(self.cpu, int) or self.cpu < 0
        ):
            raise ValueError(f"cpu must be an int >= 0 or None, got {self.cpu!r}")
        if not isinstance(self.isolate, bool):
            raise ValueError(f"isolate must be a bool, got {self.isolate!r}")
        if self.isolate and self.cpu is None:
            raise ValueError("isolate needs cpu: the CPU to keep the server off")
        if self.cpu_idle not in ("os", "poll"):
            raise ValueError(f"cpu_idle must be 'os' or 'poll', got {self.cpu_idle!r}")
        if self.cpu_idle == "poll" and self.cpu is None:
            raise ValueError("cpu_idle 'poll' needs cpu: the CPU to keep awake")
        if self.start_method not in ("spawn", "forkserver"):
            raise ValueError(
                f"start_method must be 'spawn' or 'forkserver', got {self.start_method!r}"
            )


@dataclass(frozen=True)
class ConsoleSpec:
    """A console described by device URLs (scripts and tests; the server passes its settings).

    Parameters
    ----------
    hand : str
        ``"sim"`` or ``"serial://DEVICE"`` (``controller.runtime.factory.make_hand``).
    emg : str
        EMG source URL (``"slider"``, ...).
    config : ConsoleConfig
        Rates, design, set point, limits.
    plant : TruePlantParams
        The simulated hand's physics.
    seed : int
        Seed of the simulated hand's noise.
    """

    hand: str = "sim"
    emg: str = "slider"
    config: ConsoleConfig = field(default_factory=ConsoleConfig)
    plant: TruePlantParams = field(default_factory=TruePlantParams)
    seed: int = 0


def console_from_spec(spec: ConsoleSpec) -> Console:
    """The console a :class:`ConsoleSpec` describes (devices built, not opened)."""
    from controller.runtime.factory import make_emg, make_hand

    hand = make_hand(spec.hand, plant=spec.plant, seed=spec.seed, dt_s=spec.config.dt_s)
    return Console(hand, make_emg(spec.emg), spec.config, plant=spec.plant)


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


def build_process_console(settings: Any) -> ProcessConsole:
    """The server's console with its loop in a child process (``create_app``'s factory).

    Same signature and surface as ``server.app.build_console``; the child calls that very
    function with ``settings``, so both modes build the same console. ``settings.loop_cpu``
    places the child (:func:`plan_loop_cpu`); ``settings.loop_cpu_idle`` keeps a CPU of its
    own awake (:class:`controller.runtime.cpuidle.CpuIdleHold`). Raises
    :class:`LoopProcessError` (with the child's exception as its cause) if it cannot be
    built, ``ValueError`` for a ``loop_cpu`` this process may not use.
    """
    cpu, isolate = plan_loop_cpu(getattr(settings, "loop_cpu", "auto"))
    cpu_idle: Literal["os", "poll"] = (
        "os" if getattr(settings, "loop_cpu_idle", "poll") == "os" else "poll"
    )
    options = ProcessOptions(
        switch_interval_s=float(getattr(settings, "gil_switch_interval_s", 5e-5)),
        cpu=cpu,
        isolate=isolate,
        # Only a CPU the loop has to itself is kept awake (not one it shares with the server).
        cpu_idle=cpu_idle if isolate else "os",
        log_formatter=JSON_LOG_FORMATTER if getattr(settings, "log_format", "") == "json" else None,
    )
    return ProcessConsole(SERVER_FACTORY, settings, options)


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


# ============================================================================ wire format
def _pack_exception(exc: BaseException) -> tuple[bytes | None, str, str, str]:
    """An exception for the pipe: ``(pickle or None, type name, message, traceback text)``."""
    try:
        blob: bytes | None = pickle.dumps(exc)
    except Exception:
        blob = None
    kind = f"{type(exc).__module__}.{type(exc).__qualname__}"
    tb = "".join(traceback.format_exception(exc))
    return blob, kind, str(exc), tb


def _unpack_exception(payload: tuple[bytes | None, str, str, str]) -> BaseException:
    blob, kind, message, tb = payload
    exc: BaseException | None = None
    if blob is not None:
        try:
            exc = pickle.loads(blob)
        except Exception:
            exc = None
    if not isinstance(exc, BaseException):
        exc = RuntimeError(f"{kind}: {message}")
    logger.debug("exception in the control process:\n%s", tb)
    exc.add_note("(raised in the control process)")
    return exc


def _resolve_factory(spec: str) -> Any:
    module, sep, attr = spec.partition(":")
    if not sep or not module or not attr:
        raise ValueError(f"factory must be 'module:function', got {spec!r}")
    target: Any = importlib.import_module(module)
    for part in attr.split("."):
        target = getattr(target, part)
    if not callable(target):
        raise ValueError(f"factory {spec!r} is not callable")
    return target


def _resolve_path(root: object, path: str) -> Any:
    """``root.a.b`` for ``"a.b"``; private names are refused (the RPC reaches public API only)."""
    target: Any = root
    for part in path.split("."):
        if not part or part.startswith("_"):
            raise AttributeError(f"{path!r} is not a public attribute path")
        target = getattr(target, part)
    return target


# ============================================================================ child side
class _EstopGuard:
    """The hand as the loop sees it in the control process.

    ``read`` (the first device call of every tick) first compares the shared e-stop request
    counter with the last one seen and latches the supervisor's e-stop when it moved, so the
    torque written later in the same tick is zero. Everything else goes to the real hand.
    Hot path: one shared-memory load and a compare per tick.
    """

    def __init__(self, hand: Any, control: Any, supervisor: SafetySupervisor) -> None:
        self._hand = hand
        self._control = control
        self._supervisor = supervisor
        self._seen = int(control[_C_ESTOP])

    def acknowledge(self) -> None:
        """The requests so far are handled (the RPC latched the e-stop itself)."""
        self._seen = int(self._control[_C_ESTOP])

    def read(self) -> HandReading:
        requests = self._control[_C_ESTOP]
        if requests != self._seen:
            self._seen = requests
            self._supervisor.estop("operator, shared flag")
        reading: HandReading = self._hand.read()
        return reading

    def write(self, torque_nmm: float, feedback_level: int) -> None:
        self._hand.write(torque_nmm, feedback_level)

    def advance(self, dt_s: float) -> None:
        self._hand.advance(dt_s)

    def disable(self) -> None:
        self._hand.disable()

    def __getattr__(self, name: str) -> Any:
        return getattr(self._hand, name)


class _ChildServer:
    """The control process: builds the console, then answers the server until told to stop."""

    def __init__(self, conn: Connection, control: Any, options: ProcessOptions) -> None:
        self.conn = conn
        self.control = control
        self.options = options
        self.send_lock = threading.Lock()
        self.console: Console | None = None
        self.guard: _EstopGuard | None = None
        self._slow: cf.ThreadPoolExecutor | None = None

    def send(self, message: tuple[Any, ...]) -> None:
        with self.send_lock:
            self.conn.send(message)

    def send_event(self, event: dict[str, Any]) -> None:
        """Event-bus listener (the child's dispatcher thread): forward to the server."""
        try:
            self.send(("event", event))
        except (OSError, ValueError, pickle.PicklingError) as exc:
            logger.debug("event not forwarded: %s", exc)

    def run(self, factory: str, arg: Any) -> None:
        try:
            self._build(factory, arg)
        except BaseException as exc:
            logger.error("control process: the console could not be built: %r", exc)
            try:
                self.send(("failed", _pack_exception(exc)))
            except OSError:
                pass
            self._shutdown()
            return
        try:
            self._serve()
        finally:
            self._shutdown()

    def _build(self, factory: str, arg: Any) -> None:
        _tune_process(self.options)
        console = _resolve_factory(factory)(arg)
        if not isinstance(console, Console):
            raise TypeError(f"factory {factory!r} returned {type(console).__name__}, not a Console")
        self.console = console
        self.send(("layout", console.ring.columns, console.ring.capacity))
        reply = self.conn.recv()
        if reply[0] != "ring":
            raise LoopProcessError("the server abandoned the start-up")
        console.ring.bind(reply[1])
        self.guard = _EstopGuard(console.loop.hand, self.control, console.supervisor)
        console.loop.hand = self.guard  # type: ignore[assignment]
        console.events.subscribe(self.send_event)
        # What the server needs once: static facts and the first status.
        info = {
            "pid": os.getpid(),
            "config": console.config,
            "simulated": console.simulated,
            "emg_settable": console.emg_settable,
            "hand_kind": getattr(console.hand, "kind", None),
            "hand_seed": getattr(console.hand, "seed", None),
            "emg_kind": getattr(console.emg, "kind", None),
            "emg_manager": console.emg_manager is not None,
            "design_report": console.design_report,
            "plant": console.plant,
        }
        gc.collect()
        gc.freeze()  # the start-up objects (numba, scipy) never reach a collection again
        sys.setswitchinterval(self.options.switch_interval_s)
        self.send(("ready", info))

    def _serve(self) -> None:
        console = self.console
        assert console is not None
        while True:
            try:
                message = self.conn.recv()
            except (EOFError, OSError):
                logger.error("control process: the server is gone; stopping the loop")
                return
            op = message[0]
            if op == "stop":
                self._stop_console()
                try:
                    self.send(("result", message[1], True, pickle.dumps(None)))
                except OSError:
                    pass  # the server stopped waiting; the loop is stopped all the same
                return
            if op == "call" and message[2] in SLOW_CALLS:
                if self._slow is None:
                    self._slow = cf.ThreadPoolExecutor(1, thread_name_prefix="myohand-slow-rpc")
                self._slow.submit(self._answer, message)
            elif op in ("call", "get"):
                self._answer(message)
            else:
                logger.error("control process: unknown request %r", op)

    def _answer(self, message: tuple[Any, ...]) -> None:
        op, req_id, path = message[0], message[1], message[2]
        try:
            if op == "get":
                result = _resolve_path(self.console, path)
            else:
                args, kwargs = message[3], message[4]
                if path == "estop":
                    self._estop(*args, **kwargs)
                    result = None
                else:
                    result = _resolve_path(self.console, path)(*args, **kwargs)
            if isinstance(result, Command):
                result = None  # holds a threading.Event; the caller only needs it applied
            reply: tuple[Any, ...] = ("result", req_id, True, pickle.dumps(result))
        except Exception as exc:
            reply = ("result", req_id, False, _pack_exception(exc))
        self.send(reply)

    def _estop(self, cause: str = "operator") -> None:
        assert self.console is not None
        self.console.estop(cause)
        if self.guard is not None:
            self.guard.acknowledge()  # the flag bumped before this request is now handled

    def _stop_console(self) -> None:
        console = self.console
        if console is None:
            return
        try:
            console.stop()
        except Exception:
            logger.exception("control process: stopping the console failed")

    def _shutdown(self) -> None:
        if self._slow is not None:
            self._slow.shutdown(wait=False, cancel_futures=True)
        self._stop_console()
        if self.console is not None:
            self.console.ring.close()
        try:
            self.conn.close()
        except OSError:
            pass


def _tune_process(options: ProcessOptions) -> None:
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


def _tag_loop_process(record: logging.LogRecord) -> bool:
    """Log filter of the child: every record says where it comes from (a JSON field)."""
    record.source = "loop process"
    return True


def _child_main(
    factory: str, arg: Any, options: ProcessOptions, conn: Connection, control: Any, level: int
) -> None:
    """Entry point of the control process."""
    if options.log_formatter is None:
        logging.basicConfig(
            level=level,
            format="%(asctime)s %(levelname)s %(name)s [loop process]: %(message)s",
        )
    else:
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(_resolve_factory(options.log_formatter)())
        handler.addFilter(_tag_loop_process)
        root = logging.getLogger()
        root.addHandler(handler)
        root.setLevel(level)
    # Python warnings (a device library's deprecation notice) are log records too: one format.
    logging.captureWarnings(True)
    # The server forwards every event and logs it; the child's bus need not log them twice.
    logging.getLogger("controller.runtime.events").setLevel(logging.ERROR)
    # Ctrl-C reaches the whole process group: the server decides when the loop stops.
    signal.signal(signal.SIGINT, signal.SIG_IGN)

    def terminated(signum: int, frame: object) -> None:
        raise SystemExit(128 + signum)  # unwinds through the shutdown: hand disabled

    signal.signal(signal.SIGTERM, terminated)
    _ChildServer(conn, control, options).run(factory, arg)


# ============================================================================ server side
class _Pending:
    """One outstanding RPC: the reader thread fills it, the caller waits on it."""

    __slots__ = ("done", "ok", "payload")

    def __init__(self) -> None:
        self.done = threading.Event()
        self.ok = False
        self.payload: Any = None


class _EmgProxy:
    """``loop.emg`` of a process console: the source's kind and level, and ``set_level``
    while the slider is the source (``None`` otherwise, as :class:`EmgManager` does)."""

    def __init__(self, console: ProcessConsole) -> None:
        self._console = console
        self.slider = None

    @property
    def kind(self) -> str | None:
        """The active source's kind (as last reported by the control process)."""
        return self._console._emg_kind

    @property
    def set_level(self) -> Any:
        """The console's ``set_emg_level`` while the operator can set the level, else ``None``."""
        console = self._console
        return console.set_emg_level if console.emg_settable else None

    @property
    def level(self) -> float | None:
        """The source's level ``E`` now, or ``None`` if it has none."""
        try:
            value = self._console.rpc_get("emg.level")
        except (AttributeError, LoopProcessError, TimeoutError):
            return None
        return float(value) if isinstance(value, int | float) else None


class _EmgManagerProxy:
    """The EMG service of a process console (:class:`~controller.devices.emg.manager.EmgService`):
    each call runs on the :class:`~controller.devices.emg.manager.EmgManager` in the control
    process, next to the loop that polls it; its ``ValueError`` and ``EmgConflictError`` come
    back with their types (HTTP 422 and 409).

    Opening a device can block for its resolve timeout, so :meth:`set_source` runs on the
    child's slow lane (other commands are answered meanwhile) with a long timeout.
    """

    def __init__(self, console: ProcessConsole) -> None:
        self._console = console

    def sources(self) -> dict[str, Any]:
        result: dict[str, Any] = self._console.rpc("emg.sources")
        return result

    def set_source(self, url: str) -> dict[str, Any]:
        console = self._console
        try:
            result: dict[str, Any] = console.rpc(
                "emg.set_source", url, timeout_s=console.options.slow_rpc_timeout_s
            )
        finally:
            console._refresh_emg()  # the slider's settability follows the active source
        return result

    def calibration_status(self) -> dict[str, Any]:
        result: dict[str, Any] = self._console.rpc("emg.calibration_status")
        return result

    def start_calibration(self, phase: str, duration_s: float) -> dict[str, Any]:
        result: dict[str, Any] = self._console.rpc("emg.start_calibration", phase, duration_s)
        return result

    def apply_calibration(self) -> dict[str, Any]:
        result: dict[str, Any] = self._console.rpc("emg.apply_calibration")
        return result

    def cancel_calibration(self) -> dict[str, Any]:
        result: dict[str, Any] = self._console.rpc("emg.cancel_calibration")
        return result


class _HandProxy:
    """``loop.hand`` of a process console: what the trial snapshot reads."""

    def __init__(self, kind: str | None, seed: object) -> None:
        self.kind = kind
        self.seed = seed


class _SetpointProxy:
    def __init__(self, console: ProcessConsole) -> None:
        self._console = console

    @property
    def released(self) -> bool:
        return bool(self._console._status_get("loop.setpoint.released", False))

    @property
    def params(self) -> SetpointParams:
        params: SetpointParams = self._console._status_get(
            "loop.setpoint.params", self._console.config.setpoint
        )
        return params


class _FeedbackProxy:
    def __init__(self, console: ProcessConsole) -> None:
        self._console = console

    @property
    def params(self) -> FeedbackParams:
        params: FeedbackParams = self._console._status_get(
            "loop.feedback.params", self._console.config.feedback
        )
        return params


class _ActiveProxy:
    def __init__(self, console: ProcessConsole) -> None:
        self._console = console

    @property
    def design(self) -> ImcDesign:
        """The design of the controller in use."""
        design: ImcDesign = self._console._status_get("loop.active.design", None)
        if design is None:
            raise LoopProcessError("the control process never reported its controller")
        return design


class _LoopProxy:
    """``console.loop`` of a process console (the fields the server and trials read)."""

    def __init__(self, console: ProcessConsole, info: dict[str, Any]) -> None:
        self._console = console
        self.ring = console.ring
        self.rate_hz = float(console.config.rate_hz)
        self.dt_s = console.config.dt_s
        self.setpoint = _SetpointProxy(console)
        self.feedback = _FeedbackProxy(console)
        self.active = _ActiveProxy(console)
        self.hand = _HandProxy(info.get("hand_kind"), info.get("hand_seed"))
        self.emg = _EmgProxy(console)

    @property
    def running(self) -> bool:
        return bool(self._console._status_get("loop.running", False))

    @property
    def ticks(self) -> int:
        return int(self._console._status_get("loop.ticks", 0))

    @property
    def overruns(self) -> int:
        return int(self._console._status_get("loop.overruns", 0))

    def recent_lateness_s(self) -> NDArray[np.float64]:
        """Lateness of the child loop's last ticks, oldest first, s (benchmarks)."""
        values: NDArray[np.float64] = self._console.rpc("loop.recent_lateness_s")
        return values

    def stats(self) -> dict[str, Any]:
        """The child loop's health (``running: false`` once the process is gone)."""
        console = self._console
        stats: dict[str, Any] = dict(console._status_call("loop.stats", {}))
        if not console.alive:
            stats["running"] = False
        stats["process"] = console.process_info()
        return stats


class _SupervisorProxy:
    """``console.supervisor`` of a process console."""

    def __init__(self, console: ProcessConsole) -> None:
        self._console = console
        self.limits: SafetyLimits = console.config.limits

    def state(self) -> dict[str, Any]:
        state: dict[str, Any] = self._console._status_call("supervisor.state", {})
        return self._console._dead_safety(state)

    @property
    def tripped(self) -> bool:
        return bool(self.state().get("tripped"))

    @property
    def trip_cause(self) -> str | None:
        cause = self.state().get("cause")
        return None if cause is None else str(cause)

    def estop(self, cause: str = "operator") -> None:
        self._console.estop(cause)


class ProcessConsole:
    """A :class:`~controller.runtime.console.Console` running in a child process.

    Construction spawns the child and waits until it has built the console (devices built,
    not opened); see the module docstring for the surface and the lifecycle.

    Parameters
    ----------
    factory : str
        ``"module:function"`` the child imports and calls with ``arg`` to build the console
        (:data:`SERVER_FACTORY` for the server, ``"controller.runtime.process:console_from_spec"``
        with a :class:`ConsoleSpec` otherwise).
    arg : object
        The factory's argument (pickled to the child).
    options : ProcessOptions, optional
        Timeouts, priority, start method.

    Raises
    ------
    LoopProcessError
        The child failed to build the console (its exception is the ``__cause__`` and in the
        message) or did not report ready within ``options.ready_timeout_s``.
    """

    def __init__(self, factory: str, arg: Any, options: ProcessOptions | None = None) -> None:
        if not isinstance(factory, str) or ":" not in factory:
            raise ValueError(f"factory must be 'module:function', got {factory!r}")
        self.options = ProcessOptions() if options is None else options
        self.factory = factory
        self.events = EventBus()
        self._ids = itertools.count(1)
        self._pending: dict[int, _Pending] = {}
        self._pending_lock = threading.Lock()
        self._send_lock = threading.Lock()
        self._lifecycle = threading.Lock()
        self._status_cache: dict[str, Any] = {}
        self._stopping = False
        self._stopped = False
        self._dead_reason: str | None = None
        self._exitcode: int | None = None
        self._reader: threading.Thread | None = None
        self.rpc_calls = 0
        self.rpc_timeouts = 0
        self._affinity_before: set[int] | None = None
        self.server_cpus: list[int] | None = None
        """The CPUs this process's threads are kept on (``isolate``), else ``None``."""
        self._cpu_idle: CpuIdleHold | None = None

        mp: Any = multiprocessing.get_context(self.options.start_method)
        self._control = mp.RawArray(ctypes.c_int64, _CONTROL_WORDS)
        self._conn, child_conn = mp.Pipe(duplex=True)
        self._process = mp.Process(
            target=_child_main,
            args=(factory, arg, self.options, child_conn, self._control, _log_level()),
            name="myohand-loop",
            daemon=True,
        )
        self._ring: TelemetryRing | None = None
        self._shm_name = f"myohand-{os.getpid()}-{secrets.token_hex(4)}"
        try:
            self._process.start()
            child_conn.close()
            info = self._handshake()
        except BaseException:
            self._abort()
            raise
        self.pid: int = int(info["pid"])
        self._isolate()
        self._hold_cpu_awake()
        self.config: ConsoleConfig = info["config"]
        self.simulated: bool = bool(info["simulated"])
        self._emg_settable = bool(info["emg_settable"])
        self._emg_kind: str | None = info.get("emg_kind")
        self._status_cache["design_report"] = info["design_report"]
        self._status_cache["plant"] = info["plant"]
        assert self._ring is not None
        self.ring: TelemetryRing = self._ring
        self.loop: _LoopProxy = _LoopProxy(self, info)
        self.supervisor: _SupervisorProxy = _SupervisorProxy(self)
        self.hand: _HandProxy = self.loop.hand
        self.emg: _EmgProxy = self.loop.emg
        self.emg_manager: _EmgManagerProxy | None = (
            _EmgManagerProxy(self) if info.get("emg_manager") else None
        )
        self.events.start()
        self._reader = threading.Thread(
            target=self._read_loop, name="myohand-loop-link", daemon=True
        )
        self._reader.start()
        logger.info("control loop process %d ready (%s)", self.pid, self.factory)

    # ------------------------------------------------------------------ start-up
    def _isolate(self) -> None:
        """Keep this process's threads off the loop's CPU (``options.isolate``)."""
        cpu = self.options.cpu
        if not self.options.isolate or cpu is None or not hasattr(os, "sched_setaffinity"):
            return
        before = set(os.sched_getaffinity(0))
        rest = before - {cpu}
        if not rest:
            logger.info("the server may only use CPU %d: it shares it with the loop", cpu)
            return
        self._affinity_before = before
        set_threads_affinity(rest)
        self.server_cpus = sorted(rest)
        logger.info(
            "control loop on CPU %d; the server's threads on CPU %s",
            cpu,
            ",".join(str(c) for c in self.server_cpus),
        )

    def _hold_cpu_awake(self) -> None:
        """Keep the loop's CPU out of its idle states (``options.cpu_idle``)."""
        if self.options.cpu_idle == "poll" and self.options.cpu is not None:
            self._cpu_idle = CpuIdleHold(self.options.cpu)
            self._cpu_idle.acquire()

    def _release_cpu(self) -> None:
        hold, self._cpu_idle = self._cpu_idle, None
        if hold is not None:
            hold.release()

    def _unisolate(self) -> None:
        before, self._affinity_before = self._affinity_before, None
        if before is not None:
            set_threads_affinity(before)
            self.server_cpus = None

    def _recv_before(self, deadline_s: float, waiting_for: str) -> tuple[Any, ...]:
        while True:
            left = deadline_s - time.monotonic()
            if left <= 0:
                raise LoopProcessError(
                    f"the control process did not report {waiting_for} within "
                    f"{self.options.ready_timeout_s:g} s"
                )
            if self._conn.poll(min(left, 0.1)):
                try:
                    message: tuple[Any, ...] = self._conn.recv()
                except (EOFError, OSError):
                    message = ("gone",)
                if message[0] == "failed":
                    cause = _unpack_exception(message[1])
                    raise LoopProcessError(
                        f"the control process could not build the console: "
                        f"{type(cause).__name__}: {cause}"
                    ) from cause
                if message[0] != "gone":
                    return message
            if not self._process.is_alive():
                self._process.join(1.0)
                raise LoopProcessError(
                    f"the control process exited (code {self._process.exitcode}) before "
                    f"reporting {waiting_for}; see its log above"
                )

    def _handshake(self) -> dict[str, Any]:
        deadline = time.monotonic() + self.options.ready_timeout_s
        message = self._recv_before(deadline, "its telemetry layout")
        if message[0] != "layout":
            raise LoopProcessError(f"unexpected message from the control process: {message[0]!r}")
        self._ring = TelemetryRing.create_shared(message[1], message[2], name=self._shm_name)
        self._conn.send(("ring", self._ring.shared_name))
        message = self._recv_before(deadline, "ready")
        if message[0] != "ready":
            raise LoopProcessError(f"unexpected message from the control process: {message[0]!r}")
        info: dict[str, Any] = message[1]
        return info

    def _abort(self) -> None:
        """Start-up failed: end the child and free everything."""
        self._stopped = True
        try:
            self._conn.close()
        except OSError:
            pass
        self._end_process()
        self._free_ring()

    # ------------------------------------------------------------------ the link
    def _read_loop(self) -> None:
        conn = self._conn
        while True:
            try:
                message = conn.recv()
            except (EOFError, OSError):
                break
            except Exception:
                logger.exception("undecodable message from the control process")
                continue
            kind = message[0]
            if kind == "result":
                with self._pending_lock:
                    pending = self._pending.pop(message[1], None)
                if pending is not None:  # None: its caller timed out and left
                    pending.ok, pending.payload = message[2], message[3]
                    pending.done.set()
            elif kind == "event":
                self.events.publish(message[1])
            else:
                logger.error("unexpected message from the control process: %r", kind)
        self._link_closed()

    def _link_closed(self) -> None:
        if not self._stopping:  # (stop() joins the child itself)
            self._process.join(1.0)
        self._exitcode = self._process.exitcode
        reason = f"the control process ended (exit code {self._exitcode})"
        self._dead_reason = reason
        with self._pending_lock:
            pending, self._pending = list(self._pending.values()), {}
        for item in pending:
            item.ok, item.payload = False, None
            item.done.set()
        if self._stopping:
            return
        self._release_cpu()  # no loop left to keep the CPU awake for
        t_s = float(self._status_cache.get("loop.stats", {}).get("t_s", math.nan))
        logger.error("%s unexpectedly: the hand is no longer driven", reason)
        self.events.publish(
            make_event(
                "trip",
                "loop_died",
                t_s,
                f"{reason} unexpectedly: the hand is no longer driven (a serial hand's "
                "firmware watchdog switches the motor off within 100 ms)",
                exitcode=self._exitcode,
            )
        )

    @property
    def alive(self) -> bool:
        """Whether the control process runs and answers."""
        return self._dead_reason is None and not self._stopped

    def process_info(self) -> dict[str, Any]:
        """The control process for ``/api/health``: pid, alive, exit code, RPC counts."""
        return {
            "pid": self.pid,
            "alive": self.alive,
            "exitcode": self._process.exitcode,
            "rpc_calls": self.rpc_calls,
            "rpc_timeouts": self.rpc_timeouts,
            "cpu": self.options.cpu,
            "server_cpus": self.server_cpus,
            "cpu_idle": "os" if self._cpu_idle is None else self._cpu_idle.state,
            "cpu_idle_reason": None if self._cpu_idle is None else self._cpu_idle.reason,
        }

    def _request(self, message: tuple[Any, ...], what: str, timeout_s: float | None) -> Any:
        if not self.alive:
            raise LoopProcessError(
                f"{what}: the control loop is not running ({self._dead_reason or 'stopped'})"
            )
        req_id = message[1]
        pending = _Pending()
        with self._pending_lock:
            self._pending[req_id] = pending
        try:
            with self._send_lock:
                self._conn.send(message)
        except (OSError, ValueError) as exc:
            with self._pending_lock:
                self._pending.pop(req_id, None)
            raise LoopProcessError(f"{what}: the control process link is closed ({exc})") from exc
        self.rpc_calls += 1
        timeout = self.options.rpc_timeout_s if timeout_s is None else timeout_s
        if not pending.done.wait(timeout):
            with self._pending_lock:
                self._pending.pop(req_id, None)
            self.rpc_timeouts += 1
            raise TimeoutError(f"the control process did not answer {what} within {timeout:g} s")
        if pending.payload is None:
            raise LoopProcessError(f"{what}: {self._dead_reason or 'the control process ended'}")
        if not pending.ok:
            raise _unpack_exception(pending.payload)
        return pickle.loads(pending.payload)

    def rpc(self, path: str, *args: Any, timeout_s: float | None = None, **kwargs: Any) -> Any:
        """Call ``console.<path>(*args, **kwargs)`` in the child and return its result.

        The child's exception is re-raised here with its type; ``TimeoutError`` after
        ``timeout_s`` (default ``options.rpc_timeout_s``); :class:`LoopProcessError` when the
        process is gone.
        """
        return self._request(("call", next(self._ids), path, args, kwargs), path, timeout_s)

    def rpc_get(self, path: str, *, timeout_s: float | None = None) -> Any:
        """The value of ``console.<path>`` in the child (see :meth:`rpc`)."""
        return self._request(("get", next(self._ids), path), path, timeout_s)

    def _status_call(self, path: str, default: Any) -> Any:
        """A status call that answers from the last known value once the process is gone."""
        try:
            value = self.rpc(path)
        except (LoopProcessError, TimeoutError):
            return self._status_cache.get(path, default)
        self._status_cache[path] = value
        return value

    def _status_get(self, path: str, default: Any) -> Any:
        try:
            value = self.rpc_get(path)
        except (LoopProcessError, TimeoutError):
            return self._status_cache.get(path, default)
        self._status_cache[path] = value
        return value

    def _dead_safety(self, state: dict[str, Any]) -> dict[str, Any]:
        if self.alive:
            return state
        return {
            **state,
            "tripped": True,
            "cause": "loop_died" if not self._stopping else "stopped",
            "message": self._dead_reason or "the control process is stopped",
        }

    # ------------------------------------------------------------------ lifecycle
    def open(self) -> None:
        """Open the devices in the child (no loop yet); idempotent."""
        self._check_startable()
        self.rpc("open")

    def start(self) -> None:
        """Open the devices if needed and start the loop and its watchdog in the child."""
        self._check_startable()
        self.rpc("start")

    def _check_startable(self) -> None:
        if self._stopped or self._stopping:
            raise LoopProcessError("this process console is stopped; build a new one")

    def stop(self) -> None:
        """Stop the loop (hand disabled), close the devices, end the child, free the memory.

        Idempotent. The child gets ``stop_timeout_s`` to stop cleanly, then is terminated.
        """
        with self._lifecycle:
            if self._stopped:
                return
            self._stopping = True
            if self.alive:
                try:
                    self._request(("stop", next(self._ids)), "stop", self.options.stop_timeout_s)
                except (TimeoutError, LoopProcessError) as exc:
                    logger.error("control process did not stop cleanly: %s", exc)
            self._stopped = True
            self._end_process()
            try:
                self._conn.close()
            except OSError:
                pass
            if self._reader is not None:
                self._reader.join(2.0)
            self._free_ring()
            self.events.stop()
            self._release_cpu()
            self._unisolate()
            logger.info("control loop process stopped (exit code %s)", self._process.exitcode)

    def _end_process(self) -> None:
        process = self._process
        if process.pid is None:
            return
        process.join(self.options.stop_timeout_s)
        if process.is_alive():
            logger.error("control process %d did not exit: terminating it", process.pid)
            process.terminate()
            process.join(2.0)
        if process.is_alive():
            process.kill()
            process.join(2.0)

    def _free_ring(self) -> None:
        ring = self._ring
        if ring is not None:
            ring.unlink()  # keeps a private copy: late readers still see the last samples
            return
        try:  # start-up failed before the ring was attached here: the name may still exist
            TelemetryRing.attach(self._shm_name).unlink()
        except (FileNotFoundError, ValueError):
            pass

    def __enter__(self) -> ProcessConsole:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ------------------------------------------------------------------ commands
    @property
    def emg_settable(self) -> bool:
        """Whether the operator can set the EMG level (the slider is the source)."""
        return self._emg_settable

    def _refresh_emg(self) -> None:
        """Re-read the source's kind and settability (after a source switch)."""
        try:
            self._emg_settable = bool(self.rpc_get("emg_settable"))
            self._emg_kind = self.rpc_get("emg.kind")
        except (LoopProcessError, TimeoutError) as exc:
            logger.warning("could not refresh the EMG source's state: %s", exc)

    def set_emg_level(self, level: float) -> None:
        """Set the slider's level ``E`` (``NotSupported`` for a device source, ``ValueError``)."""
        self.rpc("set_emg_level", level)

    def release(self, wait: bool = False) -> None:
        """Open the hand (the set point's release level) until a grasp."""
        self.rpc("release", wait)

    def grasp(self, wait: bool = False) -> None:
        """End a release: the set point follows the EMG level again."""
        self.rpc("grasp", wait)

    def estop_nowait(self) -> None:
        """Request the e-stop through shared memory only: never blocks, never raises.

        The loop latches it at the start of its next tick (cause ``operator, shared flag``).
        """
        self._control[_C_ESTOP] += 1

    def estop(self, cause: str = "operator") -> None:
        """Latch the emergency stop: the shared flag at once, then the RPC with ``cause``.

        Never raises: if the RPC fails or times out (the child busy or gone) the flag still
        stops the torque at the next tick (logged).
        """
        self.estop_nowait()
        try:
            self.rpc("estop", cause, timeout_s=self.options.estop_rpc_timeout_s)
        except (TimeoutError, LoopProcessError) as exc:
            logger.warning("e-stop RPC failed (%s); the shared flag latches it", exc)

    def reset(self, wait: bool = True) -> None:
        """Clear latched trips; the controller restarts bumplessly from zero torque."""
        self.rpc("reset", wait)

    def set_object(self, contact: ContactParams, wait: bool = True) -> None:
        """Put another object in the simulated hand (``NotSupported`` on hardware)."""
        self.rpc("set_object", contact, wait)
        self._status_cache.pop("plant", None)

    def set_plant(self, k_scale: float, c_scale: float, wait: bool = True) -> TruePlantParams:
        """Change the simulated hand's true spring and damping (model mismatch)."""
        params: TruePlantParams = self.rpc("set_plant", k_scale, c_scale, wait)
        self._status_cache["plant"] = params
        return params

    def redesign(self, epsilon: float, rho: float, wait: bool = True) -> dict[str, Any]:
        """Design, check and swap in a new controller in the child; returns its report.

        Raises ``DesignError`` with the reason if refused; the loop keeps the old one.
        """
        report: dict[str, Any] = self.rpc("redesign", epsilon, rho, wait)
        self._status_cache["design_report"] = report
        return report

    # ------------------------------------------------------------------ status
    @property
    def design_report(self) -> dict[str, Any]:
        """The design report of the controller in use."""
        report: dict[str, Any] = self._status_get("design_report", {})
        return report

    @property
    def plant(self) -> TruePlantParams:
        """The simulated hand's current physics."""
        plant: TruePlantParams = self._status_get("plant", TruePlantParams())
        return plant

    def safety(self) -> dict[str, Any]:
        state: dict[str, Any] = self._status_call("safety", {})
        return self._dead_safety(state)

    def status(self) -> dict[str, Any]:
        """The ``status`` frame's facts in one RPC (see ``Console.status``); once the process
        is gone, the last known ones with ``loop.running`` false and the ``loop_died`` trip."""
        status: dict[str, Any] = dict(self._status_call("status", {}))
        loop = dict(status.get("loop", {}))
        if not self.alive:
            loop["running"] = False
        loop["process"] = self.process_info()
        status["loop"] = loop
        status["safety"] = self._dead_safety(dict(status.get("safety", {})))
        status.setdefault("emg_settable", self.emg_settable)
        status.setdefault("simulated", self.simulated)
        return status

    def controller_info(self) -> dict[str, Any]:
        info: dict[str, Any] = self._status_call("controller_info", {})
        return info

    def hand_info(self) -> dict[str, Any]:
        info: dict[str, Any] = dict(self._status_call("hand_info", {"kind": self.hand.kind}))
        if not self.alive:
            info["error"] = self._dead_reason or "the control process is stopped"
        return info

    def emg_info(self) -> dict[str, Any]:
        default = {"kind": self.emg.kind, "settable": self.emg_settable}
        info: dict[str, Any] = dict(self._status_call("emg_info", default))
        if not self.alive:
            info["error"] = self._dead_reason or "the control process is stopped"
        return info


def _log_level() -> int:
    return logging.getLogger().getEffectiveLevel()
