"""Sound Lipschitz constants of the plant, the costs and the value function (Chapters 4 and 5).

The self-triggered condition of Chapter 4 and the feasibility thresholds of Chapter 5 are only
as good as the constants they are built from: an *estimate* of ``L_phi`` (the largest Jacobian
norm seen on samples) can be too small, and then the error bound ``E_x`` of Lemma 4.4, the
value-function constant ``L_J`` of Lemma 4.2 and the thresholds (5.13), (5.16), (5.22) certify
nothing.  Every bound here is an **upper bound**, proved over a stated region:

- ``R_x = [x_lo, x_hi]``, a box of states, and
- ``U = [u_lo, u_hi]``, the (finite) box of inputs.

The thesis assumes global constants (Assumption 4.1 and (5.8) are stated "for all x in R^n"),
which most nonlinear plants do not have.  A bound over ``R_x`` is valid for the arguments of the
proofs as long as every trajectory they compare (the actual, the predicted and the candidate
ones) stays in ``R_x``; choosing ``R_x`` large enough is part of the modelling and is recorded
with the numbers (:func:`chapter4_constants`).

Method
------
For ``phi(x, u)`` the Jacobian ``J(z) = d phi/dx (x, u)`` is built symbolically (CasADi SX) as a
function of ``z = [x; u]`` and enclosed on boxes of ``R_x x U`` by the natural interval
extension of :mod:`apmpc.intervals`.  On each box the enclosure is an interval matrix
``[J_lo, J_hi] = J_c +- J_r`` and its spectral norm is bounded by the smaller of

- ``|| max(|J_lo|, |J_hi|) ||_2 = || |J_c| + J_r ||_2`` (for every ``M`` with
  ``|M| <= N`` elementwise, ``||M||_2 <= || |M| ||_2 <= ||N||_2``: the 2-norm of a nonnegative
  matrix is monotone in its entries), and
- ``||J_c||_2 + ||J_r||_2`` (triangle inequality and the same monotonicity).

In the ``P``-weighted norm of (5.8), ``||y||_P = sqrt(y' P y)``, the induced norm is
``||S J S^{-1}||_2`` for any ``S`` with ``S' S = P`` (here the Cholesky factor): the interval
matrix ``S J S^{-1}`` has centre ``S J_c S^{-1}`` and radius ``|S| J_r |S^{-1}|``.

A branch and bound over boxes refines the bound: boxes are bisected (along the coordinate, among
those the Jacobian depends on, whose bisection lowers the bound most) until the bound is within
``rel_tol`` of the best *lower* bound, the largest norm actually attained at a sample point (box
centres, the region's corners, random points and a local maximisation from the best of them), or
until the budget ``max_boxes`` of examined boxes is spent (``converged=False``; the bound is
still sound, only looser).

From the Jacobian bound to a Lipschitz constant (mean value theorem)
-----------------------------------------------------------------------
For ``x1, x2`` in a **convex** set ``R_x`` (a box is convex) and a fixed ``u``,
``phi(x1, u) - phi(x2, u) = int_0^1 J(x2 + s (x1 - x2), u) ds (x1 - x2)``, so
``||phi(x1, u) - phi(x2, u)|| <= sup_{R_x x U} ||J|| ||x1 - x2||``, in the 2-norm and in the
P-norm alike.  On a non-convex region the segment may leave it and the supremum of the Jacobian
norm is not a Lipschitz constant; this module only works with boxes.

Floating point
--------------
The interval enclosure is rigorous (:mod:`apmpc.intervals`).  The matrix products and singular
values computed afterwards are rounded up by explicit margins: ``gamma = 4 (k + 1) eps`` of
``|S| |J_c| |S^{-1}|`` for the products (the standard forward error bound of a matrix product
with inner dimension ``k``), a relative ``16 (rows + cols) eps`` for the computed largest
singular value (backward stability of the SVD), and for the P-norm the residuals
``||P - S'S||`` and ``||I - S S^{-1}||`` of the computed factor (doubled).  Lower bounds are
plain floating-point evaluations at points; they are values actually attained (up to rounding),
never bounds.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from typing import Any

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike
from scipy.linalg import solve_triangular
from scipy.optimize import minimize

from .._validation import Array
from ..errors import InputError
from ..models.constraints import Constraints
from ..models.linear import LinearModel
from .intervals import interval_eval

__all__ = [
    "Bound",
    "bound_input_gain",
    "chapter4_constants",
    "delta_min",
    "lipschitz_phi",
    "lipschitz_quadratic",
    "lipschitz_value_function",
    "w_tilde_max",
]

_EPS = float(np.finfo(float).eps)
_TINY = 1e-300
_MAX_VERTEX_DIM = 12
_GREEDY_MAX_DIMS = 8
_SEED = 0  # the random sample points of the lower bound are reproducible


@dataclass(frozen=True)
class Bound:
    """A sound upper bound together with the evidence for it.

    Attributes
    ----------
    value : float
        The upper bound (``inf`` if the region could not be bounded, e.g. a division by an
        interval containing 0 that bisection did not remove).
    lower : float
        The best lower bound found: the largest value of the bounded quantity actually
        attained at a sample point (``value >= lower``; the true supremum lies in between).
    boxes : int
        Number of boxes examined (interval evaluations); 0 for closed-form bounds.
    method : str
        How the bound was obtained.
    converged : bool
        True when ``value <= lower * (1 + rel_tol) + atol`` was reached (always True for
        closed-form bounds); False when the box budget ran out first.
    witness : list of float or None
        The sample point attaining ``lower`` (``[x; u]`` for :func:`lipschitz_phi`, ``x`` for
        the others), or None.
    """

    value: float
    lower: float
    boxes: int
    method: str
    converged: bool = True
    witness: list[float] | None = field(default=None)

    def __float__(self) -> float:
        return float(self.value)

    @property
    def rel_gap(self) -> float:
        """``value / lower - 1`` (``inf`` when ``lower`` is 0 and ``value`` is not)."""
        if self.lower > 0:
            return self.value / self.lower - 1.0
        return 0.0 if self.value <= 0 else math.inf

    def as_dict(self) -> dict[str, Any]:
        """The bound as a JSON-ready dictionary (``value`` ``inf`` becomes None)."""
        out = asdict(self)
        out["value"] = float(self.value) if math.isfinite(self.value) else None
        out["lower"] = float(self.lower)
        rg = self.rel_gap
        out["rel_gap"] = float(rg) if math.isfinite(rg) else None
        return out


# --- input checks -----------------------------------------------------------------------------

def _box(lo: ArrayLike | None, hi: ArrayLike | None, size: int, name: str) -> tuple[Array, Array]:
    """A finite box ``lo <= hi`` of ``size`` entries (scalars are broadcast)."""
    if lo is None or hi is None:
        raise InputError(f"the box of {name} needs both bounds, {name}_lo and {name}_hi "
                         "(finite)", key=f"{name}_lo")
    out = []
    for value, key in ((lo, f"{name}_lo"), (hi, f"{name}_hi")):
        try:
            arr = np.asarray(value, dtype=float)
        except (TypeError, ValueError):
            raise InputError(f"expected numbers, got {value!r}", key=key) from None
        if arr.ndim == 0:
            arr = np.full(size, float(arr))
        arr = arr.reshape(-1)
        if arr.size != size:
            raise InputError(f"expected {size} entries, got {arr.size}", key=key)
        if not np.all(np.isfinite(arr)):
            raise InputError("the region must be bounded: every bound must be a finite number "
                             "(a Lipschitz constant over an unbounded set need not exist)",
                             key=key)
        out.append(arr)
    lo_a, hi_a = out
    bad = np.nonzero(lo_a > hi_a)[0]
    if bad.size:
        j = int(bad[0])
        raise InputError(f"{name}_lo[{j + 1}] = {lo_a[j]:g} is above {name}_hi[{j + 1}] = "
                         f"{hi_a[j]:g}", key=f"{name}_lo")
    return lo_a, hi_a


def _spd(P: ArrayLike, n: int, key: str = "P") -> Array:
    try:
        P = np.asarray(P, dtype=float)
    except (TypeError, ValueError):
        raise InputError(f"expected a matrix, got {P!r}", key=key) from None
    if P.ndim == 0 and n == 1:
        P = P.reshape(1, 1)
    if P.shape != (n, n) or not np.all(np.isfinite(P)):
        raise InputError(f"expected a finite {n}x{n} matrix, got shape "
                         f"{'x'.join(map(str, P.shape)) or 'a scalar'}", key=key)
    P = 0.5 * (P + P.T)
    if np.linalg.eigvalsh(P)[0] <= 0:
        raise InputError("must be symmetric positive definite", key=key)
    return P


def _square(W: ArrayLike, key: str) -> Array:
    try:
        W = np.asarray(W, dtype=float)
    except (TypeError, ValueError):
        raise InputError(f"expected a matrix, got {W!r}", key=key) from None
    if W.ndim == 0:
        W = W.reshape(1, 1)
    if W.ndim != 2 or W.shape[0] != W.shape[1] or not np.all(np.isfinite(W)):
        raise InputError("expected a finite square matrix", key=key)
    return 0.5 * (W + W.T)


def _nonneg(value: float, key: str) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise InputError(f"expected a number, got {value!r}", key=key) from None
    if not (math.isfinite(v) and v >= 0):
        raise InputError(f"must be a finite number >= 0, got {value!r}", key=key)
    return v


def _positive(value: float, key: str) -> float:
    v = _nonneg(value, key)
    if v == 0:
        raise InputError("must be > 0", key=key)
    return v


# --- the weighted norm ------------------------------------------------------------------------

@dataclass(frozen=True)
class _Weight:
    """``S`` with ``S'S ~ P``, its computed inverse and the factor covering both residuals.

    For ``||y||_P`` and the computed ``S``, ``Si``: with ``rho >= ||P - S'S|| / lambda_min(S'S)``
    and ``f >= ||I - S Si||``, ``||J||_P <= sqrt((1 + rho)/(1 - rho)) ||S J Si||_2 / (1 - f)``
    (``S J S^{-1} = (S J Si)(S Si)^{-1}``).
    """

    S: Array
    Si: Array
    absS: Array
    absSi: Array
    factor: float

    @classmethod
    def identity(cls, n: int) -> _Weight:
        eye = np.eye(n)
        return cls(eye, eye, eye, eye, 1.0)

    @classmethod
    def from_P(cls, P: Array) -> _Weight:
        n = P.shape[0]
        S = np.linalg.cholesky(P).T  # upper triangular, S'S = P up to rounding
        Si = solve_triangular(S, np.eye(n), lower=False)
        lam_min = float(np.linalg.eigvalsh(P)[0])
        res_p = float(np.linalg.norm(P - S.T @ S, 2)) + 4 * (n + 1) * _EPS * float(
            np.linalg.norm(P, 2))
        res_i = float(np.linalg.norm(np.eye(n) - S @ Si, 2)) + 4 * (n + 1) * _EPS * float(
            np.linalg.norm(S, 2) * np.linalg.norm(Si, 2))
        rho = 2 * res_p / max(lam_min - 2 * res_p, _TINY)
        f = 2 * res_i
        if not (rho < 0.5 and f < 0.5):
            raise InputError("P is too ill-conditioned for a reliable P-norm bound", key="P")
        factor = math.sqrt((1 + rho) / (1 - rho)) / (1 - f)
        return cls(S, Si, np.abs(S), np.abs(Si), factor)


def _sigma_max(M: np.ndarray) -> np.ndarray:
    """Largest singular value of a stack of matrices (B, r, c)."""
    if M.shape[-1] == 0 or M.shape[-2] == 0:
        return np.zeros(M.shape[:-2])
    return np.linalg.svd(M, compute_uv=False)[..., 0]


def _enclosure_norm_bound(J_lo: np.ndarray, J_hi: np.ndarray, weight: _Weight | None
                          ) -> np.ndarray:
    """Upper bounds on ``||J||`` (2-norm, or P-norm when ``weight`` is given) over
    ``J_lo <= J <= J_hi`` for a stack (B, r, c) of interval matrices.  ``inf`` where the
    enclosure is not finite."""
    _, r, c = J_lo.shape
    finite = np.all(np.isfinite(J_lo) & np.isfinite(J_hi), axis=(1, 2))
    J_lo = np.where(finite[:, None, None], J_lo, 0.0)
    J_hi = np.where(finite[:, None, None], J_hi, 0.0)
    J_c = 0.5 * J_lo + 0.5 * J_hi
    J_r = np.nextafter(np.maximum(J_hi - J_c, J_c - J_lo), np.inf)
    if weight is None:
        T_c, T_r = J_c, J_r
        absmax = np.maximum(np.abs(J_lo), np.abs(J_hi))  # = |J_c| + J_r, exact
        factor = 1.0
    else:
        if r != c:
            raise ValueError("the P-norm needs a square matrix")
        T_c = weight.S @ J_c @ weight.Si
        gamma = 4 * (r + 1) * _EPS
        T_r = (weight.absS @ J_r @ weight.absSi
               + gamma * (weight.absS @ np.abs(J_c) @ weight.absSi)) * (1 + gamma)
        absmax = (np.abs(T_c) + T_r) * (1 + 2 * _EPS)
        factor = weight.factor
    b1 = _sigma_max(absmax)
    b2 = _sigma_max(T_c) + _sigma_max(T_r)
    bound = np.minimum(b1, b2) * (1 + 16 * (r + c) * _EPS) * factor + _TINY
    return np.where(finite, bound, np.inf)


# --- branch and bound of sup ||M(z)|| over a box --------------------------------------------

class _SupNorm:
    """``sup_{lo <= z <= hi} ||S M(z) S^{-1}||_2`` for an SX matrix expression ``M(z)``."""

    def __init__(self, z: ca.SX, M: ca.SX, weight: _Weight | None):
        self.d = z.numel()
        M = ca.densify(M)
        self.rows, self.cols = M.shape
        self.fun = ca.Function("M", [z], [M])
        self.weight = weight
        self.depends = [k for k in range(self.d) if ca.depends_on(M, z[k])]

    def box_bound(self, lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
        B = lo.shape[0]
        flat_lo, flat_hi = interval_eval(self.fun, lo, hi)  # column-major (B, r*c)
        M_lo = flat_lo.reshape(B, self.cols, self.rows).transpose(0, 2, 1)
        M_hi = flat_hi.reshape(B, self.cols, self.rows).transpose(0, 2, 1)
        return _enclosure_norm_bound(M_lo, M_hi, self.weight)

    def point_norm(self, z: np.ndarray) -> np.ndarray:
        """``||S M(z) S^{-1}||_2`` at points (B, d), in floating point."""
        z = np.atleast_2d(z)
        B = z.shape[0]
        out = np.asarray(self.fun(z.T)).reshape(self.rows, B, self.cols).transpose(1, 0, 2)
        if self.weight is not None:
            out = self.weight.S @ out @ self.weight.Si
        return _sigma_max(out)

    def polish(self, z0: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> tuple[float, np.ndarray]:
        """A local maximisation of the norm from ``z0`` (a better lower bound)."""
        free = hi > lo
        if not np.any(free):
            return float(self.point_norm(z0)[0]), z0

        def neg(v: np.ndarray) -> float:
            z = z0.copy()
            z[free] = v
            return -float(self.point_norm(z)[0])

        try:
            res = minimize(neg, z0[free], method="L-BFGS-B",
                           bounds=list(zip(lo[free], hi[free], strict=True)),
                           options={"maxiter": 40})
            z = z0.copy()
            z[free] = np.clip(res.x, lo[free], hi[free])
        except (ValueError, FloatingPointError):  # pragma: no cover - defensive
            return float(self.point_norm(z0)[0]), z0
        val = float(self.point_norm(z)[0])
        return val, z

    def run(self, lo0: Array, hi0: Array, *, rel_tol: float, atol: float, max_boxes: int,
            batch_size: int, samples: int) -> tuple[float, float, int, bool, np.ndarray]:
        d = self.d
        width0 = hi0 - lo0
        scale = np.where(width0 > 0, width0, 1.0)
        split_dims = np.array([k for k in self.depends if width0[k] > 0], dtype=int)

        # lower bound: centre, corners (when few), random points, then a local maximisation
        rng = np.random.default_rng(_SEED)
        pts = [0.5 * (lo0 + hi0)[None, :]]
        free = np.nonzero(width0 > 0)[0]
        if free.size <= 10:
            corners = np.tile(lo0, (2 ** free.size, 1))
            for i, bits in enumerate(itertools.product((0, 1), repeat=free.size)):
                corners[i, free] = np.where(np.array(bits, bool), hi0[free], lo0[free])
            pts.append(corners)
        pts.append(lo0 + width0 * rng.uniform(size=(samples, d)))
        pts_a = np.concatenate(pts)
        vals = self.point_norm(pts_a)
        order = np.argsort(vals)[::-1][:3]
        lower, witness = float(vals[order[0]]), pts_a[order[0]].copy()
        for k in order:
            v, z = self.polish(pts_a[k].copy(), lo0, hi0)
            if v > lower:
                lower, witness = v, z

        lo_q, hi_q = lo0[None, :].copy(), hi0[None, :].copy()
        b_q = self.box_bound(lo_q, hi_q)
        boxes = 1
        closed = 0.0
        polishes = 0
        while True:
            target = lower * (1 + rel_tol) + atol
            done = b_q <= target
            if np.any(done):
                closed = max(closed, float(np.max(b_q[done])))
                keep = ~done
                lo_q, hi_q, b_q = lo_q[keep], hi_q[keep], b_q[keep]
            if not b_q.size:
                return max(closed, 0.0), lower, boxes, True, witness
            q = split_dims.size
            per_box = 2 * q if 0 < q <= _GREEDY_MAX_DIMS else 2
            room = (max_boxes - boxes) // per_box
            if q == 0 or room <= 0:
                # nothing to bisect (the bound is as tight as this enclosure gets), or budget
                value = max(closed, float(np.max(b_q)))
                return value, lower, boxes, False, witness
            take = min(batch_size, b_q.size, room)
            sel = np.argpartition(-b_q, take - 1)[:take] if take < b_q.size else np.arange(
                b_q.size)
            rest = np.ones(b_q.size, bool)
            rest[sel] = False
            lo_s, hi_s, b_s = lo_q[sel], hi_q[sel], b_q[sel]
            K = lo_s.shape[0]
            rows = np.arange(K)
            if per_box == 2 * q:
                # trial bisection along every coordinate the matrix depends on
                lo_c = np.repeat(lo_s[None, None], 2, axis=1).repeat(q, axis=0)  # (q, 2, K, d)
                hi_c = np.repeat(hi_s[None, None], 2, axis=1).repeat(q, axis=0)
                for i, k in enumerate(split_dims):
                    mid = 0.5 * (lo_s[:, k] + hi_s[:, k])
                    hi_c[i, 0, :, k] = mid
                    lo_c[i, 1, :, k] = mid
                bc = self.box_bound(lo_c.reshape(-1, d), hi_c.reshape(-1, d)).reshape(q, 2, K)
                bc = np.minimum(bc, b_s[None, None, :])  # a sub-box inherits its parent's bound
                boxes += 2 * q * K
                worst = np.max(bc, axis=1)  # (q, K)
                best = np.min(worst, axis=0)
                ok = worst <= best * (1 + 1e-9) + _TINY
                rel_w = (hi_s - lo_s)[:, split_dims].T / scale[split_dims, None]  # (q, K)
                choice = np.argmax(np.where(ok, rel_w, -1.0), axis=0)
                lo_new = np.concatenate([lo_c[choice, 0, rows], lo_c[choice, 1, rows]])
                hi_new = np.concatenate([hi_c[choice, 0, rows], hi_c[choice, 1, rows]])
                b_new = np.concatenate([bc[choice, 0, rows], bc[choice, 1, rows]])
            else:
                rel_w = (hi_s - lo_s)[:, split_dims] / scale[split_dims]
                dim = split_dims[np.argmax(rel_w, axis=1)]
                mid = 0.5 * (lo_s[rows, dim] + hi_s[rows, dim])
                hi_left, lo_right = hi_s.copy(), lo_s.copy()
                hi_left[rows, dim] = mid
                lo_right[rows, dim] = mid
                lo_new = np.concatenate([lo_s, lo_right])
                hi_new = np.concatenate([hi_left, hi_s])
                b_new = np.minimum(self.box_bound(lo_new, hi_new), np.concatenate([b_s, b_s]))
                boxes += 2 * K
            ctr = 0.5 * (lo_new + hi_new)
            vals = self.point_norm(ctr)
            k = int(np.argmax(vals))
            cand, zc = float(vals[k]), ctr[k].copy()
            if polishes < 25:
                polishes += 1
                v, z = self.polish(zc, lo0, hi0)
                if v > cand:
                    cand, zc = v, z
            if cand > lower:
                lower, witness = cand, zc
            lo_q = np.concatenate([lo_q[rest], lo_new])
            hi_q = np.concatenate([hi_q[rest], hi_new])
            b_q = np.concatenate([b_q[rest], b_new])


def _sup_bound(z: ca.SX, M: ca.SX, lo: Array, hi: Array, weight: _Weight | None, *,
               rel_tol: float, atol: float, max_boxes: int, batch_size: int, samples: int,
               what: str) -> Bound:
    if not (math.isfinite(rel_tol) and rel_tol > 0):
        raise InputError(f"must be > 0, got {rel_tol!r}", key="rel_tol")
    if int(max_boxes) < 1 or int(batch_size) < 1:
        raise InputError("max_boxes and batch_size must be >= 1", key="max_boxes")
    sup = _SupNorm(z, M, weight)
    value, lower, boxes, converged, witness = sup.run(
        lo, hi, rel_tol=float(rel_tol), atol=float(atol), max_boxes=int(max_boxes),
        batch_size=int(batch_size), samples=int(samples))
    status = ("converged" if converged else
              "NOT converged (budget spent or nothing left to bisect; the bound is sound but "
              "loose)")
    method = (f"{what}: natural interval enclosure (apmpc.intervals) on boxes, spectral norm of "
              "the interval matrix bounded by min(|| |M_c| + M_r ||_2, ||M_c||_2 + "
              f"||M_r||_2), branch and bound to rel_tol {rel_tol:g} of the best value attained "
              f"at a sample point; {boxes} boxes examined, {status}")
    return Bound(float(value), float(lower), int(boxes), method, bool(converged),
                 [float(v) for v in witness])


# --- the plant ----------------------------------------------------------------------------------

def _dynamics(model: Any) -> tuple[ca.SX, ca.SX, ca.SX]:
    """(x, u, phi(x, u)) as SX from a model with ``casadi_function`` or a casadi.Function."""
    f = model if isinstance(model, ca.Function) else getattr(model, "casadi_function", None)
    if not isinstance(f, ca.Function) or f.n_in() != 2 or f.n_out() < 1:
        raise InputError("expected a LinearModel, a NonlinearModel or a casadi.Function "
                         "f(x, u) -> xdot", key="model")
    if not f.is_a("SXFunction"):
        f = f.expand()
    n, m = f.nnz_in(0), f.nnz_in(1)
    x, u = ca.SX.sym("x", n), ca.SX.sym("u", m)
    xdot = f(x, u)
    if isinstance(xdot, (list, tuple)):
        xdot = xdot[0]
    if xdot.numel() != n:
        raise InputError(f"f(x, u) returns {xdot.numel()} entries for {n} states", key="model")
    return x, u, ca.reshape(xdot, n, 1)


def _weight_for(norm: str, P: ArrayLike | None, n: int) -> _Weight | None:
    if norm == "2":
        return None
    if norm == "P":
        if P is None:
            raise InputError('norm = "P" needs the weight matrix P (P_f of (5.8))', key="P")
        return _Weight.from_P(_spd(P, n))
    raise InputError(f'norm must be "2" or "P", got {norm!r}', key="norm")


def _norm_text(norm: str) -> str:
    return ("induced 2-norm" if norm == "2" else
            "induced P-norm ||P^{1/2} J P^{-1/2}||_2 of (5.8)")


def _constant_bound(M: Array, weight: _Weight | None, what: str, norm_text: str) -> Bound:
    M3 = M[None, :, :]
    value = float(_enclosure_norm_bound(M3, M3, weight)[0])
    Mt = M if weight is None else weight.S @ M @ weight.Si
    lower = float(_sigma_max(Mt[None])[0])
    return Bound(value, lower, 0, f"{what}: closed form, the {norm_text} of a constant matrix "
                 "(rounded up by the floating-point margins)", True, None)


def lipschitz_phi(model: Any, x_lo: ArrayLike, x_hi: ArrayLike, u_lo: ArrayLike | None = None,
                  u_hi: ArrayLike | None = None, *, norm: str = "2", P: ArrayLike | None = None,
                  rel_tol: float = 0.05, atol: float = 1e-12, max_boxes: int = 200_000,
                  batch_size: int = 512, samples: int = 256) -> Bound:
    """Sound upper bound on ``L_phi`` of (4.2) (2-norm) or (5.8) (P-norm) over ``R_x x U``.

    ``L_phi = sup_{x in R_x, u in U} ||d phi/dx (x, u)||``: by the mean value theorem on the
    **convex** box ``R_x``, ``||phi(x1, u) - phi(x2, u)|| <= L_phi ||x1 - x2||`` for all
    ``x1, x2 in R_x`` and ``u in U`` (Assumption 4.1 restricted to the region; Assumption 5.3
    with ``norm="P"``).

    Parameters
    ----------
    model : LinearModel, NonlinearModel, InputAffineModel or casadi.Function
        The plant ``x' = phi(x, u)``.  A ``casadi.Function`` ``f(x, u)`` is accepted as well.
    x_lo, x_hi : array_like, shape (n,)
        The state box ``R_x`` (finite; scalars are broadcast).
    u_lo, u_hi : array_like, shape (m,), optional
        The input box ``U`` (finite).  Needed unless the Jacobian does not depend on ``u``;
        ignored for a ``LinearModel``.
    norm : {"2", "P"}
        The induced 2-norm (4.2), or the norm of ``||y||_P = sqrt(y' P y)`` (5.8), for which
        ``||J||_P = ||P^{1/2} J P^{-1/2}||_2``.
    P : array_like, shape (n, n), optional
        The SPD weight of the P-norm (``P_f`` in Chapter 5).
    rel_tol : float
        The branch and bound stops when the bound is within ``rel_tol`` (relative) plus
        ``atol`` of the best lower bound.
    atol : float
        Absolute tolerance (matters only when the Jacobian vanishes).
    max_boxes : int
        Budget of examined boxes; when spent the (sound, looser) bound is returned with
        ``converged=False``.
    batch_size : int
        Boxes bisected per vectorised round.
    samples : int
        Random sample points for the initial lower bound (seeded, reproducible).

    Returns
    -------
    Bound
        ``value`` >= the Jacobian norm at every point of ``R_x x U``; ``lower`` the largest
        norm attained at a sample point (``witness`` = ``[x; u]``).  For a ``LinearModel`` the
        value is ``||A||`` (resp. ``||A||_P``) itself, rounded up by the floating-point
        margins.
    """
    if isinstance(model, LinearModel):
        weight = _weight_for(norm, P, model.n)
        _box(x_lo, x_hi, model.n, "x")
        return _constant_bound(model.A, weight, "L_phi = ||A|| (LTI plant)", _norm_text(norm))
    x, u, xdot = _dynamics(model)
    n, m = x.numel(), u.numel()
    weight = _weight_for(norm, P, n)
    xl, xh = _box(x_lo, x_hi, n, "x")
    J = ca.jacobian(xdot, x)
    if u_lo is None and u_hi is None and not ca.depends_on(J, u):
        ul = uh = np.zeros(m)  # the Jacobian is the same for every u
    else:
        ul, uh = _box(u_lo, u_hi, m, "u")
    z = ca.vertcat(x, u)
    return _sup_bound(z, J, np.concatenate([xl, ul]), np.concatenate([xh, uh]), weight,
                      rel_tol=rel_tol, atol=atol, max_boxes=max_boxes, batch_size=batch_size,
                      samples=samples,
                      what=f"L_phi = sup ||d phi/dx|| over R_x x U ({_norm_text(norm)})")


def bound_input_gain(model: Any, x_lo: ArrayLike, x_hi: ArrayLike,
                     u_lo: ArrayLike | None = None, u_hi: ArrayLike | None = None, *,
                     rel_tol: float = 0.05, atol: float = 1e-12, max_boxes: int = 200_000,
                     batch_size: int = 512, samples: int = 256) -> Bound:
    """Sound upper bound on ``L_G = sup_{x in R_x} ||g(x)||_2`` of Assumption 4.1.

    For an input-affine plant ``x' = f(x) + g(x) u`` (4.1) ``L_G`` enters the error bound
    (4.22): ``||g(x)(u1 - u2)|| <= L_G ||u1 - u2||``.

    Parameters
    ----------
    model : LinearModel, InputAffineModel, NonlinearModel or casadi.Function
        For a ``LinearModel`` ``L_G = ||B||_2``; for an ``InputAffineModel`` ``g`` is its
        ``input_matrix_function``.  For any other model ``g(x) = d phi/du``: when that does not
        depend on ``u`` the plant is input-affine and ``L_G`` is its supremum over ``R_x``;
        otherwise the supremum of ``||d phi/du||`` over ``R_x x U`` is returned, which is the
        Lipschitz constant in ``u`` that (4.22) needs (``U`` convex), and ``u_lo, u_hi`` are
        required.
    x_lo, x_hi : array_like, shape (n,)
        The state box ``R_x`` (finite).
    u_lo, u_hi : array_like, shape (m,), optional
        The input box, only for plants that are not input-affine.
    rel_tol, atol, max_boxes, batch_size, samples
        As in :func:`lipschitz_phi`.

    Returns
    -------
    Bound
        ``witness`` is ``x`` (or ``[x; u]`` for a plant that is not input-affine).
    """
    kw = dict(rel_tol=rel_tol, atol=atol, max_boxes=max_boxes, batch_size=batch_size,
              samples=samples)
    if isinstance(model, LinearModel):
        _box(x_lo, x_hi, model.n, "x")
        return _constant_bound(model.B, None, "L_G = ||B||_2 (LTI plant)", "induced 2-norm")
    g_fun = getattr(model, "input_matrix_function", None)
    if isinstance(g_fun, ca.Function):
        if not g_fun.is_a("SXFunction"):
            g_fun = g_fun.expand()
        n = g_fun.nnz_in(0)
        xl, xh = _box(x_lo, x_hi, n, "x")
        x = ca.SX.sym("x", n)
        G = g_fun(x)
        return _sup_bound(x, G, xl, xh, None, what="L_G = sup ||g(x)||_2 over R_x", **kw)
    x, u, xdot = _dynamics(model)
    n, m = x.numel(), u.numel()
    xl, xh = _box(x_lo, x_hi, n, "x")
    G = ca.jacobian(xdot, u)
    if not ca.depends_on(G, u):
        return _sup_bound(x, G, xl, xh, None,
                          what="L_G = sup ||g(x)||_2 over R_x, g = d phi/du (input-affine)",
                          **kw)
    if u_lo is None or u_hi is None:
        raise InputError("the plant is not input-affine (d phi/du depends on u): give the input "
                         "box u_lo, u_hi to bound sup ||d phi/du|| over R_x x U", key="u_lo")
    ul, uh = _box(u_lo, u_hi, m, "u")
    return _sup_bound(ca.vertcat(x, u), G, np.concatenate([xl, ul]), np.concatenate([xh, uh]),
                      None, what="sup ||d phi/du||_2 over R_x x U (the plant is not "
                      "input-affine: the Lipschitz constant in u replaces L_G)", **kw)


# --- the costs and the value function ---------------------------------------------------------

def lipschitz_quadratic(W: ArrayLike, x_lo: ArrayLike, x_hi: ArrayLike) -> Bound:
    """Lipschitz constant of ``x -> x' W x`` over the box ``[x_lo, x_hi]`` (Lemma 4.1).

    The constant is ``sup ||2 W x||_2`` over the box (``W`` symmetrised; mean value theorem on
    the convex box).  ``x -> ||2 W x||`` is convex, so its maximum over a box is attained at a
    vertex: for ``n <= 12`` all ``2^n`` vertices are enumerated and the value is that maximum
    (rounded up by a floating-point margin).  For larger ``n`` the bound is
    ``min(|| 2 |W| r ||_2, 2 ||W||_2 ||r||_2)`` with ``r = max(|x_lo|, |x_hi|)``, and ``lower``
    comes from a vertex found by coordinate ascent.

    ``L_F`` of Lemma 4.1 is this with ``W = Q`` (``F = x'Qx + u'Ru``; the ``u`` part does not
    depend on ``x``), ``L_Vf`` with ``W = P`` (``V_f = x'Px``).

    Parameters
    ----------
    W : array_like, shape (n, n)
        The weight.
    x_lo, x_hi : array_like, shape (n,)
        The box (finite).

    Returns
    -------
    Bound
        ``witness`` is the maximising vertex.
    """
    Ws = _square(W, "W")
    n = Ws.shape[0]
    lo, hi = _box(x_lo, x_hi, n, "x")
    gamma = 4 * (n + 2) * _EPS
    if n <= _MAX_VERTEX_DIM:
        bits = np.array(list(itertools.product((0, 1), repeat=n)), bool).reshape(-1, n)
        V = np.where(bits, hi, lo)
        g = 2.0 * V @ Ws.T
        norms = np.linalg.norm(g, axis=1)
        k = int(np.argmax(norms))
        lower = float(norms[k])
        # |fl(2 W v) - 2 W v| <= gamma |2W| |v|, then the norm's own rounding
        err = float(np.max(np.linalg.norm(gamma * (np.abs(V) @ np.abs(2 * Ws).T), axis=1)))
        value = (lower + err) * (1 + gamma) + _TINY
        return Bound(value, lower, 0, f"sup ||2 W x||_2 over the box: maximum over its 2^{n} "
                     "vertices (a convex function attains its maximum over a box at a vertex)",
                     True, V[k].tolist())
    r = np.maximum(np.abs(lo), np.abs(hi))
    b1 = float(np.linalg.norm(2 * np.abs(Ws) @ r))
    b2 = 2 * float(np.linalg.norm(Ws, 2)) * float(np.linalg.norm(r))
    value = min(b1, b2) * (1 + 16 * n * _EPS) * (1 + gamma) + _TINY
    # lower bound: coordinate ascent over vertices from the sign pattern of W r
    v = np.where(Ws @ r >= 0, hi, lo)
    best = float(np.linalg.norm(2 * Ws @ v))
    for _ in range(3 * n):
        improved = False
        for j in range(n):
            w = v.copy()
            w[j] = lo[j] if v[j] == hi[j] else hi[j]
            val = float(np.linalg.norm(2 * Ws @ w))
            if val > best:
                v, best, improved = w, val, True
        if not improved:
            break
    return Bound(value, best, 0, f"sup ||2 W x||_2 over the box (n = {n} > {_MAX_VERTEX_DIM}): "
                 "min(||2|W| r||, 2||W|| ||r||), r = max(|x_lo|, |x_hi|)",
                 value <= best * 1.05, v.tolist())


def lipschitz_value_function(L_F: float, L_Vf: float, L_phi: float, T_p: float) -> float:
    """``L_J`` of Lemma 4.2, (4.17): ``(L_F/L_phi + L_Vf) e^{L_phi T_p} - L_F/L_phi``.

    Evaluated as ``L_Vf e^{L_phi T_p} + L_F (e^{L_phi T_p} - 1)/L_phi`` (``expm1``), which is
    the same number without the cancellation; for ``L_phi = 0`` it is the limit
    ``L_F T_p + L_Vf``.  ``L_J`` increases with each of ``L_F``, ``L_Vf`` and ``L_phi``, so
    upper bounds on them give an upper bound on ``L_J``.

    Parameters
    ----------
    L_F, L_Vf : float
        Lipschitz constants of the stage cost ``F`` and the terminal cost ``V_f`` in ``x``
        (Lemma 4.1), >= 0.
    L_phi : float
        Lipschitz constant of ``phi`` in ``x`` (4.2), >= 0.
    T_p : float
        Prediction horizon, > 0.

    Returns
    -------
    float
    """
    L_F = _nonneg(L_F, "L_F")
    L_Vf = _nonneg(L_Vf, "L_Vf")
    L_phi = _nonneg(L_phi, "L_phi")
    T_p = _positive(T_p, "T_p")
    if L_phi == 0:
        return L_F * T_p + L_Vf
    a = L_phi * T_p
    return L_Vf * math.exp(a) + L_F * math.expm1(a) / L_phi


def w_tilde_max(lambda_min_QP: float, L_phi_P: float, T0_star: float, alpha: float,
                eps_f: float) -> float:
    """The disturbance bound (5.16) of Theorem 5.1 (recursive feasibility).

    ``w~_max = lambda_min(Q^_P) (1 - alpha) eps_f / (4 e^{L_phi T_0*})``.

    Parameters
    ----------
    lambda_min_QP : float
        ``lambda_min(Q^_P)``, ``Q^_P = P_f^{-1/2} (Q + K'RK) P_f^{-1/2}`` (Lemma 5.1), > 0.
    L_phi_P : float
        ``L_phi`` of (5.8) in the ``P_f``-norm (:func:`lipschitz_phi` with ``norm="P"``).
    T0_star : float
        ``T_0*``, the time the optimal predicted state of the first OCP reaches ``Phi_f``.
    alpha : float
        The horizon shrinking factor of Problem 5.1, ``0 < alpha < 1``.
    eps_f : float
        The radius of ``Phi_f = {x : x' P_f x <= eps_f^2}``.

    Returns
    -------
    float
        The bound on ``||w||_{P_f}``.
    """
    lam = _positive(lambda_min_QP, "lambda_min_QP")
    L = _nonneg(L_phi_P, "L_phi_P")
    T0 = _nonneg(T0_star, "T0_star")
    a = _nonneg(alpha, "alpha")
    if not a < 1:
        raise InputError(f"must satisfy 0 < alpha < 1, got {alpha!r}", key="alpha")
    ef = _positive(eps_f, "eps_f")
    return lam * (1 - a) * ef / (4 * math.exp(L * T0))


def delta_min(L_phi_P: float, eps: float, eps_f: float, lambda_min_QP: float, alpha: float,
              T0_star: float, Tk_star: float, *, factor: float = 2.0) -> float:
    """The minimum inter-event time ``Delta_k^min`` of (5.22).

    ``Delta_k^min = (1/L_phi) ln(1 + factor L_phi (eps - eps_f) e^{L_phi (T_0* - T_k*)} /
    (lambda_min(Q^_P) (1 - alpha) eps_f))``: the time during which the error bound (5.21),
    ``w/L_phi (e^{L_phi (t - t_k)} - 1)``, stays below the feasibility threshold (5.19),
    ``(eps - eps_f) e^{-L_phi T_k*}``, when ``w = 4 w~_max / factor``.

    ``factor = 2`` is (5.22) as printed (its derivation uses ``2 w~_max``: sound, and
    conservative by a factor 2 in the disturbance).  ``factor = 4`` is the value that (5.16)
    and (5.21) give with ``w = w~_max`` exactly.  For ``L_phi -> 0`` the limit
    ``factor (eps - eps_f) / (lambda_min(Q^_P) (1 - alpha) eps_f)`` is returned.

    Parameters
    ----------
    L_phi_P : float
        ``L_phi`` of (5.8), >= 0.
    eps, eps_f : float
        Radii of ``Phi`` and ``Phi_f`` in the ``P_f``-norm, ``0 < eps_f < eps``.
    lambda_min_QP : float
        ``lambda_min(Q^_P)`` of Lemma 5.1, > 0.
    alpha : float
        ``0 < alpha < 1``.
    T0_star, Tk_star : float
        ``T_0*`` and ``T_k*`` (times to reach ``Phi_f`` of the first and the current OCP).
    factor : float
        2 (printed) or 4 (see above); any positive value is accepted.

    Returns
    -------
    float
    """
    L = _nonneg(L_phi_P, "L_phi_P")
    e = _positive(eps, "eps")
    ef = _positive(eps_f, "eps_f")
    if not ef < e:
        raise InputError(f"must satisfy eps_f < eps, got eps_f = {eps_f!r}, eps = {eps!r}",
                         key="eps_f")
    lam = _positive(lambda_min_QP, "lambda_min_QP")
    a = _nonneg(alpha, "alpha")
    if not a < 1:
        raise InputError(f"must satisfy 0 < alpha < 1, got {alpha!r}", key="alpha")
    T0 = _nonneg(T0_star, "T0_star")
    Tk = _nonneg(Tk_star, "Tk_star")
    c = _positive(factor, "factor") * (e - ef) / (lam * (1 - a) * ef)
    if L == 0:
        return c
    return math.log1p(L * c * math.exp(L * (T0 - Tk))) / L


# --- all Chapter 4 constants ------------------------------------------------------------------

def _pair(value: Any, lo_key: str, hi_key: str) -> tuple[Any, Any]:
    if isinstance(value, Mapping):
        return value.get(lo_key), value.get(hi_key)
    if isinstance(value, (tuple, list)) and len(value) == 2:
        return value[0], value[1]
    raise InputError(f"expected {{{lo_key!r}: .., {hi_key!r}: ..}} or a pair (lo, hi)",
                     key=lo_key)


def _finite_or_none(lo: Any, hi: Any, size: int) -> tuple[Array | None, Array | None]:
    """The input box when both ends are given and finite, else (None, None)."""
    if lo is None or hi is None:
        return None, None
    try:
        finite = bool(np.all(np.isfinite(np.asarray(lo, float)))
                      and np.all(np.isfinite(np.asarray(hi, float))))
    except (TypeError, ValueError):
        raise InputError(f"expected numbers, got {lo!r}, {hi!r}", key="u_min") from None
    if not finite:
        return None, None
    return _box(lo, hi, size, "u")


def chapter4_constants(model: Any, Q: ArrayLike, P: ArrayLike, constraints_or_boxes: Any,
                       T_p: float, region: Any = None, *, rel_tol: float = 0.05,
                       max_boxes: int = 200_000) -> dict[str, Any]:
    """Every constant of Chapter 4, bounded soundly over a stated region.

    ``L_phi`` (4.2) and ``L_G`` (Assumption 4.1) by :func:`lipschitz_phi` and
    :func:`bound_input_gain`, ``L_F`` and ``L_Vf`` (Lemma 4.1) by :func:`lipschitz_quadratic`
    with ``W = Q`` and ``W = P``, and ``L_J`` (4.17) by :func:`lipschitz_value_function`
    (rounded up by 16 ulps).

    Parameters
    ----------
    model : LinearModel, InputAffineModel or NonlinearModel
        The plant (4.1).
    Q : array_like, shape (n, n)
        Stage-cost weight, ``F = x'Qx + u'Ru``.
    P : array_like, shape (n, n)
        Terminal-cost weight, ``V_f = x'Px``.
    constraints_or_boxes : Constraints, dict or (u_min, u_max)
        The input box ``U`` (``u_min``, ``u_max``); a ``Constraints`` or a dict may also carry
        the state box (``x_min``, ``x_max``) used when ``region`` is None.  Infinite input
        bounds are accepted only where ``U`` is not needed (an LTI plant).
    T_p : float
        Prediction horizon.
    region : dict or (x_min, x_max), optional
        The state box ``R_x`` (finite).  It must contain every trajectory the proofs compare
        (for Lemma 4.2: the optimal and the candidate trajectories from the states of the
        stability region Sigma_V); the constants hold on it, not on R^n.
    rel_tol, max_boxes
        Passed to the branch and bound.

    Returns
    -------
    dict
        ``{"L_phi", "L_G", "L_F", "L_Vf", "L_J": float, "T_p": float,
        "region": {"x_min", "x_max", "u_min", "u_max"}, "method": str,
        "bounds": {name: Bound.as_dict()}}`` (JSON-ready).

    Raises
    ------
    InputError
        For a missing or unbounded region, or when a constant could not be bounded.
    """
    n = int(model.n)
    m = int(model.m)
    if isinstance(constraints_or_boxes, Constraints):
        u_min, u_max = constraints_or_boxes.u_min, constraints_or_boxes.u_max
        x_min, x_max = constraints_or_boxes.x_min, constraints_or_boxes.x_max
    elif isinstance(constraints_or_boxes, Mapping):
        u_min, u_max = _pair(constraints_or_boxes, "u_min", "u_max")
        x_min, x_max = constraints_or_boxes.get("x_min"), constraints_or_boxes.get("x_max")
    else:
        u_min, u_max = _pair(constraints_or_boxes, "u_min", "u_max")
        x_min = x_max = None
    if region is not None:
        x_min, x_max = _pair(region, "x_min", "x_max")
    if x_min is None or x_max is None:
        raise InputError("the state region R_x is needed: give region = (x_min, x_max) or "
                         "finite x_min, x_max in the constraints", key="region")
    xl, xh = _box(x_min, x_max, n, "x")
    ul, uh = _finite_or_none(u_min, u_max, m)
    T_p = _positive(T_p, "T_p")
    kw = dict(rel_tol=rel_tol, max_boxes=max_boxes)
    b_phi = lipschitz_phi(model, xl, xh, ul, uh, **kw)
    b_G = bound_input_gain(model, xl, xh, ul, uh, **kw)
    b_F = lipschitz_quadratic(_square(Q, "Q"), xl, xh)
    b_V = lipschitz_quadratic(_square(P, "P"), xl, xh)
    for name, b in (("L_phi", b_phi), ("L_G", b_G), ("L_F", b_F), ("L_Vf", b_V)):
        if not math.isfinite(b.value):
            raise InputError(f"{name} could not be bounded over the region ({b.method})",
                             key="region")
    L_J = lipschitz_value_function(b_F.value, b_V.value, b_phi.value, T_p) * (1 + 16 * _EPS)

    def lst(a: Array | None) -> list[float] | None:
        return None if a is None else [float(v) for v in a]

    method = ("sound upper bounds over R_x x U: L_phi = sup ||d phi/dx||_2 (4.2) and "
              "L_G = sup ||g(x)||_2 (Assumption 4.1) by interval branch and bound (closed form "
              "for an LTI plant), L_F = sup ||2Qx||_2 and L_Vf = sup ||2Px||_2 (Lemma 4.1) over "
              "the vertices of R_x, L_J from (4.17); valid for trajectories that stay in R_x")
    return {
        "L_phi": b_phi.value, "L_G": b_G.value, "L_F": b_F.value, "L_Vf": b_V.value,
        "L_J": float(L_J), "T_p": T_p,
        "region": {"x_min": lst(xl), "x_max": lst(xh), "u_min": lst(ul), "u_max": lst(uh)},
        "method": method,
        "bounds": {"L_phi": b_phi.as_dict(), "L_G": b_G.as_dict(), "L_F": b_F.as_dict(),
                   "L_Vf": b_V.as_dict(),
                   "L_J": {"value": float(L_J), "method": "(4.17) from the bounds above, "
                           "rounded up by 16 ulps (L_J is increasing in L_F, L_Vf, L_phi)"}},
    }
