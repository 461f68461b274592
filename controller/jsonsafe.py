"""JSON-safe conversion: the one place that turns numpy values and non-finite floats into
what ``json.dumps(..., allow_nan=False)`` accepts (JSON has no NaN: they become ``null``)."""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np


def json_safe(value: Any) -> Any:
    """``value`` with mappings and sequences copied as dicts (string keys) and lists, numpy
    arrays and scalars as Python values, and every non-finite float replaced by ``None``."""
    if isinstance(value, Mapping):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    if isinstance(value, np.ndarray):
        return json_safe(value.tolist())
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value
