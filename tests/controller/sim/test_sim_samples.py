"""CSV form of the sample columns."""

from __future__ import annotations

import io
import math

import numpy as np
import pytest

from controller.sim.samples import SAMPLE_COLUMNS, read_csv, samples_to_csv_text, write_csv


def test_header_nan_as_empty_and_round_trip() -> None:
    cols = {name: np.array([0.1 * i for i in range(3)]) for name in SAMPLE_COLUMNS}
    cols["xi_true_nmm"] = np.array([np.nan, -1.5, np.nan])
    text = samples_to_csv_text(cols)
    lines = text.splitlines()
    assert (
        lines[0] == "t_s,emg,alpha_nmm,xi_hat_nmm,xi_true_nmm,theta_rad,torque_nmm,feedback_level"
    )
    assert lines[1].split(",")[4] == ""
    assert lines[2].split(",")[4] == "-1.5"
    back = read_csv(io.StringIO(text))
    assert math.isnan(back["xi_true_nmm"][0]) and back["xi_true_nmm"][1] == -1.5
    np.testing.assert_allclose(back["t_s"], cols["t_s"], rtol=1e-9)


def test_general_columns_integers_and_order() -> None:
    buf = io.StringIO()
    n = write_csv({"b": np.array([1, 2]), "a": np.array([1 / 3, 2.0])}, buf, names=["a", "b"])
    assert n == 2
    assert buf.getvalue() == "a,b\n0.333333333,1\n2,2\n"


def test_errors_name_the_problem() -> None:
    with pytest.raises(ValueError, match="missing columns: c"):
        samples_to_csv_text({"a": np.zeros(2)}, names=["a", "c"])
    with pytest.raises(ValueError, match="differ in length"):
        samples_to_csv_text({"a": np.zeros(2), "b": np.zeros(3)})
