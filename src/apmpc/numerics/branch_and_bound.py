"""A sound upper bound on ``sup_z ||M(z)||`` over a box: interval branch and bound.

The engine behind the Lipschitz constants of :mod:`apmpc.numerics.lipschitz`: for a matrix
expression ``M(z)`` (CasADi SX; for ``L_phi`` of (4.2) the Jacobian ``J = d phi/dx`` as a
function of ``z = [x; u]``) and a finite box ``lo <= z <= hi`` it returns a :class:`Bound`, an
**upper bound** on the supremum of the induced 2-norm, or of the P-norm of (5.8), together with
the evidence for it.

Method
------
``M`` is enclosed on sub-boxes by the natural interval extension of
:mod:`apmpc.numerics.intervals`.  On each box the enclosure is an interval matrix
``[M_lo, M_hi] = M_c +- M_r`` and its spectral norm is bounded by the smaller of

- ``|| max(|M_lo|, |M_hi|) ||_2 = || |M_c| + M_r ||_2`` (for every ``A`` with
  ``|A| <= N`` elementwise, ``||A||_2 <= || |A| ||_2 <= ||N||_2``: the 2-norm of a nonnegative
  matrix is monotone in its entries), and
- ``||M_c||_2 + ||M_r||_2`` (triangle inequality and the same monotonicity).

In the ``P``-weighted norm of (5.8), ``||y||_P = sqrt(y' P y)``, the induced norm is
``||S M S^{-1}||_2`` for any ``S`` with ``S' S = P`` (here the Cholesky factor): the interval
matrix ``S M S^{-1}`` has centre ``S M_c S^{-1}`` and radius ``|S| M_r |S^{-1}|``.

A branch and bound over boxes refines the bound: boxes are bisected (along the coordinate, among
those ``M`` depends on, whose bisection lowers the bound most) until the bound is within
``rel_tol`` of the best *lower* bound, the largest norm actually attained at a sample point (box
centres, the region's corners, random points and a local maximisation from the best of them), or
until the budget ``max_boxes`` of examined boxes is spent (``converged=False``; the bound is
still sound, only looser).

Floating point
--------------
The interval enclosure is rigorous (:mod:`apmpc.numerics.intervals`).  The matrix products and
singular values computed afterwards are rounded up by explicit margins: ``gamma = 4 (k + 1) eps`` of
``|S| |M_c| |S^{-1}|`` for the products (the standard forward error bound of a matrix product
with inner dimension ``k``), a relative ``16 (rows + cols) eps`` for the computed largest
singular value (backward stability of the SVD), and for the P-norm the residuals
``||P - S'S||`` and ``||I - S S^{-1}||`` of the computed factor (doubled).  Lower bounds are
plain floating-point evaluations at points; they are values actually attained (up to rounding),
never bounds.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import asdict, dataclass, field
from typing import Any

import casadi as ca
import numpy as np
from scipy.linalg import solve_triangular

from .._validation import Array
from ..errors import InputError
from ._lazy import lazy
from .intervals import interval_eval

minimize = lazy("scipy.optimize", "minimize")

__all__ = ["EPS", "TINY", "Bound", "Weight", "constant_bound", "sup_bound"]

EPS = float(np.finfo(float).eps)
"""The machine epsilon of float64, the unit of the rounding margins."""
TINY = 1e-300
"""Added to upper bounds (and to divisors) so that a bound of 0 is still rounded up."""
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
        The sample point attaining ``lower`` (``[x; u]`` for
        :func:`~apmpc.numerics.lipschitz.lipschitz_phi`, ``x`` for the others), or None.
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


# --- the weighted norm ------------------------------------------------------------------------

@dataclass(frozen=True)
class Weight:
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
    def identity(cls, n: int) -> Weight:
        eye = np.eye(n)
        return cls(eye, eye, eye, eye, 1.0)

    @classmethod
    def from_P(cls, P: Array) -> Weight:
        n = P.shape[0]
        # upper triangular, S'S = P up to rounding
        S = np.asarray(np.linalg.cholesky(P).T, dtype=np.float64)
        Si = solve_triangular(S, np.eye(n), lower=False)
        lam_min = float(np.linalg.eigvalsh(P)[0])
        res_p = float(np.linalg.norm(P - S.T @ S, 2)) + 4 * (n + 1) * EPS * float(
            np.linalg.norm(P, 2))
        res_i = float(np.linalg.norm(np.eye(n) - S @ Si, 2)) + 4 * (n + 1) * EPS * float(
            np.linalg.norm(S, 2) * np.linalg.norm(Si, 2))
        rho = 2 * res_p / max(lam_min - 2 * res_p, TINY)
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


def _enclosure_norm_bound(J_lo: np.ndarray, J_hi: np.ndarray, weight: Weight | None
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
            raise InputError("the P-norm needs a square matrix", key="weight", source="argument")
        T_c = weight.S @ J_c @ weight.Si
        gamma = 4 * (r + 1) * EPS
        T_r = (weight.absS @ J_r @ weight.absSi
               + gamma * (weight.absS @ np.abs(J_c) @ weight.absSi)) * (1 + gamma)
        absmax = (np.abs(T_c) + T_r) * (1 + 2 * EPS)
        factor = weight.factor
    b1 = _sigma_max(absmax)
    b2 = _sigma_max(T_c) + _sigma_max(T_r)
    bound = np.minimum(b1, b2) * (1 + 16 * (r + c) * EPS) * factor + TINY
    return np.where(finite, bound, np.inf)


# --- branch and bound of sup ||M(z)|| over a box --------------------------------------------

class _SupNorm:
    """``sup_{lo <= z <= hi} ||S M(z) S^{-1}||_2`` for an SX matrix expression ``M(z)``."""

    def __init__(self, z: ca.SX, M: ca.SX, weight: Weight | None):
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
                ok = worst <= best * (1 + 1e-9) + TINY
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


def sup_bound(z: ca.SX, M: ca.SX, lo: Array, hi: Array, weight: Weight | None, *,
               rel_tol: float, atol: float, max_boxes: int, batch_size: int, samples: int,
               what: str) -> Bound:
    """The branch and bound of ``sup_{lo <= z <= hi} ||M(z)||`` (the module's method).

    Parameters
    ----------
    z : casadi.SX
        The variables, a column of ``d`` symbols.
    M : casadi.SX
        The matrix expression in ``z``.
    lo, hi : ndarray, shape (d,)
        The box (finite, ``lo <= hi``).
    weight : Weight or None
        The P-norm of (5.8) (``Weight.from_P(P)``), or None for the induced 2-norm.
    rel_tol, atol : float
        Stop when the bound is within ``rel_tol`` (relative) plus ``atol`` of the best lower
        bound.
    max_boxes : int
        Budget of examined boxes; when spent the (sound, looser) bound is returned with
        ``converged=False``.
    batch_size : int
        Boxes bisected per vectorised round.
    samples : int
        Random sample points for the initial lower bound (seeded, reproducible).
    what : str
        What is bounded, the start of ``Bound.method``.

    Returns
    -------
    Bound
        ``witness`` is the sample point ``z`` attaining ``lower``.
    """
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
    method = (f"{what}: natural interval enclosure (apmpc.numerics.intervals) on boxes, spectral "
              "norm of the interval matrix bounded by min(|| |M_c| + M_r ||_2, ||M_c||_2 + "
              f"||M_r||_2), branch and bound to rel_tol {rel_tol:g} of the best value attained "
              f"at a sample point; {boxes} boxes examined, {status}")
    return Bound(float(value), float(lower), int(boxes), method, bool(converged),
                 [float(v) for v in witness])


# --- a constant matrix ---------------------------------------------------------------------------

def constant_bound(M: Array, weight: Weight | None, what: str, norm_text: str) -> Bound:
    """``||M||`` of a constant matrix (a linear plant's ``A`` or ``B``), rounded up by the
    floating-point margins; ``lower`` is the computed norm itself.

    Parameters
    ----------
    M : ndarray, shape (r, c)
    weight : Weight or None
        As in :func:`sup_bound`.
    what, norm_text : str
        What is bounded and the name of the norm, for ``Bound.method``.
    """
    M3 = M[None, :, :]
    value = float(_enclosure_norm_bound(M3, M3, weight)[0])
    Mt = M if weight is None else weight.S @ M @ weight.Si
    lower = float(_sigma_max(Mt[None])[0])
    return Bound(value, lower, 0, f"{what}: closed form, the {norm_text} of a constant matrix "
                 "(rounded up by the floating-point margins)", True, None)
