"""Validation shared by the generators' parameter dataclasses: finite floats, signs, one message."""

from __future__ import annotations

import math
from dataclasses import fields
from typing import Any

import numpy as np

from ..core.errors import ParameterError


def as_float(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float, np.floating, np.integer)):
        raise ParameterError(f"{name} must be a number, got {value!r}")
    out = float(value)
    if not math.isfinite(out):
        raise ParameterError(f"{name} must be finite, got {value!r}")
    return out


def positive(name: str, value: float) -> None:
    if value <= 0.0:
        raise ParameterError(f"{name} must be > 0, got {value!r}")


def non_negative(name: str, value: float) -> None:
    if value < 0.0:
        raise ParameterError(f"{name} must be >= 0, got {value!r}")


def coerce_floats(obj: Any, skip: tuple[str, ...] = ()) -> None:
    """Turn every numeric field of a frozen dataclass into a finite float (or raise)."""
    for f in fields(obj):
        if f.name in skip:
            continue
        object.__setattr__(obj, f.name, as_float(f.name, getattr(obj, f.name)))
