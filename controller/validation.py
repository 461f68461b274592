"""Bounds for numbers, defined once: field types for pydantic models and dataclasses, and
checks for plain arguments and the hand-written ``__post_init__`` of the frozen parameter
dataclasses (they are packed into numba kernels' arrays, so they stay stdlib dataclasses).
A bad value raises ``pydantic.ValidationError`` or ``ValueError`` (the former subclasses the
latter; a caller may ask for its own subclass, e.g. ``DesignError``), naming the field."""

from __future__ import annotations

import math
import numbers
from typing import Annotated, Any

from pydantic import Field

FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]
"""A finite float (NaN and infinities refused)."""
PositiveFloat = Annotated[float, Field(gt=0, allow_inf_nan=False)]
"""A finite float > 0."""
NonNegativeFloat = Annotated[float, Field(ge=0, allow_inf_nan=False)]
"""A finite float >= 0."""


def _number(value: Any) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, bool)


def require_finite(name: str, value: Any, *, error: type[ValueError] = ValueError) -> float:
    """``value`` as a float when it is a finite real number (not a bool), else ``error``."""
    if not _number(value) or not math.isfinite(value):
        raise error(f"{name} must be a finite number, got {value!r}")
    return float(value)


def require_positive(name: str, value: Any, *, error: type[ValueError] = ValueError) -> float:
    """``value`` as a float when it is a finite real number > 0, else ``error`` naming
    ``name``. Booleans and strings are refused."""
    if not _number(value) or not (math.isfinite(value) and value > 0):
        raise error(f"{name} must be a finite number > 0, got {value!r}")
    return float(value)


def require_bounded(
    name: str,
    value: Any,
    *,
    minimum: float = -math.inf,
    maximum: float = math.inf,
    strict: bool = False,
    error: type[ValueError] = ValueError,
) -> float:
    """A finite number ``>= minimum`` (``> minimum`` with ``strict``) and ``<= maximum``."""
    out = require_finite(name, value, error=error)
    if out < minimum or (strict and out == minimum):
        relation = ">" if strict else ">="
        raise error(f"{name} must be {relation} {minimum:g}, got {value!r}")
    if out > maximum:
        raise error(f"{name} must be <= {maximum:g}, got {value!r}")
    return out


def require_in_range(name: str, value: Any, lo: float, hi: float, unit: str = "") -> float:
    """A finite number in ``[lo, hi]`` (the message names the interval and its unit)."""
    out = require_finite(name, value)
    if not lo <= out <= hi:
        raise ValueError(f"{name} must be in [{lo:g}, {hi:g}]{unit}, got {value!r}")
    return out
