"""Sound certification of the terminal region of nonlinear MPC.

The terminal ingredients of the thesis are a local gain ``K`` (``u = K x``), a matrix ``P`` and
a level ``epsilon`` with ``Phi = {x : x' P x <= epsilon}`` such that ``V_f(x) = x' P x``
decreases along the closed loop ``x' = phi(x, K x)``:

    2 x' P phi(x, K x) <= -c x' Q* x     for all x in Phi,     Q* = Q + K' R K,

which is (2.11) (Assumption 2.2) and (4.9) (Assumption 4.2) with ``c = 1``, and (5.6)
(Lemma 5.1) with ``c = 1/2``.  Lemma 5.1 proves such a level exists but gives no number;
sampling points of ``Phi`` certifies nothing.  This module *proves* the inequality on a given
level by branch and bound with interval arithmetic (:mod:`apmpc.numerics.intervals`), and
searches for the largest level that it can prove.

The sufficient condition
------------------------
Let ``A_K = A_f + B_f K`` be the linearised closed loop, ``P`` solve
``A_K' P + P A_K = -rho Q*`` (``rho > 0``) and ``0 < c < rho``.  With ``J(z)`` the Jacobian of
``x -> phi(x, K x)`` at ``z`` and ``E(z) = J(z) - A_K``, as ``phi(0, 0) = 0``,

    phi(x, K x) = A_K x + psi(x),   psi(x) = int_0^1 E(theta x) dtheta x,
    2 x' P phi(x, K x) = -rho x' Q* x + 2 x' P psi(x),

as in the proof of Lemma 5.1.  Substituting ``x = H y`` with
``Qhat = P^{-1/2} Q* P^{-1/2}``, ``G = Qhat^{-1/2} P^{1/2}``, ``H = P^{-1/2} Qhat^{-1/2}``
(so ``x' Q* x = y' y`` and ``H' P = G``) and ``T(z) = G E(z) H + (G E(z) H)'``,
``2 x' P psi(x) = y' [int_0^1 T(theta x) dtheta] y``.  As ``lambda_max`` is convex and ``Phi``
is star-shaped about 0, the inequality holds on ``Phi_level = {z : z' P z <= level}`` if

    lambda_max(T(z)) <= rho - c     for all z in Phi_level.                      (*)

Box bound.  If ``[J_lo, J_hi]`` encloses ``J`` over a box ``B``, with centre ``J_c`` and radius
``J_r``, then ``E(z) = (J_c - A_K) + D`` with ``|D| <= J_r`` and, for every ``z`` in ``B``,

    lambda_max(T(z)) <= lambda_max(T_c) + 2 || |G| J_r |H| ||_2,    T_c = T at E = J_c - A_K,

because ``||G D H||_2 <= || |G| |D| |H| ||_2`` and the spectral norm is monotone on
nonnegative matrices.  :func:`certify_decrease` splits boxes covering ``Phi_level`` until every
box meeting it has a bound ``<= rho - c`` (certified), or a point of ``Phi_level`` violates
(*) (a counterexample to the sufficient condition), or the box budget runs out.

Floating point.  Interval enclosures are outward rounded.  ``G`` and ``H`` are computed in
floating point, so each bound also carries the residual of the transformation
(``lambda_max(G A_K H + (G A_K H)') + rho + c ||H' Q* H - I||_2``, which is ~1e-15 when ``P``
solves the Lyapunov equation) and a relative margin of a few hundred ulps for the rounding of
the small dense linear algebra (matrix products, ``eigvalsh``, ``svd``).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike

from ..errors import InputError
from .intervals import interval_eval

__all__ = ["CertifyResult", "DecreaseCondition", "certify_decrease", "largest_certified_level"]

_EPS = np.finfo(float).eps


@dataclass
class CertifyResult:
    """Outcome of a certification.

    Attributes
    ----------
    ok : bool
        True when (*) (hence the decrease inequality) is proved on ``Phi_level``.
    level : float
        The level of ``Phi_level = {x : x' P x <= level}`` (``epsilon`` of Assumption 2.2,
        ``epsilon**2`` of Lemma 5.1).
    bound : float
        The largest certified box bound on ``lambda_max(T)`` when ``ok``; the value of
        ``lambda_max(T(z))`` at the counterexample when one was found.
    target : float
        ``rho - c``.
    boxes : int
        Number of boxes examined.
    reason : str
        Human-readable explanation.
    counterexample : list of float or None
        A point of ``Phi_level`` where (*) fails.
    """

    ok: bool
    level: float
    bound: float
    target: float
    boxes: int
    reason: str
    counterexample: list[float] | None = None

    def as_dict(self) -> dict[str, Any]:
        """The result as a JSON-ready dictionary."""
        return asdict(self)


def _sym_power(S: np.ndarray, p: float) -> np.ndarray:
    w, V = np.linalg.eigh(0.5 * (S + S.T))
    if np.min(w) <= 0:
        raise InputError("matrix is not positive definite")
    return (V * w**p) @ V.T


class DecreaseCondition:
    """The sufficient condition (*) ``lambda_max(T(z)) <= rho - c`` and its box bounds.

    Parameters
    ----------
    f : casadi.Function
        ``f(x, u) -> xdot`` with ``x`` of size n and ``u`` of size m, ``f(0, 0) = 0``.
    K : array_like, shape (m, n)
        Local gain, ``u = K x``.
    P : array_like, shape (n, n)
        SPD solution of ``A_K' P + P A_K = -rho Q*``.
    Q_star : array_like, shape (n, n)
        ``Q + K' R K`` (SPD).
    rho, c : float
        Lyapunov factor and required decrease, ``0 < c < rho``.
    """

    def __init__(self, f: ca.Function, K: ArrayLike, P: ArrayLike, Q_star: ArrayLike,
                 rho: float, c: float):
        if not isinstance(f, ca.Function) or f.n_in() != 2 or f.n_out() < 1:
            raise TypeError("f must be a casadi.Function f(x, u) -> xdot")
        n, m = f.nnz_in(0), f.nnz_in(1)
        K = np.atleast_2d(np.asarray(K, float))
        P = np.asarray(P, float)
        Q_star = np.asarray(Q_star, float)
        if K.shape != (m, n) or P.shape != (n, n) or Q_star.shape != (n, n):
            raise InputError(f"expected K {(m, n)}, P and Q_star {(n, n)}; got "
                             f"{K.shape}, {P.shape}, {Q_star.shape}")
        if not (np.isfinite(rho) and np.isfinite(c) and 0 < c < rho):
            raise InputError(f"need 0 < c < rho, got c={c}, rho={rho}")
        self.n, self.rho, self.c = n, float(rho), float(c)
        self.target = self.rho - self.c
        self.P = 0.5 * (P + P.T)
        self.Q_star = 0.5 * (Q_star + Q_star.T)

        z = ca.SX.sym("z", n)
        xdot = f(z, ca.mtimes(ca.DM(K), z))
        if xdot.numel() != n:
            raise InputError(f"f(x, u) must return {n} entries, got {xdot.numel()}")
        xdot = ca.reshape(xdot, n, 1)
        self._f_cl = ca.Function("f_cl", [z], [xdot])
        self._jac = ca.Function("J_cl", [z], [ca.densify(ca.jacobian(xdot, z))])
        f0 = np.asarray(self._f_cl(np.zeros(n))).ravel()
        if np.any(f0 != 0):
            raise InputError(f"the origin must be an equilibrium, f(0, 0) = {f0.tolist()}")
        self.A_K = np.asarray(self._jac(np.zeros(n)))

        try:
            P_mh = _sym_power(self.P, -0.5)
            Qhat_mh = _sym_power(P_mh @ self.Q_star @ P_mh, -0.5)
        except ValueError as exc:
            raise InputError("P and Q_star must be symmetric positive definite") from exc
        self.H = P_mh @ Qhat_mh
        self.G = self.H.T @ self.P  # = Qhat^{-1/2} P^{1/2}
        self.P_inv = np.linalg.inv(self.P)
        self._absG, self._absH = np.abs(self.G), np.abs(self.H)
        self._scale = np.linalg.norm(self.G, 2) * np.linalg.norm(self.H, 2)

        S_K = self._T(self.A_K)  # = -rho I when P solves the Lyapunov equation exactly
        resid = np.linalg.norm(S_K + self.rho * np.eye(n), 2)
        if resid > 1e-6 * max(1.0, self.rho):
            raise InputError("P does not solve A_K' P + P A_K = -rho Q* (residual "
                             f"{resid:.3g} in the scaled form), with A_K the Jacobian of "
                             "f(x, Kx) at 0")
        lyap = np.linalg.eigvalsh(S_K)[-1] + self.rho
        gram = np.linalg.norm(self.H.T @ self.Q_star @ self.H - np.eye(n), 2)
        self.correction = max(0.0, lyap + self.c * gram) * (1 + 1e-6) + 1e-300

    def _jac_at(self, z: np.ndarray) -> np.ndarray:
        B, n = z.shape
        out = np.asarray(self._jac(z.T))  # (n, n * B), block b is J(z_b)
        return out.reshape(n, B, n).transpose(1, 0, 2)

    def _T(self, E: np.ndarray) -> np.ndarray:
        M = self.G @ E @ self.H
        return M + np.swapaxes(M, -1, -2)

    def lambda_max(self, z: ArrayLike) -> np.ndarray:
        """``lambda_max(T(z))`` with the exact Jacobian, for points ``z`` of shape (B, n)."""
        z = np.atleast_2d(np.asarray(z, float))
        return np.linalg.eigvalsh(self._T(self._jac_at(z) - self.A_K))[:, -1]

    def decrease_margin(self, x: ArrayLike) -> np.ndarray:
        """``2 x' P f(x, Kx) + c x' Q* x`` for points of shape (B, n); <= 0 is required."""
        x = np.atleast_2d(np.asarray(x, float))
        fx = np.asarray(self._f_cl(x.T)).T
        return (2 * np.sum((x @ self.P) * fx, axis=1)
                + self.c * np.sum((x @ self.Q_star) * x, axis=1))

    def box_bound(self, lo: ArrayLike, hi: ArrayLike) -> np.ndarray:
        """Certified upper bounds on ``lambda_max(T(z))`` over boxes ``lo <= z <= hi``.

        Parameters
        ----------
        lo, hi : array_like, shape (B, n)

        Returns
        -------
        ndarray, shape (B,)
            ``lambda_max(T_c) + 2 || |G| J_r |H| ||_2`` plus the floating-point margin and the
            transformation residual; ``inf`` where the Jacobian enclosure is not finite.
        """
        lo = np.atleast_2d(np.asarray(lo, float))
        hi = np.atleast_2d(np.asarray(hi, float))
        B, n = lo.shape
        flat_lo, flat_hi = interval_eval(self._jac, lo, hi)  # column-major (B, n*n)
        J_lo = flat_lo.reshape(B, n, n).transpose(0, 2, 1)
        J_hi = flat_hi.reshape(B, n, n).transpose(0, 2, 1)
        finite = np.all(np.isfinite(J_lo) & np.isfinite(J_hi), axis=(1, 2))
        J_lo = np.where(finite[:, None, None], J_lo, 0.0)
        J_hi = np.where(finite[:, None, None], J_hi, 0.0)
        J_c = 0.5 * (J_lo + J_hi)
        J_r = np.nextafter(np.maximum(J_hi - J_c, J_c - J_lo), np.inf)
        E_c = J_c - self.A_K
        lam = np.linalg.eigvalsh(self._T(E_c))[:, -1]
        nrm = np.linalg.svd(self._absG @ J_r @ self._absH, compute_uv=False)[:, 0]
        size = self._scale * np.linalg.norm(E_c, axis=(1, 2)) + np.abs(lam) + nrm
        margin = 256 * n * _EPS * size
        bound = lam + 2 * nrm * (1 + 8 * n * _EPS) + margin + self.correction
        return np.where(finite, bound, np.inf)


def _misses_ellipsoid(lo: np.ndarray, hi: np.ndarray, P: np.ndarray, P_inv: np.ndarray,
                      level: float) -> np.ndarray:
    """True for boxes that provably do not meet ``{z : z' P z <= level}``.

    Two sound tests: the separating hyperplane with normal ``P c`` (``c`` the box centre),
    and an interval lower bound of ``z' P z`` over the box.
    """
    c, r = 0.5 * (lo + hi), 0.5 * (hi - lo)
    a = c @ P
    support = np.sqrt(level * np.sum((a @ P_inv) * a, axis=1))
    lowest = np.sum(a * c, axis=1) - np.sum(np.abs(a) * r, axis=1)
    sep = lowest > support * (1 + 1e-9) + 1e-300
    # interval lower bound of sum_ij P_ij z_i z_j
    prods = np.stack([lo[:, :, None] * lo[:, None, :], lo[:, :, None] * hi[:, None, :],
                      hi[:, :, None] * lo[:, None, :], hi[:, :, None] * hi[:, None, :]])
    pmin, pmax = prods.min(axis=0), prods.max(axis=0)
    diag = np.arange(lo.shape[1])
    straddle = (lo <= 0) & (hi >= 0)
    pmin[:, diag, diag] = np.where(straddle, 0.0, pmin[:, diag, diag])
    q_lo = np.sum(np.where(P > 0, P * pmin, P * pmax), axis=(1, 2))
    return sep | (q_lo > level * (1 + 1e-9) + 1e-300)


def _branch_and_bound(cond: DecreaseCondition, level: float, max_boxes: int,
                      batch_size: int) -> CertifyResult:
    P, target = cond.P, cond.target
    half = np.sqrt(level * np.diag(cond.P_inv)) * (1 + 1e-9)
    lo_q, hi_q = -half[None, :], half[None, :]
    metric = np.sqrt(np.diag(P))
    boxes, best = 0, -np.inf
    while lo_q.shape[0]:
        if boxes >= max_boxes:
            return CertifyResult(False, level, best, target, boxes,
                                 f"inconclusive: budget of {max_boxes} boxes exhausted with "
                                 f"{lo_q.shape[0]} boxes still open", None)
        take = min(batch_size, lo_q.shape[0], max_boxes - boxes)
        lo, hi = lo_q[:take], hi_q[:take]
        lo_q, hi_q = lo_q[take:], hi_q[take:]
        boxes += take
        meet = ~_misses_ellipsoid(lo, hi, P, cond.P_inv, level)
        lo, hi = lo[meet], hi[meet]
        if not lo.shape[0]:
            continue
        bound = cond.box_bound(lo, hi)
        done = bound <= target
        if np.any(done):
            best = max(best, float(np.max(bound[done])))
        lo, hi = lo[~done], hi[~done]
        if not lo.shape[0]:
            continue
        # the box centres pulled radially into Phi_level: candidate counterexamples
        ctr = 0.5 * (lo + hi)
        q = np.sum((ctr @ P) * ctr, axis=1)
        with np.errstate(divide="ignore"):
            scale = np.where(q > level, np.sqrt(level / np.where(q > 0, q, 1.0)), 1.0)
        z = ctr * (scale * (1 - 1e-12))[:, None]
        lam = cond.lambda_max(z)
        k = int(np.argmax(lam))
        if lam[k] > target:
            zk = z[k]
            dec = float(cond.decrease_margin(zk[None, :])[0])
            verdict = ("is violated there too" if dec > 0 else
                       "still holds there (the sufficient condition is conservative)")
            reason = (f"counterexample: lambda_max(T(z)) = {lam[k]:.6g} > rho - c = "
                      f"{target:.6g} at z with z'Pz = {float(zk @ P @ zk):.6g} <= level; "
                      f"the decrease inequality itself {verdict} "
                      f"(2z'Pf + c z'Q*z = {dec:.3g})")
            return CertifyResult(False, level, float(lam[k]), target, boxes, reason,
                                 zk.tolist())
        # split along the side that is longest in the P metric
        dim = np.argmax((hi - lo) * metric, axis=1)
        rows = np.arange(lo.shape[0])
        mid = 0.5 * (lo[rows, dim] + hi[rows, dim])
        hi_left, lo_right = hi.copy(), lo.copy()
        hi_left[rows, dim] = mid
        lo_right[rows, dim] = mid
        lo_q = np.concatenate([lo_q, lo, lo_right])
        hi_q = np.concatenate([hi_q, hi_left, hi])
    return CertifyResult(True, level, best, target, boxes,
                         f"certified: lambda_max(T) <= {best:.6g} <= rho - c = {target:.6g} "
                         f"on Phi_level ({boxes} boxes)", None)


def certify_decrease(f: ca.Function, K: ArrayLike, P: ArrayLike, Q_star: ArrayLike,
                     rho: float, c: float, level: float, *, max_boxes: int = 20000,
                     batch_size: int = 1024) -> CertifyResult:
    """Prove ``2 x' P f(x, Kx) <= -c x' Q* x`` on ``{x : x' P x <= level}``.

    Branch and bound on the sufficient condition (*) of the module docstring (the decrease
    condition (2.11), (4.9) with ``c = 1`` and (5.6) with ``c = 1/2``).

    Parameters
    ----------
    f : casadi.Function
        ``f(x, u) -> xdot`` built from SX (or expandable to SX), ``f(0, 0) = 0``.
    K : array_like, shape (m, n)
        Local gain, ``u = K x``, ``A_K = A_f + B_f K`` Hurwitz.
    P : array_like, shape (n, n)
        SPD solution of ``A_K' P + P A_K = -rho Q*``.
    Q_star : array_like, shape (n, n)
        ``Q + K' R K``.
    rho, c : float
        ``0 < c < rho``.
    level : float
        The level of ``Phi_level`` (>= 0).
    max_boxes : int
        Budget of examined boxes; when exhausted the result is inconclusive (``ok=False``).
    batch_size : int
        Boxes processed per vectorised batch.

    Returns
    -------
    CertifyResult
        ``ok=True`` only if the inequality is proved on the whole of ``Phi_level``.
    """
    if not (np.isfinite(level) and level >= 0):
        raise InputError(f"level must be finite and >= 0, got {level}")
    cond = DecreaseCondition(f, K, P, Q_star, rho, c)
    return _branch_and_bound(cond, float(level), int(max_boxes), int(batch_size))


def largest_certified_level(f: ca.Function, K: ArrayLike, P: ArrayLike, Q_star: ArrayLike,
                            rho: float, c: float, level_max: float, *, rel_tol: float = 1e-3,
                            max_boxes: int = 20000, batch_size: int = 1024,
                            min_ratio: float = 1e-12) -> CertifyResult:
    """The largest level ``<= level_max`` that :func:`certify_decrease` proves.

    ``level_max`` is tried first; otherwise a certified level is searched downwards by factors
    of 10 (down to ``min_ratio * level_max``), then the bracket is bisected on a log scale
    until ``hi / lo <= 1 + rel_tol``.  A counterexample at some level also caps the bracket at
    its ``z' P z``.

    Parameters
    ----------
    f, K, P, Q_star, rho, c, max_boxes, batch_size
        As in :func:`certify_decrease`.
    level_max : float
        Cap on the level (> 0).
    rel_tol : float
        Relative width of the final bracket.
    min_ratio : float
        Smallest level tried, relative to ``level_max``.

    Returns
    -------
    CertifyResult
        The result at the largest certified level; ``ok=False, level=0`` if no level
        certifies.
    """
    if not (np.isfinite(level_max) and level_max > 0):
        raise InputError(f"level_max must be finite and > 0, got {level_max}")
    cond = DecreaseCondition(f, K, P, Q_star, rho, c)

    def run(level: float) -> CertifyResult:
        return _branch_and_bound(cond, level, int(max_boxes), int(batch_size))

    def cap(res: CertifyResult, level: float) -> float:
        if res.counterexample is None:
            return level
        z = np.asarray(res.counterexample)
        return min(level, float(z @ cond.P @ z))

    res = run(float(level_max))
    if res.ok:
        return res
    hi, level, best = cap(res, float(level_max)), float(level_max), None
    while level > min_ratio * level_max:
        level = min(level, hi) / 10
        res = run(level)
        if res.ok:
            best = res
            break
        hi = cap(res, level)
    if best is None:
        return CertifyResult(False, 0.0, res.bound, res.target, res.boxes,
                             f"no level down to {level:.3g} certifies; last attempt: "
                             f"{res.reason}", res.counterexample)
    lo = best.level
    while hi > lo * (1 + rel_tol):
        mid = float(np.sqrt(lo * hi))
        res = run(mid)
        if res.ok:
            lo, best = mid, res
        else:
            hi = max(cap(res, mid), lo * (1 + 0.5 * rel_tol))
    best.reason += f"; largest certified level {lo:.6g} (not certified at {hi:.6g})"
    return best
