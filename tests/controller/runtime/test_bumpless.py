"""bumpless_state: the first tick of a (re)started controller continues xi_hat and u."""

from __future__ import annotations

import numpy as np
import pytest

from controller.core.imc import discretise_force_controller, imc_step
from controller.design import hand_design
from controller.runtime.bumpless import bumpless_state


@pytest.mark.parametrize("y_hold", ["foh", "zoh"])
@pytest.mark.parametrize(("epsilon", "rho"), [(0.00408, 0.015), (0.01, 0.03), (0.002, 0.05)])
@pytest.mark.parametrize(
    ("theta", "xi_hat", "u"), [(0.85, -150.0, 155.1), (0.0, 0.0, 0.0), (1.2, -40.0, -20.0)]
)
def test_first_tick_continues_estimate_and_torque(
    y_hold: str, epsilon: float, rho: float, theta: float, xi_hat: float, u: float
) -> None:
    ctrl = discretise_force_controller(hand_design(epsilon, rho), 1e-3, y_hold=y_hold)  # type: ignore[arg-type]
    z = bumpless_state(
        ctrl, np.array([theta]), np.array([xi_hat]), np.array([u]), np.array([-100.0])
    )
    u1, xi1 = imc_step(ctrl.arrays(), z.copy(), theta, -100.0, 1e6)
    assert u1 == pytest.approx(u, abs=1e-6)
    assert xi1 == pytest.approx(xi_hat, abs=1e-6)


def test_the_start_state_is_an_equilibrium_of_the_observer() -> None:
    """Hand at rest on an object pushing back with xi: the estimate stays at xi, tick after tick.

    Independent check with the model: a free hand held at theta by u = spring torque - xi
    (eq. 33 at rest: 0 = -2kr^2 theta + u + xi) is a real steady state of plant and observer.
    """
    design = hand_design()
    ctrl = discretise_force_controller(design, 1e-3)
    theta, xi = 0.7, -120.0
    u = 6.0 * theta - xi  # 2 k r^2 = 6 N·mm/rad
    z = bumpless_state(ctrl, np.array([theta]), np.array([xi]), np.array([u]), np.array([xi]))
    arrays = ctrl.arrays()
    F = float(design.F_eps[0, 0])
    # Feed the same applied torque every tick (the motor holds u): the estimate must not drift.
    estimates = []
    for _ in range(200):
        u_cmd, xi_hat = imc_step(arrays, z, theta, -120.0, 1e6)
        np.add(z, ctrl.Bd[:, 2] * (u - u_cmd), out=z)  # applied v = u - F x, as the loop does
        estimates.append(xi_hat)
    assert F == pytest.approx(-239.17, abs=0.01)
    np.testing.assert_allclose(estimates, xi, atol=1e-6)
