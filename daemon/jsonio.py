"""JSON as every part of the daemon writes it: full precision, never NaN (docs/reference.md: JSON
numbers are printed at full precision)."""

from __future__ import annotations

import json
import math
from typing import Any


def dumps(obj: Any) -> str:
    """JSON at full precision; non-finite numbers (never valid JSON) become null."""
    return json.dumps(_finite(obj), allow_nan=False)


def encode(obj: Any) -> bytes:
    """Compact JSON bytes at full precision: the C encoder directly when ``obj`` is plain
    finite JSON (the loop's records, a decoded request), :func:`dumps` otherwise (numpy
    values, NaN or infinity become null); the walk of :func:`_finite` over every element
    in Python costs more than the encoding itself."""
    try:
        return json.dumps(obj, allow_nan=False, separators=(",", ":")).encode()
    except (TypeError, ValueError):
        return dumps(obj).encode()


def _finite(obj: Any) -> Any:
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    if hasattr(obj, "tolist"):  # numpy arrays and scalars
        return _finite(obj.tolist())
    return obj
