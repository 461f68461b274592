"""The wire between the server and the control process: messages, exceptions, control words.

Messages are tuples over a :func:`multiprocessing.Pipe` (pickled by it):

===============================  ==========  ===============================================
message                          direction   meaning
===============================  ==========  ===============================================
``("layout", columns, cap)``     child→      the telemetry ring's layout, before ``ready``
``("ring", shm_name)``           →child      the shared memory the server made for it
``("ready", info)``              child→      console built; :class:`ReadyInfo` as a dict
``("failed", exc)``              child→      the console could not be built
``("call", id, name, a, kw)``    →child      call ``console.<name>(*a, **kw)``
``("get", id, name)``            →child      read the property ``console.<name>``
``("stop", id)``                 →child      stop the console and exit
``("result", id, ok, payload)``  child→      pickled result, or a packed exception
``("event", event)``             child→      one event of the child's bus
===============================  ==========  ===============================================

Only members of :class:`~controller.runtime.port.ConsolePort` may be called
(:func:`resolve_member`): the RPC reaches the console's public face, nothing behind it.

The e-stop also has a path that needs no message: a counter in shared memory
(:data:`C_ESTOP`) the loop reads at the start of every tick.
"""

from __future__ import annotations

import logging
import pickle
import traceback
from typing import Any

from controller.devices.emg.manager import EmgService
from controller.runtime.port import ConsolePort

logger = logging.getLogger(__name__)

C_ESTOP = 0
"""Control word: e-stop requests (written by the server, read by the loop every tick)."""
CONTROL_WORDS = 4
"""Words of the shared control array (the rest are spare)."""

SLOW_CALLS = frozenset({"emg_manager.set_source"})
"""Calls that may block for seconds (opening a device): the child answers them on a lane of
their own, so commands and status calls are answered meanwhile (in order among themselves)."""

PORT_MEMBERS = frozenset(name for name in dir(ConsolePort) if not name.startswith("_")) | frozenset(
    ConsolePort.__annotations__
)
"""The names the RPC may reach: :class:`ConsolePort`'s members."""
EMG_SERVICE_MEMBERS = frozenset(name for name in dir(EmgService) if not name.startswith("_"))
"""And behind ``emg_manager``: the :class:`~controller.devices.emg.manager.EmgService` calls."""

ExceptionPayload = tuple[bytes | None, str, str, str]


def pack_exception(exc: BaseException) -> ExceptionPayload:
    """An exception for the pipe: ``(pickle or None, type name, message, traceback text)``."""
    try:
        blob: bytes | None = pickle.dumps(exc)
    except Exception:
        blob = None
    kind = f"{type(exc).__module__}.{type(exc).__qualname__}"
    tb = "".join(traceback.format_exception(exc))
    return blob, kind, str(exc), tb


def unpack_exception(payload: ExceptionPayload) -> BaseException:
    """The exception raised in the child, with its type when it unpickles (a note says where
    it came from), else a ``RuntimeError`` naming it."""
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


def resolve_member(console: object, name: str) -> Any:
    """``console.<name>``, or ``console.emg_manager.<method>`` for ``"emg_manager.<method>"``.

    Raises ``AttributeError`` for anything that is not a member of :class:`ConsolePort` (or
    a call of the :class:`~controller.devices.emg.manager.EmgService` protocol).
    """
    head, _, rest = name.partition(".")
    if head not in PORT_MEMBERS or (rest and head != "emg_manager"):
        raise AttributeError(f"{name!r} is not a public member of the console's port")
    target = getattr(console, head)
    if rest:
        if target is None or rest not in EMG_SERVICE_MEMBERS:
            raise AttributeError(f"{name!r}: this console has no such EMG service call")
        target = getattr(target, rest)
    return target
