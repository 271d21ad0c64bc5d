"""Decision times of the periodic MPC baselines over a closed-loop run.

* **Linear** (Example 3.2, cart-pendulum l = 2, N_p = 100, delta = 0.1, |u| <= 10): the wall
  time of ``PeriodicLinearMPC.decide`` at every t_k of a 30 s run (301 decisions), i.e. the
  update of the parametric QP (built once), the warm-started DAQP solve, the terminal check and
  the packet.  Baseline in the same process: the same QP solved from scratch every time
  (``daqp.solve``, no reuse, no warm start).  Target (foundation issue): median <= 1 ms.
* **Nonlinear** (Example 4.2, unicycle, T_p = 6, 60 shooting intervals, piecewise-linear input
  with ||du/dt|| <= 1.5, IPOPT): the OCP solve time at every t_k of a 10 s periodic run with
  delta = 0.1, warm-started from the shifted previous solution.  Baseline in the same process:
  the same OCPs solved cold (initial guess x(t) = x0, u = 0).

Run:  ``python benchmarks/periodic.py [--quick]``; results go to benchmarks/results/periodic.json.
"""

from __future__ import annotations

import argparse
import time

import daqp
import numpy as np
from _stats import machine, ms, summary, write_results

from apmpc import (
    Constraints,
    PeriodicLinearMPC,
    PeriodicNonlinearMPC,
    cart_pendulum,
    simulate,
    unicycle,
)
from apmpc.numerics.terminal import TerminalIngredients, discrete_terminal


def linear(repeats: int) -> dict:
    plant = cart_pendulum(l=2.0)
    Q, R = np.eye(4), np.array([[0.1]])
    cons = Constraints(4, 1, u_min=-10, u_max=10)
    term = discrete_terminal(plant, Q, R, 0.1, cons, epsilon=0.01)
    mpc = PeriodicLinearMPC(plant, Q, R, horizon=10.0, delta=0.1, constraints=cons,
                            terminal=term)
    decide: list[float] = []
    solve: list[float] = []
    for _ in range(repeats):
        res = simulate(plant, mpc, [1.0, 0.0, 0.0, 0.0], 30.0)
        decide += [d["decision_time"] for d in res.decisions]
        solve += [d["solve_time"] for d in res.decisions]
    states = np.array([d["x"] for d in res.decisions])
    qp = mpc.problem.qp(1)
    cold: list[float] = []
    for _ in range(repeats):
        for x in states:
            f = qp.F @ x
            shift = qp.D_con @ x
            t0 = time.perf_counter()
            daqp.solve(qp.H, f, qp.A_con, qp.hi - shift, qp.lo - shift)
            cold.append(time.perf_counter() - t0)
    d, c = summary(decide), summary(cold)
    return {"decision": d, "qp_solve": summary(solve), "baseline_cold_daqp": c,
            "ratio_baseline_over_decision": c["median"] / d["median"],
            "target_median_s": 1e-3, "meets_target": d["median"] <= 1e-3,
            "transmissions": res.metrics["transmissions"]}


def nonlinear(duration: float) -> dict:
    plant = unicycle()
    cons = Constraints(3, 2, u_min=[-2, -1], u_max=[2, 1], du_max=1.5)
    term = TerminalIngredients(P=np.eye(3), K=None, level=0.8, level_f=0.4)
    mpc = PeriodicNonlinearMPC(plant, np.eye(3), np.eye(2), horizon=6.0, delta=0.1,
                               constraints=cons, terminal=term, intervals=60)
    res = simulate(plant, mpc, [-10.0, -5.0, np.pi / 2], duration)
    warm = [d["solve_time"] for d in res.decisions]
    iters = [d["certificate"]["iterations"] for d in res.decisions]
    cold, cold_iters = [], []
    for d in res.decisions:
        mpc.ocp.reset()
        t0 = time.perf_counter()
        sol = mpc.ocp.solve(np.asarray(d["x"]))
        cold.append(time.perf_counter() - t0)
        cold_iters.append(sol.iterations)
    w, c = summary(warm), summary(cold)
    return {"decision_warm": w, "iterations_warm_median": float(np.median(iters)),
            "baseline_cold": c, "iterations_cold_median": float(np.median(cold_iters)),
            "ratio_cold_over_warm": c["median"] / w["median"],
            "nlp_variables": mpc.ocp.num_variables}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="one linear run, a 3 s nonlinear run")
    args = ap.parse_args()
    out = {"machine": machine()}
    out["linear_example_3_2"] = lin = linear(1 if args.quick else 5)
    print("Periodic linear MPC, Example 3.2 (N_p = 100):")
    print("  decision (decide):     ", ms(lin["decision"]))
    print("  cold daqp.solve (base):", ms(lin["baseline_cold_daqp"]))
    print(f"  ratio cold / decision: {lin['ratio_baseline_over_decision']:.2f}; target median "
          f"<= 1 ms: {'met' if lin['meets_target'] else 'NOT met'}")
    out["nonlinear_example_4_2"] = nl = nonlinear(3.0 if args.quick else 10.0)
    print(f"Periodic nonlinear MPC, Example 4.2 (T_p = 6, {nl['nlp_variables']} NLP variables):")
    print("  warm-started solve:    ", ms(nl["decision_warm"]),
          f"; IPOPT iterations median {nl['iterations_warm_median']:g}")
    print("  cold solve (baseline): ", ms(nl["baseline_cold"]),
          f"; IPOPT iterations median {nl['iterations_cold_median']:g}")
    print(f"  ratio cold / warm: {nl['ratio_cold_over_warm']:.2f}")
    write_results("periodic", out)


if __name__ == "__main__":
    main()
