"""The fast closed-loop simulator: plant + Fig. 2 controller + set point + feedback.

One numba-jitted loop calls the same step kernels the live loop uses
(:func:`controller.plant.true_plant.plant_advance`, :func:`controller.core.imc.imc_step`,
:func:`controller.core.setpoint.setpoint_step`, :func:`controller.core.feedback.feedback_step`)
and writes preallocated columns. Sample ``i`` is at ``t_s = i / rate_hz``: the angle measured at
that tick, the true reflection torque at that instant, and the set point, estimate, torque and
feedback level computed there; the torque is then held for one tick, from that tick or, with
the hand's ``actuation_delay_ticks``, that much later (a firmware's or a link's delay from the
sample to the motor: :mod:`controller.plant.true_plant`).

``theta_rad`` is the *measured* angle (what the controller saw); ``feedback_level`` the
continuous level 0..1.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, cast

import numba
import numpy as np
from numpy.typing import NDArray

from controller.core.feedback import feedback_step, new_feedback_state
from controller.core.imc import (
    ControllerArrays,
    DiscreteForceController,
    discretise_force_controller,
    imc_step,
)
from controller.core.setpoint import new_setpoint_state, setpoint_step
from controller.design.imc import hand_design
from controller.plant.true_plant import (
    S_MEAS,
    S_XI,
    new_plant_state,
    new_rng,
    pack_plant_params,
    plant_advance,
    plant_reset,
)
from controller.sim.samples import SAMPLE_COLUMNS
from controller.sim.scenario import EmgTraceSpec, Scenario, load_scenario

SETTLE_FRACTION = 0.2
"""Segment summaries average over the last 20 % of each EMG segment."""


@dataclass(frozen=True)
class SegmentSummary:
    """Settled values over the last 20 % of one EMG segment ``[t0_s, t1_s)``.

    ``bias_nmm = xi_hat_nmm - xi_true_nmm`` is the estimation error (N·mm);
    ``xi_true_ripple_nmm`` the peak-to-peak of the true torque over the same window, so an
    oscillating (unsettled or unstable) loop shows instead of hiding in the means.
    """

    t0_s: float
    t1_s: float
    emg: float
    alpha_nmm: float
    xi_true_nmm: float
    xi_hat_nmm: float
    theta_rad: float
    bias_nmm: float
    xi_true_ripple_nmm: float

    def as_dict(self) -> dict[str, float]:
        return {k: float(getattr(self, k)) for k in self.__dataclass_fields__}


@dataclass(frozen=True, eq=False)
class SimResult:
    """A finished simulation: ``columns`` (name -> array, in ``SAMPLE_COLUMNS`` order)."""

    columns: dict[str, NDArray[np.float64]]
    scenario: Scenario

    @property
    def n_samples(self) -> int:
        return len(self.columns["t_s"])

    def segments(self) -> list[SegmentSummary]:
        """One summary per EMG step that starts inside the run."""
        t = self.columns["t_s"]
        duration = self.scenario.duration_s
        emg = self.scenario.emg
        if isinstance(emg, EmgTraceSpec):
            # A trace's segments are its metric segments (if it names them), at their level.
            steps = [(seg.t_start_s, seg.emg if seg.emg is not None else math.nan)
                     for seg in (emg.segments or [])]  # fmt: skip
        else:
            steps = list(emg.steps)
        out: list[SegmentSummary] = []
        for k, (t0, level) in enumerate(steps):
            if t0 >= duration:
                break
            t1 = min(steps[k + 1][0], duration) if k + 1 < len(steps) else duration
            settle_from = t1 - SETTLE_FRACTION * (t1 - t0)
            sel = (t >= settle_from - 1e-12) & (t < t1 - 1e-12)
            if not np.any(sel):
                sel = (t >= t0 - 1e-12) & (t < t1 - 1e-12)
            if not np.any(sel):
                continue

            def mean(name: str, sel: NDArray[np.bool_] = sel) -> float:
                return float(np.mean(self.columns[name][sel]))

            xi_true = mean("xi_true_nmm")
            xi_hat = mean("xi_hat_nmm")
            out.append(
                SegmentSummary(
                    t0_s=float(t0),
                    t1_s=float(t1),
                    emg=float(level),
                    alpha_nmm=mean("alpha_nmm"),
                    xi_true_nmm=xi_true,
                    xi_hat_nmm=xi_hat,
                    theta_rad=mean("theta_rad"),
                    bias_nmm=xi_hat - xi_true,
                    xi_true_ripple_nmm=float(np.ptp(self.columns["xi_true_nmm"][sel])),
                )
            )
        return out


@numba.njit(cache=True)
def run_closed_loop(
    plant_p: NDArray[np.float64],
    plant_s: NDArray[np.float64],
    rng: NDArray[np.uint64],
    ctrl: ControllerArrays,
    z: NDArray[np.float64],
    u_limit_nmm: float,
    sp_p: NDArray[np.float64],
    sp_s: NDArray[np.float64],
    fb_p: NDArray[np.float64],
    fb_s: NDArray[np.float64],
    step_t_s: NDArray[np.float64],
    step_e: NDArray[np.float64],
    rate_hz: float,
    out: NDArray[np.float64],
) -> None:
    """Run ``out.shape[1]`` ticks, filling ``out`` (8, n) in ``SAMPLE_COLUMNS`` order.

    All states are updated in place, so a run can be continued by calling again.
    """
    n = out.shape[1]
    dt_s = 1.0 / rate_hz
    n_steps = step_t_s.shape[0]
    k = 0
    level = 0.0
    for i in range(n):
        t_s = i / rate_hz
        # A step at t applies from the first tick at or after t (a tiny tolerance absorbs
        # the rounding of i / rate_hz).
        while k < n_steps and step_t_s[k] <= t_s + 1e-9 * dt_s:
            level = step_e[k]
            k += 1
        y = plant_s[S_MEAS]
        xi_true = plant_s[S_XI]
        alpha = setpoint_step(sp_p, sp_s, level, dt_s)
        u, xi_hat = imc_step(ctrl, z, y, alpha, u_limit_nmm)
        fb_level, _ = feedback_step(fb_p, fb_s, xi_hat)
        out[0, i] = t_s
        out[1, i] = level
        out[2, i] = alpha
        out[3, i] = xi_hat
        out[4, i] = xi_true
        out[5, i] = y
        out[6, i] = u
        out[7, i] = fb_level
        plant_advance(plant_p, plant_s, rng, u, dt_s)


@dataclass(eq=False)
class PreparedRun:
    """Everything :func:`run_closed_loop` needs, built from a scenario (Python side, once).

    ``settle_args`` and ``settle_out``: a pre-roll run before tick 0 on the same states (an
    EMG trace's ``settle_s``), its samples discarded; ``None`` without one.
    """

    scenario: Scenario
    args: tuple[Any, ...]
    out: NDArray[np.float64]
    settle_args: tuple[Any, ...] | None = None
    settle_out: NDArray[np.float64] | None = None

    def run(self) -> SimResult:
        """Run the jitted loop and wrap the columns (call once per preparation)."""
        if self.settle_args is not None and self.settle_out is not None:
            cast(Any, run_closed_loop)(*self.settle_args, self.settle_out)
        cast(Any, run_closed_loop)(*self.args, self.out)
        columns = {name: self.out[j] for j, name in enumerate(SAMPLE_COLUMNS)}
        return SimResult(columns=columns, scenario=self.scenario)


def force_controller(scenario: Scenario) -> DiscreteForceController:
    """The scenario's Fig. 2 controller: ``hand_design(epsilon, rho)`` discretised at its tick."""
    design = hand_design(epsilon=scenario.controller.epsilon, rho=scenario.controller.rho)
    return discretise_force_controller(design, scenario.dt_s)


def trace_steps(
    levels: NDArray[np.float64], rate_hz: float
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """A per-tick level trace as the kernel's steps: one step where the level changes
    (tick ``i`` at ``i / rate_hz``, the kernel's own tick times), so holding each step gives
    tick ``i`` exactly ``levels[i]``."""
    e = np.ascontiguousarray(levels, dtype=np.float64).ravel()
    if e.size == 0:
        raise ValueError("emg.levels: a trace needs at least one level")
    idx = np.concatenate(([0], np.flatnonzero(e[1:] != e[:-1]) + 1))
    return np.ascontiguousarray(idx / float(rate_hz)), np.ascontiguousarray(e[idx])


def emg_step_arrays(
    scenario: Scenario, emg_levels: NDArray[np.float64] | None = None
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """``(t_s, E)`` step arrays of the scenario's EMG: its steps, or its trace (inline
    levels, or ``emg_levels`` for a trace whose levels are in the trial store)."""
    emg = scenario.emg
    if isinstance(emg, EmgTraceSpec):
        if emg_levels is not None:
            levels = np.asarray(emg_levels, dtype=np.float64)
        elif emg.levels is not None:
            levels = np.asarray(emg.levels, dtype=np.float64)
        else:
            raise ValueError(
                f"emg.trial_id: the levels of trial {emg.trial_id} are in the trial store; "
                "replay it there (myohand replay, POST /api/trials/{id}/replay) or give "
                "emg.levels"
            )
        return trace_steps(levels, scenario.rate_hz)
    if emg_levels is not None:
        raise ValueError("emg_levels: only a trace (emg.kind 'trace') takes levels")
    steps = np.array(emg.steps, dtype=float).reshape(-1, 2)
    return np.ascontiguousarray(steps[:, 0]), np.ascontiguousarray(steps[:, 1])


def prepare(
    scenario: Scenario,
    controller: DiscreteForceController | None = None,
    *,
    emg_levels: NDArray[np.float64] | None = None,
) -> PreparedRun:
    """Design and discretise the controller (unless ``controller`` is given: the one
    :func:`force_controller` returns for this scenario, e.g. cached by a sweep), pack every
    kernel's arrays, allocate the output. ``emg_levels``: the per-tick levels of a trace
    whose levels are not inline (a replay's, read from the trial store)."""
    ctrl = controller if controller is not None else force_controller(scenario)
    plant_params = scenario.plant_params()
    plant_p = pack_plant_params(plant_params)
    plant_s = new_plant_state(plant_params)
    rng = new_rng(scenario.seed)
    theta0 = min(max(0.0, plant_params.theta_min_rad), plant_params.theta_max_rad)
    plant_reset(plant_p, plant_s, rng, theta0)
    step_t, step_e = emg_step_arrays(scenario, emg_levels)
    states = (
        plant_p,
        plant_s,
        rng,
        ctrl.arrays(),
        ctrl.initial_state(),
        float(plant_params.torque_limit_nmm),
        scenario.setpoint.to_params().pack(),
        new_setpoint_state(),
        scenario.feedback.to_params().pack(),
        new_feedback_state(),
    )
    args = (*states, step_t, step_e, float(scenario.rate_hz))
    out = np.empty((len(SAMPLE_COLUMNS), scenario.n_samples))
    settle_s = scenario.emg.settle_s if isinstance(scenario.emg, EmgTraceSpec) else 0.0
    n_settle = round(settle_s * scenario.rate_hz)
    if n_settle <= 0:
        return PreparedRun(scenario=scenario, args=args, out=out)
    # The pre-roll holds the trace's first level; the states carry over into tick 0.
    settle = (*states, np.zeros(1), step_e[:1].copy(), float(scenario.rate_hz))
    settle_out = np.empty((len(SAMPLE_COLUMNS), n_settle))
    return PreparedRun(
        scenario=scenario, args=args, out=out, settle_args=settle, settle_out=settle_out
    )


def simulate(
    scenario: Scenario | dict[str, Any], *, emg_levels: NDArray[np.float64] | None = None
) -> SimResult:
    """Run a scenario's closed loop as fast as possible; deterministic for its ``seed``.

    ``hand.kind`` is ignored: the simulator always runs the simulated hand. ``emg_levels``:
    the per-tick levels of an ``emg`` trace that names a stored trial (see :func:`prepare`).
    """
    sc = scenario if isinstance(scenario, Scenario) else load_scenario(scenario)
    return prepare(sc, emg_levels=emg_levels).run()


def warm_up() -> None:
    """Compile (or load from numba's cache) every kernel with a 10-tick run."""
    simulate({"duration_s": 0.01})


def expected_angle_rad(scenario: Scenario, alpha_nmm: float) -> float:
    """Where a sponge or rigid object settles for ``alpha_nmm`` (NaN without an object)."""
    angle = scenario.object.to_contact().settled_angle_rad(alpha_nmm)
    return angle if math.isfinite(angle) else math.nan
