"""Validation of design_imc: every refusal is a DesignError naming the parameter."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from controller.design import DesignError, ImcDesign, design_imc, design_report, hand_design
from controller.design.imc import EPSILON_MAX, EPSILON_MIN, RHO_MAX_S, RHO_MIN_S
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


# --------------------------------------------------------------- extreme values (issue 6)
@pytest.mark.parametrize(
    ("epsilon", "rho", "name"),
    [
        (10.0, 1e-300, "rho"),  # was numpy LinAlgError from the stability check
        (0.00408, 1e-9, "rho"),
        (10.0, 1e-12, "rho"),
        (0.00408, 1e300, "rho"),  # was OverflowError
        (1e-300, 0.015, "epsilon"),
        (5e-324, 5e-324, "epsilon"),
        (1e300, 0.015, "epsilon"),  # was OverflowError
        (0.00408, 1e3 * (1 + 1e-12), "rho"),
        (1e-6 * (1 - 1e-12), 0.015, "epsilon"),
    ],
)
def test_extreme_values_are_refused_with_a_design_error(
    epsilon: float, rho: float, name: str
) -> None:
    with pytest.raises(DesignError, match=rf"^{name} must be in \[1e-06, 1000\]"):
        hand_design(epsilon=epsilon, rho=rho)


def test_the_bounds_themselves_are_accepted() -> None:
    for epsilon in (EPSILON_MIN, EPSILON_MAX):
        for rho in (RHO_MIN_S, RHO_MAX_S):
            design = hand_design(epsilon=epsilon, rho=rho)
            assert np.all(np.isfinite(design.F_eps)) and np.all(np.isfinite(design.Q.D))


def test_numerical_failure_inside_the_bounds_is_a_design_error(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # A solver that gives up (as LAPACK may on extreme numbers) surfaces as a DesignError
    # naming both parameters, not as numpy's exception.
    import controller.design.imc as imc_module

    def fail(*_args: object) -> object:
        raise np.linalg.LinAlgError("SVD did not converge")

    monkeypatch.setattr(imc_module, "approximate_inverse", fail)
    with pytest.raises(DesignError, match=r"^epsilon 0.00408, rho 0.015 s: .*did not converge"):
        hand_design()


@settings(max_examples=60, deadline=None, derandomize=True, database=None)
@given(
    log_eps=st.floats(math.log10(EPSILON_MIN), math.log10(EPSILON_MAX)),
    log_rho=st.floats(math.log10(RHO_MIN_S), math.log10(RHO_MAX_S)),
)
def test_every_accepted_design_reports_stable_or_refuses_clearly(
    log_eps: float, log_rho: float
) -> None:
    epsilon, rho = 10.0**log_eps, 10.0**log_rho
    try:
        design = hand_design(epsilon=epsilon, rho=rho)
        report: dict[str, Any] = design_report(design)
    except DesignError as exc:
        assert "epsilon" in str(exc) and "rho" in str(exc)
        return
    # For the hand every such design is stable: A_e's eigenvalues are A_f = a + b F_eps
    # (three times), -1/rho and the IMC integrator at 0 (closed form, eq. 26-29).
    a_f = float(design.A_f[0, 0])
    assert a_f < 0.0
    eig = sorted(complex(re, im).real for re, im in report["eigenvalues_Ae"])
    expected = sorted([a_f, a_f, a_f, -1.0 / rho, 0.0])
    scale = max(1.0, 1.0 / rho, abs(a_f))
    np.testing.assert_allclose(eig, expected, atol=1e-6 * scale)
    assert report["stable"] is True, (epsilon, rho, eig)
    assert report["integrator_modes"] == 1
