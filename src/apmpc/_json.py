"""JSON conversion of numpy values, shared by results and the wire format."""

from __future__ import annotations

import math

import numpy as np


def json_default(o: object) -> object:
    """``default=`` hook of :func:`json.dumps`: numpy arrays and scalars become Python values,
    non-finite floats become None (JSON has no inf or NaN)."""
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, np.floating | np.integer | np.bool_):
        v = o.item()
        return None if isinstance(v, float) and not math.isfinite(v) else v
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def sanitize(obj: object) -> object:
    """Replace non-finite floats by None, recursively (JSON has no inf or NaN)."""
    if isinstance(obj, dict):
        return {k: sanitize(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [sanitize(v) for v in obj]
    if isinstance(obj, float | np.floating) and not math.isfinite(float(obj)):
        return None
    if isinstance(obj, np.ndarray):
        return sanitize(obj.tolist())
    return obj
