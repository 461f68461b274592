"""F_eps (eqs 3-5) against the paper's number, the scalar closed form and control.lqr."""

from __future__ import annotations

import math

import control
import numpy as np
import pytest

from controller.design import DesignError, hand_design, lqr_gain
from controller.plant.hand import HandModel


def test_hand_gain_matches_paper_and_closed_form() -> None:
    design = hand_design()
    hand = HandModel()
    # Scalar Riccati: 2 a P - b^2 P^2 + 1/eps^2 = 0 -> F = -(a + sqrt(a^2 + b^2/eps^2)) / b.
    a, b, eps = hand.a, hand.b, 0.00408
    closed_form = -(a + math.sqrt(a * a + b * b / eps**2)) / b
    assert design.F_eps.shape == (1, 1)
    assert design.F_eps[0, 0] == pytest.approx(-239.17, abs=0.05)
    assert design.F_eps[0, 0] == pytest.approx(closed_form, rel=1e-12)
    assert design.A_f[0, 0] == pytest.approx(-8.915, abs=5e-4)


@pytest.mark.parametrize("epsilon", [0.00408, 0.05, 1.0])
def test_mimo_gain_matches_control_lqr(epsilon: float) -> None:
    A = np.array([[0.0, 1.0, 0.0], [-2.0, -0.5, 1.0], [0.3, 0.0, -1.0]])
    B = np.array([[0.0, 0.0], [1.0, 0.2], [0.0, 1.0]])
    C = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    K, _S, _E = control.lqr(A, B, C.T @ C / epsilon**2, np.eye(2))
    F = lqr_gain(A, B, C, epsilon)
    assert F.shape == (2, 3)
    np.testing.assert_allclose(F, -K, rtol=1e-7, atol=1e-9)
    # u = F x stabilises the plant.
    assert np.max(np.linalg.eigvals(A + B @ F).real) < 0


def test_gain_grows_as_epsilon_shrinks() -> None:
    mags = [abs(hand_design(epsilon=e).F_eps[0, 0]) for e in (0.1, 0.01, 0.001)]
    assert mags[0] < mags[1] < mags[2]


@pytest.mark.parametrize("epsilon", [0.0, -1.0, math.nan, math.inf, "abc", True])
def test_bad_epsilon_names_the_parameter(epsilon: object) -> None:
    A, B, C, _ = HandModel().state_space()
    with pytest.raises(DesignError, match="epsilon"):
        lqr_gain(A, B, C, epsilon)  # type: ignore[arg-type]
