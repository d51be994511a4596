"""Comparing a C stepper with its Python reference: the same floats, or the same error."""

from __future__ import annotations

import math
from typing import Any, Callable


def same_bits(a: Any, b: Any) -> bool:
    """Equal element for element, NaN where NaN, the same sign of zero and the same types."""
    if isinstance(a, tuple) and isinstance(b, tuple):
        return len(a) == len(b) and all(same_bits(x, y) for x, y in zip(a, b))
    if type(a) is not type(b):
        return False
    if isinstance(a, float):
        if math.isnan(a) or math.isnan(b):
            return math.isnan(a) and math.isnan(b)
        return a == b and math.copysign(1.0, a) == math.copysign(1.0, b)
    return a == b


def outcome(f: Callable[..., Any], *args: Any) -> tuple[str, Any]:
    """``("ok", f(*args))`` or ``(exception type name, message)``: what a caller sees."""
    try:
        return "ok", f(*args)
    except (ArithmeticError, ValueError) as exc:
        return type(exc).__name__, str(exc)
