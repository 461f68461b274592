"""The AVR build: it fits the ATmega328P, and no interrupt handler calls another."""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

from firmware.sim.board import FIRMWARE_DIR

_FUNC = re.compile(r"^[0-9a-f]+ <(?P<name>[^>]+)>:$")
_CALL = re.compile(r"\b(?:r?call|r?jmp)\b.*<(?P<target>__vector_\d+)>$")


def test_the_size_check_passes_and_prints_flash_and_ram_use(firmware_elf: Path) -> None:
    proc = subprocess.run(
        ["make", "--no-print-directory", "-s", "-C", str(FIRMWARE_DIR), "size"],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    m = re.search(
        r"flash (\d+) B \(([\d.]+) % of 32768\), RAM (\d+) B \(([\d.]+) % of 2048\)", proc.stdout
    )
    assert m, proc.stdout
    assert 0 < float(m.group(2)) <= 75.0 and 0 < float(m.group(4)) <= 75.0


def test_the_size_check_fails_over_the_budget(firmware_elf: Path) -> None:
    proc = subprocess.run(
        ["make", "--no-print-directory", "-s", "-C", str(FIRMWARE_DIR), "size", "BUDGET_PERCENT=1"],
        capture_output=True,
        text=True,
        timeout=120,
        check=False,
    )
    assert proc.returncode != 0 and "over the size budget" in proc.stdout


def test_no_interrupt_handler_calls_or_jumps_into_another(firmware_elf: Path) -> None:
    """A handler that calls another runs that one's RETI early: interrupts nest (the INT0/INT1
    fold avr-gcc -Os made, which overran the stack at a fast encoder edge rate)."""
    listing = subprocess.run(
        ["avr-objdump", "-d", str(firmware_elf)],
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    ).stdout
    current = ""
    offenders = []
    handlers = 0
    for line in listing.splitlines():
        if m := _FUNC.match(line):
            current = m.group("name")
            handlers += current.startswith("__vector_")
            continue
        if current.startswith("__vector_") and _CALL.search(line.strip()):
            offenders.append(f"{current}: {line.strip()}")
    assert handlers >= 4  # UART RX and UDRE, Timer1, INT0 (INT1 its alias or its own)
    assert not offenders, offenders
