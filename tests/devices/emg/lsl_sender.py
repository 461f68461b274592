"""A separate LSL sender process for the tests: ``python lsl_sender.py NAME``.

Publishes a 1 kHz, one-channel "EMG" stream of a 100 Hz sine and prints ``ready`` once the outlet
exists. Killing the process is how a stream disappears in a lab (the device's app ends); liblsl
must not tear an outlet down in the process that also holds an inlet to it (it can crash there).
"""

from __future__ import annotations

import sys
import time

import numpy as np
import pylsl


def main() -> None:
    name = sys.argv[1]
    info = pylsl.StreamInfo(name, "EMG", 1, 1000.0, pylsl.cf_float32, name)
    outlet = pylsl.StreamOutlet(info)
    print("ready", flush=True)
    n = 0
    t_next = time.perf_counter()
    while True:
        t_next += 0.01
        k = n + np.arange(10)
        outlet.push_chunk((50.0 * np.sin(2 * np.pi * 100.0 * k / 1000.0)).astype(np.float32))
        n += 10
        time.sleep(max(0.0, t_next - time.perf_counter()))


if __name__ == "__main__":
    main()
