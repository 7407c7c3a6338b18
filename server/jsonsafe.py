"""JSON helpers: strict JSON has no NaN or infinity, so such floats leave as ``null``."""

from __future__ import annotations

import math
from typing import Any


def finite(value: Any) -> Any:
    """A copy of a JSON-like value with every non-finite float replaced by None."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: finite(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [finite(v) for v in value]
    return value
