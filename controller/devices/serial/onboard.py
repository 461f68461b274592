"""The controller block sent to the hand for onboard mode (``docs/serial-protocol.md``).

The hand runs the same discrete Fig. 2 controller as the console (``controller/core/imc.py``)
in float32; every number comes from here, computed once per design on the host:

    Ad (nz*nz, row-major) | Bd (nz*3) | Cd (2*nz) | Dd (2*3) | F_eps | C_inv |
    T (nz*3) | P (2*4) | fb_full_scale_nmm | fb_n_steps | fb_hysteresis |
    release_nmm | ramp_nmm_per_s | hold_s | ticks_per_step

``ticks_per_step`` is the controller's period in the hand's 1 kHz ticks (the controller is
discretised at that period; the hand holds the torque in between): one float32 step costs
~11 000 of the AVR's 16 000 cycles per tick and the encoder's interrupts up to half the CPU
while closing (``firmware/README.md``), so the default onboard controller runs at 250 Hz.

``T`` and ``P`` are the bumpless restart of ``controller/runtime/bumpless.py`` solved for any
``(y, xi_hat, u, alpha)``: ``[alpha*, v*] = P [xi_hat, u - F_eps x, y, alpha]`` and
``z = T [y, alpha*, v*]``, so the hand only multiplies.

:func:`onboard_block` refuses a design the console's stability check would reject
(:func:`check_stable`, the criterion of ``ActiveController``) before anything is sent.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from controller.core.feedback import FeedbackParams
from controller.core.imc import DiscreteForceController
from controller.design.types import DesignError
from controller.devices.serial.protocol import CTRL_DATA_MAX_FLOATS, CtrlData, crc16_ccitt_false

NZ_MAX = 6
"""Largest controller order the firmware holds (``ONBOARD_NZ_MAX`` in firmware/onboard.h)."""


def block_floats(nz: int) -> int:
    """Length of the block of a controller of order ``nz``, floats."""
    return nz * nz + 3 * nz + 2 * nz + 6 + 2 + 3 * nz + 8 + 7


TICK_S = 0.001
"""The hand's control tick (``TICK_RATE_HZ`` in firmware/main_avr.c), s."""
MAX_TICKS_PER_STEP = 10


@dataclass(frozen=True)
class LinkLossParams:
    """What the hand does when the host's set points stop (onboard mode).

    Parameters
    ----------
    hold_s : float
        Hold the last set point this long after the watchdog notices the silence, s (>= 0).
    ramp_nmm_per_s : float
        Then move the set point to ``release_nmm`` at this rate, N·mm/s (> 0); when it
        arrives the hand's watchdog disables the driver.
    release_nmm : float
        The releasing set point, N·mm (> 0 opens the hand).
    """

    hold_s: float = 0.5
    ramp_nmm_per_s: float = 200.0
    release_nmm: float = 50.0

    def __post_init__(self) -> None:
        for name, lo in (("hold_s", 0.0), ("ramp_nmm_per_s", 1e-9)):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value >= lo):
                raise ValueError(f"{name} must be a finite number >= {lo:g}, got {value!r}")
        if not (math.isfinite(self.release_nmm) and abs(self.release_nmm) <= 1e4):
            raise ValueError(f"release_nmm must be in [-1e4, 1e4], got {self.release_nmm!r}")


def check_stable(controller: DiscreteForceController) -> None:
    """The console's check (``ActiveController``): finite matrices, spectral radius < 1.

    Raises
    ------
    DesignError
        Names the offending matrix or the spectral radius.
    """
    for name in ("Ad", "Bd", "Cd", "Dd"):
        if not np.all(np.isfinite(getattr(controller, name))):
            raise DesignError(f"the discrete controller has non-finite entries in {name}")
    radius = float(np.max(np.abs(np.linalg.eigvals(controller.Ad))))
    if not radius < 1.0:
        raise DesignError(
            f"the discrete controller is unstable (spectral radius {radius:.6f} >= 1): "
            "not sent to the hand"
        )


def bumpless_maps(
    controller: DiscreteForceController,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``(T, P)``: the bumpless restart as two matrices (see the module docstring).

    Same equations as :func:`controller.runtime.bumpless.bumpless_state` for ``m = 1``.
    """
    Ad, Bd, Cd, Dd = controller.Ad, controller.Bd, controller.Cd, controller.Dd
    T = np.asarray(np.linalg.solve(np.eye(Ad.shape[0]) - Ad, Bd), dtype=float)  # z_eq = T w
    S = Cd @ T  # outputs per unit w, (2, 3)
    L_inv = np.linalg.inv(S[:, 1:3])
    # unknowns = L_inv ([xi_hat, v_t] - (S[:, 0] + Dd[:, 0]) y - Dd[:, 1] alpha)
    P = np.hstack([L_inv, -(L_inv @ (S[:, 0] + Dd[:, 0]))[:, None], -(L_inv @ Dd[:, 1])[:, None]])
    return T, P


def onboard_block(
    controller: DiscreteForceController,
    feedback: FeedbackParams,
    link_loss: LinkLossParams,
) -> NDArray[np.float32]:
    """The float32 block for ``controller`` (order ``nz <= 6``, one torque channel).

    Raises
    ------
    ValueError
        Not a single-input Fig. 2 controller with a scalar ``x = C^-1 y``, too large for the
        hand, or unstable (``DesignError``, a ``ValueError``).
    """
    if (
        controller.structure != "fig2"
        or controller.n_inputs != 1
        or controller.F_eps.shape != (1, 1)
    ):
        raise ValueError(
            "onboard mode runs a single-input Fig. 2 controller with x = C^-1 y scalar"
        )
    ticks = round(controller.dt_s / TICK_S)
    if not (1 <= ticks <= MAX_TICKS_PER_STEP and abs(ticks * TICK_S - controller.dt_s) < 1e-12):
        raise ValueError(
            f"the hand steps its controller every 1..{MAX_TICKS_PER_STEP} ticks of "
            f"{TICK_S * 1e3:g} ms; a controller discretised at {controller.dt_s:g} s does not fit"
        )
    nz = controller.n_states
    if nz > NZ_MAX:
        raise ValueError(f"the hand holds controllers of order <= {NZ_MAX}, this one has {nz}")
    check_stable(controller)
    T, P = bumpless_maps(controller)
    parts = [
        controller.Ad.ravel(),
        controller.Bd.ravel(),
        controller.Cd.ravel(),
        controller.Dd.ravel(),
        controller.F_eps.ravel(),
        controller.C_inv.ravel(),
        T.ravel(),
        P.ravel(),
        [
            feedback.full_scale_nmm,
            float(feedback.n_steps),
            feedback.hysteresis,
            link_loss.release_nmm,
            link_loss.ramp_nmm_per_s,
            link_loss.hold_s,
            float(ticks),
        ],
    ]
    block = np.concatenate([np.asarray(p, dtype=float) for p in parts]).astype(np.float32)
    if block.size != block_floats(nz):
        raise AssertionError("block layout")  # pragma: no cover - a bug here, not user input
    if not np.all(np.isfinite(block)):
        raise ValueError("the controller does not fit float32 (non-finite entries)")
    return block


def block_frames(block: NDArray[np.float32]) -> list[CtrlData]:
    """The CTRL_DATA messages that carry ``block`` (7 floats each)."""
    values = [float(v) for v in block]
    step = CTRL_DATA_MAX_FLOATS
    return [CtrlData(i, tuple(values[i : i + step])) for i in range(0, len(values), step)]


def block_crc(block: NDArray[np.float32]) -> int:
    """CRC-16/CCITT-FALSE of the block's little-endian float32 bytes (CTRL_COMMIT)."""
    return crc16_ccitt_false(np.ascontiguousarray(block, dtype="<f4").tobytes())
