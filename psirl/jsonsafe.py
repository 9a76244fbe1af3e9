"""Plain JSON from what psirl computes: the one cleaner every JSON writer uses (JSON has no NaN)."""

from __future__ import annotations

import math
from typing import Any

__all__ = ["jsonsafe"]


def jsonsafe(value: Any, *, nonfinite_as_none: bool = True) -> Any:
    """``value`` as plain JSON data: NumPy/JAX scalars and arrays become Python numbers and lists, NaN and
    infinities become ``None`` (``nonfinite_as_none=False`` keeps them, for files only Python reads back), tuples
    become lists, dict keys become strings; recursively. Anything else is returned as it is (``json.dumps`` then
    rejects what it cannot write)."""
    if value is None or isinstance(value, str | bool):
        return value
    if isinstance(value, dict):
        return {str(k): jsonsafe(v, nonfinite_as_none=nonfinite_as_none) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [jsonsafe(v, nonfinite_as_none=nonfinite_as_none) for v in value]
    if hasattr(value, "tolist") and callable(value.tolist):  # NumPy / JAX arrays and scalars
        return jsonsafe(value.tolist(), nonfinite_as_none=nonfinite_as_none)
    if isinstance(value, int):
        return int(value)
    if isinstance(value, float):
        return float(value) if math.isfinite(value) or not nonfinite_as_none else None
    return value
