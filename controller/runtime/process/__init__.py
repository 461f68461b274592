"""The control loop in its own process: the server's GIL can no longer stall a tick.

In thread mode the 1 kHz loop shares the interpreter lock with the web server: websocket JSON
encoding, viser and asyncio delay ticks (README, "Benchmarks", has the figures). Here the
real :class:`~controller.runtime.console.Console` runs in a child process and the server holds
a :class:`ProcessConsole`, the same :class:`~controller.runtime.port.ConsolePort`.

Rooms:

- :mod:`.options` — :class:`ProcessOptions` (timeouts, priority, placement), validated;
- :mod:`.placement` — which CPU the loop gets and keeping the server off it;
- :mod:`.wire` — the messages, packed exceptions, the shared e-stop word;
- :mod:`.child` — the control process: builds the console, answers requests;
- :mod:`.client` — :class:`ProcessConsole`, the server's side.
"""

from controller.runtime.process.child import ConsoleFactory, LoopProcessError
from controller.runtime.process.client import ProcessConsole
from controller.runtime.process.options import ProcessOptions
from controller.runtime.process.placement import plan_loop_cpu, set_threads_affinity

__all__ = [
    "ConsoleFactory",
    "LoopProcessError",
    "ProcessConsole",
    "ProcessOptions",
    "plan_loop_cpu",
    "set_threads_affinity",
]
