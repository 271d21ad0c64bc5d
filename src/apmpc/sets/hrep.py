"""The row-level numerics of H-representations {x : H x <= h} behind :class:`Polytope
<apmpc.sets.polytope.Polytope>`: unit rows, the Chebyshev ball, qhull's halfspace intersection,
vertex enumeration and redundancy removal (by LP, ray shooting and verified qhull).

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
from collections.abc import Callable
from typing import Any, NamedTuple

import numpy as np
from scipy.linalg import null_space
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from ..errors import InputError
from ..numerics._lazy import lazy

linprog = lazy("scipy.optimize", "linprog")
ConvexHull = lazy("scipy.spatial", "ConvexHull")
HalfspaceIntersection = lazy("scipy.spatial", "HalfspaceIntersection")
_kd_tree = lazy("scipy.spatial", "cKDTree")


def _qhull_error() -> type[Exception]:
    """scipy.spatial.QhullError (for an except clause: scipy.spatial is imported lazily)."""
    from scipy.spatial import QhullError
    return QhullError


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
    facets: list[Any]        # facets[k]: the rows through raw[k] (dual facet k's vertices)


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
        raise InputError(f"unknown method {method!r}: expected 'auto', 'lp' or 'qhull'")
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
                raise InputError("minimal(method='qhull') needs a bounded polytope") from None
            V = None
        except _qhull_error() as err:
            if method == "qhull":
                raise InputError(f"qhull failed: {err}") from None
            V = None
        if V is not None:
            out["rows"] = rows[cand]
            out["vertices"] = V
            return out
        if method == "qhull":
            warnings.warn("qhull redundancy removal failed its verification; finished by LP",
                          RuntimeWarning, stacklevel=3)
    elif method == "qhull":
        raise InputError("minimal(method='qhull') needs a bounded, full-dimensional polytope")
    Hd, hd, rows = Hd[cand], hd[cand], rows[cand]
    keep = _minimal_lp(Hd, hd, c if full else None, r if full else 0.0)
    out["rows"] = rows[keep]
    return out


def _pruner(method: str) -> Callable[[np.ndarray, np.ndarray, np.ndarray | None],
                                     tuple[np.ndarray, np.ndarray, np.ndarray | None]]:
    """The redundancy removal applied after each variable Fourier-Motzkin eliminates
    (:func:`apmpc.sets.projection.fourier_motzkin`): the rows :func:`_irredundant` keeps
    (``method``) and their vertices when it computed them; an empty set as 0 x <= -1."""
    def prune(H1: np.ndarray, h1: np.ndarray, c1: np.ndarray | None
              ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
        res = _irredundant(H1, h1, method, interior=c1)
        if res["empty"]:
            return np.zeros((1, H1.shape[1])), np.array([-1.0]), None
        rows = res["rows"]
        return H1[rows], h1[rows], res.get("vertices")
    return prune


# --------------------------------------------------------------------------------------------
# Vertex enumeration (the V-representation of a set given by unit rows)
# --------------------------------------------------------------------------------------------

def _vertices_1d(Hn: np.ndarray, hn: np.ndarray) -> np.ndarray:
    """The two end points of a non-empty interval {x in R : Hn x <= hn}; ValueError when it is
    unbounded, empty or a point."""
    up = hn[Hn[:, 0] > 0]
    lo = -hn[Hn[:, 0] < 0]
    if not (up.size and lo.size):
        raise InputError("the polytope is unbounded: no V-representation")
    a, b = float(lo.max()), float(up.min())
    if b < a - REDUNDANCY_TOL * max(1.0, abs(a)):
        raise InputError("the polytope is empty: no vertices")
    if b - a <= _interior_tol(hn):
        raise InputError("the polytope is not full-dimensional (a point)")
    return np.array([[a], [b]])


def _vertices_nd(Hn: np.ndarray, hn: np.ndarray, c: np.ndarray, r: float,
                 bounded: Callable[[], bool]) -> np.ndarray:
    """The vertices of the non-empty {x : Hn x <= hn} (n >= 2) with Chebyshev ball (c, r), by
    qhull's halfspace intersection from c (retried on the LP-minimal rows); ``bounded`` tells
    whether the set is bounded (called only when qhull's result suggests it is not).
    ValueError when the set is empty, unbounded or not full-dimensional."""
    if r < -_interior_tol(hn):
        raise InputError("the polytope is empty: no vertices")
    if r == np.inf:
        raise InputError("the polytope is unbounded: no V-representation")
    if not r > _interior_tol(hn):
        raise InputError("the polytope is not full-dimensional (Chebyshev radius "
                         f"{r:.3g}); vertices need a strictly interior point")
    try:
        V = _hsi(Hn, hn, c).V
    except _qhull_error() as err:
        if not bounded():
            raise InputError("the polytope is unbounded: no V-representation") from None
        # Near-degenerate redundant rows are the usual cause: retry on the LP-minimal rows.
        keep = _minimal_lp(Hn, hn, c, r)
        try:
            V = _hsi(Hn[keep], hn[keep], c).V
        except _qhull_error():
            raise InputError(f"vertex enumeration failed in qhull: {err}") from None
    if np.abs(V - c).max() > 1e10 * max(1.0, r) and not bounded():
        raise InputError("the polytope is unbounded: no V-representation")
    return V


def _hull_rows(V: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray | None]:
    """Irredundant unit rows (H, h) of the convex hull co{v_1, ..., v_N} of the points V
    (N, n), eq. (3.34), by qhull, and its vertices when it is full-dimensional (else None).

    A lower-dimensional point set's affine hull becomes pairs of opposite inequalities (its
    hull within the affine hull by recursion); 1-D directly."""
    _N, n = V.shape
    if n == 1:
        lo, up = float(V.min()), float(V.max())
        return (np.array([[1.0], [-1.0]]), np.array([up, -lo]),
                np.array([[lo], [up]]) if up > lo else None)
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
        return (Hh[keep], hh[keep],
                _unique_points(V[np.sort(hull.vertices)], VERTEX_MERGE_TOL * scale))
    B, C = Wt[:rank], Wt[rank:]
    Hs = [C, -C]
    hs = [C @ centre, -(C @ centre)]
    if rank >= 1:
        QH, Qh, _ = _hull_rows((V - centre) @ B.T)
        Hs.insert(0, QH @ B)
        hs.insert(0, Qh + QH @ (B @ centre))
    return np.vstack(Hs), np.concatenate(hs), None
