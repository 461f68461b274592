"""The simulated hand: the true-plant kernel of :mod:`controller.plant.true_plant` behind the
``Hand`` protocol (and ``SimulationControls``), for the live console and for tests.

It steps itself, as ros2_control's mock hardware does: each :meth:`SimulatedHand.read`
completes the tick in progress — the physics steps by exactly one fixed tick ``dt_s`` with the
torque last written (zero while disabled) — and then reads the sensor; the first read after
construction reads the initial state. The loop reads once per tick, so a run is deterministic
per tick whatever the wall-clock jitter. :meth:`peek` reads without stepping (tests, tools).
:meth:`set_object` and :meth:`set_params` may be called from any thread; the change is swapped
in atomically at the start of the next step.
"""

from __future__ import annotations

import logging
import math
import threading
from dataclasses import replace

import numpy as np

from controller.devices.base import HandReading, HandStatus
from controller.plant.contact import ContactParams
from controller.plant.hand import HandModel
from controller.plant.true_plant import (
    S_BUF0,
    S_BUF_POS,
    S_MEAS,
    S_THETA,
    S_THETA_DOT,
    S_XI,
    TruePlantParams,
    external_torque,
    new_plant_state,
    new_rng,
    pack_plant_params,
    plant_advance,
    plant_reset,
)

logger = logging.getLogger(__name__)


class SimulatedHand:
    """A simulated hand (``kind = "sim"``) driven one tick at a time.

    Parameters
    ----------
    params : TruePlantParams
        Physics (defaults: the paper's exact model grasping a sponge).
    dt_s : float
        The fixed physics tick, s (> 0, 0.001).
    seed : int
        Seed of the encoder noise.
    hand : HandModel, optional
        The model the true plant's ``k_scale`` / ``c_scale`` apply to.
    """

    kind = "sim"

    def __init__(
        self,
        params: TruePlantParams | None = None,
        *,
        dt_s: float = 0.001,
        seed: int = 0,
        hand: HandModel | None = None,
    ) -> None:
        if isinstance(dt_s, bool) or not isinstance(dt_s, int | float) or not math.isfinite(dt_s):
            raise ValueError(f"dt_s must be a finite number > 0, got {dt_s!r}")
        if dt_s <= 0:
            raise ValueError(f"dt_s must be > 0, got {dt_s!r}")
        self.dt_s = float(dt_s)
        self._hand = HandModel() if hand is None else hand
        self._params = TruePlantParams() if params is None else params
        self._p = pack_plant_params(self._params, self._hand)
        self._s = new_plant_state(self._params)
        self._rng = new_rng(seed)
        self._lock = threading.Lock()
        self._pending: TruePlantParams | None = None
        self._torque_nmm = 0.0
        self._feedback_level = 0
        self._enabled = True
        self._open = False
        self.seed = seed
        self._ticks = 0
        self._writes = 0
        self._started = False
        theta0 = min(max(0.0, self._params.theta_min_rad), self._params.theta_max_rad)
        plant_reset(self._p, self._s, self._rng, theta0)

    # lifecycle ---------------------------------------------------------------------------
    def open(self) -> None:
        """Mark the hand open (enables the driver); idempotent."""
        self._open = True
        self._enabled = True

    def close(self) -> None:
        """Torque zero and closed; idempotent."""
        self.disable()
        self._open = False

    def __enter__(self) -> SimulatedHand:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # hot path ----------------------------------------------------------------------------
    def read(self) -> HandReading:
        """Complete the tick in progress (:meth:`step`; not on the first read), then the
        measured angle (delay, noise, quantisation applied) and the true reflection."""
        if self._started:
            self.step()
        self._started = True
        return self.peek()

    def peek(self) -> HandReading:
        """The reading :meth:`read` last returned (after any :meth:`step`), without stepping."""
        status = HandStatus.OK if self._enabled else HandStatus.DISABLED
        return HandReading(
            theta_rad=float(self._s[S_MEAS]), xi_true_nmm=float(self._s[S_XI]), status=status
        )

    def write(self, torque_nmm: float, feedback_level: int) -> None:
        """Command a torque (clipped to the torque limit; NaN counts as 0) and a feedback level."""
        limit = self._params.torque_limit_nmm
        torque = float(torque_nmm)
        if not math.isfinite(torque):
            torque = 0.0
        self._torque_nmm = min(max(torque, -limit), limit) if self._enabled else 0.0
        self._feedback_level = int(feedback_level)
        self._writes += 1

    def disable(self) -> None:
        """Torque zero until :meth:`enable` or :meth:`open` (the safe state; idempotent)."""
        self._enabled = False
        self._torque_nmm = 0.0

    def enable(self) -> None:
        """Leave the safe state: later writes apply torque again."""
        self._enabled = True

    def step(self) -> None:
        """Step the physics by exactly one tick of :attr:`dt_s` with the last torque held
        (zero while disabled); :meth:`read` calls it. A pending object or physics change is
        swapped in first."""
        pending = self._pending
        if pending is not None:
            with self._lock:
                pending, self._pending = self._pending, None
            if pending is not None:
                self._apply(pending)
        torque = self._torque_nmm if self._enabled else 0.0
        plant_advance(self._p, self._s, self._rng, torque, self.dt_s)
        self._ticks += 1

    # configuration (any thread) ----------------------------------------------------------
    def set_params(self, params: TruePlantParams) -> None:
        """Swap in new physics (model mismatch, object, imperfections) at the next tick."""
        if not isinstance(params, TruePlantParams):
            raise ValueError(f"params must be a TruePlantParams, got {type(params).__name__}")
        with self._lock:
            self._pending = params

    def set_object(self, contact: ContactParams) -> None:
        """Swap in a new object at the next tick, keeping the rest of the physics."""
        if not isinstance(contact, ContactParams):
            raise ValueError(f"contact must be a ContactParams, got {type(contact).__name__}")
        with self._lock:
            base = self._pending if self._pending is not None else self._params
            self._pending = _replace_contact(base, contact)

    @property
    def params(self) -> TruePlantParams:
        """The physics in force (a pending change shows after the next tick)."""
        return self._params

    def _apply(self, params: TruePlantParams) -> None:
        # Keep the true angle; rebuild the delay line and the torque queue (their lengths may
        # change) at that angle.
        theta = float(self._s[S_THETA])
        theta_dot = float(self._s[S_THETA_DOT])
        p = pack_plant_params(params, self._hand)
        if (params.delay_ticks, params.actuation_delay_ticks) != (
            self._params.delay_ticks,
            self._params.actuation_delay_ticks,
        ):
            s = new_plant_state(params)
            plant_reset(p, s, self._rng, theta)
            s[S_THETA_DOT] = theta_dot
        else:
            s = self._s
            s[S_XI] = external_torque(p, theta, theta_dot)
        self._p, self._s, self._params = p, s, params
        logger.info("simulated hand: physics changed (object %s)", params.contact.kind)

    # diagnostics -------------------------------------------------------------------------
    def stats(self) -> dict[str, object]:
        return {
            "kind": self.kind,
            "ticks": self._ticks,
            "writes": self._writes,
            "enabled": self._enabled,
            "torque_nmm": self._torque_nmm,
            "feedback_level": self._feedback_level,
            "theta_true_rad": float(self._s[S_THETA]),
            "object": self._params.contact.kind,
        }

    @property
    def theta_true_rad(self) -> float:
        """The true (unmeasured) angle, rad."""
        return float(self._s[S_THETA])

    @property
    def torque_nmm(self) -> float:
        """The torque the next tick will apply, N·mm."""
        return self._torque_nmm

    @property
    def delay_line(self) -> np.ndarray:
        """A copy of the sensor delay line (oldest first), rad."""
        n = self._params.delay_ticks + 1
        pos = int(self._s[S_BUF_POS])
        buf = self._s[S_BUF0 : S_BUF0 + n]
        return np.roll(buf, -(pos + 1)).copy()


def _replace_contact(params: TruePlantParams, contact: ContactParams) -> TruePlantParams:
    return replace(params, contact=contact)
