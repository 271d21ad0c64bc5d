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

**The floor** (issue 29, ``--floor``): the decisions of one closed loop (Example 3.2, M = 30,
bisection; and periodic MPC, pattern 1 every delta) are replayed through ``decide`` (after
``reset``, so each replay makes the same decisions), alternating, repetition by repetition,
with the bare DAQP calls of the same QPs: for every decision, ``Model.update(f, bupper,
blower)`` and ``Model.solve()`` of each pattern it solved, on DAQP models of their own set up
with the same scaled H and A (and the adapter's settings), with the data formed outside the
timer.  That is the floor: what the decision costs beyond it is apmpc's.  Wall time and the
thread's CPU time per decision are both reported (this 2-core machine is shared: the CPU time
is what the decision itself used).  ``--baseline SRC`` runs the same measurement on another
source tree (e.g. a pristine copy of an older commit) in a subprocess, alternating with this
one, and records both.  Target: Algorithm 3.1 <= 0.1 ms median.

Run: ``python benchmarks/alg31.py [--quick] [--floor [--baseline SRC]]``; results in
benchmarks/results/alg31.json (``--floor`` updates only its ``floor`` section).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import daqp
import numpy as np
from _stats import machine, ms, summary, write_results

from apmpc import Constraints, PeriodicLinearMPC, cart_pendulum, simulate
from apmpc.numerics.terminal import discrete_terminal
from apmpc.strategies.multiple_discretizations import MultipleDiscretizations

THESIS_TABLE_3_5 = {10: 1.70, 30: 5.42, 50: 9.55, 70: 13.0, 90: 16.3}   # seconds


class CvxpyPattern:
    """Problem 3.1 for one pattern, written plainly in CVXPY (sparse form)."""

    def __init__(self, strategy: MultipleDiscretizations, pattern: int):
        import cvxpy as cp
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
        import cvxpy as cp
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


def example_3_2(cls: type, **kw) -> tuple:
    plant = cart_pendulum(l=2.0)
    Q, R = np.eye(4), np.array([[0.1]])
    cons = Constraints(4, 1, u_min=-10, u_max=10)
    term = discrete_terminal(plant, Q, R, 0.1, cons, epsilon=0.01)
    return plant, cls(plant, Q, R, horizon=10.0, delta=0.1, constraints=cons, terminal=term,
                      **kw)


class Floor:
    """The bare DAQP calls of the QPs a strategy's decisions solved (module docstring)."""

    def __init__(self, problem, patterns: list[int]):
        self.models: dict[int, daqp.Model] = {}
        self.qps = {i: problem.qp(i) for i in patterns}
        for i, qp in self.qps.items():
            model = daqp.Model()
            nv = qp._H_scaled.shape[0]
            model.setup(qp._H_scaled, np.zeros(nv), qp._A_scaled, qp._r * qp.hi, qp._r * qp.lo,
                        np.zeros(qp.hi.size, dtype=np.int32))
            model.settings = {"primal_tol": 1e-9, "iter_limit": 5000}
            self.models[i] = model

    def data(self, i: int, x0: np.ndarray) -> tuple:
        """(model, f, bupper, blower) of pattern i at x0, as the decision passes them."""
        qp = self.qps[i]
        shift = qp.D_con @ x0
        return (self.models[i], qp._d * (qp.F @ x0 + qp.f0), qp._r * (qp.hi - shift),
                qp._r * (qp.lo - shift))


def thread_time() -> float:
    return time.clock_gettime(time.CLOCK_THREAD_CPUTIME_ID)


def floor_case(name: str, repeats: int) -> dict:
    """Replay one closed loop's decisions through ``decide`` and through the bare DAQP calls
    of the same QPs, alternating by repetition."""
    if name == "alg31":
        plant, strategy = example_3_2(MultipleDiscretizations, M=30, selection="bisection")
    else:
        plant, strategy = example_3_2(PeriodicLinearMPC)
    res = simulate(plant, strategy, [1.0, 0.0, 0.0, 0.0], 30.0)
    loop_times = [d["decision_time"] for d in res.decisions]
    seq = [(d["t"], np.array(d["x"], float)) for d in res.decisions]
    # the patterns each decision solved (x_start = x: no delay), from its certificate
    solved = []
    extra_solves = 0
    for d in res.decisions:
        cert = d["certificate"]
        pats = sorted({int(i) for i in cert.get("costs", {"1": 0})}
                      | {int(i) for i in cert.get("cost_lower_bounds", {})}
                      | set(cert.get("infeasible", [])))
        solved.append(pats)
        extra_solves += d["ocp_solves"] - len(pats)
    floor = Floor(strategy.problem, sorted({i for p in solved for i in p}))
    calls = [[floor.data(i, x) for i in pats] for (_, x), pats in zip(seq, solved, strict=True)]
    wall, cpu, fwall, fcpu = [], [], [], []
    for rep in range(repeats + 2):
        strategy.reset()
        w, c = [], []
        for t, x in seq:
            c0, t0 = thread_time(), time.perf_counter()
            strategy.decide(t, x)
            w.append(time.perf_counter() - t0)
            c.append(thread_time() - c0)
            strategy.solves.drain()
        fw, fc = [], []
        for batch in calls:
            c0, t0 = thread_time(), time.perf_counter()
            for model, f, bu, bl in batch:
                model.update(f=f, bupper=bu, blower=bl)
                model.solve()
            fw.append(time.perf_counter() - t0)
            fc.append(thread_time() - c0)
        if rep >= 2:                       # two warm-up repetitions
            wall += w
            cpu += c
            fwall += fw
            fcpu += fc
    out = {"decisions_per_run": len(seq), "repeats": repeats,
           "qps_per_decision": float(np.mean([len(p) for p in solved])),
           "solves_beyond_one_per_pattern": extra_solves,
           "decide_wall": summary(wall), "decide_cpu": summary(cpu),
           "daqp_floor_wall": summary(fwall), "daqp_floor_cpu": summary(fcpu),
           "closed_loop_decision_time": summary(loop_times)}
    out["above_floor_median_wall"] = out["decide_wall"]["median"] - \
        out["daqp_floor_wall"]["median"]
    return out


def floor(repeats: int) -> dict:
    return {name: floor_case(name, repeats) for name in ("alg31", "periodic")}


def print_floor(label: str, result: dict) -> None:
    for name, r in result.items():
        print(f"{label:9s} {name:8s} decide {ms(r['decide_wall'])}")
        print(f"{'':9s} {'':8s} cpu    {ms(r['decide_cpu'])}")
        print(f"{'':9s} {'':8s} floor  {ms(r['daqp_floor_wall'])} "
              f"({r['qps_per_decision']:.2f} QPs per decision)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="M = 30 and 90 only, one repeat")
    ap.add_argument("--floor", action="store_true",
                    help="only the floor measurement (updates the 'floor' section)")
    ap.add_argument("--baseline", type=Path,
                    help="with --floor: also measure the source tree SRC (alternating)")
    ap.add_argument("--floor-json", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    repeats = 10 if args.quick else 40
    if args.floor_json:                    # a baseline's subprocess: figures on stdout
        print(json.dumps(floor(repeats)))
        return
    if args.floor:
        path = Path(__file__).parent / "results" / "alg31.json"
        out = json.loads(path.read_text()) if path.exists() else {}
        runs: dict[str, list[dict]] = {"this tree": [], "baseline": []}
        for _ in range(2 if args.baseline else 1):
            runs["this tree"].append(floor(repeats))
            print_floor("this tree", runs["this tree"][-1])
            if args.baseline:
                env = {**os.environ, "PYTHONPATH": str(args.baseline)}
                proc = subprocess.run([sys.executable, __file__, "--floor-json"]
                                      + (["--quick"] if args.quick else []),
                                      capture_output=True, text=True, env=env, check=True)
                runs["baseline"].append(json.loads(proc.stdout))
                print_floor("baseline", runs["baseline"][-1])
        out["floor"] = {"machine": machine(), "load_average": os.getloadavg(),
                        "this_tree": runs["this tree"],
                        "baseline": runs["baseline"] or None,
                        "baseline_source": None if args.baseline is None else
                        str(args.baseline),
                        "target_alg31_median_le_0.1ms": all(
                            r["alg31"]["decide_wall"]["median"] <= 1e-4
                            for r in runs["this tree"])}
        write_results("alg31", out)
        return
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
