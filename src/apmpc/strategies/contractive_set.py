"""Algorithm 3.2: self-triggered MPC via a lambda-contractive set (Section 3.2).

With S a (verified) lambda-contractive polytope of X and Psi_S its gauge, the controller solves,
for every candidate interval i delta, i = 1..M, the one-step LP of Problem 3.2

    min_{u, eps} eps   s.t.  A_{i delta} x + B_{i delta} u in eps Psi_S(x) S          (3.36)
                             A_{j delta} x + B_{j delta} u in X,  j = 1..i             (3.37)
                             u in U,  eps in [0, lambda]                               (3.38)

and picks i_k = max {i in I(x) : eps_i <= beta2 (eps_1)^i  (3.43),  eps_i <= gamma2  (3.44)}.

**The LP.**  Problem 3.2 is homogeneous in (x, u) except for X and U, so it is solved in the
normalised variables x~ = x / Psi_S(x) (on the boundary of S) and u~ = u / Psi_S(x):
[H_S B_i, -h_S] (u~, eps) <= -H_S A_i x~, eps in [0, lambda], and X, U scaled by
1 / Psi_S(x).  The matrix is constant and x enters only the bounds, so each of the M LPs is set
up once (DAQP, proximal-point LP mode) and updated per decision, and the LP stays well scaled
however close x is to the origin; u = Psi_S(x) u~.

**(3.44).**  As printed, (3.44) reads eps_i <= gamma2 Psi_S(x), which compares a relative
contraction with the absolute gauge; near the origin no pattern would satisfy it, contradicting
Theorem 3.2 (i).  The proof of Theorem 3.2 uses Psi_S(x_{k+1}) <= eps_i Psi_S(x_k) <= gamma2
Psi_S(x_k), i.e. eps_i <= gamma2, which is the reading implemented (with lambda <= gamma2 it is
implied by (3.38)).  Theorem 3.2 (ii): Psi_S decreases by gamma2 at every transmission.
"""

from __future__ import annotations

from typing import Any

import daqp
import numpy as np
from numpy.typing import ArrayLike

from .._validation import Array, in_interval, positive_int, positive_scalar, symmetric_psd
from ..errors import InfeasibleProblem, InputError
from ..loop.protocol import ControlPacket, hold_packet
from ..loop.strategy import Strategy
from ..models import LinearModel
from ..models.constraints import Constraints
from ..numerics.discretization import zoh
from ..sets import Polytope
from ..sets.contractive import ContractiveSet, lambda_contractive_set

_BIG = 1e30


class OneStepLP:
    """Problem 3.2 for one interval i delta, as an LP in (u~, eps) in normalised variables.

    ``rows_x`` selects the form of (3.37)-(3.38): True keeps them as LP rows (any m); False
    (single input) passes them as simple bounds on u~ that :class:`ContractiveSetMPC`
    computes for all intervals at once, so that the LP keeps only the rows of S.
    """

    def __init__(self, i: int, S: Polytope, X: Polytope, U: Polytope,
                 steps: list[tuple[Array, Array]], rows_x: bool):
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
        self._upper = np.concatenate([np.full(m, _BIG), [1.0], np.zeros(self.n_rows)])
        self._lower = np.concatenate([np.full(m, -_BIG), [0.0], np.full(self.n_rows, -_BIG)])
        self._lp = daqp.Model()
        flag, _ = self._lp.setup(np.zeros((m + 1, m + 1)), c, self.rows, self._upper,
                                 self._lower, np.zeros(self._upper.size, dtype=np.int32))
        if flag < 0:
            raise InputError(f"the LP of Problem 3.2 (i = {i}) could not be set up",
                             key="[controller] M")
        self._lp.settings = {**self._lp.settings, "eta_prox": 1e-12, "primal_tol": 1e-10}
        self._cold = np.zeros(self._upper.size, dtype=np.int32)

    @property
    def num_variables(self) -> int:
        """Decision variables: u and eps (the thesis's count per LP is 2 for m = 1)."""
        return self.m + 1

    def solve(self, x_tilde: Array, scale: float, lam: float,
              u_bounds: tuple[Array, Array] | None = None,
              row_bounds: Array | None = None) -> tuple[Array, float] | None:
        """(u~*, eps*) at the normalised state x~ = x / Psi_S(x), scale = 1 / Psi_S(x);
        None when infeasible.  ``u_bounds`` are the simple bounds of the single-input form;
        ``row_bounds`` the right-hand sides of the rows when the caller computed them."""
        m = self.m
        up, lo = self._upper, self._lower
        if row_bounds is None:
            row_bounds = np.minimum(self.rhs * scale, _BIG) - self.offset @ x_tilde
        up[m + 1:] = row_bounds
        up[m] = lam
        if u_bounds is not None:
            lo[:m], up[:m] = u_bounds
        # a cold working set each time: warm-started proximal-point LPs stop up to ~1e-8 off
        # the optimum, cold ones within ~1e-10 (about 5 us dearer)
        self._lp.update(bupper=up, blower=lo, sense=self._cold)
        z, _, flag, _ = self._lp.solve()
        if flag != 1:
            return None
        return z[:m], max(float(z[-1]), 0.0)


class ContractiveSetMPC(Strategy):
    """Algorithm 3.2 (self-triggered MPC via a lambda-contractive set).

    Parameters
    ----------
    model : LinearModel
    Q, R : array_like
        Weights of the recorded cost (Problem 3.2 itself has no quadratic cost).
    delta : float
        Sampling interval of the discretisation and of the candidate intervals i delta.
    M : int
        Number of candidate intervals.
    lam : float
        The lambda of the contractive set, 0 <= lambda < 1.
    beta2 : float
        Weight of (3.43), beta2 >= 1.
    gamma2 : float
        Decrease factor of (3.44), lambda_bar <= gamma2 < 1.
    constraints : Constraints
        X (bounds or H-polytope; compact, 0 inside) and U.
    contractive : ContractiveSet, optional
        A precomputed set (default: :func:`apmpc.sets.contractive.lambda_contractive_set`,
        cached on disk).
    max_iterations, max_facets : int
        Budgets of the set iteration.
    set_method : {"outside-in", "inside-out"}
        The iteration (3.31) from X, or from a lambda-contractive seed (see
        :mod:`apmpc.sets.contractive`).
    """

    name = "contractive-set"

    def __init__(self, model: LinearModel, Q: ArrayLike, R: ArrayLike, *, delta: float,
                 M: int, lam: float, beta2: float = 1.0, gamma2: float = 0.9,
                 constraints: Constraints, contractive: ContractiveSet | None = None,
                 max_iterations: int = 200, max_facets: int = 4000,
                 set_method: str = "outside-in", progress: Any = None):
        super().__init__()
        if not isinstance(model, LinearModel):
            raise InputError("the contractive-set strategy needs a linear plant",
                             key="[plant] kind")
        self.model = model
        self.Q = symmetric_psd(Q, "[cost] Q", model.n, definite=False)
        self.R = symmetric_psd(R, "[cost] R", model.m, definite=True)
        self.delta = positive_scalar(delta, "[controller] delta")
        self.base_interval = self.delta
        self.M = positive_int(M, "[controller] M")
        self.lam = in_interval(lam, "[controller] lambda", 0.0, 1.0, closed="[)")
        self.beta2 = positive_scalar(beta2, "[controller] beta2")
        if self.beta2 < 1.0:
            raise InputError(f"must be >= 1, got {self.beta2:g}", key="[controller] beta2")
        self.constraints = constraints = self.own_constraints(model, constraints)
        Hx, hx = constraints.state_polytope()
        Hu, hu = constraints.input_polytope()
        if hx.size == 0:
            raise InputError("the contractive-set strategy needs a compact state constraint "
                             "set X (bounds or an H-polytope)", key="[constraints] X")
        self.X = Polytope(Hx, hx)
        self.U = Polytope(Hu, hu)
        A, B = zoh(model.A, model.B, self.delta)
        self.cset = contractive or lambda_contractive_set(
            A, B, self.X, self.U, self.lam, delta=self.delta, max_iterations=max_iterations,
            max_facets=max_facets, method=set_method, progress=progress)
        self.S = self.cset.S
        self.lam_eff = self.lam if self.cset.converged else self.cset.lam_bar
        self.gamma2 = in_interval(gamma2, "[controller] gamma2", 0.0, 1.0, closed="[)")
        # Theorem 3.2 asks lambda <= gamma2 < 1; with gamma2 < lambda (as printed in Example
        # 3.4) (3.44) can exclude every interval, and pattern 1 is then used: it still gives
        # Psi_S(x_{k+1}) <= lambda Psi_S(x_k) by (3.38).
        self.gamma2_below_lambda = self.gamma2 < self.lam_eff - 1e-12
        steps = [zoh(model.A, model.B, j * self.delta) for j in range(1, self.M + 1)]
        self._single_input = model.m == 1
        self.lps = [OneStepLP(i, self.S, self.X, self.U, steps, rows_x=not self._single_input)
                    for i in range(1, self.M + 1)]
        if self._single_input:
            # (3.37)-(3.38) as intervals of u: row r of step j reads b_jr u <= c_jr - a_jr' x
            self._b = np.concatenate([(self.X.H @ Bj).ravel() for _, Bj in steps]
                                     + [self.U.H.ravel()])
            self._a = np.vstack([self.X.H @ Aj for Aj, _ in steps]
                                + [np.zeros((self.U.h.size, model.n))])
            self._c = np.concatenate([self.X.h] * self.M + [self.U.h])
            self._step = np.concatenate([np.repeat(np.arange(self.M), self.X.h.size),
                                         np.full(self.U.h.size, -1)])
            # the S rows of every interval, stacked: one product gives all their bounds
            self._S_offsets = np.vstack([lp.offset for lp in self.lps])
        self._decided = False

    def reset(self) -> None:
        super().reset()
        self._decided = False

    def gauge(self, x: ArrayLike) -> float | np.ndarray:
        """Psi_S(x)."""
        return self.S.gauge(x)

    def _decide(self, t: float, x: Array) -> ControlPacket:
        gx = float(self.S.gauge(x))
        if gx > 1.0 + 1e-9:
            what = ("x0 lies outside the lambda-contractive set S (Assumption 3.2)"
                    if not self._decided else "the state left the lambda-contractive set S")
            raise InfeasibleProblem(f"{what}: Psi_S(x) = {gx:.4g} > 1")
        self._decided = True
        if gx <= 1e-300:
            u = np.zeros(self.model.m)
            self._last_u = u
            return hold_packet(t, u, self.M * self.delta,
                               certificate={"pattern": self.M, "gauge": gx, "epsilons": {}})
        inputs, eps = self.problem_3_2(x, gx)
        if 1 not in eps:
            raise InfeasibleProblem(f"Problem 3.2 is infeasible for i = 1 at Psi_S(x) = {gx:.4g}"
                                    " (Lemma 3.4 fails: S is not contractive here)")
        e1 = eps[1]
        admissible = [i for i, e in eps.items()
                      if e <= self.beta2 * e1 ** i + 1e-9 and e <= self.gamma2 + 1e-12]
        i_k = max(admissible) if admissible else 1
        u = inputs[i_k]
        self._last_u = u
        cert = {"pattern": i_k, "gauge": gx, "epsilons": {str(i): e for i, e in eps.items()},
                "infeasible": [lp.i for lp in self.lps if lp.i not in eps]}
        if not admissible:
            cert["no_admissible_interval"] = True
        return hold_packet(t, u, i_k * self.delta, certificate=cert)

    def problem_3_2(self, x: Array, gx: float | None = None
                    ) -> tuple[dict[int, Array], dict[int, float]]:
        """Problem 3.2 for i = 1..M at x: ({i: u_i*}, {i: eps_i*}) over the feasible i."""
        gx = float(self.S.gauge(x)) if gx is None else gx
        eps: dict[int, float] = {}
        inputs: dict[int, Array] = {}
        xt, scale = x / gx, 1.0 / gx
        bounds = self._input_intervals(xt, scale) if self._single_input else None
        all_rows = -(self._S_offsets @ xt) if self._single_input else None
        F = self.S.n_facets
        for k, lp in enumerate(self.lps):
            ub = rb = None
            if bounds is not None:
                ub = (bounds[0][k:k + 1], bounds[1][k:k + 1])
                if ub[0][0] > ub[1][0]:
                    continue                        # (3.37)-(3.38) infeasible for this i
                rb = all_rows[k * F:(k + 1) * F]  # type: ignore[index]
            with self.solves.timed():
                sol = lp.solve(xt, scale, self.lam_eff, ub, rb)
            if sol is not None:
                inputs[lp.i], eps[lp.i] = gx * sol[0], sol[1]
        return inputs, eps

    def _input_intervals(self, xt: Array, scale: float) -> tuple[Array, Array]:
        """For a single input: the interval of u~ allowed by (3.37)-(3.38) for every interval
        i delta, i.e. the intersection over the steps j <= i of the X rows and of U."""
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
        u_hi = min(np.min(hi[~rows], initial=np.inf), _BIG)
        u_lo = max(np.max(lo[~rows], initial=-np.inf), -_BIG)
        return (np.maximum(np.maximum.accumulate(step_lo), u_lo),
                np.minimum(np.minimum.accumulate(step_hi), u_hi))

    def infeasible_start_hint(self) -> tuple[str, str]:
        return "[simulation] x0", ("start inside S (Assumption 3.2), or enlarge X or lambda; "
                                   "`apmpc contractive-set` exports S")

    def settings(self) -> dict[str, Any]:
        return {"name": self.name, "delta": self.delta, "M": self.M, "lambda": self.lam,
                "lambda_bar": self.cset.lam_bar, "lambda_used": self.lam_eff,
                "beta2": self.beta2, "gamma2": self.gamma2,
                "gamma2_below_lambda": self.gamma2_below_lambda,
                "contractive_set": {"facets": int(self.S.n_facets),
                                    "iterations": self.cset.iterations,
                                    "converged": self.cset.converged,
                                    "seconds": self.cset.seconds,
                                    "from_cache": self.cset.from_cache},
                "solver": "DAQP (LP, proximal point)", "constraints": self.constraints.as_dict()}

    def constants(self) -> dict[str, Any]:
        return {"S": {"H": self.S.H.tolist(), "h": self.S.h.tolist()},
                "lambda_bar": self.cset.lam_bar}
