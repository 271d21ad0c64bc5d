"""Decision time of Algorithm 3.1 on Example 3.2 (n = 4, N_p = 100) for M = 10, 30, 50, 70, 90.

For every M the closed loop of Example 3.2 (30 s) is run with

* apmpc's Algorithm 3.1 (one condensed, scaled, pre-stabilised DAQP QP per pattern, built once,
  warm-started), with ``selection = "bisection"`` and ``"scan"``, and
* the same decision written plainly in CVXPY with Clarabel (what a user would otherwise write):
  one ``cp.Problem`` per pattern in sparse form (states and inputs as variables), x(t_k) a
  ``cp.Parameter``, the terminal constraint as a quadratic constraint, solved with
  CLARABEL; the pattern selection is apmpc's, so both choose from the same costs.

Both run in the same process on the same states; the ratio of medians is reported, with the
thesis's Table 3.5 (MATLAB, 2.4 GHz laptop; Example 3.4, l = 3) alongside.  Targets: median
<= 1 ms at M = 30 with bisection, <= 5 ms at M = 90 with scan, CVXPY / apmpc >= 50.

Run: ``python benchmarks/alg31.py [--quick]``; results in benchmarks/results/alg31.json.
"""

from __future__ import annotations

import argparse
import time
from types import SimpleNamespace

import cvxpy as cp
import numpy as np
from _stats import machine, ms, summary, write_results

from apmpc import Constraints, cart_pendulum, simulate
from apmpc.numerics.terminal import discrete_terminal
from apmpc.strategies.multiple_discretizations import MultipleDiscretizations

THESIS_TABLE_3_5 = {10: 1.70, 30: 5.42, 50: 9.55, 70: 13.0, 90: 16.3}   # seconds


class CvxpyPattern:
    """Problem 3.1 for one pattern, written plainly in CVXPY (sparse form)."""

    def __init__(self, strategy: MultipleDiscretizations, pattern: int):
        sd, term, cons = strategy.sampled, strategy.terminal, strategy.constraints
        n, m = strategy.model.n, strategy.model.m
        N = strategy.N_p - pattern + 1
        taus = [pattern * strategy.delta] + [strategy.delta] * (N - 1)
        self.x0 = cp.Parameter(n)
        X, U = cp.Variable((N + 1, n)), cp.Variable((N, m))
        constraints = [X[0] == self.x0]
        cost = 0
        for j, tau in enumerate(taus):
            A, B, G = sd(tau)
            constraints += [X[j + 1] == A @ X[j] + B @ U[j],
                            U[j] <= cons.u_max, U[j] >= cons.u_min]
            cost = cost + cp.quad_form(cp.hstack([X[j], U[j]]), cp.psd_wrap(G))
        Lp = np.linalg.cholesky(term.P)
        cost = cost + cp.sum_squares(Lp.T @ X[N])
        constraints.append(cp.sum_squares(Lp.T @ X[N]) <= term.level)
        self.problem = cp.Problem(cp.Minimize(cost), constraints)
        self.U = U

    def solve(self, x0: np.ndarray, cost_cap: float = np.inf) -> SimpleNamespace | None:
        """Solve plainly (the cap is apmpc's shortcut; a plain formulation solves fully)."""
        self.x0.value = np.asarray(x0, float)
        self.problem.solve(solver=cp.CLARABEL)
        if self.problem.status not in ("optimal", "optimal_inaccurate"):
            from apmpc.errors import InfeasibleProblem
            raise InfeasibleProblem(self.problem.status)
        return SimpleNamespace(cost=float(self.problem.value), u0=self.U.value[0].copy(),
                               terminal_active=False, exact=True)


class CvxpyAlgorithm31(MultipleDiscretizations):
    """Algorithm 3.1 with every pattern's OCP solved by CVXPY + Clarabel."""

    def _qp(self, i: int) -> CvxpyPattern:
        cache = self.__dict__.setdefault("_cvx", {})
        if i not in cache:
            cache[i] = CvxpyPattern(self, i)
        return cache[i]


def run(cls: type, M: int, selection: str) -> tuple[list[float], list[int]]:
    plant = cart_pendulum(l=2.0)
    Q, R = np.eye(4), np.array([[0.1]])
    cons = Constraints(4, 1, u_min=-10, u_max=10)
    term = discrete_terminal(plant, Q, R, 0.1, cons, epsilon=0.01)
    strategy = cls(plant, Q, R, horizon=10.0, delta=0.1, M=M, constraints=cons, terminal=term,
                   selection=selection)
    res = simulate(plant, strategy, [1.0, 0.0, 0.0, 0.0], 30.0)
    return ([d["decision_time"] for d in res.decisions],
            [d["certificate"]["pattern"] for d in res.decisions])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="M = 30 and 90 only, one repeat")
    args = ap.parse_args()
    Ms = [30, 90] if args.quick else [10, 30, 50, 70, 90]
    repeats = 1 if args.quick else 3
    out: dict = {"machine": machine(), "thesis_table_3_5_s": THESIS_TABLE_3_5, "rows": []}
    print(f"{'M':>3} {'selection':>9} | apmpc decision | CVXPY+Clarabel | ratio | same i_k | "
          "thesis (s)")
    for M in Ms:
        for selection in ("bisection", "scan"):
            ours: list[float] = []
            for _ in range(repeats):
                t, pats = run(MultipleDiscretizations, M, selection)
                ours += t
            t0 = time.perf_counter()
            cvx_t, cvx_pats = run(CvxpyAlgorithm31, M, selection)
            a, b = summary(ours), summary(cvx_t)
            row = {"M": M, "selection": selection, "apmpc": a, "cvxpy_clarabel": b,
                   "ratio_median": b["median"] / a["median"], "same_patterns": pats == cvx_pats,
                   "cvxpy_wall_s": time.perf_counter() - t0}
            out["rows"].append(row)
            print(f"{M:>3} {selection:>9} | {1e3 * a['median']:8.3f} ms    | "
                  f"{1e3 * b['median']:10.1f} ms  | {row['ratio_median']:5.0f} | "
                  f"{row['same_patterns']!s:>8} | {THESIS_TABLE_3_5.get(M, '-')}")
            print(f"      apmpc {ms(a)}")
    bis30 = next(r for r in out["rows"] if r["M"] == 30 and r["selection"] == "bisection")
    scan90 = next(r for r in out["rows"] if r["M"] == 90 and r["selection"] == "scan")
    out["targets"] = {
        "bisection_M30_median_le_1ms": bis30["apmpc"]["median"] <= 1e-3,
        "scan_M90_median_le_5ms": scan90["apmpc"]["median"] <= 5e-3,
        "cvxpy_ratio_ge_50": all(r["ratio_median"] >= 50 for r in out["rows"]),
    }
    print("targets:", out["targets"])
    write_results("alg31", out)


if __name__ == "__main__":
    main()
