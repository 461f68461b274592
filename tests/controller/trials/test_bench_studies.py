"""The study benchmark's grids (``bench/studies.py``): the sizes it reports are the sizes run."""

from __future__ import annotations

import math

import pytest

from bench.studies import SIZES, study_grid
from controller.trials.sweep import SweepGrid


@pytest.mark.parametrize("n", SIZES)
def test_study_grid_has_the_reported_size(n: int) -> None:
    grid = SweepGrid(**study_grid(n))
    assert len(grid) == n == math.prod(len(v) for v in study_grid(n).values())
    c_scales = study_grid(n)["c_scale"]
    assert min(c_scales) >= 0.8 and max(c_scales) <= 1.2 and len(set(c_scales)) == len(c_scales)


def test_study_grid_refuses_other_sizes() -> None:
    with pytest.raises(ValueError, match="1000"):
        study_grid(1500)
