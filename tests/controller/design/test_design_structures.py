"""Fig. 1 / Fig. 2 builders against the paper's augmented system and a direct ODE integration."""

from __future__ import annotations

import control
import numpy as np
import pytest
import scipy.integrate
import scipy.linalg

from controller.design import (
    DesignError,
    augmented_system,
    design_imc,
    fig1_closed_loop,
    fig2_closed_loop,
    hand_design,
    with_contact,
)
from controller.plant.hand import HandModel

A2 = np.array([[-1.0, 0.0, 0.0], [0.0, -2.0, 1.0], [0.5, 0.0, -3.0]])
B2 = np.array([[1.0, 0.0], [0.0, 0.0], [0.0, 1.0]])
C2 = np.array([[1.0, 1.0, 0.0], [0.0, 1.0, 0.0]])


@pytest.mark.parametrize(
    "design",
    [hand_design(), design_imc(A2, B2, C2, epsilon=0.05, rho=0.02)],
    ids=["hand", "mimo"],
)
def test_fig2_is_eq13_in_other_coordinates(design) -> None:  # type: ignore[no-untyped-def]
    # Builder state z = (x, x_bar, mu, x_til, eta); eq. 13 state x_e = (x, e, x_til, mu, eta)
    # with e = x - x_bar. With x_e = P z the matrices must be similar through P.
    n, n_q = design.n_states, design.Q.A.shape[0]
    m = design.n_inputs
    fig2 = fig2_closed_loop(design)
    aug = augmented_system(design)
    I_n, I_q = np.eye(n), np.eye(n_q)
    Z = np.zeros
    P = np.block(
        [
            [I_n, Z((n, n)), Z((n, n_q)), Z((n, n)), Z((n, n_q))],
            [I_n, -I_n, Z((n, n_q)), Z((n, n)), Z((n, n_q))],
            [Z((n, n)), Z((n, n)), Z((n, n_q)), I_n, Z((n, n_q))],
            [Z((n_q, n)), Z((n_q, n)), I_q, Z((n_q, n)), Z((n_q, n_q))],
            [Z((n_q, n)), Z((n_q, n)), Z((n_q, n_q)), Z((n_q, n)), I_q],
        ]
    )
    P_inv = np.linalg.inv(P)
    scale = np.abs(aug.A_e).max()
    np.testing.assert_allclose(P @ fig2.A @ P_inv, aug.A_e, atol=1e-10 * scale)
    np.testing.assert_allclose(P @ fig2.B[:, :m], aug.B_e_alpha, atol=1e-12)
    np.testing.assert_allclose(P @ fig2.B[:, m:], aug.B_e_xi, atol=1e-12)
    np.testing.assert_allclose(fig2.C[:m] @ P_inv, aug.C_ey, atol=1e-12)
    np.testing.assert_allclose(
        fig2.C[m : 2 * m] @ P_inv, aug.C_e_xihat, atol=1e-12 * np.abs(aug.C_e_xihat).max()
    )
    eig_fig2 = np.sort_complex(np.linalg.eigvals(fig2.A))
    eig_ae = np.sort_complex(np.linalg.eigvals(aug.A_e))
    # Repeated eigenvalues (A_f appears three times) are only accurate to ~eps^(1/3).
    np.testing.assert_allclose(eig_fig2, eig_ae, atol=1e-3 * np.abs(eig_ae).max())


def test_labels_and_shapes() -> None:
    design = design_imc(A2, B2, C2, epsilon=0.05, rho=0.02)
    fig1, fig2 = fig1_closed_loop(design), fig2_closed_loop(design)
    assert fig1.input_labels == ["r[0]", "r[1]", "xi[0]", "xi[1]"]
    assert fig1.output_labels == ["y[0]", "y[1]", "xi_hat[0]", "xi_hat[1]"]
    assert fig2.input_labels == ["alpha[0]", "alpha[1]", "xi[0]", "xi[1]"]
    assert fig2.output_labels[-2:] == ["u[0]", "u[1]"]
    assert fig2.nstates == 3 * 3 + 2 * design.Q.A.shape[0]


def test_fig1_exact_model_tracks_and_estimates() -> None:
    design = design_imc(A2, B2, C2, epsilon=0.05, rho=0.02)
    fig1 = fig1_closed_loop(design)
    assert np.max(np.linalg.eigvals(fig1.A).real) < 0
    dc = fig1.D - fig1.C @ np.linalg.solve(fig1.A, fig1.B)
    np.testing.assert_allclose(dc[:2, :2], np.eye(2), atol=1e-9)  # y / r
    np.testing.assert_allclose(dc[:2, 2:], np.zeros((2, 2)), atol=1e-9)  # y / xi
    np.testing.assert_allclose(dc[2:, 2:], np.eye(2), atol=1e-9)  # xi_hat / xi


def test_fig2_with_contact_regulates_true_force_to_alpha() -> None:
    design = hand_design()
    stiffness = 80.0  # N·mm/rad, a sponge
    closed = with_contact(fig2_closed_loop(design), stiffness)
    assert np.max(np.linalg.eigvals(closed.A).real) < 0
    dc = closed.D - closed.C @ np.linalg.solve(closed.A, closed.B)  # per unit alpha
    y, xi_hat = dc[0, 0], dc[1, 0]
    assert -stiffness * y == pytest.approx(1.0, rel=1e-9)  # xi_true = alpha
    assert xi_hat == pytest.approx(1.0, rel=1e-9)


def test_fig2_mismatched_stiffness_biases_the_estimate() -> None:
    design = hand_design()
    true = HandModel().scaled(1.3, 1.0)
    A_t, B_t, C_t, _ = true.state_space()
    stiffness = 80.0
    closed = with_contact(fig2_closed_loop(design, A_t, B_t, C_t), stiffness)
    assert np.max(np.linalg.eigvals(closed.A).real) < 0
    dc = closed.D - closed.C @ np.linalg.solve(closed.A, closed.B)
    y, xi_hat = dc[0, 0], dc[1, 0]
    xi_true = -stiffness * y
    assert xi_hat == pytest.approx(1.0, rel=1e-9)
    # Steady state: xi_hat - xi = (2 k r^2 - 2 k_true r^2) theta.
    spring_error = HandModel().spring_nmm_per_rad - true.spring_nmm_per_rad
    assert xi_hat - xi_true == pytest.approx(spring_error * y, rel=1e-9)


def _direct_fig2_rhs(design, hand_true: HandModel, stiffness: float, alpha: float):  # type: ignore[no-untyped-def]
    """The five scalar ODEs of docs/design.md §5, written out, with eq. 36 (corrected) as Q."""
    hand = HandModel()
    rho, F = design.rho, design.F_eps[0, 0]
    a_f, b = hand.a + hand.b * F, hand.b
    c36 = (hand.spring_nmm_per_rad - F) / rho - hand.damping_nmms_per_rad / rho**2
    d36 = hand.damping_nmms_per_rad / rho

    def rhs(_t: float, s: np.ndarray) -> list[float]:
        x, x_bar, mu, x_til, eta = s
        xi = -stiffness * x
        xi_hat = c36 * mu + d36 * (x - x_bar)
        v = c36 * eta + d36 * (x - x_til) - xi_hat
        u = F * x + v
        return [
            hand_true.a * x + hand_true.b * (u + xi),
            a_f * x_bar + b * v,
            -mu / rho + (x - x_bar),
            a_f * x_til + b * (alpha - xi_hat),
            -eta / rho + (x - x_til),
        ]

    return rhs


@pytest.mark.parametrize("scales", [(1.0, 1.0), (1.3, 0.8)])
def test_fig2_builder_matches_direct_integration(scales: tuple[float, float]) -> None:
    design = hand_design()
    true = HandModel().scaled(*scales)
    A_t, B_t, C_t, _ = true.state_space()
    stiffness, alpha = 2000.0, -100.0
    closed = with_contact(fig2_closed_loop(design, A_t, B_t, C_t), stiffness)
    t = np.linspace(0.0, 1.0, 201)
    resp = control.forced_response(closed, t, np.full_like(t, alpha))
    direct = scipy.integrate.solve_ivp(
        _direct_fig2_rhs(design, true, stiffness, alpha),
        (0.0, 1.0),
        np.zeros(5),
        t_eval=t,
        method="LSODA",
        rtol=1e-10,
        atol=1e-12,
    )
    y = np.asarray(resp.outputs)[0]
    np.testing.assert_allclose(y, direct.y[0], rtol=1e-6, atol=1e-8 * np.max(np.abs(y)))


def test_mismatch_with_low_true_damping_destabilises_free_fig2() -> None:
    # -20 % damping: Fig. 2 in free motion (xi external) has eigenvalues in the right
    # half-plane, while Fig. 1 stays stable. The direct ODEs of docs/design.md §5 are linear, so
    # their matrix (columns = rhs at unit states, no contact, alpha = 0) is an independent
    # construction of the builder's.
    design = hand_design()
    true = HandModel().scaled(1.0, 0.8)
    A_t, B_t, C_t, _ = true.state_space()
    rhs = _direct_fig2_rhs(design, true, 0.0, 0.0)
    direct = np.column_stack([rhs(0.0, e) for e in np.eye(5)])
    built = fig2_closed_loop(design, A_t, B_t, C_t).A
    np.testing.assert_allclose(built, direct, rtol=1e-12, atol=1e-9)
    assert np.max(np.linalg.eigvals(direct).real) > 1.0
    assert np.max(np.linalg.eigvals(fig1_closed_loop(design, A_t, B_t, C_t).A).real) < 0


def test_discretised_builder_is_zoh() -> None:
    design = hand_design()
    cont = fig2_closed_loop(design)
    disc = fig2_closed_loop(design, dt_s=1e-3)
    assert disc.dt == pytest.approx(1e-3)
    np.testing.assert_allclose(disc.A, scipy.linalg.expm(cont.A * 1e-3), rtol=1e-9, atol=1e-12)
    with pytest.raises(DesignError, match="dt_s"):
        fig1_closed_loop(design, dt_s=-1.0)


def test_true_plant_shape_is_checked() -> None:
    design = hand_design()
    with pytest.raises(DesignError, match="A_true must have the model's shape"):
        fig2_closed_loop(design, A_true=np.eye(2))
    with pytest.raises(DesignError, match="B_true contains NaN"):
        fig1_closed_loop(design, B_true=[[np.nan]])
