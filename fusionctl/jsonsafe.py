"""Plain JSON values from numpy-laden results (metrics.json, timing.json, registration.json)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np


def json_safe(obj: Any, *, digits: int | None = None) -> Any:
    """``obj`` with NaN/inf as None, numpy scalars and arrays as plain numbers and lists.

    ``digits``: round floats to that many significant digits (a result whose last bits
    depend on the BLAS thread count stays byte-stable); None keeps them exact.
    """
    if isinstance(obj, dict):
        return {k: json_safe(v, digits=digits) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v, digits=digits) for v in obj]
    if isinstance(obj, np.ndarray):
        return json_safe(obj.tolist(), digits=digits)
    if isinstance(obj, (np.bool_, bool)):
        return bool(obj)
    if isinstance(obj, (np.floating, float)):
        if not math.isfinite(obj):
            return None
        return float(obj) if digits is None else float(f"{float(obj):.{digits}g}")
    if isinstance(obj, np.integer):
        return int(obj)
    return obj
