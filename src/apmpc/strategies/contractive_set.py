"""Algorithm 3.2: self-triggered MPC via a lambda-contractive set (Section 3.2).

With S a (verified) lambda-contractive polytope of X and Psi_S its gauge, the controller solves,
for every candidate interval i delta, i = 1..M, the one-step LP of Problem 3.2

    min_{u, eps} eps   s.t.  A_{i delta} x + B_{i delta} u in eps Psi_S(x) S          (3.36)
                             A_{j delta} x + B_{j delta} u in X,  j = 1..i             (3.37)
                             u in U,  eps in [0, lambda]                               (3.38)

and picks i_k = max {i in I(x) : eps_i <= beta2 (eps_1)^i  (3.43),  eps_i <= gamma2  (3.44)}.

**The LP.**  :class:`apmpc.ocp.one_step_lp.OneStepLP` is Problem 3.2 for one interval, in
normalised variables x~ = x / Psi_S(x), u~ = u / Psi_S(x); each of the M LPs is set up once (in
the chosen solver, DAQP's proximal-point LP mode by default) and updated per decision.  For a
single input, (3.37)-(3.38) are intervals of u~ computed for all intervals at once
(:class:`apmpc.ocp.one_step_lp.InputIntervals`) and the LPs keep only the rows of S.

**(3.44).**  As printed, (3.44) reads eps_i <= gamma2 Psi_S(x), which compares a relative
contraction with the absolute gauge; near the origin no pattern would satisfy it, contradicting
Theorem 3.2 (i).  The proof of Theorem 3.2 uses Psi_S(x_{k+1}) <= eps_i Psi_S(x_k) <= gamma2
Psi_S(x_k), i.e. eps_i <= gamma2, which is the reading implemented (with lambda <= gamma2 it is
implied by (3.38)).  Theorem 3.2 (ii): Psi_S decreases by gamma2 at every transmission.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from .._validation import Array, in_interval, positive_int, positive_scalar, symmetric_psd
from ..errors import InfeasibleProblem, InputError, SolverFailure
from ..loop.protocol import ControlPacket, hold_packet
from ..loop.strategy import Strategy
from ..models import LinearModel
from ..models.constraints import Constraints
from ..numerics.discretization import zoh
from ..numerics.solvers import DEFAULT_SOLVER, solver_class
from ..ocp.one_step_lp import InputIntervals, OneStepLP
from ..sets import Polytope
from ..sets.contractive import ContractiveSet, lambda_contractive_set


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
    progress : callable, optional
        Called as ``progress(iteration, facets)`` during the set iteration.
    solver : str
        The LP solver of Problem 3.2 (default "daqp"; see :mod:`apmpc.numerics.solvers`).
    solver_options : mapping, optional
        Its own settings.

    Raises
    ------
    InputError
        For a bad parameter; ``key`` names it.
    """

    name = "contractive-set"

    def __init__(self, model: LinearModel, Q: ArrayLike, R: ArrayLike, *, delta: float,
                 M: int, lam: float, beta2: float = 1.0, gamma2: float = 0.9,
                 constraints: Constraints, contractive: ContractiveSet | None = None,
                 max_iterations: int = 200, max_facets: int = 4000,
                 set_method: str = "outside-in", progress: Any = None,
                 solver: str = DEFAULT_SOLVER, solver_options: Mapping[str, Any] | None = None):
        super().__init__()
        if not isinstance(model, LinearModel):
            raise InputError("the contractive-set strategy needs a linear plant", key="model")
        self.model = model
        self.Q = symmetric_psd(Q, "Q", model.n, definite=False)
        self.R = symmetric_psd(R, "R", model.m, definite=True)
        self.delta = positive_scalar(delta, "delta")
        self.base_interval = self.delta
        self.M = positive_int(M, "M")
        self.lam = in_interval(lam, "lam", 0.0, 1.0, closed="[)")
        self.beta2 = positive_scalar(beta2, "beta2")
        if self.beta2 < 1.0:
            raise InputError(f"must be >= 1, got {self.beta2:g}", key="beta2")
        solver_class(solver)
        self.constraints = constraints = self.own_constraints(model, constraints)
        Hx, hx = constraints.state_polytope()
        Hu, hu = constraints.input_polytope()
        if hx.size == 0:
            raise InputError("the contractive-set strategy needs a compact state constraint "
                             "set X (bounds or an H-polytope)", key="constraints")
        if constraints.soft_rows:
            raise InputError(f"names {list(constraints.soft_rows)}, but Algorithm 3.2 keeps "
                             "the state in its lambda-contractive set S, a subset of X, so its "
                             "state constraints stay hard (soft rows need the optimal control "
                             "problem of periodic MPC or Algorithm 3.1)", key="soft")
        self.X = Polytope(Hx, hx)
        self.U = Polytope(Hu, hu)
        A, B = zoh(model.A, model.B, self.delta)
        self.cset = contractive or lambda_contractive_set(
            A, B, self.X, self.U, self.lam, delta=self.delta, max_iterations=max_iterations,
            max_facets=max_facets, method=set_method, progress=progress)
        self.S = self.cset.S
        self.lam_eff = self.lam if self.cset.converged else self.cset.lam_bar
        self.gamma2 = in_interval(gamma2, "gamma2", 0.0, 1.0, closed="[)")
        # Theorem 3.2 asks lambda <= gamma2 < 1; with gamma2 < lambda (as printed in Example
        # 3.4) (3.44) can exclude every interval, and pattern 1 is then used: it still gives
        # Psi_S(x_{k+1}) <= lambda Psi_S(x_k) by (3.38).
        self.gamma2_below_lambda = self.gamma2 < self.lam_eff - 1e-12
        steps = [zoh(model.A, model.B, j * self.delta) for j in range(1, self.M + 1)]
        self._single_input = model.m == 1
        self.lps: list[OneStepLP] = []
        for i in range(1, self.M + 1):
            try:
                self.lps.append(OneStepLP(i, self.S, self.X, self.U, steps,
                                          rows_x=not self._single_input, solver=solver,
                                          solver_options=solver_options))
            except SolverFailure as exc:
                raise InputError(f"the LP of Problem 3.2 (i = {i}) could not be set up: {exc}",
                                 key="M") from None
        if self._single_input:
            self._intervals = InputIntervals(self.X, self.U, steps)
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
            return hold_packet(t, self.plant_input(np.zeros(self.model.m)), self.M * self.delta,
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
        cert = {"pattern": i_k, "gauge": gx, "epsilons": {str(i): e for i, e in eps.items()},
                "infeasible": [lp.i for lp in self.lps if lp.i not in eps]}
        if not admissible:
            cert["no_admissible_interval"] = True
        return hold_packet(t, self.plant_input(u), i_k * self.delta, certificate=cert)

    def problem_3_2(self, x: Array, gx: float | None = None
                    ) -> tuple[dict[int, Array], dict[int, float]]:
        """Problem 3.2 for i = 1..M at x: ({i: u_i*}, {i: eps_i*}) over the feasible i."""
        gx = float(self.S.gauge(x)) if gx is None else gx
        eps: dict[int, float] = {}
        inputs: dict[int, Array] = {}
        xt, scale = x / gx, 1.0 / gx
        bounds = self._intervals(xt, scale) if self._single_input else None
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
                "solver": self.lps[0].solver_description,
                "constraints": self.constraints.as_dict()}

    def constants(self) -> dict[str, Any]:
        return {"S": {"H": self.S.H.tolist(), "h": self.S.h.tolist()},
                "lambda_bar": self.cset.lam_bar}
