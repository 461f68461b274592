"""The server's side: :class:`ProcessConsole`, a :class:`~controller.runtime.port.ConsolePort`
whose console runs in a child process.

- ``ring``: the telemetry ring in shared memory; the child's loop is its single writer,
  readers here copy from it without any IPC;
- ``events``: a local :class:`~controller.runtime.events.EventBus` fed by a reader thread from
  the child's bus (trips, clears, limits, controller swaps);
- every other member of the port: one generic RPC (:meth:`ProcessConsole.rpc`), a
  request/response over a :func:`multiprocessing.Pipe`. An exception raised in the child
  comes back with its type (``DesignError``, ``ValueError``, ``NotSupported``, ...), so routes
  keep their 4xx mapping; no answer within ``rpc_timeout_s`` raises ``TimeoutError``.

E-stop does not depend on the RPC: :meth:`ProcessConsole.estop` first bumps a counter in shared
memory that the loop checks at the start of every tick (``child.EstopGuard``), then the RPC
latches it at once with the operator's cause.

If the child dies (a crash, ``SIGKILL``, the OOM killer), the reader thread sees the pipe
close at once: ``loop_stats()`` reports ``running: false`` (``/api/health`` answers 503),
``safety()`` the trip ``loop_died`` (also published as an event), and commands raise
:class:`~controller.runtime.process.child.LoopProcessError`. Nothing drives the hand any more:
a serial hand's firmware watchdog (100 ms without a torque frame) switches the motor off by
itself; the simulated hand simply stops.
"""

from __future__ import annotations

import ctypes
import itertools
import logging
import math
import multiprocessing
import os
import pickle
import secrets
import threading
import time
from typing import Any

import numpy as np
from numpy.typing import NDArray

from controller.plant.contact import ContactParams
from controller.plant.true_plant import TruePlantParams
from controller.runtime.console import ConsoleConfig
from controller.runtime.events import EventBus, make_event
from controller.runtime.process.child import ConsoleFactory, LoopProcessError, child_main
from controller.runtime.process.options import ProcessOptions
from controller.runtime.process.placement import CpuPlacement
from controller.runtime.process.wire import C_ESTOP, CONTROL_WORDS, unpack_exception
from controller.runtime.telemetry import TelemetryRing

logger = logging.getLogger(__name__)


class _Pending:
    """One outstanding RPC: the reader thread fills it, the caller waits on it."""

    __slots__ = ("done", "ok", "payload")

    def __init__(self) -> None:
        self.done = threading.Event()
        self.ok = False
        self.payload: Any = None


class RemoteEmgService:
    """The console's EMG service (:class:`~controller.devices.emg.manager.EmgService`) in
    the control process, next to the loop that polls it; ``ValueError`` and
    ``EmgConflictError`` come back with their types (HTTP 422 and 409). Opening a device can
    block for its resolve timeout, so :meth:`set_source` runs on the child's slow lane with a
    long timeout."""

    def __init__(self, console: ProcessConsole) -> None:
        self._console = console

    def _call(self, method: str, *args: Any, timeout_s: float | None = None) -> dict[str, Any]:
        result: dict[str, Any] = self._console.rpc(
            f"emg_manager.{method}", *args, timeout_s=timeout_s
        )
        return result

    def sources(self) -> dict[str, Any]:
        return self._call("sources")

    def set_source(self, url: str) -> dict[str, Any]:
        try:
            return self._call("set_source", url, timeout_s=self._console.options.slow_rpc_timeout_s)
        finally:
            self._console.refresh_emg()  # the slider's settability follows the active source

    def calibration_status(self) -> dict[str, Any]:
        return self._call("calibration_status")

    def start_calibration(self, phase: str, duration_s: float) -> dict[str, Any]:
        return self._call("start_calibration", phase, duration_s)

    def apply_calibration(self) -> dict[str, Any]:
        return self._call("apply_calibration")

    def cancel_calibration(self) -> dict[str, Any]:
        return self._call("cancel_calibration")


class ProcessConsole:
    """A :class:`~controller.runtime.console.Console` running in a child process.

    Construction spawns the child and waits until it has built the console (devices built,
    not opened); :meth:`start` opens them and starts the loop there, :meth:`stop` stops it,
    joins the child (terminated if it does not exit) and frees the shared memory. A stopped
    process console cannot be started again.

    Parameters
    ----------
    factory : callable
        ``factory(arg) -> Console``, a module-level function the child imports by reference
        (the server passes ``server.consoles.build_console``; scripts
        ``controller.runtime.factory.console_from_spec``).
    arg : object
        The factory's argument (pickled to the child).
    options : ProcessOptions, optional
        Timeouts, priority, placement, start method.

    Raises
    ------
    LoopProcessError
        The child failed to build the console (its exception is the ``__cause__`` and in the
        message) or did not report ready within ``options.ready_timeout_s``.
    """

    def __init__(
        self, factory: ConsoleFactory, arg: Any, options: ProcessOptions | None = None
    ) -> None:
        if not callable(factory):
            raise ValueError(f"factory must be a callable returning a Console, got {factory!r}")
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
        self._reader: threading.Thread | None = None
        self.rpc_calls = 0
        self.rpc_timeouts = 0
        self.placement = CpuPlacement(self.options)

        mp: Any = multiprocessing.get_context(self.options.start_method)
        self._control = mp.RawArray(ctypes.c_int64, CONTROL_WORDS)
        self._conn, child_conn = mp.Pipe(duplex=True)
        self._process = mp.Process(
            target=child_main,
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
        self.placement.apply()
        self.config: ConsoleConfig = info["config"]
        self._simulated = bool(info["simulated"])
        self._emg_settable = bool(info["emg_settable"])
        self._hand_kind: str | None = info.get("hand_kind")
        self._emg_kind: str | None = info.get("emg_kind")
        self._status_cache["design_report"] = info["design_report"]
        self._status_cache["plant"] = info["plant"]
        assert self._ring is not None
        self.ring: TelemetryRing = self._ring
        self._emg_service: RemoteEmgService | None = (
            RemoteEmgService(self) if info.get("emg_manager") else None
        )
        self.events.start()
        self._reader = threading.Thread(
            target=self._read_loop, name="myohand-loop-link", daemon=True
        )
        self._reader.start()
        logger.info("control loop process %d ready", self.pid)

    # ------------------------------------------------------------------ start-up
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
                    cause = unpack_exception(message[1])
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
        exitcode = self._process.exitcode
        reason = f"the control process ended (exit code {exitcode})"
        self._dead_reason = reason
        with self._pending_lock:
            pending, self._pending = list(self._pending.values()), {}
        for item in pending:
            item.ok, item.payload = False, None
            item.done.set()
        if self._stopping:
            return
        self.placement.release_cpu()  # no loop left to keep the CPU awake for
        t_s = float(self._status_cache.get("loop_stats", {}).get("t_s", math.nan))
        logger.error("%s unexpectedly: the hand is no longer driven", reason)
        self.events.publish(
            make_event(
                "trip",
                "loop_died",
                t_s,
                f"{reason} unexpectedly: the hand is no longer driven (a serial hand's "
                "firmware watchdog switches the motor off within 100 ms)",
                exitcode=exitcode,
            )
        )

    @property
    def alive(self) -> bool:
        """Whether the control process runs and answers."""
        return self._dead_reason is None and not self._stopped

    @property
    def server_cpus(self) -> list[int] | None:
        """The CPUs this process's threads are kept on (``isolate``), else ``None``."""
        return self.placement.server_cpus

    def process_info(self) -> dict[str, Any]:
        """The control process for ``/api/health``: pid, alive, exit code, RPC counts."""
        cpu_idle, cpu_idle_reason = self.placement.cpu_idle_state()
        return {
            "pid": self.pid,
            "alive": self.alive,
            "exitcode": self._process.exitcode,
            "rpc_calls": self.rpc_calls,
            "rpc_timeouts": self.rpc_timeouts,
            "cpu": self.options.cpu,
            "server_cpus": self.server_cpus,
            "cpu_idle": cpu_idle,
            "cpu_idle_reason": cpu_idle_reason,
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
            raise unpack_exception(pending.payload)
        return pickle.loads(pending.payload)

    def rpc(self, name: str, *args: Any, timeout_s: float | None = None, **kwargs: Any) -> Any:
        """Call the member ``name`` of the child's console and return its result.

        ``name`` is a :class:`~controller.runtime.port.ConsolePort` method (or
        ``"emg_manager.<method>"``). The child's exception is re-raised here with its type;
        ``TimeoutError`` after ``timeout_s`` (default ``options.rpc_timeout_s``);
        :class:`LoopProcessError` when the process is gone.
        """
        return self._request(("call", next(self._ids), name, args, kwargs), name, timeout_s)

    def rpc_get(self, name: str, *, timeout_s: float | None = None) -> Any:
        """The value of the property ``name`` of the child's console (see :meth:`rpc`)."""
        return self._request(("get", next(self._ids), name), name, timeout_s)

    def _status(self, name: str, default: Any, *, call: bool = True) -> Any:
        """A status call or property that answers from the last known value once the process
        is gone (or does not answer in time)."""
        try:
            value = self.rpc(name) if call else self.rpc_get(name)
        except (LoopProcessError, TimeoutError):
            return self._status_cache.get(name, default)
        self._status_cache[name] = value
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

    def _dead_error(self, info: dict[str, Any]) -> dict[str, Any]:
        if not self.alive:
            info["error"] = self._dead_reason or "the control process is stopped"
        return info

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
            self.placement.undo()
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

    # ------------------------------------------------------------------ operator
    @property
    def emg_settable(self) -> bool:
        """Whether the operator can set the EMG level (the slider is the source)."""
        return self._emg_settable

    def refresh_emg(self) -> None:
        """Re-read the source's settability (after a source switch)."""
        try:
            self._emg_settable = bool(self.rpc_get("emg_settable"))
            self._emg_kind = self.emg_info().get("kind", self._emg_kind)
        except (LoopProcessError, TimeoutError) as exc:
            logger.warning("could not refresh the EMG source's state: %s", exc)

    def set_emg_level(self, level: float) -> None:
        """Set the slider's level ``E`` (``NotSupported`` for a device source, ``ValueError``)."""
        self.rpc("set_emg_level", level)

    def emg_level(self) -> float | None:
        """The source's level now (``None`` if it has none or the process does not answer)."""
        value = self._status("emg_level", None)
        return None if value is None else float(value)

    def release(self, wait: bool = False) -> None:
        """Open the hand (the set point's release level) until a grasp."""
        self.rpc("release", wait)

    def grasp(self, wait: bool = False) -> None:
        """End a release: the set point follows the EMG level again."""
        self.rpc("grasp", wait)

    @property
    def released(self) -> bool:
        return bool(self._status("released", False, call=False))

    def estop_nowait(self) -> None:
        """Request the e-stop through shared memory only: never blocks, never raises.

        The loop latches it at the start of its next tick (cause ``operator, shared flag``).
        """
        self._control[C_ESTOP] += 1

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

    def redesign(self, epsilon: float, rho: float, wait: bool = True) -> dict[str, Any]:
        """Design, check and swap in a new controller in the child; returns its report.

        Raises ``DesignError`` with the reason if refused; the loop keeps the old one.
        """
        report: dict[str, Any] = self.rpc("redesign", epsilon, rho, wait)
        self._status_cache["design_report"] = report
        return report

    @property
    def design_report(self) -> dict[str, Any]:
        """The design report of the controller in use."""
        report: dict[str, Any] = self._status("design_report", {}, call=False)
        return report

    # ------------------------------------------------------------------ hand model
    def start_identification(
        self, confirm_free: bool = False, duration_s: float | None = None
    ) -> dict[str, Any]:
        """Start a calibration run in the child (see ``Console.start_identification``)."""
        result: dict[str, Any] = self.rpc("start_identification", confirm_free, duration_s)
        return result

    def identification(self) -> dict[str, Any]:
        result: dict[str, Any] = self.rpc("identification")
        return result

    def cancel_identification(self) -> dict[str, Any]:
        result: dict[str, Any] = self.rpc("cancel_identification")
        return result

    def apply_identification(self, wait: bool = True) -> dict[str, Any]:
        """Re-design for the identified model in the child (stability checked)."""
        result: dict[str, Any] = self.rpc("apply_identification", wait)
        self._status_cache["design_report"] = result.get("design", {})
        return result

    def hand_model(self) -> dict[str, Any]:
        result: dict[str, Any] = self._status("hand_model", {})
        return result

    def trust(self) -> dict[str, Any]:
        result: dict[str, Any] = self._status("trust", {"level": "unknown", "reasons": []})
        return result

    # ------------------------------------------------------------------ simulation
    @property
    def simulated(self) -> bool:
        return self._simulated

    @property
    def plant(self) -> TruePlantParams:
        """The simulated hand's current physics."""
        plant: TruePlantParams = self._status("plant", TruePlantParams(), call=False)
        return plant

    def set_object(self, contact: ContactParams, wait: bool = True) -> None:
        """Put another object in the simulated hand (``NotSupported`` on hardware)."""
        self.rpc("set_object", contact, wait)
        self._status_cache.pop("plant", None)

    def set_plant(self, k_scale: float, c_scale: float, wait: bool = True) -> TruePlantParams:
        """Change the simulated hand's true spring and damping (model mismatch)."""
        params: TruePlantParams = self.rpc("set_plant", k_scale, c_scale, wait)
        self._status_cache["plant"] = params
        return params

    # ------------------------------------------------------------------ services and status
    @property
    def emg_manager(self) -> RemoteEmgService | None:
        return self._emg_service

    def status(self) -> dict[str, Any]:
        """The ``status`` frame's facts in one RPC (see ``Console.status``); once the process
        is gone, the last known ones with ``loop.running`` false and the ``loop_died`` trip."""
        status: dict[str, Any] = dict(self._status("status", {}))
        status["loop"] = self._loop_facts(dict(status.get("loop", {})))
        status["safety"] = self._dead_safety(dict(status.get("safety", {})))
        status.setdefault("emg_settable", self.emg_settable)
        status.setdefault("simulated", self.simulated)
        return status

    def _loop_facts(self, stats: dict[str, Any]) -> dict[str, Any]:
        if not self.alive:
            stats["running"] = False
        stats["process"] = self.process_info()
        return stats

    def loop_stats(self) -> dict[str, Any]:
        """The child loop's health (``running: false`` once the process is gone) and the
        process's facts under ``process``."""
        return self._loop_facts(dict(self._status("loop_stats", {})))

    def recent_lateness_s(self) -> NDArray[np.float64]:
        """Lateness of the child loop's last ticks, oldest first, s (benchmarks)."""
        values: NDArray[np.float64] = self.rpc("recent_lateness_s")
        return values

    def latency(self) -> dict[str, dict[str, Any]]:
        """The child console's stages of the latency budget (the last known once it is gone)."""
        stages: dict[str, dict[str, Any]] = self._status("latency", {})
        return stages

    def safety(self) -> dict[str, Any]:
        return self._dead_safety(dict(self._status("safety", {})))

    def controller_info(self) -> dict[str, Any]:
        info: dict[str, Any] = self._status("controller_info", {})
        return info

    def hand_info(self) -> dict[str, Any]:
        return self._dead_error(dict(self._status("hand_info", {"kind": self._hand_kind})))

    def emg_info(self) -> dict[str, Any]:
        default = {"kind": self._emg_kind, "settable": self.emg_settable}
        return self._dead_error(dict(self._status("emg_info", default)))

    def snapshot(self) -> dict[str, Any]:
        snap: dict[str, Any] = self.rpc("snapshot")
        return snap


def _log_level() -> int:
    return logging.getLogger().getEffectiveLevel()
