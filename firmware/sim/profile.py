"""Where the firmware's cycles go on the simulated board: a flat profile by function.

:meth:`firmware.sim.board.Board.profile` counts the core's cycles per flash word of the
program counter (``board.c``, ``profile_step``: an interrupt's entry goes to its vector);
:func:`by_function` folds them into the ELF's functions (``avr-nm``), the interrupt vectors'
jumps into their handlers, so ``__vector_18`` (USART_RX) is that handler's whole cost.
Needs ``avr-nm`` (Debian's binutils-avr, with gcc-avr). Variables are found the same way
(:func:`symbol_address`) and read with :meth:`~firmware.sim.board.Board.peek`.
"""

from __future__ import annotations

import shutil
import subprocess
from dataclasses import dataclass
from pathlib import Path

import numpy as np

VECTOR_BYTES = 4
"""One entry of the ATmega328P's vector table (a ``jmp``)."""
N_VECTORS = 26
VECTOR_NAMES = {
    0: "RESET",
    1: "INT0",
    2: "INT1",
    11: "TIMER1_COMPA",
    18: "USART_RX",
    19: "USART_UDRE",
    20: "USART_TX",
}
DATA_OFFSET = 0x800000
"""avr-nm's addresses of data (RAM) symbols carry this offset."""


@dataclass(frozen=True)
class Symbol:
    name: str
    address: int
    size: int
    kind: str


def symbols(elf: str | Path) -> list[Symbol]:
    """The ELF's defined symbols with a size (``avr-nm -S``), by address."""
    nm = shutil.which("avr-nm")
    if nm is None:
        raise RuntimeError("avr-nm is missing (Debian: apt-get install binutils-avr)")
    out = subprocess.run(
        [nm, "-S", "-n", "--defined-only", str(elf)],
        capture_output=True,
        text=True,
        check=True,
        timeout=30,
    ).stdout
    found: list[Symbol] = []
    for line in out.splitlines():
        parts = line.split()
        if len(parts) == 4:
            found.append(Symbol(parts[3], int(parts[0], 16), int(parts[1], 16), parts[2]))
    return found


def symbol_address(elf: str | Path, name: str) -> int:
    """The data-space address of the variable ``name`` (a RAM address for ``peek``)."""
    for sym in symbols(elf):
        if sym.name == name and sym.kind in "bBdD":
            return sym.address - DATA_OFFSET
    raise KeyError(f"{name} is not a variable of {elf}")


def by_function(elf: str | Path, profile: np.ndarray) -> dict[str, int]:
    """Cycles per function (text symbols); a vector's ``jmp`` counted with its handler
    (``__vector_N``); anything outside a sized symbol under ``?``."""
    text = [s for s in symbols(elf) if s.kind in "tTwW" and s.size > 0]
    totals: dict[str, int] = {}
    words = np.nonzero(profile)[0]
    starts = np.array([s.address for s in text])
    for w in words:
        addr = int(w) * 2
        cycles = int(profile[w])
        if addr < N_VECTORS * VECTOR_BYTES:
            name = f"__vector_{addr // VECTOR_BYTES}" if addr else "__vectors"
        else:
            i = int(np.searchsorted(starts, addr, side="right")) - 1
            name = text[i].name if i >= 0 and addr < text[i].address + text[i].size else "?"
        totals[name] = totals.get(name, 0) + cycles
    return totals


def handler_name(function: str) -> str:
    """``__vector_18`` -> ``USART_RX`` (the ATmega328P's names); others unchanged."""
    if function.startswith("__vector_"):
        n = int(function.removeprefix("__vector_"))
        return VECTOR_NAMES.get(n, function)
    return function
