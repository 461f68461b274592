"""Property tests of the hot-path maths (controller.core): no input makes them raise, return
NaN/inf, or leave their documented bounds.

Deterministic: hypothesis runs derandomised with a fixed number of examples and no database.
"""

from __future__ import annotations

import functools
import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from controller.core.feedback import FeedbackMap, FeedbackParams
from controller.core.imc import discretise_force_controller, imc_step
from controller.core.setpoint import SetpointMap, SetpointParams
from controller.design import hand_design

PROPERTY = settings(
    max_examples=150,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow],
)

DT_S = 0.001
ANY_FLOAT = st.floats(allow_nan=True, allow_infinity=True, width=64)
ANGLE = st.floats(-10.0, 10.0, allow_nan=False)
TARGET = st.floats(-1000.0, 1000.0, allow_nan=False)

_DESIGNS = {
    "paper": discretise_force_controller(hand_design(), DT_S),
    "slow": discretise_force_controller(hand_design(epsilon=0.02, rho=0.08), DT_S),
}


# ---------------------------------------------------------------------------- force step
@pytest.mark.parametrize("name", sorted(_DESIGNS))
@PROPERTY
@given(
    u_limit_nmm=st.floats(0.5, 2000.0),
    inputs=st.lists(st.tuples(ANGLE, TARGET), min_size=1, max_size=300),
)
def test_imc_step_stays_finite_and_within_the_torque_limit(
    name: str, u_limit_nmm: float, inputs: list[tuple[float, float]]
) -> None:
    ctrl = _DESIGNS[name]
    arrays = ctrl.arrays()
    z = ctrl.initial_state()
    for y, alpha in inputs:
        u, xi_hat = imc_step(arrays, z, y, alpha, u_limit_nmm)
        assert math.isfinite(u) and math.isfinite(xi_hat), (y, alpha, u, xi_hat)
        assert abs(u) <= u_limit_nmm
    assert np.isfinite(z).all()


@functools.cache
def _power_norm_sum(name: str) -> float:
    """``sum_j ||Ad^j||_inf``: bounds ``||z_k||`` by it times ``sup ||Bd w||`` (stable Ad)."""
    Ad = _DESIGNS[name].Ad
    total, power = 0.0, np.eye(Ad.shape[0])
    for _ in range(200000):
        norm = float(np.linalg.norm(power, np.inf))
        total += norm
        if norm < 1e-14:
            return total
        power = power @ Ad
    raise AssertionError("Ad^j does not decay: the discrete controller is not stable")


@PROPERTY
@given(inputs=st.lists(st.tuples(ANGLE, TARGET), min_size=1, max_size=50), hold=st.integers(1, 60))
def test_imc_step_state_stays_within_its_bibo_bound(
    inputs: list[tuple[float, float]], hold: int
) -> None:
    # z' = Ad z + Bd w with w = [y, alpha, v_applied] and |v_applied| <= u_lim + |F C^-1 y|:
    # from z = 0, ||z||_inf <= sum_j ||Ad^j||_inf * ||Bd||_inf * sup ||w||_inf, whatever the
    # sequence. Each input is held for ``hold`` ticks.
    ctrl = _DESIGNS["paper"]
    u_lim = 400.0
    arrays = ctrl.arrays()
    z = ctrl.initial_state()
    w_max = max(
        max(abs(y), abs(a), u_lim + abs(float((ctrl.F_eps @ ctrl.C_inv).ravel()[0])) * abs(y))
        for y, a in inputs
    )
    bound = _power_norm_sum("paper") * float(np.linalg.norm(ctrl.Bd, np.inf)) * w_max
    for y, alpha in inputs:
        for _ in range(hold):
            imc_step(arrays, z, y, alpha, u_lim)
            assert float(np.max(np.abs(z))) <= bound * (1 + 1e-9) + 1e-9


# ---------------------------------------------------------------------------- set point
SETPOINT_PARAMS = st.builds(
    SetpointParams,
    gain_nmm=st.floats(-500.0, 0.0),
    offset_nmm=st.floats(-500.0, 0.0),
    mode=st.sampled_from(["proportional", "integrating"]),
    rise_per_s=st.floats(0.01, 50.0),
    fall_per_s=st.floats(0.01, 50.0),
    threshold_on=st.floats(0.05, 1.0),
    threshold_off=st.just(0.05),
    e_max=st.floats(0.1, 5.0),
    release_nmm=st.floats(0.0, 200.0),
    max_slew_nmm_per_s=st.floats(1.0, 1e6),
    regrasp_on_emg=st.booleans(),
)
ACTION = st.one_of(
    st.tuples(st.just("step"), ANY_FLOAT),
    st.tuples(st.just("release"), st.just(0.0)),
    st.tuples(st.just("grasp"), st.just(0.0)),
)


@PROPERTY
@given(params=SETPOINT_PARAMS, actions=st.lists(ACTION, min_size=1, max_size=300))
def test_setpoint_map_is_finite_bounded_and_slew_limited(
    params: SetpointParams, actions: list[tuple[str, float]]
) -> None:
    sp = SetpointMap(params, dt_s=DT_S)
    ends = (params.offset_nmm, params.offset_nmm + params.gain_nmm * params.e_max)
    lo = min(*ends, params.release_nmm)
    hi = max(*ends, params.release_nmm)
    step_max = params.max_slew_nmm_per_s * DT_S
    previous: float | None = None
    for kind, emg in actions:
        if kind == "release":
            sp.release()
            continue
        if kind == "grasp":
            sp.grasp()
            continue
        alpha = sp.step(emg)
        assert math.isfinite(alpha), (emg, alpha)
        assert lo - 1e-9 <= alpha <= hi + 1e-9
        assert 0.0 <= sp.e_level <= params.e_max
        if previous is not None:
            assert abs(alpha - previous) <= step_max * (1 + 1e-12) + 1e-9
        previous = alpha


@PROPERTY
@given(emg=ANY_FLOAT)
def test_setpoint_map_treats_non_finite_levels_as_rest(emg: float) -> None:
    sp = SetpointMap(SetpointParams(), dt_s=DT_S)
    alpha = sp.step(emg)
    if math.isfinite(emg):
        assert alpha == pytest.approx(-50.0 * min(max(emg, 0.0), 2.0) - 100.0)
    else:
        assert alpha == -100.0  # eq. 37 at E = 0


# ---------------------------------------------------------------------------- feedback
FEEDBACK_PARAMS = st.integers(1, 100).flatmap(
    lambda n: st.builds(
        FeedbackParams,
        full_scale_nmm=st.floats(1e-3, 1e4),
        n_steps=st.just(n),
        hysteresis=st.floats(0.0, 0.5 / n, exclude_max=True),
    )
)


@PROPERTY
@given(params=FEEDBACK_PARAMS, xs=st.lists(ANY_FLOAT, min_size=1, max_size=300))
def test_feedback_map_is_bounded_and_hysteretic(params: FeedbackParams, xs: list[float]) -> None:
    fb = FeedbackMap(params)
    n, h = params.n_steps, params.hysteresis
    for xi_hat in xs:
        level, k = fb.step(xi_hat)
        assert math.isfinite(level) and 0.0 <= level <= 1.0, (xi_hat, level)
        assert isinstance(k, int) and 0 <= k <= n
        if math.isfinite(xi_hat):
            assert level == pytest.approx(min(abs(xi_hat) / params.full_scale_nmm, 1.0))
        else:
            assert level == 0.0
        # The step is the one whose hysteresis band holds the level.
        if k < n:
            assert level <= (k + 0.5) / n + h
        if k > 0:
            assert level >= (k - 0.5) / n - h
