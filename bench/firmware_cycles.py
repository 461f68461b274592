"""The onboard firmware's cycle budget, measured in simavr (``python -m bench firmware_cycles``).

The same bench ELF as ``tests/devices/serial/test_onboard_cycles.py`` (``firmware/test/
bench_avr.c``): each figure in cycles and as a fraction of the 16 000-cycle 1 ms tick at
16 MHz. ``uart_*`` are from the handler listings (~50 cycles per byte's interrupt) and the
link's occupancy at 1 Mbaud. Needs gcc-avr and simavr (``make firmware``).
"""

from __future__ import annotations

import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path

TICK_CYCLES = 16_000


def run() -> Iterator[tuple[str, float]]:
    root = Path(__file__).resolve().parents[1]
    sys.path.insert(0, str(root / "tests" / "devices" / "serial"))
    import test_onboard_cycles as cycles

    class _Tmp:
        def mktemp(self, name: str) -> Path:
            return Path(tempfile.mkdtemp(prefix=name))

    bench = cycles.bench.__wrapped__(_Tmp())  # type: ignore[attr-defined]
    edge = int(bench(3).max())
    step = int(bench(1, 0.001).max())
    tick_1k = int(bench(0, 0.001).max())
    tick_250 = int(bench(0, 0.004).max())
    edges_per_ms = cycles._fastest_closing_rad_s() * cycles.COUNTS_PER_REV / 6.283185307 / 1e3
    isr = edges_per_ms * edge
    uart = (32 + 11) * 50
    for name, value in (
        ("step_cycles", step),
        ("tick_1khz_worst_cycles", tick_1k),
        ("tick_250hz_worst_cycles", tick_250),
        ("encoder_edge_cycles", edge),
        ("encoder_isr_per_ms_fastest_cycles", isr),
        ("uart_isr_per_ms_cycles", uart),
        ("worst_ms_1khz_with_isrs_cycles", tick_1k + isr + uart),
    ):
        yield name, float(value)
        yield name.replace("_cycles", "_of_budget"), float(value) / TICK_CYCLES
    yield "uart_link_use_of_1mbaud", (32 + 11) * 10 * 1000 / 1e6
