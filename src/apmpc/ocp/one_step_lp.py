"""Problem 3.2: the one-step LP of Algorithm 3.2 (Section 3.2) for the interval i delta.

With S a lambda-contractive polytope of X and Psi_S its gauge, Problem 3.2 reads

    min_{u, eps} eps   s.t.  A_{i delta} x + B_{i delta} u in eps Psi_S(x) S          (3.36)
                             A_{j delta} x + B_{j delta} u in X,  j = 1..i             (3.37)
                             u in U,  eps in [0, lambda]                               (3.38)

It is homogeneous in (x, u) except for X and U, so it is solved in the normalised variables
x~ = x / Psi_S(x) (on the boundary of S) and u~ = u / Psi_S(x):
[H_S B_i, -h_S] (u~, eps) <= -H_S A_i x~, eps in [0, lambda], and X, U scaled by 1 / Psi_S(x).
The matrix is constant and x enters only the bounds, so the LP is set up once (in the solver
of :mod:`apmpc.numerics.solvers`; DAQP's proximal-point LP mode by default) and updated per
decision, and it stays well scaled however close x is to the origin; u = Psi_S(x) u~.

For a single input, (3.37)-(3.38) are intervals of u~; :class:`InputIntervals` computes them
for every i at once, and the LP then keeps only the rows of S (``rows_x`` False).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np

from .._validation import Array
from ..numerics.solvers import DEFAULT_SOLVER, INF, LP, OPTIMAL, make_solver
from ..sets import Polytope


class OneStepLP:
    """Problem 3.2 for one interval i delta, as an LP in (u~, eps) in normalised variables.

    Parameters
    ----------
    i : int
        The interval i delta, 1 <= i <= len(steps).
    S, X, U : Polytope
        The lambda-contractive set, the state and the input constraint sets.
    steps : list of (ndarray, ndarray)
        (A_{j delta}, B_{j delta}) for j = 1, 2, ...
    rows_x : bool
        The form of (3.37)-(3.38): True keeps them as LP rows (any m); False (single input)
        passes them as simple bounds on u~ given to :meth:`solve` (see
        :class:`InputIntervals`), so that the LP keeps only the rows of S.
    solver : str, optional
        The LP solver (default "daqp"; see :mod:`apmpc.numerics.solvers`).
    solver_options : mapping, optional
        Its own settings.

    Raises
    ------
    InputError
        For an unknown or uninstalled solver (key ``solver``).
    SolverFailure
        If the solver refuses the LP.
    """

    def __init__(self, i: int, S: Polytope, X: Polytope, U: Polytope,
                 steps: list[tuple[Array, Array]], rows_x: bool, solver: str = DEFAULT_SOLVER,
                 solver_options: Mapping[str, Any] | None = None):
        Ai, Bi = steps[i - 1]
        m = Bi.shape[1]
        self.m, self.i = m, i
        rows = [np.hstack([S.H @ Bi, -S.h[:, None]])]
        offsets = [S.H @ Ai]
        rhs = [np.zeros(S.h.size)]                  # the S rows do not scale with Psi_S(x)
        if rows_x:
            for j in range(1, i + 1):               # (3.37): x at every delta of the hold in X
                Aj, Bj = steps[j - 1]
                rows.append(np.hstack([X.H @ Bj, np.zeros((X.h.size, 1))]))
                offsets.append(X.H @ Aj)
                rhs.append(X.h)
            rows.append(np.hstack([U.H, np.zeros((U.h.size, 1))]))
            offsets.append(np.zeros((U.h.size, Ai.shape[0])))
            rhs.append(U.h)
        self.rows = np.vstack(rows)
        self.offset = np.vstack(offsets)
        self.rhs = np.concatenate(rhs)
        self.n_rows = self.rows.shape[0]
        c = np.zeros(m + 1)
        c[-1] = 1.0
        self._ub = np.concatenate([np.full(m, INF), [1.0]])      # bounds of (u~, eps)
        self._lb = np.concatenate([np.full(m, -INF), [0.0]])
        self._lp = make_solver(LP(c, self.rows, np.full(self.n_rows, -INF),
                                  np.zeros(self.n_rows), self._lb, self._ub),
                               solver, solver_options)

    @property
    def num_variables(self) -> int:
        """Decision variables: u and eps (the thesis's count per LP is 2 for m = 1)."""
        return self.m + 1

    @property
    def solver_description(self) -> str:
        """The solver and its mode (for settings records)."""
        return self._lp.description

    def solve(self, x_tilde: Array, scale: float, lam: float,
              u_bounds: tuple[Array, Array] | None = None,
              row_bounds: Array | None = None) -> tuple[Array, float] | None:
        """(u~*, eps*) at the normalised state x~ = x / Psi_S(x), scale = 1 / Psi_S(x);
        None when the LP has no optimum (infeasible, or the solver failed).

        Parameters
        ----------
        x_tilde : ndarray
            x / Psi_S(x).
        scale : float
            1 / Psi_S(x).
        lam : float
            The upper bound lambda of eps (3.38).
        u_bounds : (ndarray, ndarray), optional
            The simple bounds of u~ of the single-input form (they persist to later solves).
        row_bounds : ndarray, optional
            The right-hand sides of the rows when the caller computed them.
        """
        m = self.m
        if row_bounds is None:
            row_bounds = np.minimum(self.rhs * scale, INF) - self.offset @ x_tilde
        ub, lb = self._ub, self._lb
        ub[m] = lam
        if u_bounds is not None:
            lb[:m], ub[:m] = u_bounds
        self._lp.update(hi=row_bounds, lb=lb, ub=ub)
        res = self._lp.solve()
        if res.status != OPTIMAL:
            return None
        z = res.x
        return z[:m], max(float(z[-1]), 0.0)


class InputIntervals:
    """For a single input: the interval of u~ that (3.37)-(3.38) allow for every interval
    i delta, i = 1..M, i.e. the intersection over the steps j <= i of the X rows and of U.

    Parameters
    ----------
    X, U : Polytope
        The state and input constraint sets (m = 1).
    steps : list of (ndarray, ndarray)
        (A_{j delta}, B_{j delta}) for j = 1..M.
    """

    def __init__(self, X: Polytope, U: Polytope, steps: list[tuple[Array, Array]]):
        M = len(steps)
        n = steps[0][0].shape[0]
        self.M = M
        # row r of step j reads b_jr u <= c_jr - a_jr' x
        self._b = np.concatenate([(X.H @ Bj).ravel() for _, Bj in steps] + [U.H.ravel()])
        self._a = np.vstack([X.H @ Aj for Aj, _ in steps] + [np.zeros((U.h.size, n))])
        self._c = np.concatenate([X.h] * M + [U.h])
        self._step = np.concatenate([np.repeat(np.arange(M), X.h.size),
                                     np.full(U.h.size, -1)])

    def __call__(self, xt: Array, scale: float) -> tuple[Array, Array]:
        """(lower, upper) ends of u~ for i = 1..M at x~ = ``xt``, scale = 1 / Psi_S(x); a lower
        end above the upper one means that (3.37)-(3.38) are infeasible for that i."""
        rhs = self._c * scale - self._a @ xt
        b = self._b
        with np.errstate(divide="ignore", invalid="ignore"):
            bound = rhs / b
        hi = np.where(b > 0, bound, np.inf)
        lo = np.where(b < 0, bound, -np.inf)
        never = (b == 0) & (rhs < 0)                  # a row no input can satisfy
        lo = np.where(never, np.inf, lo)
        M = self.M
        step_hi = np.full(M, np.inf)
        step_lo = np.full(M, -np.inf)
        rows = self._step >= 0
        np.minimum.at(step_hi, self._step[rows], hi[rows])
        np.maximum.at(step_lo, self._step[rows], lo[rows])
        u_hi = min(np.min(hi[~rows], initial=np.inf), INF)
        u_lo = max(np.max(lo[~rows], initial=-np.inf), -INF)
        return (np.maximum(np.maximum.accumulate(step_lo), u_lo),
                np.minimum(np.minimum.accumulate(step_hi), u_hi))
