"""H-polytopes with a lazily computed V-representation, for the set computations of Section 3.2.

Section 3.2 works with polyhedral constraint sets X = {x : H_x x <= h_x} (3.25) and
U = {u : H_u u <= h_u} (3.26), builds a lambda-contractive set S of X (Definition 3.3) by the
iteration Omega_{j+1} = Q_lambda(Omega_j) cap X (3.30)-(3.31), represents it by its vertices
S = co{v_1, ..., v_N} (3.34), and uses its gauge function Psi_S (Lemma 3.3, eq. 3.32; Problem 3.2,
eq. 3.36).  :class:`Polytope` provides the operations this needs: exact projection
(Fourier-Motzkin, :mod:`apmpc.sets.projection`), redundancy removal, vertex enumeration,
scaling lambda S, pre-images {x : A x in S}, inclusion tests and the gauge.

Numerics and tolerances
-----------------------
Everything is float64.  Wherever a tolerance is applied the rows are first normalised to unit
Euclidean norm, so that ``H_i x - h_i`` is a signed distance to the hyperplane of row i and the
tolerances below are distances (relative ones are multiplied by ``max(1, |h_i|)`` or by the
size of the set):

* :data:`ROW_ZERO_TOL` -- a row with ``||H_i|| <= ROW_ZERO_TOL * max_j ||H_j||`` is a zero row:
  redundant when ``h_i >= 0``, a proof of emptiness when ``h_i < 0``.
* :data:`DUPLICATE_DECIMALS` -- unit normals equal after rounding to this many decimals are one
  direction; only the row with the smallest offset is kept.
* :data:`REDUNDANCY_TOL` -- row i is redundant when ``max H_i x`` over the other rows is at most
  ``h_i + REDUNDANCY_TOL * max(1, |h_i|)``: removing it enlarges the set by at most that
  distance.  The same margin is required before a ray-shooting test certifies a facet.
* :data:`INTERIOR_TOL` -- the set counts as full-dimensional when its Chebyshev radius exceeds
  ``INTERIOR_TOL * max(1, max_i |h_i|)``.
* :data:`VERTEX_MERGE_TOL` -- computed vertices closer than ``VERTEX_MERGE_TOL * scale`` are one.
* :data:`VERIFY_TOL` -- the qhull redundancy removal is accepted only if every dropped row is
  satisfied by every vertex of the reduced set within ``VERIFY_TOL * scale``.

LPs are solved by HiGHS through :func:`scipy.optimize.linprog` (``method="highs"``) with primal
and dual feasibility tolerances of 1e-9; convex hulls and halfspace intersections by qhull
(:mod:`scipy.spatial`).
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import ArrayLike
from scipy.linalg import null_space
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from ..numerics._lazy import lazy
from .projection import fourier_motzkin

linprog = lazy("scipy.optimize", "linprog")
ConvexHull = lazy("scipy.spatial", "ConvexHull")
HalfspaceIntersection = lazy("scipy.spatial", "HalfspaceIntersection")
_kd_tree = lazy("scipy.spatial", "cKDTree")


def _qhull_error() -> type[Exception]:
    """scipy.spatial.QhullError (for an except clause: scipy.spatial is imported lazily)."""
    from scipy.spatial import QhullError
    return QhullError

__all__ = [
    "DUPLICATE_DECIMALS",
    "INTERIOR_TOL",
    "REDUNDANCY_TOL",
    "ROW_ZERO_TOL",
    "VERIFY_TOL",
    "VERTEX_MERGE_TOL",
    "Polytope",
]

ROW_ZERO_TOL = 1e-12
DUPLICATE_DECIMALS = 10
REDUNDANCY_TOL = 1e-9
INTERIOR_TOL = 1e-9
VERTEX_MERGE_TOL = 1e-9
ACTIVE_TOL = 1e-8
VERIFY_TOL = 1e-8

_LP_OPTIONS = {"primal_feasibility_tolerance": 1e-9, "dual_feasibility_tolerance": 1e-9}
_RAY_BUDGET = 2_000_000        # entries of one (rows x directions) block in ray shooting
_SEED = 20240601               # fixed seed of the random ray directions (deterministic results)


# --------------------------------------------------------------------------------------------
# Row-level helpers (all on unit-norm rows)
# --------------------------------------------------------------------------------------------

def _prepare(H: np.ndarray, h: np.ndarray) -> tuple[np.ndarray, np.ndarray, bool]:
    """Unit-norm rows without zero rows or +inf offsets; ``empty`` when a row proves P empty."""
    m, _n = H.shape
    if m == 0:
        return H.copy(), h.copy(), False
    if np.any(h == -np.inf):
        return H[:0].copy(), h[:0].copy(), True
    finite = np.isfinite(h)
    H, h = H[finite], h[finite]
    norms = np.linalg.norm(H, axis=1)
    big = norms.max() if norms.size else 0.0
    zero = norms <= ROW_ZERO_TOL * big if big > 0 else np.ones(norms.size, bool)
    hscale = max(1.0, float(np.abs(h).max())) if h.size else 1.0
    if np.any(h[zero] < -ROW_ZERO_TOL * hscale):
        return H[:0].copy(), h[:0].copy(), True
    keep = ~zero
    return H[keep] / norms[keep, None], h[keep] / norms[keep], False


def _dedupe(Hn: np.ndarray, hn: np.ndarray) -> np.ndarray:
    """Indices (sorted) of the rows kept when rows of the same direction are merged.

    For each group of unit normals equal after rounding to :data:`DUPLICATE_DECIMALS` decimals
    the row with the smallest offset is kept (the others are implied by it).
    """
    m = Hn.shape[0]
    if m <= 1:
        return np.arange(m)
    key = np.round(Hn, DUPLICATE_DECIMALS) + 0.0           # + 0.0 turns -0.0 into 0.0
    _, inv = np.unique(key, axis=0, return_inverse=True)
    inv = inv.ravel()
    order = np.lexsort((np.arange(m), hn, inv))
    first = np.ones(m, bool)
    first[1:] = inv[order][1:] != inv[order][:-1]
    return np.sort(order[first])


def _lp_max(c: np.ndarray, A: np.ndarray, b: np.ndarray) -> tuple[int, float, np.ndarray | None]:
    """max c'x subject to A x <= b, x free.  Returns (linprog status, value, x)."""
    n = c.size
    res = linprog(-c, A_ub=A, b_ub=b, bounds=[(None, None)] * n, method="highs",
                  options=_LP_OPTIONS)
    if res.status == 0:
        return 0, float(-res.fun), res.x
    return int(res.status), np.nan, None


def _chebyshev(Hn: np.ndarray, hn: np.ndarray) -> tuple[np.ndarray, float]:
    """Chebyshev centre and radius of {x : Hn x <= hn} (unit rows): max r, Hn x + r <= hn.

    The radius is free, so an empty set gets a negative radius (how far it is from
    feasibility) and a lower-dimensional one a radius ~ 0; an unbounded radius is ``inf``.
    """
    m, n = Hn.shape
    if m == 0:
        return np.zeros(n), np.inf
    A = np.hstack([Hn, np.ones((m, 1))])
    cost = np.zeros(n + 1)
    cost[-1] = -1.0
    res = linprog(cost, A_ub=A, b_ub=hn, bounds=[(None, None)] * (n + 1), method="highs",
                  options=_LP_OPTIONS)
    if res.status == 3:                                    # infinite inscribed ball
        res = linprog(cost, A_ub=A, b_ub=hn, bounds=[(None, None)] * n + [(None, 1.0)],
                      method="highs", options=_LP_OPTIONS)
        return res.x[:n], np.inf
    if res.status != 0:
        raise RuntimeError(f"Chebyshev-centre LP failed: {res.message}")
    return res.x[:n], float(res.x[-1])


def _interior_tol(hn: np.ndarray) -> float:
    return INTERIOR_TOL * max(1.0, float(np.abs(hn).max()) if hn.size else 1.0)


def _unique_points(V: np.ndarray, tol: float) -> np.ndarray:
    """Merge points closer than ``tol`` (connected components of the tol-neighbour graph)."""
    N = V.shape[0]
    if N <= 1:
        return V
    pairs = _kd_tree(V).query_pairs(tol, output_type="ndarray")
    if pairs.size == 0:
        return V
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(N, N))
    _, labels = connected_components(graph, directed=False)
    _, first = np.unique(labels, return_index=True)
    return V[np.sort(first)]


class _Unbounded(ValueError):
    """Raised internally when a set turns out to be unbounded."""


class _Hull(NamedTuple):
    """What one qhull halfspace intersection yields (see :func:`_hsi`)."""

    V: np.ndarray            # vertices, near-duplicates merged
    rows: np.ndarray         # rows that are vertices of the dual hull (candidate facets)
    raw: np.ndarray          # one intersection point per dual facet (not merged)
    facets: list             # facets[k]: the rows through raw[k] (dual facet k's vertices)


def _hsi(Hn: np.ndarray, hn: np.ndarray, c: np.ndarray) -> _Hull:
    """Vertices and candidate facet rows of the bounded set {Hn x <= hn}, c strictly inside.

    scipy.spatial.HalfspaceIntersection (qhull on the dual points Hn_i / (hn_i - Hn_i c)): the
    rows that are vertices of the dual hull are the facets, each dual facet gives one vertex
    and lists the rows through it.

    Raises
    ------
    _Unbounded
        If the set is unbounded (the dual hull does not contain the dual origin).
    QhullError
        On qhull trouble.
    """
    n = Hn.shape[1]
    if Hn.shape[0] < n + 1:
        raise _Unbounded("the polytope is unbounded (fewer than n + 1 rows)")
    with np.errstate(divide="ignore", invalid="ignore"):
        hs = HalfspaceIntersection(np.hstack([Hn, -hn[:, None]]), c,
                                   qhull_options="Q12 Qx" if n > 4 else "Q12")
        offsets = hs.dual_equations[:, -1]
        if not np.all(offsets < 0.0):
            raise _Unbounded("the polytope is unbounded")
        raw = hs.intersections
    if not np.all(np.isfinite(raw)):
        raise _Unbounded("the polytope is unbounded")
    scale = max(1.0, float(np.abs(raw).max()))
    V = _unique_points(raw, VERTEX_MERGE_TOL * scale)
    # hs.dual_vertices fails on non-simplicial (merged) dual facets; take the union instead.
    facets = [np.asarray(f, dtype=int) for f in hs.dual_facets]
    rows = np.unique(np.concatenate(facets))
    return _Hull(V, rows, raw, facets)


def _spanning_rows(hull: _Hull, n: int, tol: float) -> np.ndarray:
    """Rows of ``hull.rows`` whose incident vertices span a hyperplane (true facets).

    The incidence comes from qhull (the rows through each vertex).  A row whose vertices have
    affine rank < n - 1 is a lower-dimensional face (weakly redundant).  Batched SVDs, grouped
    by the number of incident vertices.
    """
    lens = np.fromiter((f.size for f in hull.facets), dtype=int, count=len(hull.facets))
    flat_rows = np.concatenate(hull.facets)
    flat_fac = np.repeat(np.arange(lens.size), lens)
    order = np.argsort(flat_rows, kind="stable")
    r_sorted, f_sorted = flat_rows[order], flat_fac[order]
    rows, start, counts = np.unique(r_sorted, return_index=True, return_counts=True)
    keep = np.zeros(rows.size, bool)
    for cnt in np.unique(counts[counts >= n]):
        sel = np.flatnonzero(counts == cnt)
        pts = hull.raw[f_sorted[start[sel][:, None] + np.arange(cnt)]]     # (g, cnt, n)
        pts = pts - pts.mean(axis=1, keepdims=True)
        sv = np.linalg.svd(pts, compute_uv=False)
        keep[sel] = (sv > tol).sum(axis=1) >= n - 1
    return rows[keep]


def _ray_shoot(Hn: np.ndarray, b: np.ndarray, tol: np.ndarray, alive: np.ndarray,
               n_random: int) -> np.ndarray:
    """Rows certified to be facets by shooting rays from an interior point (no LP).

    From the interior point c (slacks b = hn - Hn c > 0) a ray c + t d first leaves the set
    through row i at t1 = min_j b_j / (Hn_j d).  If the next row is hit only at t2 and
    (Hn_i d)(t2 - t1) > tol_i, then removing row i would add points that violate it by more than
    tol_i, so row i is a facet (in the sense of :data:`REDUNDANCY_TOL`).  Directions: the row
    normals themselves (when affordable) and ``n_random`` seeded random directions.
    """
    idx = np.flatnonzero(alive)
    A, bb = Hn[idx], b[idx]
    m, n = A.shape
    rng = np.random.default_rng(_SEED)
    blocks = []
    if m * m <= 4 * _RAY_BUDGET:
        blocks.append(A.T)
    if n_random > 0:
        blocks.append(rng.standard_normal((n, n_random)))
    facet = np.zeros(Hn.shape[0], bool)
    if not blocks:
        return facet
    D = np.hstack(blocks)
    step = max(1, _RAY_BUDGET // max(m, 1))
    cols_all = np.arange(D.shape[1])
    for s in range(0, D.shape[1], step):
        S = A @ D[:, s:s + step]
        cols = cols_all[: S.shape[1]]
        with np.errstate(divide="ignore", invalid="ignore"):
            T = np.where(S > 0.0, bb[:, None] / S, np.inf)
        i1 = np.argmin(T, axis=0)
        t1 = T[i1, cols]
        T[i1, cols] = np.inf
        t2 = T.min(axis=0)
        with np.errstate(invalid="ignore"):
            margin = S[i1, cols] * (t2 - t1)
        ok = np.isfinite(t1) & (margin > tol[idx[i1]])
        facet[idx[i1[ok]]] = True
    return facet


def _redundant_exact(Hn: np.ndarray, hn: np.ndarray, i: int, alive: np.ndarray,
                     tol: float) -> bool:
    """Row i redundant w.r.t. the other alive rows: max Hn_i x, with Hn_i x <= hn_i + 1."""
    rows = alive.copy()
    rows[i] = False
    A = np.vstack([Hn[rows], Hn[i]])
    b = np.concatenate([hn[rows], [hn[i] + 1.0]])
    status, val, _ = _lp_max(Hn[i], A, b)
    if status != 0:
        return False                       # keep the row when the LP is inconclusive (safe)
    return val <= hn[i] + tol


def _minimal_lp(Hn: np.ndarray, hn: np.ndarray, c: np.ndarray | None,
                r: float) -> np.ndarray:
    """Indices of the irredundant rows by LP (rows already deduplicated, unit norm).

    With a strictly interior point c (radius r > 0): ray shooting certifies most facets for
    free, then Clarkson's scheme tests each remaining row i by one LP over the facets found so
    far (plus row i relaxed to hn_i + 1): redundant if max Hn_i x <= hn_i + tol; otherwise the
    ray from c to the maximiser x* identifies a new facet (the first row it crosses).  At most
    (rows + facets) LPs, each with only (facets + 1) rows.  Without an interior point (lower-
    dimensional sets) each row is tested against all remaining rows, sequentially.
    """
    m = Hn.shape[0]
    tol = REDUNDANCY_TOL * np.maximum(1.0, np.abs(hn))
    alive = np.ones(m, bool)
    if c is None or not r > 0.0:
        for i in range(m):
            if _redundant_exact(Hn, hn, i, alive, tol[i]):
                alive[i] = False
        return np.flatnonzero(alive)
    b = hn - Hn @ c
    n_random = int(np.clip(4 * m, 64, max(64, _RAY_BUDGET // max(m, 1))))
    facet = _ray_shoot(Hn, b, tol, alive, n_random)
    for i in range(m):
        if facet[i]:
            continue
        while True:
            F = np.flatnonzero(facet)
            A = np.vstack([Hn[F], Hn[i]])
            bb = np.concatenate([hn[F], [hn[i] + 1.0]])
            status, val, x = _lp_max(Hn[i], A, bb)
            if status != 0 or x is None:
                if _redundant_exact(Hn, hn, i, alive, tol[i]):
                    alive[i] = False
                else:
                    facet[i] = True
                break
            if val <= hn[i] + tol[i]:
                alive[i] = False           # redundant w.r.t. a subset of the facets
                break
            d = x - c
            cand = np.flatnonzero(alive & ~facet)
            s = Hn[cand] @ d
            with np.errstate(divide="ignore", invalid="ignore"):
                t = np.where(s > 0.0, b[cand] / s, np.inf)
            j1 = int(np.argmin(t))
            t1 = t[j1]
            t[j1] = np.inf
            t2 = t.min() if t.size else np.inf
            j = int(cand[j1])
            if np.isfinite(t1) and s[j1] * (t2 - t1) > tol[j]:
                facet[j] = True
                if j == i:
                    break
            else:                          # degenerate ray: decide row i by the exact LP
                if _redundant_exact(Hn, hn, i, alive, tol[i]):
                    alive[i] = False
                else:
                    facet[i] = True
                break
    return np.flatnonzero(alive)


def _minimal_qhull(Hn: np.ndarray, hn: np.ndarray, c: np.ndarray
                   ) -> tuple[np.ndarray, np.ndarray | None]:
    """Irredundant rows of a bounded, full-dimensional set via qhull, verified.

    1. qhull on the dual points (:func:`_hsi`) gives the candidate facets F1 (the dual hull's
       vertices) and the vertices V1.
    2. Rows of F1 whose incident vertices (qhull's incidence) do not span a hyperplane, within
       ACTIVE_TOL scale, are lower-dimensional faces (weakly redundant, e.g. a row touching the
       set at one vertex) and are dropped: F2 (:func:`_spanning_rows`).
    3. qhull again on F2 gives V2; accepted iff every row of F2 is a dual vertex again and every
       input row is satisfied by all of V2 within VERIFY_TOL scale (then {Hn_F2 x <= hn_F2}
       equals the input set).

    Returns
    -------
    rows : ndarray of int
        F2 when accepted; otherwise a candidate set (F1 plus the rows violated by V2, or all
        rows) that still defines the set and must be cleaned by LP.
    V : ndarray or None
        V2 when accepted, else None.
    """
    m, n = Hn.shape
    everything = np.arange(m)
    h1 = _hsi(Hn, hn, c)
    F1 = h1.rows
    scale = max(1.0, float(np.abs(h1.V).max()))
    F2 = _spanning_rows(h1, n, ACTIVE_TOL * scale)
    if F2.size < n + 1:
        return everything, None
    try:
        h2 = _hsi(Hn[F2], hn[F2], c)
    except (_Unbounded, _qhull_error()):
        return everything, None
    V2, dual2 = h2.V, h2.rows
    vtol = VERIFY_TOL * max(scale, float(np.abs(V2).max()))
    step = max(1, _RAY_BUDGET // max(V2.shape[0], 1))
    violated = []
    for s in range(0, m, step):
        viol = (V2 @ Hn[s:s + step].T - hn[s:s + step]).max(axis=0)
        violated.append(s + np.flatnonzero(viol > vtol))
    bad = np.concatenate(violated)
    if bad.size == 0 and dual2.size == F2.size:
        return F2, V2
    return np.union1d(F1, bad), None


def _irredundant(Hn: np.ndarray, hn: np.ndarray, method: str,
                 interior: np.ndarray | None = None) -> dict[str, Any]:
    """Shared redundancy removal on unit rows: duplicates first, then LP or qhull.

    Returns a dict with ``empty`` (bool), ``rows`` (kept indices into Hn), and where known
    ``vertices`` and ``chebyshev``.
    """
    if method not in ("auto", "lp", "qhull"):
        raise ValueError(f"unknown method {method!r}: expected 'auto', 'lp' or 'qhull'")
    _m, n = Hn.shape
    rows = _dedupe(Hn, hn)
    Hd, hd = Hn[rows], hn[rows]
    out: dict[str, Any] = {"empty": False, "rows": rows}
    if rows.size == 0:
        return out
    if n == 1:
        up = hd[Hd[:, 0] > 0]
        lo = -hd[Hd[:, 0] < 0]
        if up.size and lo.size and lo.max() > up.min() + REDUNDANCY_TOL * max(
                1.0, abs(float(up.min()))):
            out["empty"] = True
        return out
    itol = _interior_tol(hd)
    c, r = None, -np.inf
    if interior is not None:
        ci = np.asarray(interior, float)
        ri = float((hd - Hd @ ci).min())
        if ri > max(itol, 1e-6 * max(1.0, float(np.abs(hd).max()))):
            c, r = ci, ri
    if c is None:
        c, r = _chebyshev(Hd, hd)
        out["chebyshev"] = (c, r)
        if r < -itol:
            out["empty"] = True
            return out
    full = r > itol
    cand = np.arange(rows.size)
    if method in ("auto", "qhull") and full and np.isfinite(r):
        try:
            cand, V = _minimal_qhull(Hd, hd, c)
        except _Unbounded:
            if method == "qhull":
                raise ValueError("minimal(method='qhull') needs a bounded polytope") from None
            V = None
        except _qhull_error() as err:
            if method == "qhull":
                raise ValueError(f"qhull failed: {err}") from None
            V = None
        if V is not None:
            out["rows"] = rows[cand]
            out["vertices"] = V
            return out
        if method == "qhull":
            warnings.warn("qhull redundancy removal failed its verification; finished by LP",
                          RuntimeWarning, stacklevel=3)
    elif method == "qhull":
        raise ValueError("minimal(method='qhull') needs a bounded, full-dimensional polytope")
    Hd, hd, rows = Hd[cand], hd[cand], rows[cand]
    keep = _minimal_lp(Hd, hd, c if full else None, r if full else 0.0)
    out["rows"] = rows[keep]
    return out


# --------------------------------------------------------------------------------------------
# The polytope
# --------------------------------------------------------------------------------------------

class Polytope:
    """P = {x in R^n : H x <= h}, an H-polytope, with a lazily computed V-representation.

    The sets of Section 3.2: the constraint sets X (3.25) and U (3.26), the iterates Omega_j of
    (3.31) and the lambda-contractive set S = co{v_1, ..., v_N} (3.34) whose gauge Psi_S is the
    Lyapunov function of Lemma 3.3.

    Parameters
    ----------
    H : array_like, shape (m, n)
        Row i is the normal of the i-th inequality.  No redundancy removal is done here (see
        :meth:`minimal`).
    h : array_like, shape (m,)
        Offsets; ``+inf`` entries are allowed (void rows), ``-inf`` makes the set empty.

    Attributes
    ----------
    H : ndarray, shape (m, n)
        float64, read-only.
    h : ndarray, shape (m,)
        float64, read-only.

    Notes
    -----
    The object is immutable; derived data (normalised rows, Chebyshev ball, vertices) are
    cached.  Results of :meth:`minimal`, :meth:`project` and :meth:`from_vertices` have rows of
    unit Euclidean norm.

    Examples
    --------
    >>> P = Polytope.from_bounds([-1, -1], [1, 1])
    >>> P.n_facets, P.vertices.shape
    (4, (4, 2))
    >>> float(P.gauge([0.5, -0.25]))
    0.5
    """

    __slots__ = ("H", "_V", "_cheb", "_minimal", "_prep", "h")

    def __init__(self, H: ArrayLike, h: ArrayLike):
        H = np.array(H, dtype=float)
        h = np.array(h, dtype=float).reshape(-1)
        if H.ndim != 2:
            raise ValueError(f"H must be a 2-D array (m, n), got shape {H.shape}")
        if H.shape[1] < 1:
            raise ValueError("the dimension n must be at least 1")
        if h.shape != (H.shape[0],):
            raise ValueError(f"h must have {H.shape[0]} entries, got {h.size}")
        if not np.all(np.isfinite(H)) or np.any(np.isnan(h)):
            raise ValueError("H must be finite and h must not contain NaN")
        H.setflags(write=False)
        h.setflags(write=False)
        self.H: np.ndarray = H
        self.h: np.ndarray = h
        self._V: np.ndarray | None = None
        self._cheb: tuple[np.ndarray, float] | None = None
        self._minimal = False
        self._prep: tuple[np.ndarray, np.ndarray, bool] | None = None

    # ---------------------------------------------------------------- constructors

    @classmethod
    def from_bounds(cls, lower: ArrayLike, upper: ArrayLike) -> Polytope:
        """The box {x : lower <= x <= upper} (infinite bounds are left out).

        Parameters
        ----------
        lower, upper : array_like, shape (n,) or scalar
            Broadcast against each other.

        Returns
        -------
        Polytope
            Rows ``e_i x <= upper_i`` then ``-e_i x <= -lower_i``.
        """
        lo, up = np.broadcast_arrays(np.atleast_1d(np.asarray(lower, float)),
                                     np.atleast_1d(np.asarray(upper, float)))
        if lo.ndim != 1:
            raise ValueError("lower and upper must be vectors")
        n = lo.size
        I = np.eye(n)
        H = np.vstack([I[np.isfinite(up)], -I[np.isfinite(lo)]])
        h = np.concatenate([up[np.isfinite(up)], -lo[np.isfinite(lo)]])
        P = cls(H.reshape(-1, n), h)
        if np.all(np.isfinite(lo)) and np.all(np.isfinite(up)) and np.all(up > lo):
            P._minimal = True
        return P

    @classmethod
    def from_vertices(cls, V: ArrayLike) -> Polytope:
        """The convex hull co{v_1, ..., v_N} of points, eq. (3.34), by qhull.

        Parameters
        ----------
        V : array_like, shape (N, n)
            The points (need not all be vertices).  Lower-dimensional point sets are handled
            (their affine hull becomes pairs of opposite inequalities); 1-D is handled directly.

        Returns
        -------
        Polytope
            Irredundant, with unit rows; when full-dimensional its vertices are cached.
        """
        V = np.asarray(V, dtype=float)
        if V.ndim == 1:
            V = V[:, None]
        if V.ndim != 2 or V.shape[0] == 0:
            raise ValueError("V must be a non-empty (N, n) array")
        _N, n = V.shape
        if n == 1:
            lo, up = float(V.min()), float(V.max())
            P = cls([[1.0], [-1.0]], [up, -lo])
            P._minimal = True
            if up > lo:
                P._V = np.array([[lo], [up]])
            return P
        centre = V.mean(axis=0)
        scale = max(1.0, float(np.abs(V).max()))
        _, sv, Wt = np.linalg.svd(V - centre, full_matrices=False)
        rank = int(np.sum(sv > VERTEX_MERGE_TOL * scale))
        if Wt.shape[0] < n:                                  # fewer points than dimensions
            Wt = np.vstack([Wt, null_space(Wt).T])
        if rank == n:
            hull = ConvexHull(V)
            eq = hull.equations
            Hh, hh = eq[:, :-1], -eq[:, -1]
            nrm = np.linalg.norm(Hh, axis=1)
            Hh, hh = Hh / nrm[:, None], hh / nrm
            keep = _dedupe(Hh, hh)
            P = cls(Hh[keep], hh[keep])
            P._V = _unique_points(V[np.sort(hull.vertices)], VERTEX_MERGE_TOL * scale)
            P._minimal = True
            return P
        B, C = Wt[:rank], Wt[rank:]
        Hs = [C, -C]
        hs = [C @ centre, -(C @ centre)]
        if rank >= 1:
            Q = cls.from_vertices((V - centre) @ B.T)
            Hs.insert(0, Q.H @ B)
            hs.insert(0, Q.h + Q.H @ (B @ centre))
        P = cls(np.vstack(Hs), np.concatenate(hs))
        P._minimal = True
        return P

    @classmethod
    def empty(cls, dim: int) -> Polytope:
        """The canonical empty set of R^dim: {x : 0 x <= -1}."""
        P = cls(np.zeros((1, dim)), [-1.0])
        P._minimal = True
        return P

    # ---------------------------------------------------------------- basic properties

    @property
    def dim(self) -> int:
        """The dimension n of the ambient space."""
        return int(self.H.shape[1])

    @property
    def n_facets(self) -> int:
        """The number of rows of H (facets only after :meth:`minimal`)."""
        return int(self.H.shape[0])

    def _normalised(self) -> tuple[np.ndarray, np.ndarray, bool]:
        if self._prep is None:
            self._prep = _prepare(np.asarray(self.H), np.asarray(self.h))
        return self._prep

    def __repr__(self) -> str:
        extra = "" if self._V is None else f", vertices={self._V.shape[0]}"
        return f"Polytope(dim={self.dim}, n_facets={self.n_facets}{extra})"

    # ---------------------------------------------------------------- LP-based queries

    def chebyshev(self) -> tuple[np.ndarray, float]:
        """Chebyshev centre and radius: the largest ball {c + r B} inside P (one LP).

        Returns
        -------
        c : ndarray, shape (n,)
        r : float
            ``r > 0`` iff P is full-dimensional; ``r <= 0`` means lower-dimensional (~0) or
            empty (< 0, the LP's radius is free); ``inf`` for sets containing arbitrarily large
            balls (c is then some point with a unit ball inside).
        """
        if self._cheb is None:
            Hn, hn, empty = self._normalised()
            if empty:
                self._cheb = (np.full(self.dim, np.nan), -np.inf)
            else:
                self._cheb = _chebyshev(Hn, hn)
        c, r = self._cheb
        return c.copy(), r

    def is_empty(self, tol: float = 1e-9) -> bool:
        """True iff no x satisfies H x <= h + tol ||H_i|| (Chebyshev LP, radius < -tol)."""
        return self.chebyshev()[1] < -tol

    def is_bounded(self) -> bool:
        """True iff the recession cone {d : H d <= 0} is {0} (or P is empty).

        Rank test (rank H = n) and Stiemke's lemma: {d : H d <= 0, H d != 0} is empty iff some
        y > 0 has H' y = 0; one feasibility LP (y >= 1, H' y = 0).
        """
        Hn, _hn, empty = self._normalised()
        if empty:
            return True
        m, n = Hn.shape
        if self._V is not None:
            return True
        if m < n + 1 or np.linalg.matrix_rank(Hn) < n:
            return self.is_empty()
        res = linprog(np.zeros(m), A_eq=Hn.T, b_eq=np.zeros(n), bounds=[(1.0, None)] * m,
                      method="highs", options=_LP_OPTIONS)
        if res.status == 0:
            return True
        return self.is_empty()

    def contains_origin_in_interior(self, tol: float = 1e-12) -> bool:
        """True iff h_i / ||H_i|| > tol for every (non-zero) row, i.e. 0 in int P."""
        _Hn, hn, empty = self._normalised()
        if empty:
            return False
        return bool(np.all(hn > tol))

    # ---------------------------------------------------------------- representations

    def minimal(self, method: str = "auto") -> Polytope:
        """The same set without duplicate or redundant rows (unit-norm rows).

        Parameters
        ----------
        method : {"auto", "lp", "qhull"}
            ``"lp"``: after merging duplicate rows, one LP per remaining row (exact): row i is
            redundant iff max H_i x subject to the other rows and H_i x <= h_i + 1 is at most
            h_i + :data:`REDUNDANCY_TOL` (facets found by ray shooting skip their LP, and the
            LPs use only the facets found so far -- Clarkson's scheme).
            ``"qhull"``: the facets are the vertices of the dual hull of the points
            H_i / (h_i - H_i c), c the Chebyshev centre (what HalfspaceIntersection computes),
            minus lower-dimensional faces, verified against the vertices of the result; needs a
            bounded full-dimensional set (ValueError otherwise).
            ``"auto"`` (default): qhull when the set is bounded and full-dimensional and the
            verification passes, otherwise LP.

        Returns
        -------
        Polytope
            Irredundant; an empty set gives :meth:`empty`.  Vertices are cached when the qhull
            path was used.  With ``method="auto"`` a polytope already known to be irredundant
            (built by :meth:`from_bounds`, :meth:`from_vertices`, :meth:`minimal`,
            :meth:`project`, or scaled / mapped from one) is returned as it is.
        """
        if self._minimal and method == "auto":
            return self
        Hn, hn, empty = self._normalised()
        if empty:
            return Polytope.empty(self.dim)
        if Hn.shape[0] == 0:
            out = Polytope(Hn, hn)
            out._minimal = True
            return out
        cheb = self._cheb
        res = _irredundant(Hn, hn, method,
                           interior=None if cheb is None or not cheb[1] > 0 else cheb[0])
        if res["empty"]:
            return Polytope.empty(self.dim)
        rows = res["rows"]
        out = Polytope(Hn[rows], hn[rows])
        out._minimal = True
        out._cheb = self._cheb if self._cheb is not None else res.get("chebyshev")
        if self._cheb is None and "chebyshev" in res:
            self._cheb = res["chebyshev"]
        V = res.get("vertices", self._V)
        if V is not None:
            out._V = V
            self._V = V if self._V is None else self._V
        return out

    @property
    def vertices(self) -> np.ndarray:
        """The V-representation: the vertices v_1, ..., v_N of (3.34), shape (N, n).

        Computed once by scipy.spatial.HalfspaceIntersection with the Chebyshev centre as the
        interior point, near-duplicates (closer than VERTEX_MERGE_TOL scale) merged; 1-D
        directly.

        Raises
        ------
        ValueError
            If P is empty, unbounded or not full-dimensional (Chebyshev radius <= tolerance).
        """
        if self._V is None:
            self._V = self._compute_vertices()
        V = self._V.view()
        V.setflags(write=False)
        return V

    def _compute_vertices(self) -> np.ndarray:
        Hn, hn, empty = self._normalised()
        if empty:
            raise ValueError("the polytope is empty: no vertices")
        n = self.dim
        if n == 1:
            up = hn[Hn[:, 0] > 0]
            lo = -hn[Hn[:, 0] < 0]
            if not (up.size and lo.size):
                raise ValueError("the polytope is unbounded: no V-representation")
            a, b = float(lo.max()), float(up.min())
            if b < a - REDUNDANCY_TOL * max(1.0, abs(a)):
                raise ValueError("the polytope is empty: no vertices")
            if b - a <= _interior_tol(hn):
                raise ValueError("the polytope is not full-dimensional (a point)")
            return np.array([[a], [b]])
        c, r = self.chebyshev()
        if r < -_interior_tol(hn):
            raise ValueError("the polytope is empty: no vertices")
        if r == np.inf:
            raise ValueError("the polytope is unbounded: no V-representation")
        if not r > _interior_tol(hn):
            raise ValueError("the polytope is not full-dimensional (Chebyshev radius "
                             f"{r:.3g}); vertices need a strictly interior point")
        try:
            V = _hsi(Hn, hn, c).V
        except _qhull_error() as err:
            if not self.is_bounded():
                raise ValueError("the polytope is unbounded: no V-representation") from None
            # Near-degenerate redundant rows are the usual cause: retry on the LP-minimal rows.
            keep = _minimal_lp(Hn, hn, c, r)
            try:
                V = _hsi(Hn[keep], hn[keep], c).V
            except _qhull_error():
                raise ValueError(f"vertex enumeration failed in qhull: {err}") from None
        if np.abs(V - c).max() > 1e10 * max(1.0, r) and not self.is_bounded():
            raise ValueError("the polytope is unbounded: no V-representation")
        return V

    # ---------------------------------------------------------------- set operations

    def scale(self, alpha: float) -> Polytope:
        """alpha P = {x : H x <= alpha h} (as in lambda S of (3.29) and eps eps_x S of (3.36)).

        Exact for alpha > 0; for alpha = 0 the result is {x : H x <= 0}, which is {0} = 0 P
        when P is bounded and contains 0.
        """
        alpha = float(alpha)
        if not alpha >= 0.0:
            raise ValueError(f"alpha must be >= 0, got {alpha}")
        out = Polytope(self.H, alpha * self.h)
        if alpha > 0.0:
            out._minimal = self._minimal
            if self._V is not None:
                out._V = alpha * self._V
            if self._cheb is not None:
                out._cheb = (alpha * self._cheb[0], alpha * self._cheb[1])
        return out

    def intersect(self, other: Polytope) -> Polytope:
        """P cap Q: the rows of both stacked (not minimised)."""
        self._check_dim(other)
        return Polytope(np.vstack([self.H, other.H]), np.concatenate([self.h, other.h]))

    def preimage(self, M: ArrayLike) -> Polytope:
        """{x : M x in P} = {x : H M x <= h}, e.g. {x : A_delta x in lambda S}.

        Parameters
        ----------
        M : array_like, shape (n, k)
        """
        M = np.atleast_2d(np.asarray(M, float))
        if M.shape[0] != self.dim:
            raise ValueError(f"M must have {self.dim} rows, got shape {M.shape}")
        return Polytope(self.H @ M, self.h)

    def linear_map(self, M: ArrayLike) -> Polytope:
        """The image {M x : x in P}.

        Square invertible M: {y : H M^{-1} y <= h} (vertices carried over).  Otherwise the image
        of a bounded full-dimensional P is the hull of the mapped vertices; in general M is
        split as M = U_r S_r W_r' (SVD): W_r' is completed to an invertible T and the image is
        the projection of {z : H T^{-1} z <= h} onto the first r coordinates (Fourier-Motzkin),
        embedded by U_r (with U_perp' y = 0 when rank M < k).

        Parameters
        ----------
        M : array_like, shape (k, n)
        """
        M = np.atleast_2d(np.asarray(M, float))
        n = self.dim
        if M.shape[1] != n:
            raise ValueError(f"M must have {n} columns, got shape {M.shape}")
        k = M.shape[0]
        if k == n and np.linalg.cond(M) < 1e12:
            out = Polytope(self.H @ np.linalg.inv(M), self.h)
            out._minimal = self._minimal
            if self._V is not None:
                out._V = self._V @ M.T
            return out
        if self.is_empty():
            return Polytope.empty(k)
        U, sv, _Wt = np.linalg.svd(M)
        rank = int(np.sum(sv > 1e-12 * max(1.0, float(sv.max()) if sv.size else 1.0)))
        if rank == k:
            try:
                V = self.vertices
            except ValueError:
                V = None
            if V is not None:
                return Polytope.from_vertices(V @ M.T)
            T = np.vstack([M, null_space(M).T])
            return self.preimage(np.linalg.inv(T)).project(range(k))
        # rank < k: the image lies in range(U_r); map onto R^r first, then embed.
        Ur, Up = U[:, :rank], U[:, rank:]
        if rank == 0:
            return Polytope(np.vstack([Up.T, -Up.T]), np.zeros(2 * k))
        Q = self.linear_map(Ur.T @ M)
        H = np.vstack([Q.H @ Ur.T, Up.T, -Up.T])
        h = np.concatenate([Q.h, np.zeros(2 * (k - rank))])
        return Polytope(H, h)

    def project(self, dims: Sequence[int], method: str = "fourier-motzkin",
                prune: str = "auto") -> Polytope:
        """Exact projection {x_dims : x in P} onto the coordinates ``dims`` (in that order).

        Q_lambda of (3.30) is such a projection of the polytope in (x, u).

        Parameters
        ----------
        dims : sequence of int
            Distinct coordinates to keep.
        method : {"fourier-motzkin", "vertices"}
            ``"fourier-motzkin"`` (default): eliminate the other variables one at a time
            (:func:`apmpc.sets.projection.fourier_motzkin`), removing duplicate and redundant
            rows after *each* eliminated variable.  ``"vertices"``: the hull of the projected
            vertices (bounded full-dimensional P only); a cross-check.
        prune : {"auto", "lp", "qhull"}
            Redundancy removal used after each elimination (as in :meth:`minimal`); ``"lp"``
            forces one LP per row, ``"auto"`` uses qhull (verified) on the bounded
            full-dimensional intermediate sets and LP otherwise.

        Returns
        -------
        Polytope
            Irredundant, unit rows.
        """
        dims = [int(d) for d in dims]
        n = self.dim
        if not dims or len(set(dims)) != len(dims) or min(dims) < 0 or max(dims) >= n:
            raise ValueError(f"dims must be distinct coordinates in 0..{n - 1}, got {dims}")
        if method == "vertices":
            return Polytope.from_vertices(self.vertices[:, dims])
        if method != "fourier-motzkin":
            raise ValueError(f"unknown method {method!r}: expected 'fourier-motzkin' or "
                             "'vertices'")
        if sorted(dims) == list(range(n)):
            return Polytope(self.H[:, dims], self.h).minimal(prune)
        P = self.minimal(prune)
        Hn, hn, empty = P._normalised()
        if empty or (Hn.shape[0] == 1 and not Hn[0].any()):
            return Polytope.empty(len(dims))
        cheb = P._cheb
        c = cheb[0] if cheb is not None and 0.0 < cheb[1] < np.inf else None
        V0 = None
        if prune != "lp":                    # the ridge filter needs the V-representation
            try:
                V0 = P.vertices
            except ValueError:
                V0 = None
            if V0 is not None and c is None:
                c = P.chebyshev()[0]

        def _prune(H1: np.ndarray, h1: np.ndarray, c1: np.ndarray | None
                   ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
            res = _irredundant(H1, h1, prune, interior=c1)
            if res["empty"]:
                return np.zeros((1, H1.shape[1])), np.array([-1.0]), None
            rows = res["rows"]
            return H1[rows], h1[rows], res.get("vertices")

        H1, h1, V1, empty = fourier_motzkin(Hn, hn, dims, _prune, interior=c, vertices=V0)
        if empty:
            return Polytope.empty(len(dims))
        out = Polytope(H1, h1)
        out._minimal = True
        out._V = V1
        return out

    # ---------------------------------------------------------------- membership

    def contains(self, x: ArrayLike, tol: float = 1e-9) -> bool | np.ndarray:
        """Membership H_i x <= h_i + tol ||H_i|| (tol is a distance).

        Parameters
        ----------
        x : array_like, shape (n,) or (N, n)

        Returns
        -------
        bool or ndarray of bool, shape (N,)
        """
        X = np.asarray(x, float)
        single = X.ndim == 1
        X2 = np.atleast_2d(X)
        if X2.ndim != 2 or X2.shape[1] != self.dim:
            raise ValueError(f"x must have shape ({self.dim},) or (N, {self.dim})")
        Hn, hn, empty = self._normalised()
        if empty:
            ok = np.zeros(X2.shape[0], bool)
        elif Hn.shape[0] == 0:
            ok = np.ones(X2.shape[0], bool)
        else:
            ok = np.all(X2 @ Hn.T - hn <= tol, axis=1)
        return bool(ok[0]) if single else ok

    def contains_polytope(self, other: Polytope, tol: float = 1e-9) -> bool:
        """other subset of self: max over other of every (unit) row of self <= h_i + tol.

        By the vertices of ``other`` when it is bounded and full-dimensional, otherwise one LP
        per row of self over ``other``.
        """
        self._check_dim(other)
        if other.is_empty():
            return True
        Hn, hn, empty = self._normalised()
        if empty:
            return False
        if Hn.shape[0] == 0:
            return True
        try:
            V = other.vertices
        except ValueError:
            V = None
        if V is not None:
            return bool(np.all(V @ Hn.T - hn <= tol))
        Ho, ho, _ = other._normalised()
        for i in range(Hn.shape[0]):
            status, val, _ = _lp_max(Hn[i], Ho, ho)
            if status == 3 or (status == 0 and val > hn[i] + tol):
                return False
            if status not in (0, 3):
                raise RuntimeError(f"LP failed (status {status}) in contains_polytope")
        return True

    def equals(self, other: Polytope, tol: float = 1e-7) -> bool:
        """Set equality within ``tol``: inclusion both ways."""
        return self.contains_polytope(other, tol) and other.contains_polytope(self, tol)

    def gauge(self, x: ArrayLike) -> float | np.ndarray:
        """Minkowski gauge Psi_S(x) = inf{mu >= 0 : x in mu S} (Lemma 3.3, eq. 3.32; eps_x of
        Problem 3.2).

        For 0 in the interior of S = {x : H x <= h} (so h > 0) the closed form is
        Psi_S(x) = max(0, max_i H_i x / h_i); it is positively homogeneous,
        Psi_S(mu x) = mu Psi_S(x), and Psi_S(x) <= 1 iff x in S.

        Parameters
        ----------
        x : array_like, shape (n,) or (N, n)

        Returns
        -------
        float or ndarray, shape (N,)

        Raises
        ------
        ValueError
            If 0 is not in the interior of the set.
        """
        if not self.contains_origin_in_interior():
            raise ValueError("the gauge needs 0 in the interior of the set")
        X = np.asarray(x, float)
        single = X.ndim == 1
        X2 = np.atleast_2d(X)
        if X2.ndim != 2 or X2.shape[1] != self.dim:
            raise ValueError(f"x must have shape ({self.dim},) or (N, {self.dim})")
        Hn, hn, _ = self._normalised()
        if Hn.shape[0] == 0:
            g = np.zeros(X2.shape[0])
        else:
            g = np.maximum(0.0, (X2 @ (Hn / hn[:, None]).T).max(axis=1))
        return float(g[0]) if single else g

    # ---------------------------------------------------------------- measures, plots

    def volume(self) -> float:
        """n-dimensional volume (qhull on the vertices); 0 for empty or lower-dimensional sets,
        inf for unbounded ones."""
        if self.is_empty():
            return 0.0
        try:
            V = self.vertices
        except ValueError:
            return np.inf if not self.is_bounded() else 0.0
        if self.dim == 1:
            return float(V.max() - V.min())
        return float(ConvexHull(V).volume)

    def plot(self, ax: Any = None, **kwargs: Any) -> Any:
        """Fill the polygon of a 2-D polytope; kwargs go to ``matplotlib Axes.fill``.

        Returns the axes (a new figure's when ``ax`` is None).  An empty set draws nothing.
        """
        from .plotting import plot_polytope

        return plot_polytope(self, ax=ax, **kwargs)

    # ---------------------------------------------------------------- helpers

    def _check_dim(self, other: Polytope) -> None:
        if not isinstance(other, Polytope):
            raise TypeError(f"expected a Polytope, got {type(other).__name__}")
        if other.dim != self.dim:
            raise ValueError(f"dimension mismatch: {self.dim} and {other.dim}")
