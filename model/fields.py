"""Pydantic field types shared by the parameter and configuration models.

Every float must be finite (NaN and infinities are refused with a message naming the field,
by pydantic's location); ``Positive`` and ``NonNegative`` add the bound. SI units are the
callers' business: the types carry no unit.
"""

from __future__ import annotations

import math
from typing import Annotated

from pydantic import AfterValidator, BaseModel, ConfigDict, Field


def _finite(value: float) -> float:
    if not math.isfinite(value):
        raise ValueError(f"must be a finite number, got {value!r}")
    return value


Finite = Annotated[float, AfterValidator(_finite)]
Positive = Annotated[float, Field(gt=0.0), AfterValidator(_finite)]
NonNegative = Annotated[float, Field(ge=0.0), AfterValidator(_finite)]


class FrozenSection(BaseModel):
    """A section of a TOML configuration: immutable, unknown keys refused."""

    model_config = ConfigDict(frozen=True, extra="forbid")
