"""Vectorised natural interval extension of CasADi SX functions.

:func:`interval_eval` walks the instruction list of a ``casadi.Function`` built from SX and
replaces every operation by its interval counterpart, for many boxes at once: every work
variable holds two numpy arrays ``lo, hi`` of shape ``(B,)``.  The result encloses the range of
the function over each box (the *enclosure property*): for every point ``x`` with
``lo <= x <= hi`` the function value lies in ``[lo_out, hi_out]``.

Soundness under floating point
------------------------------
- Correctly rounded IEEE operations (``+ - * / sqrt``) are widened outward by one ulp
  (``np.nextafter``); sums use the error-free TwoSum test, so exact sums are not widened.
- Library elementary functions (``sin``, ``exp``, ``pow``, ...) are widened outward by
  ``TRANSCENDENTAL_ULPS`` ulps and clipped to their mathematical range (``|sin| <= 1``, ...).
  This assumes numpy's elementary functions are accurate to fewer ulps than that (glibc and
  numpy's SIMD kernels are documented at <= 4 ulp).
- Negation, ``fabs``, ``fmin``, ``fmax``, ``sign``, doubling and copies are exact.
- Any NaN (``inf - inf``, ``0 * inf``) becomes ``[-inf, inf]``.  Domain violations give
  ``[-inf, inf]``: division by an interval containing 0, ``log``/``sqrt``/non-integer powers of
  an interval reaching below 0, ``asin``/``acos`` outside ``[-1, 1]``, ``tan`` across a pole.
- Unsupported operations raise :class:`NotImplementedError` naming the operation.
"""

from __future__ import annotations

from collections.abc import Callable

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike

from ..errors import InputError

__all__ = ["TRANSCENDENTAL_ULPS", "interval_eval", "supported_operations"]

TRANSCENDENTAL_ULPS = 8
"""Outward widening, in ulps, of results of library elementary functions."""

_INF = np.inf
_TWO_PI = 2.0 * np.pi
_HALF_PI_UP = np.nextafter(np.pi / 2, np.inf)
_Interval = tuple[np.ndarray, np.ndarray]
#: A numpy function of one array (np.exp, np.sin, ...).
_Ufunc = Callable[[np.ndarray], np.ndarray]
#: An interval extension of one elementary function.
_Operation = Callable[[_Interval], _Interval]


def _op_names() -> dict[int, str]:
    return {getattr(ca, k): k for k in dir(ca) if k.startswith("OP_")}


_OP_NAMES = _op_names()


# --- rounding helpers -------------------------------------------------------------------------

def _down(x: np.ndarray, k: int = 1) -> np.ndarray:
    for _ in range(k):
        x = np.nextafter(x, -_INF)
    return x


def _up(x: np.ndarray, k: int = 1) -> np.ndarray:
    for _ in range(k):
        x = np.nextafter(x, _INF)
    return x


def _widen(lo: np.ndarray, hi: np.ndarray, k: int = 1) -> _Interval:
    return _down(lo, k), _up(hi, k)


def _clean(lo: np.ndarray, hi: np.ndarray) -> _Interval:
    """Replace NaN bounds by infinite ones (sound catch-all)."""
    bad = np.isnan(lo) | np.isnan(hi)
    if np.any(bad):
        lo = np.where(bad, -_INF, lo)
        hi = np.where(bad, _INF, hi)
    return lo, hi


def _whole_where(mask: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> _Interval:
    if np.any(mask):
        lo = np.where(mask, -_INF, lo)
        hi = np.where(mask, _INF, hi)
    return lo, hi


def _elementary(fun: _Ufunc, lo: np.ndarray, hi: np.ndarray, increasing: bool = True
                ) -> _Interval:
    """Image of a monotone library function, widened by ``TRANSCENDENTAL_ULPS``."""
    with np.errstate(all="ignore"):
        a, b = fun(lo), fun(hi)
    if not increasing:
        a, b = b, a
    return _widen(a, b, TRANSCENDENTAL_ULPS)


# --- arithmetic -------------------------------------------------------------------------------

def _add(x: _Interval, y: _Interval) -> _Interval:
    def rounded_sum(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        s = a + b  # TwoSum (Knuth): s + err == a + b exactly when finite
        bp = s - a
        err = (a - (s - bp)) + (b - bp)
        return s, err

    with np.errstate(all="ignore"):
        s_lo, e_lo = rounded_sum(x[0], y[0])
        s_hi, e_hi = rounded_sum(x[1], y[1])
    lo = np.where(e_lo < 0, _down(s_lo), s_lo)
    hi = np.where(e_hi > 0, _up(s_hi), s_hi)
    # non-finite s: err is NaN, so keep a one-ulp widening there
    lo = np.where(np.isnan(e_lo), _down(s_lo), lo)
    hi = np.where(np.isnan(e_hi), _up(s_hi), hi)
    return lo, hi


def _neg(x: _Interval) -> _Interval:
    return -x[1], -x[0]


def _mul(x: _Interval, y: _Interval) -> _Interval:
    with np.errstate(all="ignore"):
        p = np.stack([x[0] * y[0], x[0] * y[1], x[1] * y[0], x[1] * y[1]])
        lo = np.fmin.reduce(p, axis=0)  # 0 * inf = NaN is ignored: the product is 0
        hi = np.fmax.reduce(p, axis=0)
    return _widen(lo, hi)


def _div(x: _Interval, y: _Interval) -> _Interval:
    with np.errstate(all="ignore"):
        q = np.stack([x[0] / y[0], x[0] / y[1], x[1] / y[0], x[1] / y[1]])
        lo = np.fmin.reduce(q, axis=0)
        hi = np.fmax.reduce(q, axis=0)
    lo, hi = _widen(lo, hi)
    return _whole_where((y[0] <= 0) & (y[1] >= 0), lo, hi)


def _sq(x: _Interval) -> _Interval:
    lo, hi = x
    with np.errstate(all="ignore"):
        a, b = lo * lo, hi * hi
    mn, mx = np.minimum(a, b), np.maximum(a, b)
    mn = np.where((lo <= 0) & (hi >= 0), 0.0, mn)
    mn, mx = _widen(mn, mx)
    return np.maximum(mn, 0.0), mx


def _fabs(x: _Interval) -> _Interval:
    lo, hi = x
    a, b = np.abs(lo), np.abs(hi)
    mn = np.where((lo <= 0) & (hi >= 0), 0.0, np.minimum(a, b))
    return mn, np.maximum(a, b)


def _sqrt(x: _Interval) -> _Interval:
    lo, hi = x
    with np.errstate(all="ignore"):
        a, b = _widen(np.sqrt(lo), np.sqrt(hi))
    a = np.maximum(a, 0.0)
    return _whole_where(lo < 0, a, b)


def _exp(x: _Interval) -> _Interval:
    lo, hi = _elementary(np.exp, *x)
    return np.maximum(lo, 0.0), hi


def _log(x: _Interval) -> _Interval:
    lo, hi = _elementary(np.log, *x)
    lo = np.where(x[0] == 0, -_INF, lo)
    return _whole_where(x[0] < 0, lo, hi)


def _log1p(x: _Interval) -> _Interval:
    lo, hi = _elementary(np.log1p, *x)
    lo = np.where(x[0] == -1, -_INF, lo)
    return _whole_where(x[0] < -1, lo, hi)


def _contains_grid(lo: np.ndarray, hi: np.ndarray, offset: float, period: float) -> np.ndarray:
    """Whether [lo, hi] (conservatively) contains a point offset + k * period."""
    slack = 1e-9 * (1.0 + np.maximum(np.abs(lo), np.abs(hi)))
    with np.errstate(all="ignore"):
        k = np.ceil((lo - slack - offset) / period)
        return offset + k * period <= hi + slack


def _periodic(fun: _Ufunc, x: _Interval, max_at: float, min_at: float) -> _Interval:
    """Image of sin or cos: endpoint values, plus +-1 where an extremum is inside."""
    lo, hi = x
    with np.errstate(all="ignore"):
        a, b = fun(lo), fun(hi)
    mn, mx = _widen(np.minimum(a, b), np.maximum(a, b), TRANSCENDENTAL_ULPS)
    wide = ~(hi - lo < _TWO_PI) | ~(np.abs(lo) < 1e15) | ~(np.abs(hi) < 1e15)
    mx = np.where(wide | _contains_grid(lo, hi, max_at, _TWO_PI), 1.0, mx)
    mn = np.where(wide | _contains_grid(lo, hi, min_at, _TWO_PI), -1.0, mn)
    return np.clip(mn, -1.0, 1.0), np.clip(mx, -1.0, 1.0)


def _sin(x: _Interval) -> _Interval:
    return _periodic(np.sin, x, np.pi / 2, -np.pi / 2)


def _cos(x: _Interval) -> _Interval:
    return _periodic(np.cos, x, 0.0, np.pi)


def _tan(x: _Interval) -> _Interval:
    lo, hi = x
    out_lo, out_hi = _elementary(np.tan, lo, hi)
    pole = (~(hi - lo < np.pi) | ~(np.abs(lo) < 1e15) | ~(np.abs(hi) < 1e15)
            | _contains_grid(lo, hi, np.pi / 2, np.pi))
    return _whole_where(pole, out_lo, out_hi)


def _clipped(fun: _Ufunc, lim_lo: float, lim_hi: float, increasing: bool = True
             ) -> _Operation:
    def op(x: _Interval) -> _Interval:
        lo, hi = _elementary(fun, *x, increasing=increasing)
        return np.clip(lo, lim_lo, lim_hi), np.clip(hi, lim_lo, lim_hi)
    return op


def _domain_11(fun: _Ufunc, increasing: bool) -> _Operation:
    base = _clipped(fun, -_INF, _INF, increasing)

    def op(x: _Interval) -> _Interval:
        lo, hi = base(x)
        return _whole_where((x[0] < -1) | (x[1] > 1), lo, hi)
    return op


def _cosh(x: _Interval) -> _Interval:
    lo, hi = x
    with np.errstate(all="ignore"):
        a, b = np.cosh(lo), np.cosh(hi)
    mn = np.where((lo <= 0) & (hi >= 0), 1.0, np.minimum(a, b))
    mn, mx = _widen(mn, np.maximum(a, b), TRANSCENDENTAL_ULPS)
    return np.maximum(mn, 1.0), mx


def _pow_const(x: _Interval, p: float) -> _Interval:
    """x ** p for a constant exponent p."""
    lo, hi = x
    if p == 0:
        return np.ones_like(lo), np.ones_like(hi)
    if p == 1:
        return lo, hi
    if p == 2:
        return _sq(x)
    with np.errstate(all="ignore"):
        a, b = np.power(lo, p), np.power(hi, p)
    mn, mx = np.minimum(a, b), np.maximum(a, b)
    has0 = (lo <= 0) & (hi >= 0)
    whole = np.zeros(lo.shape, bool)
    if float(p).is_integer():
        if p > 0 and int(p) % 2 == 0:
            mn = np.where(has0, 0.0, mn)
        elif p < 0:
            whole = has0
    else:
        whole = lo < 0 if p > 0 else lo <= 0
    mn, mx = _widen(mn, mx, TRANSCENDENTAL_ULPS)
    if float(p).is_integer() and p > 0 and int(p) % 2 == 0:
        mn = np.maximum(mn, 0.0)
    return _whole_where(whole, mn, mx)


def _pow(x: _Interval, y: _Interval) -> _Interval:
    """x ** y; a constant exponent is handled exactly, otherwise exp(y log x) with x > 0."""
    if np.all(y[0] == y[1]) and np.unique(y[0]).size == 1:
        return _pow_const(x, float(y[0].flat[0]))
    lo, hi = _exp(_mul(y, _log(x)))
    return _whole_where(x[0] <= 0, lo, hi)


def _sign(x: _Interval) -> _Interval:
    return np.sign(x[0]), np.sign(x[1])


def _hypot(x: _Interval, y: _Interval) -> _Interval:
    return _sqrt(_add(_sq(x), _sq(y)))


_UNARY = {
    ca.OP_NEG: _neg,
    ca.OP_SQ: _sq,
    ca.OP_TWICE: lambda x: (2.0 * x[0], 2.0 * x[1]),
    ca.OP_INV: lambda x: _div((np.ones_like(x[0]), np.ones_like(x[0])), x),
    ca.OP_SQRT: _sqrt,
    ca.OP_FABS: _fabs,
    ca.OP_SIGN: _sign,
    ca.OP_EXP: _exp,
    ca.OP_EXPM1: _clipped(np.expm1, -1.0, _INF),
    ca.OP_LOG: _log,
    ca.OP_LOG1P: _log1p,
    ca.OP_SIN: _sin,
    ca.OP_COS: _cos,
    ca.OP_TAN: _tan,
    ca.OP_ATAN: _clipped(np.arctan, -_HALF_PI_UP, _HALF_PI_UP),
    ca.OP_TANH: _clipped(np.tanh, -1.0, 1.0),
    ca.OP_SINH: _clipped(np.sinh, -_INF, _INF),
    ca.OP_COSH: _cosh,
    ca.OP_ASINH: _clipped(np.arcsinh, -_INF, _INF),
    ca.OP_ASIN: _domain_11(np.arcsin, True),
    ca.OP_ACOS: _domain_11(np.arccos, False),
    ca.OP_FLOOR: lambda x: (np.floor(x[0]), np.floor(x[1])),
    ca.OP_CEIL: lambda x: (np.ceil(x[0]), np.ceil(x[1])),
}

_BINARY = {
    ca.OP_ADD: _add,
    ca.OP_SUB: lambda x, y: _add(x, _neg(y)),
    ca.OP_MUL: _mul,
    ca.OP_DIV: _div,
    ca.OP_POW: _pow,
    ca.OP_CONSTPOW: _pow,
    ca.OP_FMIN: lambda x, y: (np.minimum(x[0], y[0]), np.minimum(x[1], y[1])),
    ca.OP_FMAX: lambda x, y: (np.maximum(x[0], y[0]), np.maximum(x[1], y[1])),
    ca.OP_HYPOT: _hypot,
}


def supported_operations() -> list[str]:
    """Names of the CasADi operations :func:`interval_eval` supports."""
    ops = [*_UNARY, *_BINARY, ca.OP_CONST, ca.OP_INPUT, ca.OP_OUTPUT, ca.OP_ASSIGN]
    return sorted(_OP_NAMES[o] for o in ops)


def interval_eval(fun: ca.Function, lo: ArrayLike, hi: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    """Natural interval extension of an SX function over many boxes at once.

    Parameters
    ----------
    fun : casadi.Function
        An SX function with one dense vector (or matrix) input of ``n_in`` entries and one
        output.  MX functions must be expanded first (``fun.expand()``).
    lo, hi : array_like, shape (B, n_in)
        Lower and upper corners of ``B`` boxes (``lo <= hi``); the input is read column-major,
        as CasADi stores it.

    Returns
    -------
    lo_out, hi_out : ndarray, shape (B, n_out)
        Enclosure of the output over every box, flattened column-major like CasADi stores
        matrices (``n_out = rows * cols``; structural zeros are exactly ``[0, 0]``).

    Raises
    ------
    NotImplementedError
        If the function uses an operation without an interval rule (the message names it).
    TypeError, ValueError
        For a function of the wrong kind or boxes of the wrong shape.
    """
    if not fun.is_a("SXFunction"):
        raise TypeError("interval_eval needs an SX casadi.Function (use fun.expand())")
    if fun.n_in() != 1 or fun.n_out() != 1:
        raise InputError("expected a Function with one input and one output", key="fun",
                         source="argument")
    if not fun.sparsity_in(0).is_dense():
        raise InputError("expected a Function with a dense input", key="fun", source="argument")
    lo = np.atleast_2d(np.asarray(lo, float))
    hi = np.atleast_2d(np.asarray(hi, float))
    n_in = fun.nnz_in(0)
    if lo.shape != hi.shape or lo.ndim != 2 or lo.shape[1] != n_in:
        raise InputError(f"expected lo and hi of shape (B, {n_in}), got {lo.shape}, {hi.shape}",
                         key="lo, hi", source="argument")
    if np.any(lo > hi):
        raise InputError("expected lo <= hi in every box", key="lo, hi", source="argument")
    nb = lo.shape[0]
    sp_out = fun.sparsity_out(0)
    out_index = np.asarray(sp_out.find(), int)
    out_lo = np.zeros((nb, sp_out.numel()))
    out_hi = np.zeros((nb, sp_out.numel()))

    work: dict[int, _Interval] = {}
    for k in range(fun.n_instructions()):
        op = fun.instruction_id(k)
        args = fun.instruction_input(k)
        res = fun.instruction_output(k)
        if op == ca.OP_INPUT:
            work[res[0]] = (lo[:, args[1]].copy(), hi[:, args[1]].copy())
        elif op == ca.OP_OUTPUT:
            j = out_index[res[1]]
            out_lo[:, j], out_hi[:, j] = work[args[0]]
        elif op == ca.OP_CONST:
            v = fun.instruction_constant(k)
            work[res[0]] = (np.full(nb, v), np.full(nb, v))
        elif op == ca.OP_ASSIGN:
            work[res[0]] = work[args[0]]
        elif op in _UNARY:
            work[res[0]] = _clean(*_UNARY[op](work[args[0]]))
        elif op in _BINARY:
            work[res[0]] = _clean(*_BINARY[op](work[args[0]], work[args[1]]))
        else:
            name = _OP_NAMES.get(op, f"opcode {op}")
            raise NotImplementedError(
                f"interval_eval: no interval rule for CasADi operation {name} "
                f"(instruction {k} of {fun.name()!r})")
    return out_lo, out_hi
