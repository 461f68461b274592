"""Plain-text rendering of the design report (:func:`controller.design.report.design_report`)."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

_RULE = "-" * 78


def format_report(report: dict[str, Any]) -> str:
    """The report as a readable plain-text table (one section per topic)."""
    lines: list[str] = [
        "myohand design: IMC-based sensorless force control (Suzuki, Kobayashi, Hofer)",
        _RULE,
    ]
    rows = [
        ("epsilon (eq. 5)", f"{report['epsilon']:g}", ""),
        ("rho (eq. 6)", f"{report['rho']:g}", "s"),
        ("relative degrees d_i", ", ".join(str(d) for d in report["relative_degrees"]), ""),
        ("F_eps = -B^T P (eq. 4)", _matrix(report["F_eps"]), "N·mm/rad, u = F_eps x + v"),
        ("A_f = A + B F_eps (eq. 2)", _matrix(report["A_f"]), "1/s"),
        ("Q: A_Q", _matrix(report["Q"]["A"]), ""),
        ("Q: B_Q", _matrix(report["Q"]["B"]), ""),
        ("Q: C_Q", _matrix(report["Q"]["C"]), ""),
        ("Q: D_Q", _matrix(report["Q"]["D"]), ""),
    ]
    lines += _table(rows)
    lines += _wrap(str(report["inverse_note"]))
    if report.get("eq36_printed_D") is not None:
        lines += [_RULE, "eq. 36 (the hand)            printed          derived"]
        lines += _table(
            [
                ("gamma coefficient", f"{report['eq36_C']:.2f}", f"{report['eq36_C']:.2f}"),
                (
                    "feed-through D",
                    f"{report['eq36_printed_D']:.1f}",
                    f"{report['eq36_corrected_D']:.2f}",
                ),
                ("DC gain of Q Sigma_bar_f", f"{report['eq36_printed_dc_gain']:.2f}", "1"),
            ]
        )
    lines += _wrap(str(report["eq36_note"]))
    lines += [_RULE]
    lines += _table(
        [
            ("H_xihat_xi (exact model)", _tf(report["H_xihat_xi"]), ""),
            ("H_yr (exact model)", _tf(report["H_yr"]), ""),
            ("H_y_xi (exact model)", _tf(report["H_y_xi"]), ""),
            ("||Sigma_bar_f Q||_inf (eq. 30)", f"{report['loop_gain_hinf']:.6f}", ""),
        ]
    )
    lines += _wrap(str(report["loop_gain_note"]))
    lines += [_RULE]
    lines += _table(
        [
            ("eigenvalues A_e11 (eq. 26)", _eigs(report["eigenvalues_Ae11"]), "1/s"),
            ("eigenvalues A_e22 (eq. 29)", _eigs(report["eigenvalues_Ae22"]), "1/s"),
            ("eigenvalues A_e (eq. 13)", _eigs(report["eigenvalues_Ae"]), "1/s"),
            ("stable", "yes" if report["stable"] else "NO", ""),
            ("asymptotically stable", "yes" if report["asymptotically_stable"] else "no", ""),
        ]
    )
    lines += _wrap(str(report["stability_note"]))
    lines += _contact_rows(report["contact_stability"])
    true_plant = report.get("true_plant")
    if true_plant is not None:
        lines += [_RULE, "mismatched true plant"]
        lines += _table(
            [
                ("A_true, B_true", f"{_matrix(true_plant['A'])}, {_matrix(true_plant['B'])}", ""),
                ("H_xihat_xi (true plant)", _tf(true_plant["H_xihat_xi"]), ""),
                ("Fig. 1 stable", "yes" if true_plant["fig1_stable"] else "NO", ""),
                (
                    "Fig. 2 free motion stable",
                    "yes" if true_plant["fig2_free_stable"] else "NO",
                    "",
                ),
            ]
        )
        lines += _wrap(str(true_plant["note"]))
        lines += _contact_rows(true_plant["contact_stability"])
        lines += ["estimation bias:", *_wrap(str(report["estimation_bias"]["text"]))]
    return "\n".join(lines) + "\n"


def _contact_rows(sweep: Sequence[dict[str, Any]]) -> list[str]:
    head = "contact xi = -K y:  K [N·mm/rad]   max Re(eig) [1/s]   stable"
    return [head] + [
        f"{'':20}{c['stiffness_nmm_per_rad']:>12g}   {c['max_real_eigenvalue']:>17.4f}   "
        + ("yes" if c["stable"] else "NO")
        for c in sweep
    ]


def _table(rows: Sequence[tuple[str, str, str]]) -> list[str]:
    return [f"{name:<30} {value:<28} {unit}".rstrip() for name, value, unit in rows]


def _wrap(text: str, width: int = 78) -> list[str]:
    out, line = [], "  "
    for word in text.split():
        if len(line) + len(word) + 1 > width and line.strip():
            out.append(line.rstrip())
            line = "  "
        line += word + " "
    if line.strip():
        out.append(line.rstrip())
    return out


def _matrix(rows: Sequence[Sequence[float]]) -> str:
    if len(rows) == 1 and len(rows[0]) == 1:
        return f"{rows[0][0]:.6g}"
    return "[" + "; ".join(" ".join(f"{v:.5g}" for v in row) for row in rows) + "]"


def _poly(coeffs: Sequence[float]) -> str:
    deg = len(coeffs) - 1
    terms = []
    for k, c in enumerate(coeffs):
        power = deg - k
        if c == 0:
            continue
        mag = f"{abs(c):.6g}"
        var = "" if power == 0 else ("s" if power == 1 else f"s^{power}")
        body = var if (mag == "1" and var) else (f"{mag} {var}".strip())
        terms.append(("- " if c < 0 else "+ ") + body)
    text = " ".join(terms) or "0"
    return text[2:] if text.startswith("+ ") else "-" + text[2:]


def _tf(tf: dict[str, Any]) -> str:
    num, den = tf["num"], tf["den"]
    if num and isinstance(num[0], list):
        return f"{len(num)}x{len(num[0])} matrix (see --json)"
    return f"({_poly(num)}) / ({_poly(den)})"


def _eigs(pairs: Sequence[Sequence[float]]) -> str:
    scale = max([1.0] + [abs(complex(re, im)) for re, im in pairs])
    parts = []
    for re, im in pairs:
        # Rounding noise on the IMC integrator's eigenvalue at 0 is shown as 0.
        re_text = "0" if abs(re) < 1e-9 * scale else f"{re:.4g}"
        parts.append(re_text if abs(im) < 1e-9 * scale else f"{re_text}{im:+.4g}j")
    return ", ".join(parts)
