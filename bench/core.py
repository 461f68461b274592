"""The fast simulator against python-control on the same closed loop.

Figures: numba warm-up (compile or cache load), cost per simulated tick, the 10 s 1 kHz
paper-grasp run as a multiple of real time, python-control's ``input_output_response`` on the
same closed loop, the speed ratio, and the difference between the two results.

The baseline is the *continuous* closed loop as a ``control.nlsys``: the same true plant
(sponge contact with its clipping, hard stops, torque saturation) and the continuous Fig. 2
controller ``(Ac, Bc, Cc, Dc)`` the discrete one is the sampled form of, integrated by
``solve_ivp`` (RK45) and read at the 1 kHz sample times. The difference therefore includes the
sampling itself (torque held per tick), not only numerical error.
"""

from __future__ import annotations

import itertools
import time

import control
import numpy as np

from controller.core.imc import discretise_force_controller
from controller.design.imc import hand_design
from controller.sim.presets import preset
from controller.sim.scenario import Scenario
from controller.sim.simulate import prepare, warm_up


def _alpha_of_t(scenario: Scenario, t: np.ndarray) -> np.ndarray:
    sp = scenario.setpoint
    alpha = np.full_like(t, sp.offset_nmm)
    for t0, e in scenario.emg.steps:
        alpha[t >= t0 - 1e-12] = sp.gain_nmm * e + sp.offset_nmm
    return alpha


def _python_control_loop(scenario: Scenario) -> control.NonlinearIOSystem:
    design = hand_design(scenario.controller.epsilon, scenario.controller.rho)
    Ac, Bc, Cc, Dc = discretise_force_controller(design, scenario.dt_s).continuous
    F = float(design.F_eps[0, 0])
    params = scenario.plant_params()
    K = 6.0 * params.k_scale
    D = 27.5 * params.c_scale
    c = params.contact
    k_o, c_o, th_c = c.effective_stiffness_nmm_per_rad, c.damping_nmms_per_rad, c.contact_rad
    k_s, lo, hi, limit = 1e5, params.theta_min_rad, params.theta_max_rad, params.torque_limit_nmm

    def torque(x: np.ndarray) -> tuple[float, float]:
        th, z = x[0], x[1:]
        v_cmd = float(Cc[1] @ z + Dc[1, 0] * th)
        u = min(max(F * th + v_cmd, -limit), limit)
        return u, u - F * th

    def theta_dot(th: float, u: float) -> float:
        num, den = u - K * th, D
        if th > th_c:
            num -= k_o * (th - th_c)
            den += c_o
        if th < lo:
            num += k_s * (lo - th)
        if th > hi:
            num -= k_s * (th - hi)
        return num / den

    def update(t: float, x: np.ndarray, alpha: np.ndarray, p: dict) -> np.ndarray:
        u, v_a = torque(x)
        w = np.array([x[0], alpha[0], v_a])
        return np.concatenate([[theta_dot(x[0], u)], Ac @ x[1:] + Bc @ w])

    def output(t: float, x: np.ndarray, alpha: np.ndarray, p: dict) -> np.ndarray:
        th = x[0]
        u, _ = torque(x)
        xi = 0.0
        if th > th_c:
            xi = min(-(k_o * (th - th_c) + c_o * theta_dot(th, u)), 0.0)
        xi_hat = float(Cc[0] @ x[1:] + Dc[0, 0] * th)
        return np.array([th, xi, xi_hat])

    return control.nlsys(
        update, output, states=1 + Ac.shape[0], inputs=["alpha"], outputs=["theta", "xi", "xi_hat"]
    )


def run() -> list[tuple[str, float | str]]:
    t0 = time.perf_counter()
    warm_up()
    warm_s = time.perf_counter() - t0
    scenario = preset("paper-grasp")
    best = np.inf
    result = None
    for _ in range(7):
        prepared = prepare(scenario)
        t0 = time.perf_counter()
        result = prepared.run()
        best = min(best, time.perf_counter() - t0)
    assert result is not None
    n = result.n_samples
    t = result.columns["t_s"]
    sys = _python_control_loop(scenario)
    t0 = time.perf_counter()
    resp = control.input_output_response(
        sys, T=t, U=_alpha_of_t(scenario, t), X0=np.zeros(sys.nstates), solve_ivp_method="RK45"
    )
    pc_s = time.perf_counter() - t0
    xi_pc = resp.outputs[1]
    step_nmm = 100.0  # the largest step of the run: the first grasp, 0 -> -100 N·mm
    diff = np.abs(result.columns["xi_true_nmm"] - xi_pc)
    settled = np.zeros(n, dtype=bool)
    steps = [s for s, _ in scenario.emg.steps] + [scenario.duration_s]
    for a, b in itertools.pairwise(steps):
        settled |= (t >= b - 0.2 * (b - a)) & (t < b)
    return [
        ("numba_warmup_s", warm_s),
        ("sim_ns_per_tick", best / n * 1e9),
        ("sim_paper_grasp_10s_s", best),
        ("sim_realtime_factor", scenario.duration_s / best),
        ("python_control_iores_s", pc_s),
        ("python_control_realtime_factor", scenario.duration_s / pc_s),
        ("speedup_vs_python_control", pc_s / best),
        ("max_diff_xi_true_pct_of_step", float(diff.max() / step_nmm * 100)),
        ("settled_diff_xi_true_pct_of_step", float(diff[settled].max() / step_nmm * 100)),
        ("baseline", "continuous control.nlsys (plant + Fig. 2 controller), solve_ivp RK45"),
    ]
