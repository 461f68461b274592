"""The design report (``myohand design``, ``GET /api/design``): a JSON-ready dict and a table.

:func:`design_report` collects the numbers of eqs 2-36 for a design (and, optionally, a
mismatched true plant); :func:`format_report` renders that dict as plain text. The dict has
only plain ``float``/``int``/``bool``/``str``/``None``/lists/dicts (no numpy types, no NaN).

Keys (docs/design.md §7 and more): ``epsilon``, ``rho``, ``relative_degrees``, ``F_eps``, ``A_f``,
``Q`` (``A``, ``B``, ``C``, ``D``), ``eq36_printed_D``, ``eq36_corrected_D``, ``eq36_C``,
``eq36_printed_dc_gain``, ``eq36_note``, ``H_xihat_xi`` / ``H_yr`` / ``H_y_xi`` (``num``,
``den``; flat lists for one input, ``[i][j]`` nested lists otherwise), ``loop_gain_hinf``,
``eigenvalues_Ae`` / ``eigenvalues_Ae11`` / ``eigenvalues_Ae22`` (``[re, im]`` pairs),
``stable``, ``asymptotically_stable``, ``integrator_modes``, ``stability_note``,
``contact_stability``, ``poles``, ``zeros``, ``bode`` and, with a true plant,
``true_plant`` and ``estimation_bias``.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import cast

import control
import numpy as np

from controller.design.augmented import augmented_system
from controller.design.inverse import invariant_zeros
from controller.design.report_text import format_report
from controller.design.stability import classify, contact_sweep
from controller.design.structures import fig1_closed_loop, fig2_closed_loop, true_plant_matrices
from controller.design.transfer import (
    H_xihat_xi,
    H_y_xi,
    H_yr,
    dc_gain,
    loop_gain_hinf,
    loop_gain_hinf_control,
    model_sigma_f,
)
from controller.design.types import DesignError, ImcDesign, Matrix
from controller.jsonsafe import json_safe
from controller.plant.hand import HandModel

__all__ = ["design_report", "format_report"]

TruePlant = HandModel | tuple[Matrix, Matrix, Matrix]

#: Contact stiffnesses (N·mm/rad) at which the closed loop with ``xi = -K y`` is checked.
DEFAULT_CONTACT_STIFFNESSES = (1.0, 10.0, 100.0, 1000.0, 10000.0)
#: Bode grid: 100 log-spaced points, 0.1 .. 1e4 rad/s.
BODE_OMEGA_RAD_S = np.logspace(-1, 4, 100)
#: Log grid (10 points per decade, 0.1 .. 1e6 N·mm/rad) for the stable-contact threshold.
CRITICAL_STIFFNESS_GRID = np.logspace(-1, 6, 71)
#: Angle at which the steady-state estimation bias is quoted, rad.
BIAS_EXAMPLE_THETA_RAD = 1.0


def design_report(
    design: ImcDesign,
    *,
    true_plant: TruePlant | None = None,
    contact_stiffnesses_nmm_per_rad: Sequence[float] = DEFAULT_CONTACT_STIFFNESSES,
) -> dict[str, object]:
    """The design report as a JSON-serialisable dict.

    Parameters
    ----------
    design : ImcDesign
    true_plant : HandModel or (A, B, C), optional
        A mismatched true plant (same number of states as the model); adds ``true_plant``
        and ``estimation_bias``.
    contact_stiffnesses_nmm_per_rad : sequence of float
        Stiffnesses ``K`` of a linear contact ``xi = -K y`` for the stability sweep.

    Raises
    ------
    DesignError
        If the numerics fail (an eigenvalue or linear solve that does not converge, an
        overflow); the message names ``epsilon`` and ``rho``, never a numpy exception.
    """
    try:
        with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
            return _design_report(design, true_plant, contact_stiffnesses_nmm_per_rad)
    except DesignError as exc:
        if str(exc).startswith("epsilon "):
            raise
        raise DesignError(f"epsilon {design.epsilon:g}, rho {design.rho:g} s: {exc}") from exc
    except (np.linalg.LinAlgError, ValueError, ArithmeticError) as exc:
        raise DesignError(
            f"epsilon {design.epsilon:g}, rho {design.rho:g} s: the design report cannot be "
            f"computed, the design is numerically ill-conditioned ({exc!r})"
        ) from exc


def _design_report(
    design: ImcDesign,
    true_plant: TruePlant | None,
    contact_stiffnesses_nmm_per_rad: Sequence[float],
) -> dict[str, object]:
    m = design.n_inputs
    aug = augmented_system(design)
    verdict = classify(aug.A_e, expected_integrators=m)
    fig1 = fig1_closed_loop(design)
    fig2 = fig2_closed_loop(design)
    h_est = H_xihat_xi(design)
    hinf = loop_gain_hinf(design)
    report: dict[str, object] = {
        "epsilon": design.epsilon,
        "rho": design.rho,
        "n_states": design.n_states,
        "n_inputs": m,
        "relative_degrees": list(design.relative_degrees),
        "F_eps": design.F_eps.tolist(),
        "A_f": design.A_f.tolist(),
        "Q": design.Q.as_lists(),
        "Q_order": int(design.Q.A.shape[0]),
        "inverse_note": (
            "Q is built as the right inverse Sigma_bar_f Q = diag((rho s + 1)^-d_i), which is "
            "proper for row (output) relative degrees. Eq. 6 writes the left form "
            "Q Sigma_bar_f = diag(...); the two coincide for SISO and diagonal plants, and the "
            "left form is only guaranteed proper there. For a coupled plant "
            "H_xihat_xi = Q Sigma_bar_f = Sigma_bar_f^-1 diag(...) Sigma_bar_f (I at DC)."
        ),
        **_eq36(design),
        "H_xihat_xi": _tf_json(h_est),
        "H_yr": _tf_json(H_yr(design)),
        "H_y_xi": _tf_json(H_y_xi(design)),
        "loop_gain_hinf": hinf,
        "loop_gain_hinf_control_norm": loop_gain_hinf_control(design),
        "loop_gain_hinf_method": (
            "largest singular value on a frequency grid incl. DC, refined by bounded search; "
            "control.norm(sys, 'inf') (scipy Hamiltonian bisection, slycot not needed) is "
            "given as a cross-check (accurate to ~1e-6 because the peak is at DC)"
        ),
        "loop_gain_note": (
            f"||C (sI - A_f)^-1 B Q||_inf = {hinf:.6f}: C (sI - A_f)^-1 B Q = "
            "diag((rho s + 1)^-d_i) is exactly 1 at DC, so eq. 30's '< 1' does not hold and "
            "the small-gain theorem proves nothing here; the eigenvalues below are the evidence."
        ),
        "eigenvalues_Ae": _eigs(aug.A_e),
        "eigenvalues_Ae11": _eigs(aug.A_e11),
        "eigenvalues_Ae22": _eigs(aug.A_e22),
        "stable": verdict.stable,
        "asymptotically_stable": verdict.asymptotically_stable,
        "integrator_modes": verdict.n_zero,
        "stability_note": (
            f"A_e has {verdict.n_zero} eigenvalue(s) at 0 (expected {m}: the IMC integrator of "
            "A_e11, which drives the true reflection torque to alpha) and the others at real "
            f"part <= {verdict.max_real:.4g} 1/s; 'stable' means no eigenvalue in the open right "
            "half-plane and only those semisimple zeros on the axis. With a contact xi = -K y "
            "(K > 0) the loop is asymptotically stable, see contact_stability."
        ),
        "contact_stability": contact_sweep(fig2, contact_stiffnesses_nmm_per_rad),
        "contact_note": (
            "contact_stability closes xi = -K y (a linear spring on every output, no object "
            "damping, which would only add damping) around the Fig. 2 loop."
        ),
        "poles": {
            "plant": _eigs(design.A),
            "A_f": _eigs(design.A_f),
            "Q": _eigs(design.Q.A),
            "fig1": _eigs(fig1.A),
            "fig2": _eigs(fig2.A),
        },
        "zeros": [
            [float(z.real), float(z.imag)] for z in invariant_zeros(design.A, design.B, design.C)
        ],
        "bode": _bode(design, None),
    }
    if true_plant is not None:
        A_t, B_t, C_t = _true_matrices(design, true_plant)
        report["true_plant"] = _true_plant_section(
            design, A_t, B_t, C_t, contact_stiffnesses_nmm_per_rad
        )
        report["estimation_bias"] = _estimation_bias(design, A_t, B_t, C_t)
        report["bode"] = _bode(design, (A_t, B_t, C_t))
    return cast(dict[str, object], json_safe(report))


def _true_matrices(design: ImcDesign, plant: TruePlant) -> tuple[Matrix, Matrix, Matrix]:
    if isinstance(plant, HandModel):
        A, B, C, _D = plant.state_space()
        return true_plant_matrices(design, A, B, C)
    return true_plant_matrices(design, *plant)


def _eq36(design: ImcDesign) -> dict[str, object]:
    """Eq. 36 as printed and as derived, for a first-order SISO plant (the hand)."""
    if design.n_states != 1 or design.n_inputs != 1:
        return {
            "eq36_printed_D": None,
            "eq36_corrected_D": None,
            "eq36_C": None,
            "eq36_printed_dc_gain": None,
            "eq36_note": "eq. 36 is the hand's formula (first-order SISO plant); not applicable.",
        }
    rho = design.rho
    gain = float(design.C[0, 0] * design.B[0, 0])  # 1 / (2 c r^2) for the hand
    a_f = float(design.A_f[0, 0])
    damping = 1.0 / gain  # 2 c r^2
    spring_minus_f = -a_f / gain  # 2 k r^2 - F_eps
    c36 = spring_minus_f / rho - damping / rho**2
    printed_d = damping / rho**2
    corrected_d = damping / rho
    sigma_dc = gain / -a_f
    printed_dc = (c36 * rho + printed_d) * sigma_dc
    corrected_dc = (c36 * rho + corrected_d) * sigma_dc
    derived_d = float(design.Q.D[0, 0])
    note = (
        f"Eq. 36 prints the feed-through as 2cr^2/rho^2 = {printed_d:.1f}; that is a typo. "
        f"The realisation derived from the model has D = 2cr^2/rho = {derived_d:.2f} "
        f"(formula: {corrected_d:.2f}), with gamma coefficient (2kr^2 - F)/rho - 2cr^2/rho^2 "
        f"= {c36:.2f}. With the printed D, Q Sigma_bar_f has DC gain {printed_dc:.2f} instead "
        f"of 1 ({corrected_dc:.6f} with the corrected D), i.e. it is not an approximate "
        "inverse; the corrected one gives Q Sigma_bar_f = 1/(rho s + 1)."
    )
    return {
        "eq36_printed_D": printed_d,
        "eq36_corrected_D": corrected_d,
        "eq36_C": c36,
        "eq36_printed_dc_gain": printed_dc,
        "eq36_note": note,
    }


def _true_plant_section(
    design: ImcDesign,
    A_t: Matrix,
    B_t: Matrix,
    C_t: Matrix,
    stiffnesses: Sequence[float],
) -> dict[str, object]:
    m = design.n_inputs
    fig1 = fig1_closed_loop(design, A_t, B_t, C_t)
    fig2 = fig2_closed_loop(design, A_t, B_t, C_t)
    v1 = classify(fig1.A)
    v2 = classify(fig2.A, expected_integrators=m)
    sweep = contact_sweep(fig2, stiffnesses)
    fine = contact_sweep(fig2, CRITICAL_STIFFNESS_GRID.tolist())
    unstable = [c["stiffness_nmm_per_rad"] for c in fine if not c["stable"]]
    stable_above = (
        None
        if fine[-1]["stable"] is not True
        else (
            float(min(k for k in CRITICAL_STIFFNESS_GRID if k > max(unstable))) if unstable else 0.0
        )
    )
    return {
        "A": A_t.tolist(),
        "B": B_t.tolist(),
        "C": C_t.tolist(),
        "fig1_stable": v1.asymptotically_stable,
        "fig1_max_real_eigenvalue": v1.max_real,
        "fig2_free_stable": v2.stable,
        "fig2_free_max_real_eigenvalue": float(np.max(np.linalg.eigvals(fig2.A).real)),
        "contact_stability": sweep,
        "stable_contact_above_nmm_per_rad": stable_above,
        "H_xihat_xi": _tf_json(H_xihat_xi(design, A_t, B_t, C_t)),
        "H_yr": _tf_json(H_yr(design, A_t, B_t, C_t)),
        "H_y_xi": _tf_json(H_y_xi(design, A_t, B_t, C_t)),
        "note": (
            "Fig. 2 with this true plant is "
            + ("stable" if v2.stable else "UNSTABLE")
            + " in free motion; with a linear contact it is asymptotically stable for "
            + (", ".join(f"{s['stiffness_nmm_per_rad']:g}" for s in sweep if s["stable"]) or "none")
            + " of the checked stiffnesses (N·mm/rad)"
            + (
                "."
                if stable_above is None
                else f"; on a 1e-1..1e6 grid (10 points per decade) it is stable for every "
                f"contact stiffness >= {stable_above:.3g} N·mm/rad."
            )
        ),
    }


def _estimation_bias(design: ImcDesign, A_t: Matrix, B_t: Matrix, C_t: Matrix) -> dict[str, object]:
    """DC estimation error with a mismatched plant.

    Fig. 1: ``H_xihat_xi(0) = I`` even with mismatch (``Q(0) = Sigma_bar_f(0)^-1``), so the
    DC gain minus 1 is ~0. Fig. 2 at steady state: ``xi_hat = alpha`` and
    ``xi_hat - xi = (Sigma_bar_f(0)^-1 - Sigma_f(0)^-1) y`` — a bias proportional to the
    output (for the hand, ``(2 k r^2 - 2 k_true r^2) theta``; the damping does not enter).
    """
    fig1 = fig1_closed_loop(design, A_t, B_t, C_t)
    m = design.n_inputs
    fig1_stable = classify(fig1.A).asymptotically_stable
    h0 = dc_gain(fig1[m:, m:])
    sigma_model = dc_gain(model_sigma_f(design))
    a_ft = A_t + B_t @ design.F_eps
    sigma_true = dc_gain(control.ss(a_ft, B_t, C_t, np.zeros((m, m))))
    per_output = np.linalg.inv(sigma_model) - np.linalg.inv(sigma_true)
    example = per_output @ np.full(m, BIAS_EXAMPLE_THETA_RAD)
    dc_minus_1 = h0 - np.eye(m)
    return {
        "dc_gain_minus_1": _scalar_or_list(dc_minus_1),
        "fig1_stable": fig1_stable,
        "steady_state_bias_per_output": _scalar_or_list(per_output),
        "example_output": BIAS_EXAMPLE_THETA_RAD,
        "example_bias_nmm": _scalar_or_list(example),
        "text": (
            f"Fig. 1: DC gain of H_xihat_xi minus 1 = {np.max(np.abs(dc_minus_1)):.3g} (the IMC "
            "estimate is unbiased at DC even with a mismatched plant). Fig. 2 (the hand's loop) "
            "settles at xi_hat = alpha with xi_hat - xi_true = B_bias y, B_bias = "
            f"{_short(per_output)} (N·mm per output unit, rad for the hand); at y = "
            f"{BIAS_EXAMPLE_THETA_RAD:g} that is {_short(example)} N·mm. "
            "Only stiffness mismatch biases the estimate; damping mismatch changes the transient "
            "and, if the true damping is lower, can destabilise the free loop (see true_plant)."
        ),
    }


def _bode(design: ImcDesign, true_plant: tuple[Matrix, Matrix, Matrix] | None) -> dict[str, object]:
    """Bode data of ``H_xihat_xi`` (exact model, and the true plant when given).

    For one input: ``magnitude_db`` / ``phase_deg`` lists; for m inputs: one list per
    diagonal channel.
    """
    omega = BODE_OMEGA_RAD_S
    out: dict[str, object] = {"frequency_rad_s": omega.tolist(), "transfer": "H_xihat_xi"}
    plants: list[tuple[str, tuple[Matrix, Matrix, Matrix] | None]] = [("", None)]
    if true_plant is not None:
        plants.append(("_true_plant", true_plant))
    m = design.n_inputs
    for suffix, plant in plants:
        fig1 = fig1_closed_loop(design, *(plant if plant is not None else (None, None, None)))
        resp = fig1[m:, m:](1j * omega, squeeze=False)
        mags = [(20.0 * np.log10(np.abs(resp[i, i]))).tolist() for i in range(m)]
        phases = [np.degrees(np.unwrap(np.angle(resp[i, i]))).tolist() for i in range(m)]
        out["magnitude_db" + suffix] = mags[0] if m == 1 else mags
        out["phase_deg" + suffix] = phases[0] if m == 1 else phases
    return out


def _tf_json(tf: control.TransferFunction) -> dict[str, object]:
    num = [
        [np.asarray(tf.num[i][j], dtype=float).tolist() for j in range(tf.ninputs)]
        for i in range(tf.noutputs)
    ]
    den = [
        [np.asarray(tf.den[i][j], dtype=float).tolist() for j in range(tf.ninputs)]
        for i in range(tf.noutputs)
    ]
    if tf.ninputs == 1 and tf.noutputs == 1:
        return {"num": num[0][0], "den": den[0][0]}
    return {"num": num, "den": den}


def _eigs(A: Matrix) -> list[list[float]]:
    eig = np.linalg.eigvals(np.asarray(A, dtype=float)) if np.size(A) else np.array([])
    ordered = sorted(eig, key=lambda z: (-z.real, z.imag))
    return [[float(z.real), float(z.imag)] for z in ordered]


def _scalar_or_list(M: np.ndarray) -> object:
    arr = np.asarray(M, dtype=float)
    return float(arr.reshape(-1)[0]) if arr.size == 1 else arr.tolist()


def _short(M: np.ndarray) -> str:
    arr = np.asarray(M, dtype=float)
    if arr.size == 1:
        return f"{float(arr.reshape(-1)[0]):.4g}"
    return np.array2string(arr, precision=4)
