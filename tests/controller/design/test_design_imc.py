"""Validation of design_imc: every refusal is a DesignError naming the parameter."""

from __future__ import annotations

import math

import numpy as np
import pytest

from controller.design import DesignError, ImcDesign, design_imc, hand_design
from controller.plant.hand import HandModel

A1, B1, C1, _ = HandModel().state_space()


def test_hand_design_fields() -> None:
    design = hand_design()
    assert isinstance(design, ImcDesign)
    assert design.epsilon == 0.00408
    assert design.rho == 0.015
    assert design.n_states == 1 and design.n_inputs == 1
    np.testing.assert_allclose(design.A_f, design.A + design.B @ design.F_eps, rtol=1e-15)


def test_hand_design_uses_the_given_hand() -> None:
    stiff = hand_design(hand=HandModel(k_n_per_mm=0.24))
    # F = -(a + sqrt(a^2 + b^2/eps^2))/b, a = -k/c.
    a, b = -0.24 / 0.55, 1 / 27.5
    expected = -(a + math.sqrt(a * a + b * b / 0.00408**2)) / b
    assert stiff.F_eps[0, 0] == pytest.approx(expected, rel=1e-12)


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"epsilon": 0.0, "rho": 0.015}, "epsilon"),
        ({"epsilon": -0.1, "rho": 0.015}, "epsilon"),
        ({"epsilon": math.nan, "rho": 0.015}, "epsilon"),
        ({"epsilon": math.inf, "rho": 0.015}, "epsilon"),
        ({"epsilon": 0.004, "rho": 0.0}, "rho"),
        ({"epsilon": 0.004, "rho": -1.0}, "rho"),
        ({"epsilon": 0.004, "rho": math.nan}, "rho"),
        ({"epsilon": 0.004, "rho": "abc"}, "rho"),
    ],
)
def test_bad_parameters(kwargs: dict, name: str) -> None:
    with pytest.raises(DesignError, match=rf"^{name} must be a finite number > 0"):
        design_imc(A1, B1, C1, **kwargs)


def test_hand_design_bad_parameters() -> None:
    with pytest.raises(DesignError, match="epsilon"):
        hand_design(epsilon=-1.0)
    with pytest.raises(DesignError, match="rho"):
        hand_design(rho=0.0)


@pytest.mark.parametrize(
    ("A", "B", "C", "message"),
    [
        ([[math.nan]], B1, C1, r"^A contains NaN"),
        (A1, [[math.inf]], C1, r"^B contains NaN or infinite"),
        (A1, B1, [[math.nan]], r"^C contains NaN"),
        ([[1.0, 0.0]], B1, C1, r"^A must be square"),
        (A1, [[1.0], [1.0]], C1, r"^B must have 1 rows"),
        (A1, B1, [[1.0, 0.0]], r"^C must have 1 columns"),
        (np.zeros((0, 0)), B1, C1, r"^A must be a non-empty"),
        (A1, "x", C1, r"^B must be a numeric matrix"),
    ],
)
def test_bad_matrices(A: object, B: object, C: object, message: str) -> None:
    with pytest.raises(DesignError, match=message):
        design_imc(A, B, C, epsilon=0.01, rho=0.01)


def test_non_square_plant() -> None:
    A = np.diag([-1.0, -2.0])
    B = np.eye(2)
    C = np.array([[1.0, 1.0]])
    with pytest.raises(DesignError, match=r"^C: the plant must be square.*1 outputs.*2 inputs"):
        design_imc(A, B, C, epsilon=0.01, rho=0.01)


def test_uncontrollable_plant() -> None:
    A = np.diag([-1.0, -2.0])
    with pytest.raises(DesignError, match=r"^B: the plant \(A, B\) is not controllable"):
        design_imc(A, [[1.0], [0.0]], [[1.0, 1.0]], epsilon=0.01, rho=0.01)


def test_unobservable_plant() -> None:
    A = np.diag([-1.0, -2.0])
    with pytest.raises(DesignError, match=r"^C: the plant \(A, C\) is not observable"):
        design_imc(A, [[1.0], [1.0]], [[1.0, 0.0]], epsilon=0.01, rho=0.01)


def test_singular_decoupling_matrix() -> None:
    # Controllable and observable, but both outputs see the inputs identically at first order.
    A = np.array([[-1.0, 1.0], [0.0, -2.0]])
    B = np.eye(2)
    C = np.array([[1.0, 0.0], [1.0, 0.0]])
    with pytest.raises(DesignError, match=r"decoupling matrix .* is singular"):
        design_imc(A, B, C, epsilon=0.01, rho=0.01)


def test_output_without_relative_degree() -> None:
    A = np.array([[-1.0, 1.0, 0.0], [0.0, -2.0, 1.0], [0.0, 0.0, -3.0]])
    B = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    C = np.array([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]])
    with pytest.raises(DesignError, match=r"^C: output 0 is not affected by any input"):
        design_imc(A, B, C, epsilon=0.01, rho=0.01)


@pytest.mark.parametrize(
    ("C", "zero"),
    [([[-1.5, 2.5]], "2"), ([[-0.5, 1.5]], "0")],  # zeros at +2 and at 0
)
def test_non_minimum_phase_plant(C: list, zero: str) -> None:
    A = np.diag([-1.0, -3.0])
    B = np.array([[1.0], [1.0]])
    with pytest.raises(DesignError, match=rf"non-minimum phase.*{zero}") as info:
        design_imc(A, B, C, epsilon=0.01, rho=0.01)
    assert "A, B, C" in str(info.value)
