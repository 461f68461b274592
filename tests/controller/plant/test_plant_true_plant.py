"""The true-plant kernel against closed-form solutions and an independent ODE solver."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp
from scipy.optimize import brentq

from controller.plant import (
    ContactParams,
    HandModel,
    TruePlantParams,
    new_plant_state,
    new_rng,
    pack_plant_params,
    plant_advance,
    plant_reset,
)
from controller.plant.contact import CONTACT_KINDS
from controller.plant.true_plant import S_MEAS, S_TAU, S_THETA, S_XI, SCALE_RANGE

K = 6.0  # 2 k r^2, N·mm/rad
D = 27.5  # 2 c r^2, N·mm·s/rad
DT = 0.001


def make(params: TruePlantParams, theta0: float = 0.0, seed: int = 0):
    p = pack_plant_params(params)
    s = new_plant_state(params)
    rng = new_rng(seed)
    plant_reset(p, s, rng, theta0)
    return p, s, rng


def run(params: TruePlantParams, torques, theta0: float = 0.0, seed: int = 0):
    p, s, rng = make(params, theta0, seed)
    theta, meas, xi = [], [], []
    for tau in torques:
        plant_advance(p, s, rng, float(tau), DT)
        theta.append(s[S_THETA])
        meas.append(s[S_MEAS])
        xi.append(s[S_XI])
    return np.array(theta), np.array(meas), np.array(xi), s


FREE = TruePlantParams(contact=ContactParams(kind="none"))


def test_free_motion_is_the_exact_first_order_response() -> None:
    tau = 3.0  # settles at 0.5 rad, inside the stops
    theta, _, xi, _ = run(FREE, [tau] * 2000)
    t = DT * np.arange(1, 2001)
    expected = tau / K * (1.0 - np.exp(-K * t / D))
    np.testing.assert_allclose(theta, expected, rtol=0, atol=1e-12)
    assert np.all(xi == 0.0)


def test_model_scales_change_the_true_plant() -> None:
    params = TruePlantParams(k_scale=1.3, c_scale=0.8, contact=ContactParams(kind="none"))
    theta, *_ = run(params, [3.0] * 500)
    k_t, d_t = 1.3 * K, 0.8 * D
    t = DT * np.arange(1, 501)
    np.testing.assert_allclose(theta, 3.0 / k_t * (1 - np.exp(-k_t * t / d_t)), atol=1e-12)


def _ode_reference(params: TruePlantParams, tau: float, t_end: float, theta0: float = 0.0):
    """Independent reference: the same physics through scipy's ODE solver (no regime logic)."""
    c = params.contact
    k_o = c.effective_stiffness_nmm_per_rad
    c_o = c.damping_nmms_per_rad

    def rhs(_t: float, th: np.ndarray) -> list[float]:
        theta = th[0]
        # in contact: (D + c_o) theta' = tau - K theta - k_o (theta - theta_c)
        if c.kind != "none" and theta > c.contact_rad:
            return [(tau - K * theta - k_o * (theta - c.contact_rad)) / (D + c_o)]
        return [(tau - K * theta) / D]

    sol = solve_ivp(rhs, (0, t_end), [theta0], rtol=1e-11, atol=1e-13, dense_output=True)
    return sol.sol


def test_crossing_into_the_sponge_within_a_tick_matches_an_ode_solver() -> None:
    params = TruePlantParams()  # sponge at 0.35 rad, 300 N·mm/rad, 0.2 N·mm·s/rad
    tau = 60.0
    theta, _, xi, _ = run(params, [tau] * 1500)
    ref = _ode_reference(params, tau, 1.5)
    t = DT * np.arange(1, 1501)
    np.testing.assert_allclose(theta, ref(t)[0], atol=2e-8)
    theta_eq = (tau + 300 * 0.35) / (K + 300)
    assert theta[-1] == pytest.approx(theta_eq, abs=1e-6)  # time constant 27.7/306 s
    # at rest the object pushes back with everything but the return spring's share
    assert xi[-1] == pytest.approx(-(tau - K * theta[-1]), rel=1e-5)


def test_rigid_object_is_stable_and_pushes_back_with_the_applied_torque() -> None:
    params = TruePlantParams(contact=ContactParams(kind="rigid"))
    theta, _, xi, _ = run(params, [150.0] * 1000)
    assert np.all(np.isfinite(theta))
    assert theta.max() < 0.35 + 150.0 / 1e5 + 1e-9  # no overshoot past the equilibrium
    assert xi[-1] == pytest.approx(-(150.0 - K * theta[-1]), rel=1e-9)


def test_hard_stops_hold_and_show_as_reflection_torque() -> None:
    closing, _, xi_c, _ = run(FREE, [100.0] * 3000)
    assert closing[-1] == pytest.approx((100 + 1e5 * 1.6) / (K + 1e5), abs=1e-9)
    assert xi_c[-1] == pytest.approx(-(100 - K * closing[-1]), rel=1e-9)
    opening, _, xi_o, _ = run(FREE, [-100.0] * 3000)
    assert opening[-1] == pytest.approx(-100 / (K + 1e5), rel=1e-6)
    assert xi_o[-1] == pytest.approx(100.0 + K * opening[-1], rel=1e-9) and xi_o[-1] > 0


def test_object_never_pulls_while_the_hand_opens_fast() -> None:
    params = TruePlantParams(contact=ContactParams(kind="sponge", damping_nmms_per_rad=50.0))
    p, s, rng = make(params, theta0=0.8)
    for _ in range(300):
        plant_advance(p, s, rng, -600.0, DT)
        if s[S_THETA] > 0.0:
            assert s[S_XI] <= 0.0
    assert s[S_THETA] < 0.35


def test_torque_saturates_at_the_limit() -> None:
    params = TruePlantParams(torque_limit_nmm=50.0, contact=ContactParams(kind="none"))
    p, s, rng = make(params)
    plant_advance(p, s, rng, 1e4, DT)
    assert s[S_TAU] == 50.0
    plant_advance(p, s, rng, -1e4, DT)
    assert s[S_TAU] == -50.0


def test_encoder_quantisation_rounds_to_counts() -> None:
    params = TruePlantParams(encoder_counts_per_rad=100.0, contact=ContactParams(kind="none"))
    theta, meas, *_ = run(params, [3.0] * 300)
    np.testing.assert_allclose(meas, np.round(theta * 100.0) / 100.0, atol=1e-15)
    assert np.max(np.abs(meas - theta)) <= 0.005 + 1e-12
    assert len(np.unique(meas)) < len(theta)


def test_sensor_delay_shifts_the_measurement_by_whole_ticks() -> None:
    params = TruePlantParams(delay_ticks=7, contact=ContactParams(kind="none"))
    theta, meas, *_ = run(params, [3.0] * 100)
    np.testing.assert_array_equal(meas[7:], theta[:-7])
    np.testing.assert_array_equal(meas[:7], 0.0)


def test_actuation_delay_in_whole_ticks_shifts_the_torque() -> None:
    torques = np.random.default_rng(1).uniform(-200.0, 400.0, 300)
    delayed = replace(FREE, actuation_delay_ticks=3.0)
    theta, *_ = run(delayed, torques)
    shifted, *_ = run(FREE, [0.0] * 3 + [*torques[:-3]])
    np.testing.assert_array_equal(theta, shifted)


def test_a_fractional_actuation_delay_splits_the_tick_exactly() -> None:
    # 1.25 ticks: each tick is driven by the command of 2 ticks ago for its first quarter,
    # then by that of 1 tick ago; the same as a plant stepped in quarter ticks whose
    # commands are held four quarters and arrive five quarters late.
    torques = np.random.default_rng(2).uniform(-200.0, 400.0, 300)
    sponge = ContactParams(kind="sponge", contact_rad=0.05)
    theta, meas, _, end = run(TruePlantParams(actuation_delay_ticks=1.25, contact=sponge), torques)
    assert end[S_TAU] == torques[-2]  # the command driving the end of the last tick
    p, s, rng = make(TruePlantParams(contact=sponge))
    quarters = [0.0] * 5 + [*np.repeat(torques, 4)]
    fine = []
    for k in range(4 * len(torques)):
        plant_advance(p, s, rng, quarters[k], DT / 4)
        if k % 4 == 3:
            fine.append(s[S_THETA])
    np.testing.assert_allclose(theta, fine, rtol=0.0, atol=1e-12)
    assert np.max(theta) > 0.2  # into the sponge and back: regime changes within the ticks
    np.testing.assert_array_equal(meas, theta)  # the delay is the actuator's, not the sensor's


def test_noise_is_seeded_gaussian_with_the_given_deviation() -> None:
    params = TruePlantParams(noise_rad=0.01, contact=ContactParams(kind="none"))
    theta, meas, *_ = run(params, [0.0] * 20000, seed=3)
    err = meas - theta
    assert abs(np.mean(err)) < 3 * 0.01 / math.sqrt(20000) * 1.5
    assert np.std(err) == pytest.approx(0.01, rel=0.03)
    _, meas_again, *_ = run(params, [0.0] * 20000, seed=3)
    _, meas_other, *_ = run(params, [0.0] * 20000, seed=4)
    np.testing.assert_array_equal(meas, meas_again)
    assert not np.array_equal(meas, meas_other)
    assert np.all(theta == 0.0)  # noise is on the sensor, not the physics


def test_coulomb_friction_holds_below_and_slips_above() -> None:
    params = TruePlantParams(coulomb_nmm=5.0, contact=ContactParams(kind="none"))
    theta, *_ = run(params, [4.0] * 500)
    assert np.all(theta == 0.0)
    theta, *_ = run(params, [8.0] * 2000)
    t = DT * np.arange(1, 2001)
    np.testing.assert_allclose(theta, (8.0 - 5.0) / K * (1 - np.exp(-K * t / D)), atol=1e-12)
    # it sticks where it stops: lowering the torque inside the friction band holds the angle
    p, s, rng = make(params, theta0=0.5)
    for _ in range(1000):
        plant_advance(p, s, rng, K * 0.5 + 4.0, DT)
    assert s[S_THETA] == 0.5


def test_defaults_are_the_paper_model() -> None:
    p = pack_plant_params(TruePlantParams(), HandModel())
    assert p[0] == pytest.approx(6.0) and p[1] == pytest.approx(27.5)


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"k_scale": 0.0}, "k_scale"),
        ({"c_scale": float("nan")}, "c_scale"),
        ({"torque_limit_nmm": -1.0}, "torque_limit_nmm"),
        ({"noise_rad": -0.1}, "noise_rad"),
        ({"encoder_counts_per_rad": -1.0}, "encoder_counts_per_rad"),
        ({"coulomb_nmm": float("inf")}, "coulomb_nmm"),
        ({"delay_ticks": 1.5}, "delay_ticks"),
        ({"delay_ticks": -1}, "delay_ticks"),
        ({"actuation_delay_ticks": -0.5}, "actuation_delay_ticks"),
        ({"actuation_delay_ticks": float("nan")}, "actuation_delay_ticks"),
        ({"actuation_delay_ticks": 1e5}, "actuation_delay_ticks"),
        ({"theta_min_rad": 1.0, "theta_max_rad": 0.5}, "theta_max_rad"),
    ],
)
def test_bad_parameters_name_the_field(kwargs: dict, field: str) -> None:
    with pytest.raises(ValueError, match=field):
        TruePlantParams(**kwargs)


def test_rng_seed_must_be_an_integer() -> None:
    with pytest.raises(ValueError, match="seed"):
        new_rng(1.5)  # type: ignore[arg-type]


# --------------------------------------------------------------- accepted ranges (issue 6)
@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"k_scale": 5e-324}, "k_scale"),  # was accepted: every tick divided by zero
        ({"c_scale": 5e-324}, "c_scale"),
        ({"k_scale": 0.19}, "k_scale"),
        ({"c_scale": 5.01}, "c_scale"),
        ({"k_scale": 100.0}, "k_scale"),
        ({"torque_limit_nmm": 1e300}, "torque_limit_nmm"),
        ({"encoder_counts_per_rad": 1e300}, "encoder_counts_per_rad"),
        ({"coulomb_nmm": 1e300}, "coulomb_nmm"),
        ({"noise_rad": 1e10}, "noise_rad"),
        ({"theta_min_rad": -1e300}, "theta_min_rad"),
        ({"theta_max_rad": 1e300}, "theta_max_rad"),
    ],
)
def test_values_outside_the_physical_range_are_refused(kwargs: dict, field: str) -> None:
    with pytest.raises(ValueError, match=rf"^{field} must be"):
        TruePlantParams(**kwargs)


def test_the_scale_bounds_themselves_are_accepted() -> None:
    lo, hi = SCALE_RANGE
    assert (lo, hi) == (0.2, 5.0)
    for k_scale, c_scale in ((lo, hi), (hi, lo)):
        TruePlantParams(k_scale=k_scale, c_scale=c_scale)


CONTACTS = st.builds(
    ContactParams,
    kind=st.sampled_from(CONTACT_KINDS),
    contact_rad=st.floats(-10.0, 10.0),
    stiffness_nmm_per_rad=st.none() | st.floats(5e-324, 1e8),
    damping_nmms_per_rad=st.floats(0.0, 1e5),
)
TORQUES = st.floats(-2e5, 2e5) | st.sampled_from([math.nan, math.inf, -math.inf])


@st.composite
def accepted_plants(draw: st.DrawFn) -> tuple[TruePlantParams, float]:
    t_min = draw(st.floats(-10.0, 9.9))
    t_max = draw(st.floats(t_min + 1e-3, 10.0))
    params = TruePlantParams(
        k_scale=draw(st.floats(*SCALE_RANGE)),
        c_scale=draw(st.floats(*SCALE_RANGE)),
        theta_min_rad=t_min,
        theta_max_rad=t_max,
        torque_limit_nmm=draw(st.floats(1e-3, 1e5)),
        encoder_counts_per_rad=draw(st.sampled_from([0.0, 1.0, 4096.0 / math.pi, 1e9])),
        coulomb_nmm=draw(st.floats(0.0, 1e4)),
        noise_rad=draw(st.floats(0.0, 1.0)),
        delay_ticks=draw(st.integers(0, 20)),
        contact=draw(CONTACTS),
    )
    return params, draw(st.floats(t_min, t_max))


def _static_angle(params: TruePlantParams, tau_nmm: float) -> float:
    """Where the hand settles under a held torque (independent: brentq on the torque balance).

    The net torque is strictly decreasing in theta (every spring pushes back), so the root
    is unique; a first-order plant approaches it monotonically and never overshoots.
    """
    c = params.contact
    k_obj, t_c = c.effective_stiffness_nmm_per_rad, c.contact_rad
    k_stop = 1e5

    def net(theta: float) -> float:
        out = tau_nmm - K * params.k_scale * theta
        if c.kind != "none" and theta > t_c:
            out -= k_obj * (theta - t_c)
        if theta < params.theta_min_rad:
            out += k_stop * (params.theta_min_rad - theta)
        if theta > params.theta_max_rad:
            out -= k_stop * (theta - params.theta_max_rad)
        return out

    return float(brentq(net, -1e12, 1e12, xtol=1e-14, rtol=1e-14))


@settings(max_examples=200, deadline=None, derandomize=True, database=None)
@given(plant=accepted_plants(), torques=st.lists(TORQUES, min_size=200, max_size=200))
def test_any_accepted_plant_stays_finite_and_within_the_stops(
    plant: tuple[TruePlantParams, float], torques: list[float]
) -> None:
    # Whatever the torques, theta stays between the start and the angles the hand settles at
    # under the full torque each way (the stops' reach, an object pressing on them included).
    params, theta0 = plant
    p, s, rng = make(params, theta0)
    limit = params.torque_limit_nmm
    lo = min(theta0, _static_angle(params, -limit))
    hi = max(theta0, _static_angle(params, limit))
    tol = 1e-9 * (1.0 + max(abs(lo), abs(hi)))
    for tau in torques:
        plant_advance(p, s, rng, tau, DT)
        theta = s[S_THETA]
        assert math.isfinite(theta) and math.isfinite(s[S_XI]) and math.isfinite(s[S_MEAS])
        assert lo - tol <= theta <= hi + tol, (theta, lo, hi)
        assert abs(s[S_TAU]) <= limit


def test_a_non_finite_torque_counts_as_zero() -> None:
    params = TruePlantParams(contact=ContactParams(kind="none"))
    p, s, rng = make(params, 0.5)
    plant_advance(p, s, rng, math.nan, DT)
    assert s[S_TAU] == 0.0
    # Free decay of the return spring over one tick: theta = 0.5 exp(-K/D dt).
    assert s[S_THETA] == pytest.approx(0.5 * math.exp(-K / D * DT), rel=1e-12)
