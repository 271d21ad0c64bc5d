"""Input checks shared by the public constructors (scipy style: check early, say what is wrong).

Every function raises :class:`apmpc.errors.InputError` with ``key`` set to the argument's name;
scenario loading adds the file and the TOML section.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from pathlib import Path
from types import UnionType
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from .errors import InputError

Array = NDArray[np.float64]


def _describe_shape(a: np.ndarray) -> str:
    return "x".join(str(s) for s in a.shape) if a.ndim else "a scalar"


def _numeric_array(value: ArrayLike, key: str) -> np.ndarray:
    """``value`` as an array of real numbers: text (even numeric text), booleans, tables and
    ragged lists are refused; float conversion happens here only."""
    if isinstance(value, str | bytes | dict | bool | np.bool_):
        raise InputError(f"expected numbers, got {_short(value)}", key=key)
    if isinstance(value, list | tuple):       # numpy would turn True into 1.0 silently
        stack: list[object] = [value]
        while stack:
            item = stack.pop()
            if isinstance(item, list | tuple):
                stack.extend(item)
            elif isinstance(item, bool | np.bool_ | str | bytes | dict) or item is None:
                raise InputError(f"expected numbers, got {_short(value)}", key=key)
    try:
        raw = np.asarray(value)
    except (TypeError, ValueError, OverflowError, RecursionError):
        raise InputError(f"expected numbers (a number, a list or a list of equally long "
                         f"rows), got {_short(value)}", key=key) from None
    if raw.dtype.kind == "O":
        flat = raw.reshape(-1)
        if not all(isinstance(v, int | float | np.integer | np.floating)
                   and not isinstance(v, bool) for v in flat):
            raise InputError(f"expected numbers (a number, a list or a list of equally long "
                             f"rows), got {_short(value)}", key=key)
    elif raw.dtype.kind not in "iuf":
        raise InputError(f"expected numbers, got {_short(value)}", key=key)
    try:
        return raw.astype(float)
    except (TypeError, ValueError, OverflowError):
        raise InputError(f"expected numbers representable as floats, got {_short(value)}",
                         key=key) from None


def _short(value: object, limit: int = 60) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[:limit] + "..."


def as_float_array(value: ArrayLike, key: str) -> Array:
    """Convert to a float array, refusing text, booleans, ragged lists, NaN and inf."""
    arr = _numeric_array(value, key)
    if not np.all(np.isfinite(arr)):
        raise InputError("contains NaN or inf; every entry must be a finite number", key=key)
    return arr


def as_matrix(value: ArrayLike, key: str, shape: tuple[int | None, int | None] = (None, None)
              ) -> Array:
    """A finite 2-D float array; scalars become 1x1. ``shape`` entries of None are free."""
    arr = as_float_array(value, key)
    if arr.ndim == 0:
        arr = arr.reshape(1, 1)
    if arr.ndim != 2:
        raise InputError(f"expected a matrix (list of rows), got an array of shape "
                         f"{_describe_shape(arr)}", key=key)
    rows, cols = shape
    if (rows is not None and arr.shape[0] != rows) or (cols is not None and arr.shape[1] != cols):
        want = "x".join("?" if s is None else str(s) for s in shape)
        raise InputError(f"expected shape {want}, got {_describe_shape(arr)}", key=key)
    return arr


def square_matrix(value: ArrayLike, key: str) -> Array:
    """A finite square float matrix (see :func:`as_matrix`); scalars become 1x1."""
    arr = as_matrix(value, key)
    if arr.shape[0] != arr.shape[1]:
        raise InputError(f"expected a square matrix, got shape {_describe_shape(arr)}", key=key)
    return arr


def as_vector(value: ArrayLike, key: str, size: int | None = None) -> Array:
    """A finite 1-D float array; a scalar is broadcast when ``size`` is given."""
    arr = as_float_array(value, key)
    if arr.ndim == 0 and size is not None:
        arr = np.full(size, float(arr))
    arr = arr.reshape(-1) if arr.ndim == 2 and 1 in arr.shape else arr
    if arr.ndim != 1:
        raise InputError(f"expected a vector, got an array of shape {_describe_shape(arr)}",
                         key=key)
    if size is not None and arr.size != size:
        raise InputError(f"expected {size} entries, got {arr.size}", key=key)
    return arr


def as_bound_vector(value: ArrayLike, key: str, size: int) -> Array:
    """Like :func:`as_vector` but infinite entries are allowed (an absent bound)."""
    arr = _numeric_array(value, key)
    if np.any(np.isnan(arr)):
        raise InputError("contains NaN", key=key)
    if arr.ndim == 0:
        arr = np.full(size, float(arr))
    arr = arr.reshape(-1) if arr.ndim == 2 and 1 in arr.shape else arr
    if arr.ndim != 1:
        raise InputError(f"expected a vector, got an array of shape {_describe_shape(arr)}",
                         key=key)
    if arr.size != size:
        raise InputError(f"expected {size} entries, got {arr.size}", key=key)
    return arr


def finite_box(lo: ArrayLike, hi: ArrayLike, size: int, lo_key: str, hi_key: str
               ) -> tuple[Array, Array]:
    """A bounded box ``lo <= hi``: two finite vectors of ``size`` entries (see
    :func:`as_vector`; scalars are broadcast), ``lo`` checked first."""
    lo_a, hi_a = as_vector(lo, lo_key, size), as_vector(hi, hi_key, size)
    bad = np.nonzero(lo_a > hi_a)[0]
    if bad.size:
        j = int(bad[0])
        raise InputError(f"{lo_key}[{j + 1}] = {lo_a[j]:g} is above {hi_key}[{j + 1}] = "
                         f"{hi_a[j]:g}", key=lo_key)
    return lo_a, hi_a


def positive_scalar(value: object, key: str, *, allow_zero: bool = False) -> float:
    """A finite number > 0 (or >= 0)."""
    v = finite_number(value, key)
    if v < 0 or (v == 0 and not allow_zero):
        raise InputError(f"expected a number {'>=' if allow_zero else '>'} 0, got {v:g}", key=key)
    return v


def in_interval(value: object, key: str, low: float, high: float, *, closed: str = "[]") -> float:
    """A finite number in an interval; ``closed`` is one of "[]", "[)", "(]", "()"."""
    if isinstance(value, bool) or not isinstance(value, int | float | np.floating | np.integer):
        raise InputError(f"expected a number, got {_short(value)}", key=key)
    try:
        v = float(value)
    except OverflowError:
        v = math.inf
    lo_ok = v >= low if closed[0] == "[" else v > low
    hi_ok = v <= high if closed[1] == "]" else v < high
    if not (np.isfinite(v) and lo_ok and hi_ok):
        raise InputError(f"expected a number in {closed[0]}{low:g}, {high:g}{closed[1]}, "
                         f"got {v:g}", key=key)
    return v


def positive_int(value: object, key: str, *, minimum: int = 1) -> int:
    """An integer >= minimum."""
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        if isinstance(value, float) and value.is_integer():
            value = int(value)
        else:
            raise InputError(f"expected an integer, got {_short(value)}", key=key)
    if value < minimum:
        raise InputError(f"expected an integer >= {minimum}, got {value}", key=key)
    return int(value)


def symmetric_psd(value: ArrayLike, key: str, n: int, *, definite: bool) -> Array:
    """A symmetric positive (semi-)definite n x n matrix; scalars mean multiples of I_n and
    1-D arrays of length n mean diagonal matrices."""
    arr = as_float_array(value, key)
    if arr.ndim == 0:
        arr = float(arr) * np.eye(n)
    elif arr.ndim == 1 and arr.size == n:
        arr = np.diag(arr)
    arr = as_matrix(arr, key, (n, n))
    scale = max(1.0, float(np.max(np.abs(arr))))
    if not np.allclose(arr, arr.T, rtol=0.0, atol=1e-10 * scale):
        i, j = np.unravel_index(np.argmax(np.abs(arr - arr.T)), arr.shape)
        raise InputError(f"must be symmetric, but entry ({i + 1},{j + 1}) = {arr[i, j]:g} "
                         f"differs from ({j + 1},{i + 1}) = {arr[j, i]:g}", key=key)
    arr = 0.5 * (arr + arr.T)
    lam_min = float(np.linalg.eigvalsh(arr)[0])
    if definite and lam_min <= 1e-12 * scale:
        raise InputError(f"must be positive definite, but its smallest eigenvalue is "
                         f"{lam_min:.3g}", key=key)
    if not definite and lam_min < -1e-10 * scale:
        raise InputError(f"must be positive semi-definite, but it is indefinite (smallest "
                         f"eigenvalue {lam_min:.3g})", key=key)
    return arr


def choice(value: object, key: str, options: Sequence[str]) -> str:
    """One of a list of names."""
    if not isinstance(value, str) or value not in options:
        raise InputError(f"expected one of {', '.join(repr(o) for o in options)}, got "
                         f"{_short(value)}", key=key)
    return value


def seed(value: object, key: str) -> int:
    """A random seed: an integer in [0, 2**63)."""
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise InputError(f"expected a non-negative integer seed, got {_short(value)}", key=key)
    if not 0 <= int(value) < 2**63:
        raise InputError(f"expected a non-negative integer seed below 2**63, got {value}",
                         key=key)
    return int(value)


def boolean(value: object, key: str) -> bool:
    """true or false (no other value stands for one)."""
    if not isinstance(value, bool | np.bool_):
        raise InputError(f"expected true or false, got {_short(value)}", key=key)
    return bool(value)


def names(value: object, key: str, size: int) -> list[str]:
    """A list of ``size`` labels (strings)."""
    if not isinstance(value, list | tuple) or not all(isinstance(v, str) for v in value):
        raise InputError(f"expected a list of {size} strings, got {_short(value)}", key=key)
    if len(value) != size:
        raise InputError(f"expected {size} names, got {len(value)}", key=key)
    return list(value)


def units(value: object, key: str, size: int) -> list[str]:
    """A list of ``size`` units of measurement (strings, "" for none), e.g. ``["m", "m/s"]``."""
    if not isinstance(value, list | tuple) or not all(isinstance(v, str) for v in value):
        raise InputError(f"expected a list of {size} strings (units such as \"m\" or "
                         f"\"rad/s\"), got {_short(value)}", key=key)
    if len(value) != size:
        raise InputError(f"expected {size} units, one per {'state' if 'state' in key else 'input'}"
                         f", got {len(value)}", key=key)
    return list(value)


def instance(value: object, key: str, kinds: type | UnionType | tuple[type, ...], what: str
             ) -> Any:
    """``value`` when it is one of ``kinds`` (``what`` names them, e.g. "a LinearModel or
    NonlinearModel"); only Python hands over objects, so the source is ``"argument"``."""
    if not isinstance(value, kinds):
        raise InputError(f"expected {what}, got {type(value).__name__}", key=key,
                         source="argument")
    return value


def file_path(value: object, key: str) -> str:
    """A file or directory name given from Python: a ``str`` or an ``os.PathLike``."""
    name = os.fspath(value) if isinstance(value, os.PathLike) else value
    if not isinstance(name, str):
        raise InputError(f"expected a path (str or os.PathLike), got {type(value).__name__}",
                         key=key, source="argument")
    return name


def not_below_a_file(path: os.PathLike[str] | None, key: str, *, directory: bool = False
                     ) -> None:
    """Refuse a path below an existing file (``afile/x.json``), or, for a ``directory``
    path, one that is a file: one line naming the key and the file ("--plots: 'afile' is a
    file, not a directory") instead of the OS's "Not a directory"."""
    if path is None:
        return
    p = Path(path)
    candidates = [p, *p.parents] if directory else list(p.parents)
    blocking = next((c for c in candidates if c.exists()), None)
    if blocking is not None and not blocking.is_dir():
        raise InputError(f"{str(blocking)!r} is a file, not a directory", key=key)


def finite_number(value: object, key: str) -> float:
    """A finite real number (not a boolean, not text)."""
    if isinstance(value, bool) or not isinstance(value, int | float | np.floating | np.integer):
        raise InputError(f"expected a number, got {_short(value)}", key=key)
    try:
        v = float(value)
    except OverflowError:
        raise InputError(f"expected a number representable as a float, got {value}",
                         key=key) from None
    if not math.isfinite(v):
        raise InputError("must be finite", key=key)
    return v
