"""Fixtures of the EMG source tests: LSL set-up and the LSL, serial and BrainFlow rigs.

LSL on this machine works with liblsl's defaults (multicast discovery over loopback). The
session fixture below still writes an ``lsl_api.cfg`` with ``ResolveScope = machine`` and
``KnownPeers = {127.0.0.1}`` and points ``LSLAPICFG`` at it, so the tests' streams are never
announced beyond this host; liblsl reads it on first use, so it applies when these tests are
the first in the process to touch LSL.
"""

from __future__ import annotations

import os
import pty
import sys
import tty
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

# The suite runs with --import-mode=importlib, which puts no test directory on sys.path; the
# helpers these tests share live beside this file as the module ``emg_rigs``.
sys.path.insert(0, str(Path(__file__).resolve().parent))

from emg_rigs import (
    CALIBRATION,
    Feeder,
    Rig,
    make_lsl_outlet,
    serial_line_push,
    unique,
)


@pytest.fixture(scope="session", autouse=True)
def lsl_machine_scope(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Path]:
    cfg = tmp_path_factory.mktemp("lsl") / "lsl_api.cfg"
    cfg.write_text("[multicast]\nResolveScope = machine\n\n[lab]\nKnownPeers = {127.0.0.1}\n")
    old = os.environ.get("LSLAPICFG")
    os.environ["LSLAPICFG"] = str(cfg)
    yield cfg
    if old is None:
        os.environ.pop("LSLAPICFG", None)
    else:
        os.environ["LSLAPICFG"] = old


@pytest.fixture
def lsl_rig() -> Iterator[Rig]:
    from controller.devices.emg.lsl import LslEmg

    name = unique("h7-emg")
    holder = {"outlet": make_lsl_outlet(name)}

    import pylsl

    t0 = pylsl.local_clock()

    def push(block: np.ndarray, first: int) -> None:
        # Stamped by sample index, as a device clock would: dropped samples leave a gap.
        outlet = holder["outlet"]
        if outlet is not None:
            stamps = t0 + (first + np.arange(block.shape[0])) / 1000.0
            outlet.push_chunk(block.astype(np.float32), stamps.tolist())

    feeder = Feeder(push)
    feeder.start()
    source = LslEmg(name=name, calibration=CALIBRATION, resolve_timeout_s=5.0)

    def silence() -> None:
        # The stream goes quiet; the outlet is destroyed only after the source has closed its
        # inlet (liblsl can crash tearing down an outlet while this process still pulls from
        # it). A stream that disappears with its process: test_emg_lsl's killed sender.
        feeder.stop()

    rig = Rig(
        source,
        drive=lambda e: setattr(feeder, "level", e),
        nominal_rate_hz=1000.0,
        silence=silence,
        cleanups=[feeder.stop, lambda: holder.update(outlet=None)],
    )
    rig.feeder = feeder  # type: ignore[attr-defined]
    try:
        yield rig
    finally:
        rig.close()


@pytest.fixture
def serial_rig() -> Iterator[Rig]:
    from controller.devices.emg.serial_emg import SerialEmg

    master, slave = pty.openpty()
    os.set_blocking(master, False)  # the feeder must never block on a full pty
    tty.setraw(slave)  # no line discipline: bytes pass as written
    path = os.ttyname(slave)
    fds = {"fd": master}
    feeder = Feeder(serial_line_push(fds, 1000.0))
    source = SerialEmg(path, rate_hz=1000.0, calibration=CALIBRATION)

    def silence() -> None:
        feeder.stop()

    def close_fds() -> None:
        # Close each descriptor once: a test that closes the master early pops it from ``fds``;
        # closing its number again would close whatever file has reused it since.
        for fd in (fds.pop("fd", None), slave):
            if fd is None:
                continue
            try:
                os.close(fd)
            except OSError:
                pass

    feeder.start()
    rig = Rig(
        source,
        drive=lambda e: setattr(feeder, "level", e),
        nominal_rate_hz=1000.0,
        silence=silence,
        cleanups=[close_fds, feeder.stop],
    )
    rig.feeder = feeder  # type: ignore[attr-defined]
    rig.fds = fds  # type: ignore[attr-defined]
    try:
        yield rig
    finally:
        rig.close()


@pytest.fixture
def brainflow_rig() -> Iterator[Rig]:
    from controller.devices.emg.brainflow import BrainFlowEmg

    # EMG channel 6 of the synthetic board carries a 35 Hz sine: inside the 20-112.5 Hz band
    # (channel 0's 5 Hz sine is not).
    source = BrainFlowEmg("synthetic", channel=6, calibration=CALIBRATION)
    rig = Rig(source, nominal_rate_hz=250.0)
    try:
        yield rig
    finally:
        rig.close()
