"""H-polytopes with a lazily computed V-representation, for the set computations of Section 3.2.

Section 3.2 works with polyhedral constraint sets X = {x : H_x x <= h_x} (3.25) and
U = {u : H_u u <= h_u} (3.26), builds a lambda-contractive set S of X (Definition 3.3) by the
iteration Omega_{j+1} = Q_lambda(Omega_j) cap X (3.30)-(3.31), represents it by its vertices
S = co{v_1, ..., v_N} (3.34), and uses its gauge function Psi_S (Lemma 3.3, eq. 3.32; Problem 3.2,
eq. 3.36).  :class:`Polytope` provides the operations this needs: exact projection
(Fourier-Motzkin, :mod:`apmpc.sets.projection`), redundancy removal, vertex enumeration,
scaling lambda S, pre-images {x : A x in S}, inclusion tests and the gauge.

The numerics (unit rows, redundancy removal, vertex enumeration) and their tolerances are in
:mod:`apmpc.sets.hrep`.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike
from scipy.linalg import null_space

from ..errors import InputError
from ..numerics._lazy import lazy
from .hrep import (
    _LP_OPTIONS,
    DUPLICATE_DECIMALS,
    INTERIOR_TOL,
    REDUNDANCY_TOL,
    ROW_ZERO_TOL,
    VERIFY_TOL,
    VERTEX_MERGE_TOL,
    _chebyshev,
    _hull_rows,
    _irredundant,
    _lp_max,
    _prepare,
    _pruner,
    _vertices_1d,
    _vertices_nd,
)
from .projection import fourier_motzkin

linprog = lazy("scipy.optimize", "linprog")
ConvexHull = lazy("scipy.spatial", "ConvexHull")

__all__ = [
    "DUPLICATE_DECIMALS",
    "INTERIOR_TOL",
    "REDUNDANCY_TOL",
    "ROW_ZERO_TOL",
    "VERIFY_TOL",
    "VERTEX_MERGE_TOL",
    "Polytope",
]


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
            raise InputError(f"expected a 2-D array (m, n), got shape {H.shape}", key="H",
                             source="argument")
        if H.shape[1] < 1:
            raise InputError("expected at least one column (the dimension n >= 1)", key="H",
                             source="argument")
        if h.shape != (H.shape[0],):
            raise InputError(f"expected {H.shape[0]} entries (one per row of H), got {h.size}",
                             key="h", source="argument")
        if not np.all(np.isfinite(H)) or np.any(np.isnan(h)):
            raise InputError("expected a finite H and an h without NaN", key="H, h",
                             source="argument")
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
            raise InputError("expected vectors", key="lower, upper", source="argument")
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
            raise InputError("expected a non-empty (N, n) array", key="V", source="argument")
        H, h, vertices = _hull_rows(V)
        P = cls(H, h)
        P._minimal = True
        P._V = vertices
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
            raise InputError("the polytope is empty: no vertices")
        if self.dim == 1:
            return _vertices_1d(Hn, hn)
        c, r = self.chebyshev()
        return _vertices_nd(Hn, hn, c, r, self.is_bounded)

    # ---------------------------------------------------------------- set operations

    def scale(self, alpha: float) -> Polytope:
        """alpha P = {x : H x <= alpha h} (as in lambda S of (3.29) and eps eps_x S of (3.36)).

        Exact for alpha > 0; for alpha = 0 the result is {x : H x <= 0}, which is {0} = 0 P
        when P is bounded and contains 0.
        """
        alpha = float(alpha)
        if not alpha >= 0.0:
            raise InputError(f"alpha must be >= 0, got {alpha}")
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
            raise InputError(f"M must have {self.dim} rows, got shape {M.shape}")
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
            raise InputError(f"M must have {n} columns, got shape {M.shape}")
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
            raise InputError(f"dims must be distinct coordinates in 0..{n - 1}, got {dims}")
        if method == "vertices":
            return Polytope.from_vertices(self.vertices[:, dims])
        if method != "fourier-motzkin":
            raise InputError(f"unknown method {method!r}: expected 'fourier-motzkin' or "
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
        H1, h1, V1, empty = fourier_motzkin(Hn, hn, dims, _pruner(prune), interior=c,
                                            vertices=V0)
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
            raise InputError(f"x must have shape ({self.dim},) or (N, {self.dim})")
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
            raise InputError("the gauge needs 0 in the interior of the set")
        X = np.asarray(x, float)
        single = X.ndim == 1
        X2 = np.atleast_2d(X)
        if X2.ndim != 2 or X2.shape[1] != self.dim:
            raise InputError(f"x must have shape ({self.dim},) or (N, {self.dim})")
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
            raise InputError(f"dimension mismatch: {self.dim} and {other.dim}")
