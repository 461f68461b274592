"""The control process: builds the console, then answers the server until told to stop.

Entry point :func:`child_main` (``multiprocessing``'s target). The console is built by the
factory the server passed in (a module-level callable, pickled by reference: the child
imports its module), so both modes build the very same console. Calls are answered by the
child's main thread (never the loop thread); :data:`~controller.runtime.process.wire.SLOW_CALLS`
on a lane of their own.
"""

from __future__ import annotations

import concurrent.futures as cf
import gc
import logging
import os
import pickle
import signal
import sys
import threading
from collections.abc import Callable
from multiprocessing.connection import Connection
from typing import Any

from controller.devices.base import HandReading
from controller.runtime.console import Console
from controller.runtime.process.options import ProcessOptions
from controller.runtime.process.placement import tune_child
from controller.runtime.process.wire import (
    C_ESTOP,
    SLOW_CALLS,
    pack_exception,
    resolve_member,
)
from controller.runtime.supervisor import SafetySupervisor

logger = logging.getLogger(__name__)

ConsoleFactory = Callable[[Any], Console]
"""Builds the console in the child from the server's argument (devices built, not opened)."""


class LoopProcessError(RuntimeError):
    """The control process did not start, has died, or has been stopped."""


class EstopGuard:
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
        self._seen = int(control[C_ESTOP])

    def acknowledge(self) -> None:
        """The requests so far are handled (the RPC latched the e-stop itself)."""
        self._seen = int(self._control[C_ESTOP])

    def read(self) -> HandReading:
        requests = self._control[C_ESTOP]
        if requests != self._seen:
            self._seen = requests
            self._supervisor.estop("operator, shared flag")
        reading: HandReading = self._hand.read()
        return reading

    def write(self, torque_nmm: float, feedback_level: int) -> None:
        self._hand.write(torque_nmm, feedback_level)

    def disable(self) -> None:
        self._hand.disable()

    def __getattr__(self, name: str) -> Any:
        return getattr(self._hand, name)


class ChildServer:
    """The console in the child and the loop that answers the server's requests."""

    def __init__(self, conn: Connection, control: Any, options: ProcessOptions) -> None:
        self.conn = conn
        self.control = control
        self.options = options
        self.send_lock = threading.Lock()
        self.console: Console | None = None
        self.guard: EstopGuard | None = None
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

    def run(self, factory: ConsoleFactory, arg: Any) -> None:
        try:
            self._build(factory, arg)
        except BaseException as exc:
            logger.error("control process: the console could not be built: %r", exc)
            try:
                self.send(("failed", pack_exception(exc)))
            except OSError:
                pass
            self._shutdown()
            return
        try:
            self._serve()
        finally:
            self._shutdown()

    def _build(self, factory: ConsoleFactory, arg: Any) -> None:
        tune_child(self.options)
        console = factory(arg)
        if not isinstance(console, Console):
            name = getattr(factory, "__qualname__", repr(factory))
            raise TypeError(f"factory {name} returned {type(console).__name__}, not a Console")
        self.console = console
        self.send(("layout", console.ring.columns, console.ring.capacity))
        reply = self.conn.recv()
        if reply[0] != "ring":
            raise LoopProcessError("the server abandoned the start-up")
        console.ring.bind(reply[1])
        self.guard = EstopGuard(console.loop.hand, self.control, console.supervisor)
        console.loop.hand = self.guard  # type: ignore[assignment]
        console.events.subscribe(self.send_event)
        # What the server needs once: static facts and the first status.
        info = {
            "pid": os.getpid(),
            "config": console.config,
            "simulated": console.simulated,
            "emg_settable": console.emg_settable,
            "emg_manager": console.emg_manager is not None,
            "design_report": console.design_report,
            "plant": console.plant,
            "hand_kind": getattr(console.hand, "kind", None),
            "emg_kind": getattr(console.emg, "kind", None),
        }
        gc.collect()
        gc.freeze()  # the start-up objects (numba, scipy) never reach a collection again
        sys.setswitchinterval(self.options.switch_interval_s)
        self.send(("ready", info))

    def _serve(self) -> None:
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
        op, req_id, name = message[0], message[1], message[2]
        try:
            if op == "get":
                result = resolve_member(self.console, name)
            elif name == "estop":
                self._estop(*message[3], **message[4])
                result = None
            else:
                result = resolve_member(self.console, name)(*message[3], **message[4])
            reply: tuple[Any, ...] = ("result", req_id, True, pickle.dumps(result))
        except Exception as exc:
            reply = ("result", req_id, False, pack_exception(exc))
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


def _tag_loop_process(record: logging.LogRecord) -> bool:
    """Log filter of the child: every record says where it comes from (a JSON field)."""
    record.source = "loop process"
    return True


def child_main(
    factory: ConsoleFactory,
    arg: Any,
    options: ProcessOptions,
    conn: Connection,
    control: Any,
    level: int,
) -> None:
    """Entry point of the control process."""
    if options.log_formatter is None:
        logging.basicConfig(
            level=level,
            format="%(asctime)s %(levelname)s %(name)s [loop process]: %(message)s",
        )
    else:
        handler = logging.StreamHandler(sys.stderr)
        handler.setFormatter(options.log_formatter())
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
    ChildServer(conn, control, options).run(factory, arg)
