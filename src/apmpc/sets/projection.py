"""Exact projection of H-polytopes by Fourier-Motzkin elimination (used for Q_lambda, eq. 3.30).

The one-step set of Section 3.2,

    Q_lambda(D) = {x in X : exists u in U, A_delta x + B_delta u in lambda D},      (3.30)

is the projection onto x of the polytope {(x, u) : H_x x <= h_x, H_u u <= h_u,
H_D (A_delta x + B_delta u) <= lambda h_D} in R^(n+m).  Projection of an H-polytope is done here
exactly (no approximation, no sampling) by Fourier-Motzkin elimination: to eliminate the
variable k from {z : H z <= h} split the rows by the sign of column k,

    P = {i : H_ik > 0},   N = {j : H_jk < 0},   Z = {l : H_lk = 0},

and replace P and N by every pair combination scaled so that column k cancels,

    (H_i / H_ik + H_j / |H_jk|) z <= h_i / H_ik + h_j / |H_jk|,   i in P, j in N,

keeping the rows of Z.  This is the projection (Fourier 1827, Motzkin 1936): a point z' of the
remaining coordinates lifts to z iff max_j (lower bounds) <= min_i (upper bounds) on z_k, which is
exactly the pair inequalities.

Complexity.  One elimination turns m = |P| + |N| + |Z| rows into |Z| + |P| |N| <= |Z| + m^2/4 rows
(forming them is O(|P| |N| n) flops, vectorised); without pruning, eliminating d variables can
produce O(m^(2^d)) rows, almost all redundant.  Hence, after *each* eliminated variable, duplicate
rows are merged and redundant rows removed (the ``prune`` callback, normally
:meth:`apmpc.sets.Polytope.minimal`'s machinery: by LP, one small LP per row, or by qhull on the
dual points, O(M log M) in low dimension).  The variable eliminated next is the one that
minimises |P| |N| - |P| - |N| (the growth of the row count), a standard greedy ordering.

When the vertices of the current set are known (the qhull pruning computes them), only pairs of
facets that share a ridge are combined (:func:`eliminate_variable`): every facet of the
projection comes from such a pair or from a facet parallel to the eliminated axis, so this is
still exact, and the number of combinations drops from |P| |N| to about the number of ridges.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
from scipy.sparse import csc_matrix, vstack

#: A coefficient |H_ik| <= COEF_TOL of a unit-norm row is treated as an exact zero when the
#: variable k is eliminated (it is round-off of a zero; the error is COEF_TOL * |z_k|).
COEF_TOL = 1e-12
#: A combined row whose norm is below CANCEL_TOL times the norms of the two rows it came from is
#: a zero row (the two rows were parallel): redundant when its offset is >= 0, and a proof of
#: emptiness when its (relative) offset is below -EMPTY_TOL.
CANCEL_TOL = 1e-10
EMPTY_TOL = 1e-9
#: A vertex v is on the facet i when |H_i v - h_i| <= INCIDENCE_TOL * max(1, max |v|) (used only
#: to skip facet pairs that cannot share a ridge: loose on purpose, a spurious pair only costs a
#: redundant row that pruning removes).
INCIDENCE_TOL = 1e-7

#: prune(H, h, interior) -> (H, h, V): remove duplicate and redundant rows of {z : H z <= h}
#: (unit rows); ``interior`` is an optional strictly interior point (or None); V the vertices of
#: the pruned set when they were computed on the way (else None).
PruneFn = Callable[[np.ndarray, np.ndarray, "np.ndarray | None"],
                   tuple[np.ndarray, np.ndarray, "np.ndarray | None"]]


def _normalise_rows(H: np.ndarray, h: np.ndarray) -> tuple[np.ndarray, np.ndarray, bool]:
    """Unit-norm rows; rows of norm <= CANCEL_TOL are zero rows (dropped, or the set is empty)."""
    norms = np.linalg.norm(H, axis=1)
    zero = norms <= CANCEL_TOL
    if np.any(h[zero] < -EMPTY_TOL):
        return H[:0], h[:0], True
    keep = ~zero
    return H[keep] / norms[keep, None], h[keep] / norms[keep], False


def adjacent_pairs(H: np.ndarray, h: np.ndarray, V: np.ndarray, pos: np.ndarray,
                   neg: np.ndarray) -> np.ndarray:
    """Boolean (|pos|, |neg|) mask of facet pairs that may share a ridge.

    A ridge of a d-polytope has at least d - 1 vertices, so a pair of facets with fewer common
    vertices (incidence |H_i v - h_i| <= INCIDENCE_TOL scale, deliberately loose) is not
    adjacent.
    """
    d = H.shape[1]
    scale = max(1.0, float(np.abs(V).max()))
    step = max(1, 2_000_000 // max(H.shape[0], 1))          # bounded memory: chunks of V
    A = vstack([csc_matrix(np.abs(V[s:s + step] @ H.T - h) <= INCIDENCE_TOL * scale,
                           dtype=np.int32) for s in range(0, V.shape[0], step)], format="csc")
    common = (A[:, np.flatnonzero(pos)].T @ A[:, np.flatnonzero(neg)]).toarray()
    return common >= d - 1


def eliminate_variable(H: np.ndarray, h: np.ndarray, k: int, V: np.ndarray | None = None
                       ) -> tuple[np.ndarray, np.ndarray, bool]:
    """One Fourier-Motzkin step: the projection of {z : H z <= h} that drops coordinate k.

    Parameters
    ----------
    H : ndarray, shape (m, d)
        Rows of unit Euclidean norm.
    h : ndarray, shape (m,)
    k : int
        The coordinate to eliminate.
    V : ndarray, shape (N, d), optional
        The vertices of the set, when the set is bounded, full-dimensional and every row of H
        is a facet.  Then only pairs of facets sharing a ridge are combined: every facet of
        the projection is the image of a facet parallel to e_k (a row of Z) or of a ridge
        F_i cap F_j with i in P, j in N (its normal cone is spanned by the two facet normals,
        and the k-th component must cancel), so the other pairs give redundant rows.  This is
        still exact, and removes most of the |P| |N| combinations.

    Returns
    -------
    H1 : ndarray, shape (m1, d - 1)
        Unit-norm rows of the projection (not pruned; duplicates possible).
    h1 : ndarray, shape (m1,)
    empty : bool
        True when a combination 0 <= negative proves the set empty.
    """
    col = H[:, k]
    pos = col > COEF_TOL
    neg = col < -COEF_TOL
    zer = ~(pos | neg)
    rest = np.delete(H, k, axis=1)
    Hz, hz = rest[zer], h[zer]
    if not pos.any() or not neg.any():
        # z_k is unbounded on one side: only the rows free of z_k constrain the projection.
        return _normalise_rows(Hz, hz)
    cp, cn = col[pos], -col[neg]
    Ap, bp = rest[pos] / cp[:, None], h[pos] / cp
    An, bn = rest[neg] / cn[:, None], h[neg] / cn
    if V is not None:
        ip, jn = np.nonzero(adjacent_pairs(H, h, V, pos, neg))
    else:
        ip, jn = (a.ravel() for a in np.meshgrid(np.arange(cp.size), np.arange(cn.size),
                                                 indexing="ij"))
    C = Ap[ip] + An[jn]
    c = bp[ip] + bn[jn]
    ref = 1.0 / cp[ip] + 1.0 / cn[jn]
    # Offsets of cancelled (zero) rows are judged relative to the rows they came from.
    norms = np.linalg.norm(C, axis=1)
    zero = norms <= CANCEL_TOL * ref
    if np.any(c[zero] < -EMPTY_TOL * ref[zero]):
        return rest[:0], h[:0], True
    keep = ~zero
    C, c, norms = C[keep], c[keep], norms[keep]
    C /= norms[:, None]
    c = c / norms
    Hz, hz, empty = _normalise_rows(Hz, hz)
    if empty:
        return rest[:0], h[:0], True
    return np.vstack([Hz, C]), np.concatenate([hz, c]), False


def fourier_motzkin(H: np.ndarray, h: np.ndarray, keep: Sequence[int], prune: PruneFn,
                    interior: np.ndarray | None = None, vertices: np.ndarray | None = None
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray | None, bool]:
    """Exact projection of {z : H z <= h} onto the coordinates ``keep`` (in that order).

    The other coordinates are eliminated one at a time (:func:`eliminate_variable`), the next
    one chosen greedily to minimise the row growth |P| |N| - |P| - |N|; after each elimination
    ``prune`` removes duplicate and redundant rows.

    Parameters
    ----------
    H : ndarray, shape (m, d)
        Unit-norm rows, already free of duplicates and (ideally) of redundancy.
    h : ndarray, shape (m,)
    keep : sequence of int
        Distinct coordinates to keep; the result's coordinates follow this order.
    prune : callable
        ``prune(H, h, interior) -> (H, h, V)``, see :data:`PruneFn`.
    interior : ndarray, shape (d,), optional
        A strictly interior point of the set; its projection stays strictly interior (the
        projection of a ball of radius r contains the ball of radius r), so it is passed on to
        ``prune`` after each step.
    vertices : ndarray, shape (N, d), optional
        The vertices of the set when every row of H is a facet; enables the ridge filter of
        :func:`eliminate_variable` (the pruned sets' vertices, when ``prune`` returns them,
        are used for the following steps).

    Returns
    -------
    H1 : ndarray, shape (m1, len(keep))
    h1 : ndarray, shape (m1,)
    V1 : ndarray, shape (N1, len(keep)) or None
        The vertices of the projection when the last pruning computed them.
    empty : bool
        True when the set was found empty (H1, h1 are then meaningless).
    """
    d = H.shape[1]
    keep = [int(k) for k in keep]
    alive = list(range(d))                 # original coordinate of each current column
    drop = [k for k in range(d) if k not in set(keep)]
    c = None if interior is None else np.asarray(interior, float).copy()
    V = vertices
    while drop:
        cols = [alive.index(k) for k in drop]
        sign = H[:, cols]
        npos = (sign > COEF_TOL).sum(axis=0)
        nneg = (sign < -COEF_TOL).sum(axis=0)
        growth = npos * nneg - npos - nneg
        j = int(np.argmin(growth))
        k = drop.pop(j)
        col = alive.index(k)
        H, h, empty = eliminate_variable(H, h, col, V)
        if empty:
            return H, h, None, True
        alive.pop(col)
        if c is not None:
            c = np.delete(c, col)
        V = None
        if H.shape[0] == 0:
            break
        H, h, V = prune(H, h, c)
        if H.shape[0] == 1 and not H[0].any():   # prune's canonical empty set
            return H, h, None, True
    perm = [alive.index(k) for k in keep]
    return H[:, perm], h, None if V is None else V[:, perm], False
