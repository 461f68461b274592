"""One calibration: the excitation run the loop drives, then the fit, the plot and the belief.

The console makes a :class:`IdentificationSession` per request; the loop steps its
:attr:`run`; once the run is over, :meth:`IdentificationSession.status` fits (once, off the
control thread) and reports. Everything here is JSON-safe through ``status()``.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from controller.identify.excitation import ExcitationRun
from controller.identify.fit import (
    FitResult,
    fit_plant,
    resample_on_clock,
    simulate_angle,
    smooth_derivative,
)
from controller.identify.trust import ModelBelief
from controller.jsonsafe import json_safe
from controller.plant.hand import HandModel

PLOT_POINTS = 600
"""Points of the measured-vs-model plot series."""
MAX_GAP_S = 0.05
"""Longest pause between two ticks a real hand's record may have and still be fitted, s."""


class IdentificationSession:
    """A calibration run and, once it is done, its identification.

    Parameters
    ----------
    run : ExcitationRun
        The excitation (posted to the loop by the console).
    model : HandModel
        The model in use when the run started (the feed-forward, and what the free-motion
        residual of the live estimate refers to).
    real_time : bool
        The hand's physics runs on the clock (a real hand): the fit is refused when the
        loop's timing was irregular during the run.
    """

    def __init__(self, run: ExcitationRun, model: HandModel, *, real_time: bool = False) -> None:
        self.run = run
        self.model = model
        self.real_time = real_time
        """Whether the hand's physics runs on the clock (hardware): then the run's timing
        must be steady for the fit to mean anything."""
        self.started_wall_s = time.time()
        self.fit: FitResult | None = None
        self.error: str | None = None
        self.applied = False
        self._plot: dict[str, list[float]] | None = None
        self._measured_residual: float | None = None
        self._fitted = False
        self.timing: str | None = None
        """Why the run's ticks were uneven (then the fit used the clock), ``None`` if not."""

    @property
    def state(self) -> str:
        """``running``, ``done`` (identified), ``failed`` (fit refused) or ``aborted``."""
        if self.run.state == "done" and self._fitted and self.fit is None:
            return "failed"
        return self.run.state

    def _ensure_fit(self) -> None:
        if self._fitted or self.run.state != "done":
            return
        self._fitted = True
        run = self.run
        theta, torque, skip = run.theta_rad, run.torque_nmm, run.move_ticks
        self.timing = run.timing_problem() if self.real_time else None
        if self.timing is not None:
            # The hand's physics ran on the clock: fit on an even grid of it instead.
            clock = run.clock_s
            grid, theta, torque = resample_on_clock(clock, theta, torque, run.dt_s)
            skip = int(np.searchsorted(grid, clock[run.move_ticks]))
            gaps = np.diff(clock[np.isfinite(clock)])
            if gaps.size and float(gaps.max()) > MAX_GAP_S:
                self.error = f"{self.timing}; a gap of {gaps.max() * 1e3:.0f} ms is too long"
                return
        try:
            self.fit = fit_plant(
                theta, torque, run.dt_s, window_rad=run.window_rad, skip_ticks=skip
            )
        except ValueError as exc:
            self.error = str(exc)
            return
        after = run.xi_hat_nmm[run.move_ticks :]
        after = after[np.isfinite(after)]
        self._measured_residual = float(np.sqrt(np.mean(after**2))) if after.size else None
        self._plot = self._plot_series(self.fit)

    def _plot_series(self, fit: FitResult) -> dict[str, list[float]]:
        run = self.run
        n = run.index
        theta, tau = run.theta_rad[:n], run.torque_nmm[:n]
        theta_s, dtheta = smooth_derivative(theta, run.dt_s, fit.window_ticks)
        tau_model = (
            fit.spring_nmm_per_rad * theta_s
            + fit.damping_nmms_per_rad * dtheta
            + fit.coulomb_nmm * np.sign(dtheta)
        )
        start = run.move_ticks
        sim = simulate_angle(
            float(theta[start]),
            tau[start:-1],
            run.dt_s,
            fit.spring_nmm_per_rad,
            fit.damping_nmms_per_rad,
            fit.coulomb_nmm,
        )
        step = max(1, (n - start) // PLOT_POINTS)
        sl = slice(start, n, step)
        return {
            "t_s": (np.arange(n)[sl] * run.dt_s).round(4).tolist(),
            "theta_rad": theta[sl].round(5).tolist(),
            "theta_model_rad": sim[::step][: len(range(start, n, step))].round(5).tolist(),
            "torque_nmm": tau[sl].round(3).tolist(),
            "torque_model_nmm": tau_model[sl].round(3).tolist(),
        }

    def identified_model(self) -> HandModel:
        """The identified hand as a :class:`HandModel` (the model's pulley radius)."""
        self._ensure_fit()
        if self.fit is None:
            raise ValueError(self.error or f"no identification (the run is {self.state})")
        r2 = 2.0 * self.model.r_mm**2
        return HandModel(
            self.fit.spring_nmm_per_rad / r2, self.model.r_mm, self.fit.damping_nmms_per_rad / r2
        )

    def belief(self, model_in_use: HandModel) -> ModelBelief | None:
        """The belief about the true hand, with the free-motion residual the estimate has
        with ``model_in_use`` (measured live if it is the run's model, else predicted from
        the record), or ``None`` without an identification."""
        self._ensure_fit()
        fit = self.fit
        if fit is None:
            return None
        if model_in_use == self.model:
            residual = self._measured_residual
        else:
            residual = self.predicted_residual(model_in_use)
        return ModelBelief(
            fit.spring_nmm_per_rad,
            fit.damping_nmms_per_rad,
            fit.coulomb_nmm,
            fit.spring_se,
            fit.damping_se,
            fit.coulomb_se,
            "identified",
            residual,
        )

    def predicted_residual(self, model: HandModel) -> float | None:
        """RMS of ``K_m theta + D_m theta' - tau`` over the run after the move: the estimate's
        free-motion error with ``model`` (N·mm)."""
        run, fit = self.run, self.fit
        if fit is None:
            return None
        n = run.index
        theta_s, dtheta = smooth_derivative(run.theta_rad[:n], run.dt_s, fit.window_ticks)
        s = slice(run.move_ticks, n)
        err = (
            model.spring_nmm_per_rad * theta_s[s]
            + model.damping_nmms_per_rad * dtheta[s]
            - run.torque_nmm[:n][s]
        )
        return float(np.sqrt(np.mean(err**2)))

    def status(self, *, plot: bool = True) -> dict[str, Any]:
        """State, progress and, once identified, the fit (true-over-model ratios too)."""
        self._ensure_fit()
        run = self.run
        out: dict[str, Any] = {
            "state": self.state,
            "progress": run.progress(),
            "elapsed_s": run.index * run.dt_s,
            "duration_s": run.n * run.dt_s,
            "reason": run.reason if run.state == "aborted" else self.error,
            "timing": self.timing,
            "applied": self.applied,
            "started_wall_s": self.started_wall_s,
            "excitation": {
                "torque_max_nmm": run.torque_max_nmm,
                "window_rad": list(run.window_rad),
                "center_rad": run.params.center_rad,
                "amplitude_rad": run.params.amplitude_rad,
            },
            "model_at_start": {
                "spring_nmm_per_rad": self.model.spring_nmm_per_rad,
                "damping_nmms_per_rad": self.model.damping_nmms_per_rad,
            },
        }
        if run.index:
            done = run.torque_nmm[: run.index]
            out["excitation"]["torque_peak_nmm"] = float(np.nanmax(np.abs(done)))
        fit = self.fit
        if fit is not None:
            out["fit"] = {
                **fit.as_dict(),
                "spring_ratio": fit.spring_nmm_per_rad / self.model.spring_nmm_per_rad,
                "damping_ratio": fit.damping_nmms_per_rad / self.model.damping_nmms_per_rad,
                "free_residual_measured_nmm": self._measured_residual,
            }
            if plot and self._plot is not None:
                out["plot"] = self._plot
        return dict(json_safe(out))
