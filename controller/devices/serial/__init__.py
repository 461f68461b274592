"""The serial hand: wire protocol, host driver and firmware emulator.

``SerialHand`` drives a hand over a serial port (``docs/serial-protocol.md``);
``Emulator`` runs the simulated hand behind the same protocol on a pseudo-terminal.
"""

from controller.devices.serial.emulator import Emulator, EmulatorSettings
from controller.devices.serial.hand import (
    LinkState,
    SerialHand,
    SerialHandError,
    SerialHandSettings,
    parse_port,
)

__all__ = [
    "Emulator",
    "EmulatorSettings",
    "LinkState",
    "SerialHand",
    "SerialHandError",
    "SerialHandSettings",
    "parse_port",
]
