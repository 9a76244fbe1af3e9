"""Plain JSON from what psirl computes: the one cleaner every JSON writer uses (JSON has no NaN)."""

from __future__ import annotations

import math
from typing import Any

__all__ = ["jsonsafe"]


def jsonsafe(value: Any) -> Any:
    """``value`` as plain JSON data: NumPy/JAX scalars and arrays become Python numbers and lists, NaN and
    infinities become ``None``, tuples become lists, dict keys become strings; recursively. Anything else is
    returned as it is (``json.dumps`` then rejects what it cannot write)."""
    if value is None or isinstance(value, str | bool):
        return value
    if isinstance(value, dict):
        return {str(k): jsonsafe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [jsonsafe(v) for v in value]
    if hasattr(value, "tolist") and callable(value.tolist):  # NumPy / JAX arrays and scalars
        return jsonsafe(value.tolist())
    if isinstance(value, int):
        return int(value)
    if isinstance(value, float):
        return float(value) if math.isfinite(value) else None
    return value
