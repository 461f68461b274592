"""Bounds for numbers, defined once: field types for pydantic models and dataclasses, and
a check for plain arguments. A bad value raises ``pydantic.ValidationError`` or
``ValueError`` (the former subclasses the latter), naming the field or argument."""

from __future__ import annotations

from typing import Annotated, Any

from pydantic import Field, TypeAdapter, ValidationError

FiniteFloat = Annotated[float, Field(allow_inf_nan=False)]
"""A finite float (NaN and infinities refused)."""
PositiveFloat = Annotated[float, Field(gt=0, allow_inf_nan=False)]
"""A finite float > 0."""
NonNegativeFloat = Annotated[float, Field(ge=0, allow_inf_nan=False)]
"""A finite float >= 0."""

_POSITIVE = TypeAdapter(PositiveFloat)


def require_positive(name: str, value: Any) -> float:
    """``value`` as a float when it is a finite number > 0, else ``ValueError`` naming
    ``name``. Booleans and strings are refused."""
    if isinstance(value, bool) or not isinstance(value, int | float):
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}")
    try:
        return float(_POSITIVE.validate_python(value))
    except ValidationError:
        raise ValueError(f"{name} must be a finite number > 0, got {value!r}") from None
