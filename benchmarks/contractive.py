"""Contractive sets and Algorithm 3.2 (Section 3.2).

* Time and facet count of the lambda-contractive sets of Example 3.3 (lambda = 1.0, 0.9, 0.8;
  target <= 2 s each) and of Example 3.4 (four states, lambda = 0.98; target <= 60 s): the
  thesis's outside-in iteration (3.31) with a 60 s budget, and the inside-out iteration from a
  lambda-contractive seed that the reproduction uses.  The cache is bypassed.
* Decision time of Algorithm 3.2 on Example 3.4 for M = 10, 30, 50, 70, 90 (target <= 2 ms
  median at M = 90; the thesis reports 1.49 s), with Algorithm 3.1 (selection "scan", as the
  thesis solves every pattern, and "bisection") on the same plant in the same process.

Run: ``python benchmarks/contractive.py [--quick]``; results in results/contractive.json.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
from _stats import machine, ms, summary, write_results

from apmpc import cart_pendulum, scenario_from_dict, spring_mass_damper
from apmpc.errors import InputError
from apmpc.numerics.discretization import zoh
from apmpc.scenario.thesis_examples import X_3_4, example
from apmpc.sets import Polytope
from apmpc.sets.contractive import lambda_contractive_set


def sets_3_3() -> list[dict]:
    plant = spring_mass_damper()
    A, B = zoh(plant.A, plant.B, 0.2)
    X = Polytope.from_bounds([-4.0, -4.0], [4.0, 4.0])
    U = Polytope.from_bounds([-2.0], [2.0])
    out = []
    for lam in (1.0, 0.9, 0.8):
        t0 = time.perf_counter()
        cs = lambda_contractive_set(A, B, X, U, lam, delta=0.2, cache=False)
        out.append({"lambda": lam, "seconds": time.perf_counter() - t0,
                    "facets": int(cs.S.n_facets), "lambda_bar": cs.lam_bar,
                    "iterations": cs.iterations, "converged": cs.converged})
    return out


def sets_3_4(budget_s: float) -> list[dict]:
    plant = cart_pendulum(l=3.0)
    A, B = zoh(plant.A, plant.B, 0.1)
    X = Polytope.from_bounds([-v for v in X_3_4], X_3_4)
    U = Polytope.from_bounds([-10.0], [10.0])
    out = []
    t0 = time.perf_counter()
    trace: list[tuple[int, int, float]] = []

    def stop_after_budget(j: int, facets: int) -> None:
        trace.append((j, facets, time.perf_counter() - t0))
        if time.perf_counter() - t0 > budget_s:
            raise TimeoutError
    try:
        cs = lambda_contractive_set(A, B, X, U, 0.98, delta=0.1, cache=False,
                                    progress=stop_after_budget)
        out.append({"method": "outside-in (3.31)", "seconds": time.perf_counter() - t0,
                    "facets": int(cs.S.n_facets), "lambda_bar": cs.lam_bar,
                    "iterations": cs.iterations})
    except TimeoutError:
        j, facets, sec = trace[-1]
        out.append({"method": "outside-in (3.31)", "seconds": sec, "facets": facets,
                    "lambda_bar": None, "iterations": j,
                    "note": f"stopped by the {budget_s:g} s budget before lambda_bar < 1"})
    except InputError as exc:                 # the facet budget ran out first
        j, facets, sec = trace[-1]
        out.append({"method": "outside-in (3.31)", "seconds": time.perf_counter() - t0,
                    "facets": facets, "lambda_bar": None, "iterations": j,
                    "note": f"refused: {exc.message}"})
    for steps in (0, 2):
        t0 = time.perf_counter()
        cs = lambda_contractive_set(A, B, X, U, 0.98, delta=0.1, cache=False,
                                    method="inside-out", max_iterations=steps)
        out.append({"method": f"inside-out, seed + {steps} steps",
                    "seconds": time.perf_counter() - t0, "facets": int(cs.S.n_facets),
                    "lambda_bar": cs.lam_bar, "iterations": cs.iterations,
                    "gauge_x0": float(cs.S.gauge(np.array([1.0, 0, 0, 0])))})
    return out


def decisions(Ms: list[int]) -> list[dict]:
    rows = []
    for M in Ms:
        row: dict = {"M": M}
        sc = scenario_from_dict(example("example-3.4", {"controller.M": M}))
        res = sc.run()
        row["alg32"] = summary([d["decision_time"] for d in res.decisions])
        row["alg32_lp_rows_max"] = max(lp.n_rows for lp in sc.strategy.lps)
        for sel in ("scan", "bisection"):
            t = example("example-3.4", {
                "controller.strategy": "multiple-discretizations", "controller.horizon": 10.0,
                "controller.M": M, "controller.beta": 1.0, "controller.gamma": 0.5,
                "controller.selection": sel, "controller.lambda": None,
                "controller.beta2": None, "controller.gamma2": None,
                "controller.set_method": None, "controller.max_iterations": None,
                "terminal.epsilon": 0.01})
            r = scenario_from_dict(t).run()
            row[f"alg31_{sel}"] = summary([d["decision_time"] for d in r.decisions])
        row["ratio_alg31scan_over_alg32"] = row["alg31_scan"]["median"] / row["alg32"]["median"]
        rows.append(row)
        print(f"M = {M:3d}: Alg 3.2 {ms(row['alg32'])}")
        print(f"         Alg 3.1 scan {ms(row['alg31_scan'])}; bisection "
              f"{1e3 * row['alg31_bisection']['median']:.3g} ms; ratio scan / 3.2 "
              f"{row['ratio_alg31scan_over_alg32']:.2f}")
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="M = 10, 90; a 10 s outside-in budget")
    args = ap.parse_args()
    out: dict = {"machine": machine()}
    out["example_3_3_sets"] = sets_3_3()
    for s in out["example_3_3_sets"]:
        print(f"Example 3.3, lambda = {s['lambda']}: {s['seconds']:.3f} s, {s['facets']} facets,"
              f" lambda_bar {s['lambda_bar']:.4f}, {s['iterations']} iterations")
    out["example_3_4_sets"] = sets_3_4(10.0 if args.quick else 60.0)
    for s in out["example_3_4_sets"]:
        print(f"Example 3.4, {s['method']}: {s['seconds']:.2f} s, {s['facets']} facets, "
              f"lambda_bar {s['lambda_bar']}, {s['iterations']} iterations "
              f"{s.get('note', '')}")
    Ms = [10, 90] if args.quick else [10, 30, 50, 70, 90]
    out["decisions_example_3_4"] = decisions(Ms)
    m90 = next(r for r in out["decisions_example_3_4"] if r["M"] == 90)
    out["targets"] = {
        "example_3_3_each_le_2s": all(s["seconds"] <= 2 for s in out["example_3_3_sets"]),
        "example_3_4_le_60s (inside-out)": all(
            s["seconds"] <= 60 for s in out["example_3_4_sets"] if "inside" in s["method"]),
        "alg32_M90_median_le_2ms": m90["alg32"]["median"] <= 2e-3}
    print("targets:", out["targets"])
    write_results("contractive", out)


if __name__ == "__main__":
    main()
