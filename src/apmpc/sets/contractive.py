"""lambda-contractive sets (Definition 3.3) by the iteration (3.30)-(3.31), verified vertex by
vertex, with a finite stop (the footnote of Section 3.2) and an on-disk cache.

For the sampled plant x+ = A_delta x + B_delta u, constraint polytopes X and U and
0 <= lambda <= 1,

    Q_lambda(D) = {x in X : exists u in U, A_delta x + B_delta u in lambda D}         (3.30)
    Omega_0 = X,   Omega_{j+1} = Q_lambda(Omega_j) intersected with X                 (3.31)

Q_lambda is the projection onto x of the polytope {(x, u) : H_D (A x + B u) <= lambda h_D,
u in U, x in X}, computed exactly by Fourier-Motzkin elimination of u
(:meth:`apmpc.sets.Polytope.project`).  The sets decrease; if Omega_{j+1} = Omega_j the set is
lambda-contractive.  Otherwise the iteration stops after a budget of iterations (or of facets)
at a set Omega_j that is lambda_bar-contractive for some lambda_bar < 1 (Theorem 3.2 of [55]).

**Inside-out (``method = "inside-out"``).**  For plants where (3.31) would need far too many
iterations (Example 3.4: after 19 iterations the set has 4400 facets and is only
1.05-contractive), the same operator is iterated from a lambda-contractive seed S_0, the
lambda-contractive admissible set of a linear gain K (the largest set on which u = K x keeps
x in X, K x in U and contracts by lambda; finitely determined because (A + B K) / lambda is
Schur, K being the LQR gain of (A / lambda, B / lambda)).  Then S_{j+1} = Q_lambda(S_j)
intersected with X contains S_j, and every iterate is itself lambda-contractive (x in S_{j+1}
has u with A x + B u in lambda S_j, inside lambda S_{j+1}): the iteration can stop at any
budget with an exact lambda-contractive inner approximation of the maximal set (Gutman and
Cwikel, 1987; Blanchini, 1999).

**Verification.**  Whatever the stop, the contraction factor of the returned set is computed,
not assumed: for each vertex v of S one LP gives mu_v = min {mu : A v + B u in mu S, u in U};
by convexity S is lambda_bar-contractive with lambda_bar = max_v mu_v (a convex combination of
the vertices' inputs serves every point of S).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from ..errors import InputError
from ..numerics._lazy import lazy
from ..numerics.solvers import DEFAULT_SOLVER, INF, LP, OPTIMAL, Solver, make_solver
from .polytope import Polytope

linprog = lazy("scipy.optimize", "linprog")

CACHE_VERSION = "1"


@dataclass
class ContractiveSet:
    """A verified lambda_bar-contractive polytope S of X (Definition 3.3).

    Attributes
    ----------
    S : Polytope
        The set, irredundant.
    lam : float
        The lambda the iteration was run with.
    lam_bar : float
        The contraction factor verified at the vertices of S (<= lam when converged).
    delta : float
        The sampling interval of the discretisation.
    iterations : int
        Iterations of (3.31) performed.
    converged : bool
        Whether Omega_{j+1} = Omega_j was reached.
    seconds : float
        Computation time, or the time to load it when loaded from the cache.
    from_cache : bool
        Whether it was loaded from the on-disk cache.
    computed_seconds : float or None
        The computation time the cache recorded (None: not recorded, or not from the cache).
    state_names : list of str or None
        The names of the state coordinates (the scenario's ``state_names``), for figures.
    state_units : list of str or None
        Their units (the scenario's ``state_units``), for figures.
    """

    S: Polytope
    lam: float
    lam_bar: float
    delta: float
    iterations: int
    converged: bool
    seconds: float = 0.0
    from_cache: bool = False
    computed_seconds: float | None = None
    state_names: list[str] | None = None
    state_units: list[str] | None = None

    def to_dict(self) -> dict[str, Any]:
        """The export of docs/design.md: S = {x : H x <= h}, its vertices, lambda, lambda_bar,
        delta."""
        return {"H": self.S.H.tolist(), "h": self.S.h.tolist(),
                "vertices": self.S.vertices.tolist(), "lambda": self.lam,
                "lambda_bar": self.lam_bar, "delta": self.delta, "iterations": self.iterations,
                "converged": self.converged, "facets": int(self.S.n_facets),
                "seconds": self.seconds, "from_cache": self.from_cache,
                "computed_seconds": self.computed_seconds}


def contraction_factors(S: Polytope, A: ArrayLike, B: ArrayLike, U: Polytope
                        ) -> tuple[np.ndarray, np.ndarray]:
    """mu_v = min {mu >= 0 : A v + B u in mu S, u in U} at every vertex v of S (one LP each).

    Returns
    -------
    mu : ndarray, shape (N,)
        The factors (inf where no u in U keeps A v + B u in any scaled copy of S).
    u : ndarray, shape (N, m)
        The minimising inputs.
    """
    A = np.asarray(A, float)
    B = np.asarray(B, float)
    V = S.vertices
    m = B.shape[1]
    rows = np.vstack([np.hstack([S.H @ B, -S.h[:, None]]),
                      np.hstack([U.H, np.zeros((U.h.size, 1))])])
    c = np.zeros(m + 1)
    c[-1] = 1.0
    # finite bounds keep the proximal-point LP well scaled: |u| within U's bounding box and
    # mu below the factor of u = 0, which is always feasible
    ubox = np.max(np.abs(U.vertices), axis=0) * 2.0 + 1.0
    gauge_free = np.max(S.gauge(V @ A.T))
    mu_cap = 2.0 * max(float(gauge_free), 1.0) + 1.0
    lb, ub = np.concatenate([-ubox, [0.0]]), np.concatenate([ubox, [mu_cap]])
    lo = np.full(rows.shape[0], -INF)
    mu = np.full(V.shape[0], np.inf)
    us = np.zeros((V.shape[0], m))
    lp: Solver | None = None
    for k, v in enumerate(V):
        hi = np.concatenate([-(S.H @ (A @ v)), U.h])
        if lp is None:
            lp = make_solver(LP(c, rows, lo, hi, lb, ub), DEFAULT_SOLVER)
        else:
            lp.update(hi=hi)
        res = lp.solve()
        if res.status == OPTIMAL:
            mu[k], us[k] = max(float(res.x[-1]), 0.0), res.x[:m]
        else:                        # DAQP did not solve this one: HiGHS decides
            alt = linprog(c, A_ub=rows, b_ub=hi, bounds=[(-b, b) for b in ubox] + [(0.0, None)],
                          method="highs")
            if alt.status == 0:
                mu[k], us[k] = max(float(alt.x[-1]), 0.0), alt.x[:m]
    return mu, us


def admissible_contractive_set(A: ArrayLike, B: ArrayLike, K: ArrayLike, X: Polytope,
                               U: Polytope, lam: float, max_steps: int = 500) -> Polytope:
    """{x : (A_K / lam)^j x in X and K (A_K / lam)^j x in U for all j >= 0}, A_K = A + B K.

    Under u = K x this set is lambda-contractive (A_K x in lam S for x in S).  It is finitely
    determined when A_K / lam is Schur: the rows are added step by step until a whole step is
    redundant (one LP per candidate row)."""
    A = np.asarray(A, float)
    K = np.atleast_2d(np.asarray(K, float))
    Acl = (A + np.asarray(B, float) @ K) / lam
    if np.max(np.abs(np.linalg.eigvals(Acl))) >= 1.0:
        raise InputError(f"(A + B K) / lambda is not Schur stable for lambda = {lam:g}; no "
                         "finitely determined seed", key="lam")
    Hc = np.vstack([X.H, U.H @ K])
    hc = np.concatenate([X.h, U.h])
    S = Polytope(Hc, hc).minimal()
    M = np.eye(A.shape[0])
    for _ in range(max_steps):
        M = Acl @ M
        new = Hc @ M
        grow = [k for k in range(hc.size)
                if _support(S, new[k]) > hc[k] + 1e-9 * max(1.0, abs(hc[k]))]
        if not grow:
            return S
        S = Polytope(np.vstack([S.H, new[grow]]), np.concatenate([S.h, hc[grow]])).minimal()
    raise InputError(f"the lambda-contractive admissible set is not determined within "
                     f"{max_steps} steps", key="lam")


def _support(P: Polytope, a: np.ndarray) -> float:
    """max a'x over P (LP)."""
    res = linprog(-a, A_ub=P.H, b_ub=P.h, bounds=[(None, None)] * a.size, method="highs")
    return -float(res.fun) if res.status == 0 else math.inf


def _cache_dir() -> Path:
    base = os.environ.get("APMPC_CACHE_DIR")
    if base:
        return Path(base)
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg) if xdg else Path.home() / ".cache") / "apmpc"


def _cache_key(A: np.ndarray, B: np.ndarray, X: Polytope, U: Polytope, lam: float,
               max_iterations: int, max_facets: int, lambda_tol: float) -> str:
    h = hashlib.sha256()
    h.update(CACHE_VERSION.encode())
    for a in (A, B, X.H, X.h, U.H, U.h,
              np.array([lam, max_iterations, max_facets, lambda_tol], float)):
        h.update(np.ascontiguousarray(np.round(a, 12)).tobytes())
        h.update(str(a.shape).encode())
    return h.hexdigest()[:32]


def lambda_contractive_set(A: ArrayLike, B: ArrayLike, X: Polytope, U: Polytope, lam: float,
                           *, delta: float = math.nan, max_iterations: int = 200,
                           max_facets: int = 4000, lambda_tol: float = 2e-3,
                           method: str = "outside-in", seed_gain: ArrayLike | None = None,
                           tol: float = 1e-9,
                           progress: Callable[[int, int], None] | None = None,
                           cache: bool = True) -> ContractiveSet:
    """The lambda-contractive set of X by (3.30)-(3.31), verified, with a finite stop.

    Parameters
    ----------
    A, B : array_like
        The sampled plant A_delta, B_delta (3.27).
    X, U : Polytope
        State and input constraint sets (compact, 0 in the interior).
    lam : float
        Contraction factor, 0 <= lam <= 1.
    delta : float
        The sampling interval (recorded only).
    max_iterations, max_facets : int
        Budgets: the iteration stops early when either is exceeded and then reports the
        verified lambda_bar of the last set (the footnote of Section 3.2).
    lambda_tol : float
        Finite stop of the footnote: the iteration also stops at the first Omega_j whose
        verified factor is lambda_bar <= lambda + lambda_tol (0: only exact convergence or the
        budgets stop it).
    method : {"outside-in", "inside-out"}
        (3.31) from X (the thesis), or the same operator from the lambda-contractive
        admissible set of ``seed_gain`` (see the module docstring); "inside-out" stops at
        convergence or at the budgets, every iterate being lambda-contractive.
    seed_gain : array_like, optional
        K of the inside-out seed (default: the LQR gain of (A / lambda, B / lambda) with
        identity weights).
    tol : float
        Tolerance of the convergence test Omega_j subset of Omega_{j+1}.
    progress : callable, optional
        Called as ``progress(j, facets)`` after each iteration.
    cache : bool
        Load from / store to the on-disk cache (``$APMPC_CACHE_DIR``, default
        ``~/.cache/apmpc``), keyed by every input.

    Raises
    ------
    InputError
        If X or U is unbounded or does not contain the origin in its interior, if an iterate is
        empty, or if no set with lambda_bar < 1 is found within the budgets.
    """
    A = np.atleast_2d(np.asarray(A, float))
    B = np.atleast_2d(np.asarray(B, float))
    if not 0.0 <= lam <= 1.0:
        raise InputError(f"lambda must lie in [0, 1], got {lam:g}", key="lam")
    for P, name in ((X, "X"), (U, "U")):
        if not P.is_bounded():
            raise InputError(f"{name} must be bounded (a compact polytope) for the "
                             "lambda-contractive set", key=name)
        if not P.contains_origin_in_interior():
            raise InputError(f"{name} must contain the origin in its interior", key=name)
    if method not in ("outside-in", "inside-out"):
        raise InputError(f"expected 'outside-in' or 'inside-out', got {method!r}",
                         key="method")
    key = _cache_key(A, B, X, U, lam, max_iterations, max_facets,
                     lambda_tol if method == "outside-in" else -1.0)
    if method == "inside-out":
        key = hashlib.sha256((key + repr(np.asarray(seed_gain).tolist() if seed_gain is not None
                                         else "lqr")).encode()).hexdigest()[:32]
    path = _cache_dir() / f"contractive-{key}.npz"
    t0 = time.perf_counter()
    if cache and path.is_file():
        try:
            data = np.load(path)
            meta = json.loads(str(data["meta"]))
            return ContractiveSet(Polytope(data["H"], data["h"]), lam, meta["lam_bar"],
                                  delta, meta["iterations"], meta["converged"],
                                  time.perf_counter() - t0, True, meta.get("seconds"))
        except (OSError, ValueError, KeyError):
            pass                                     # a broken cache entry is recomputed
        t0 = time.perf_counter()
    n, m = B.shape
    X = X.minimal()
    if method == "inside-out":
        if seed_gain is None:
            from ..numerics.lqr import dlqr
            seed_gain = dlqr(A / max(lam, 1e-12), B / max(lam, 1e-12), np.eye(n), np.eye(m))[0]
        omega = admissible_contractive_set(A, B, seed_gain, X, U, lam)
    else:
        omega = X
    converged = False
    j = 0
    for j in range(1, max_iterations + 1):
        lifted = Polytope(np.vstack([np.hstack([omega.H @ A, omega.H @ B]),
                                     np.hstack([np.zeros((U.h.size, n)), U.H]),
                                     np.hstack([X.H, np.zeros((X.h.size, m))])]),
                          np.concatenate([lam * omega.h, U.h, X.h]))
        nxt = lifted.project(list(range(n)))
        if nxt.is_empty() or nxt.chebyshev()[1] <= 1e-9 * max(1.0, float(np.max(X.h))):
            raise InputError(f"the lambda-contractive set is empty (it has no interior) for "
                             f"lambda = {lam:g}: iterate {j} of (3.31)", key="lam")
        nxt = nxt.minimal()
        if progress is not None:
            progress(j, nxt.n_facets)
        if method == "inside-out":
            done = omega.contains_polytope(nxt, tol=tol)
            if nxt.n_facets > max_facets:      # keep the last iterate within the budget
                break
        else:
            done = nxt.contains_polytope(omega, tol=tol)
        omega = nxt
        if done:
            converged = True
            break
        if omega.n_facets > max_facets:
            break
        if method == "outside-in" and lambda_tol > 0 and lam < 1.0:
            lam_bar = float(np.max(contraction_factors(omega, A, B, U)[0]))
            if lam_bar <= lam + lambda_tol:
                break
    mu, _ = contraction_factors(omega, A, B, U)
    lam_bar = float(np.max(mu))
    if not lam_bar < 1.0 and not (converged and lam_bar <= lam + 1e-7):
        raise InputError(f"no lambda-contractive set found for lambda = {lam:g}: after {j} "
                         f"iterations the set is only {lam_bar:.4g}-contractive (raise the "
                         "iteration budget or lambda)", key="lam")
    out = ContractiveSet(omega, lam, lam_bar, delta, j, converged,
                         time.perf_counter() - t0, False)
    if cache:
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            meta = json.dumps({"lam_bar": lam_bar, "iterations": j, "converged": converged,
                               "seconds": out.seconds})
            np.savez(path, H=omega.H, h=omega.h, meta=np.array(meta))
        except OSError:
            pass                                     # a read-only cache is no error
    return out
