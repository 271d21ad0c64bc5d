"""Solve times of Example 4.2's OCP (Problem 4.1 on the unicycle) along its closed loop, next
to do-mpc solving the same continuous-time problem from the same states, in one process.

Problem (both tools): unicycle (4.45), Q = I3, R = I2, V_f = x'x, T_p = 6 on 60 intervals of
0.1, |v| <= 2, |omega| <= 1, ||du/dt|| <= K_u = 1.5, x(T_p)'x(T_p) <= 0.4, IPOPT with
tol = 1e-8, max_iter = 500, print_level 0.  The states are those of the periodic closed loop
(``apmpc.PeriodicNonlinearMPC`` + ``apmpc.simulate``, delta = 0.1, 10 s from [-10, -5, pi/2],
``TerminalIngredients(P=I, K=None, level=0.8, level_f=0.4)``).

* **apmpc** -- ``ContinuousOCP`` with its defaults: multiple shooting, piecewise-linear input,
  RK4 with 4 sub-steps, structured derivatives compiled to C (cached), primal-dual warm start
  shifted by delta.  Timed: ``warm_start`` + ``solve`` (wall), and the IPOPT call alone.
* **do-mpc** -- its own orthogonal collocation (Radau, degree 2, one element per interval,
  n_horizon = 60, t_step = 0.1).  do-mpc's inputs are piecewise constant and it has no rate
  constraint, so the input is made a state: the model is x' = f(x, u), u' = w, q' = F(x, u)
  with the new input w = du/dt piecewise constant -- exactly apmpc's piecewise-linear input --
  and the slope bound is ``set_nl_cons(w'w <= K_u^2)`` (exact: w is constant on each interval).
  The bounds on u are state bounds (checked at the collocation points; u is linear on each
  interval, so this equals the node bounds).  The cost is the quadrature state, mterm =
  q(T_p) + x(T_p)'x(T_p) (do-mpc's lterm would be a rectangle rule).  The terminal constraint
  and a free initial input u(t_k) (in Problem 4.1 u(t_k) is a decision variable) are added with
  do-mpc's documented ``prepare_nlp`` / ``nlp_cons`` / ``create_nlp`` route: one extra
  constraint row, and the rows of the initial condition for u relaxed.  Timed: ``make_step``
  (wall; do-mpc warm-starts from its previous solution and multipliers, unshifted), and the
  IPOPT call alone.  A second do-mpc run uses apmpc's
  warm-start IPOPT options from its second solve on, to show how much of the gap is options.

**Algorithm 4.2's decision** (``--alg42``, also part of the full run): ``AdaptiveSamples.decide``
on Example 4.2 (N = 1, sigma = 0.99), the whole decision -- Problem 4.1, L_J, Algorithm 4.1, the
decrease check and the packet -- with the local L_J (the default) and with the global estimate
(the previous default), in one process, on the same sequence of reported states (those of the
default closed loop), repeated; the first decision of each repeat is excluded (cold solve; the
global estimate's 21 extra solves).

The optimal costs of the two discretisations agree to about 1e-5 (reported).  Also reported:
the first solve (construction, code generation and compilation, and the solve from x0), with an
empty and with a filled cache, and (full run) variants of apmpc's options.

What was tried on the way (medians of the warm-started closed loop, this machine; the variants
below are re-measured by this script):

* the original formulation (SX, CasADi AD of the inlined NLP, primal warm start): 22-25 ms,
  14 IPOPT iterations, of which the Lagrangian Hessian took ~7 ms;
* CasADi ``jit`` of that NLP (gcc -O2): 240 s to compile, 15 ms -- the inlined code is too big;
* MX with the interval function mapped (AD through ``map``), compiled: 1 s compile, 16 ms
  (the AD Hessian of the map stays expensive);
* structured interval-wise derivatives, compiled: 8 ms with 14 iterations;
* + primal-dual warm start with warm_start_init_point, mu_init 1e-6, pushes 1e-9: 3.3 ms
  (4 iterations); + mu_strategy adaptive: 2.5 ms (2 iterations);
* IPOPT limited-memory Hessian: 36 ms (18 iterations); Gauss-Newton Hessian (RK4 stage
  residuals): fails from the far initial states (500 iterations) -- the multipliers' curvature
  matters for the unicycle; linear solver SPRAL: 3x slower than MUMPS (MA27/57/86 are not
  shipped); MUMPS without scaling: -0.2 ms (not kept: less robust in general);
* fatrop (stage-wise reformulation with the input as a state, structure_detection "auto"):
  11-19 ms, 9-15 iterations, because CasADi's fatrop interface does not use initial
  multipliers; sqpmethod with qrqp / osqp: 14 / 21 ms median, 11 failures (iteration limit)
  at the start of the loop.

Run:  ``python benchmarks/ocp_unicycle.py [--quick]``; results go to
benchmarks/results/ocp_unicycle.json.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import json
import tempfile
import time
import warnings
from importlib import metadata
from pathlib import Path

import casadi as ca
import numpy as np
from _stats import machine, ms, summary, write_results

from apmpc import Constraints, PeriodicNonlinearMPC, simulate, unicycle
from apmpc.numerics.terminal import TerminalIngredients
from apmpc.ocp.nonlinear import ContinuousOCP
from apmpc.ocp.warm_start import IPOPT_WARM

T_P, N, DELTA, K_U, LEVEL_F = 6.0, 60, 0.1, 1.5, 0.4
X0 = [-10.0, -5.0, np.pi / 2]
IPOPT = {"ipopt.print_level": 0, "ipopt.sb": "yes", "print_time": False, "ipopt.tol": 1e-8,
         "ipopt.max_iter": 500}


def constraints() -> Constraints:
    return Constraints(3, 2, u_min=[-2, -1], u_max=[2, 1], du_max=K_U)


def apmpc_ocp(**options) -> ContinuousOCP:
    return ContinuousOCP(unicycle(), np.eye(3), np.eye(2), np.eye(3), horizon=T_P, intervals=N,
                         constraints=constraints(), terminal_level=LEVEL_F,
                         parametrization="linear", substeps=4, **options)


def closed_loop(duration: float) -> tuple[np.ndarray, dict]:
    """The periodic closed loop of Example 4.2; its states and the decisions' solve times."""
    plant = unicycle()
    term = TerminalIngredients(P=np.eye(3), K=None, level=0.8, level_f=LEVEL_F)
    t0 = time.perf_counter()
    mpc = PeriodicNonlinearMPC(plant, np.eye(3), np.eye(2), horizon=T_P, delta=DELTA,
                               constraints=constraints(), terminal=term, intervals=N)
    build = time.perf_counter() - t0
    res = simulate(plant, mpc, X0, duration)
    states = np.array([d["x"] for d in res.decisions])
    st = [d["solve_time"] for d in res.decisions]
    return states, {"decisions": summary(st[1:]), "first_decision_s": st[0],
                    "construction_s": build, "failures": len(res.failures),
                    "terminal_entry_time": res.metrics.get("terminal_entry_time"),
                    "iterations_median": float(np.median(
                        [d["certificate"]["iterations"] for d in res.decisions])),
                    "jit": mpc.ocp.jit_active, "counters": dict(mpc.ocp.counters)}


def time_apmpc(ocp: ContinuousOCP, states: np.ndarray, repeats: int) -> dict:
    wall, solver, iters, costs, u0 = [], [], [], [], []
    for r in range(repeats):
        ocp.reset()
        prev = None
        for x in states:
            t0 = time.perf_counter()
            if prev is not None:
                ocp.warm_start(prev, DELTA)
            sol = ocp.solve(x)
            dt = time.perf_counter() - t0
            if prev is not None:                 # the first solve is reported separately
                wall.append(dt)
                solver.append(sol.solve_time)
                iters.append(sol.iterations)
            if r == 0:
                costs.append(sol.cost)
                u0.append(sol.input_at(0.0))
            prev = sol
    return {"wall": summary(wall), "solver": summary(solver),
            "iterations_median": float(np.median(iters)), "iterations_max": int(max(iters)),
            "counters": dict(ocp.counters), "costs": np.array(costs), "u0": np.array(u0)}


# ---- do-mpc ----------------------------------------------------------------------------------
def dompc_controller(nlpsol_opts: dict):
    import do_mpc

    model = do_mpc.model.Model("continuous", "SX")
    px, py, th = (model.set_variable("_x", k) for k in ("px", "py", "th"))
    q = model.set_variable("_x", "q")
    v, om = model.set_variable("_x", "v"), model.set_variable("_x", "om")
    dv, dom = model.set_variable("_u", "dv"), model.set_variable("_u", "dom")
    model.set_rhs("px", v * ca.cos(th))
    model.set_rhs("py", v * ca.sin(th))
    model.set_rhs("th", om)
    model.set_rhs("q", px ** 2 + py ** 2 + th ** 2 + v ** 2 + om ** 2)    # F = x'Qx + u'Ru
    model.set_rhs("v", dv)
    model.set_rhs("om", dom)
    model.setup()
    mpc = do_mpc.controller.MPC(model)
    s = mpc.settings
    s.n_horizon, s.t_step = N, DELTA
    s.state_discretization, s.collocation_type = "collocation", "radau"
    s.collocation_deg, s.collocation_ni = 2, 1
    s.store_full_solution, s.store_lagr_multiplier = False, False
    s.nlpsol_opts = dict(nlpsol_opts)
    mpc.set_objective(lterm=ca.DM(0), mterm=q + px ** 2 + py ** 2 + th ** 2)
    mpc.set_rterm(dv=0.0, dom=0.0)
    mpc.bounds["lower", "_x", "v"], mpc.bounds["upper", "_x", "v"] = -2.0, 2.0
    mpc.bounds["lower", "_x", "om"], mpc.bounds["upper", "_x", "om"] = -1.0, 1.0
    mpc.set_nl_cons("slope", dv ** 2 + dom ** 2, ub=K_U ** 2)
    mpc.prepare_nlp()
    xN = mpc.opt_x["_x", -1, 0, -1]
    mpc.nlp_cons.append(xN[0] ** 2 + xN[1] ** 2 + xN[2] ** 2)           # V_f(x(T)) <= eps_f
    mpc.nlp_cons_lb.append(np.array([[-np.inf]]))
    mpc.nlp_cons_ub.append(np.array([[LEVEL_F]]))
    # the first block of do-mpc's constraints is x(0) = x0; u(0) (states 4, 5) is free
    mpc.nlp_cons_lb[0][4:6] = -np.inf
    mpc.nlp_cons_ub[0][4:6] = np.inf
    mpc.create_nlp()
    return mpc


class TimedSolver:
    """do-mpc calls ``self.S(**kwargs)`` and ``self.S.stats()``: this wrapper times the call."""

    def __init__(self, solver: ca.Function):
        self.solver, self.last = solver, 0.0

    def __call__(self, **kwargs):
        t0 = time.perf_counter()
        out = self.solver(**kwargs)
        self.last = time.perf_counter() - t0
        return out

    def stats(self) -> dict:
        return self.solver.stats()


def time_dompc(states: np.ndarray, repeats: int, warm_options: dict | None = None) -> dict:
    t0 = time.perf_counter()
    mpc = dompc_controller(IPOPT)
    setup = time.perf_counter() - t0
    mpc.S = TimedSolver(mpc.S)
    wall, solver, iters, costs, u0 = [], [], [], [], []
    first = None
    fails = 0
    for r in range(repeats):
        if r > 0 or warm_options is not None:      # a fresh start: default options, no duals
            mpc.S = TimedSolver(ca.nlpsol("S", "ipopt", mpc.nlp, IPOPT))
        mpc.flags["initial_run"] = False
        mpc.x0 = np.r_[states[0], 0.0, 0.0, 0.0]
        mpc.set_initial_guess()
        for k, x in enumerate(states):
            t1 = time.perf_counter()
            mpc.make_step(np.r_[x, 0.0, 0.0, 0.0])
            dt = time.perf_counter() - t1
            st = mpc.solver_stats
            fails += not st["success"]
            if k == 0:
                if first is None:
                    first = dt
                if warm_options is not None:
                    mpc.S = TimedSolver(ca.nlpsol("S", "ipopt", mpc.nlp,
                                                  {**IPOPT, **warm_options}))
            else:
                wall.append(dt)
                solver.append(mpc.S.last)
                iters.append(int(st["iter_count"]))
            if r == 0:
                xN = np.asarray(mpc.opt_x_num["_x", -1, 0, -1]).ravel()
                costs.append(xN[3] + xN[:3] @ xN[:3])
                u0.append(np.asarray(mpc.opt_x_num["_x", 0, 0, -1]).ravel()[4:6])
    return {"wall": summary(wall), "solver": summary(solver),
            "iterations_median": float(np.median(iters)), "iterations_max": int(max(iters)),
            "failures": fails, "setup_s": setup, "first_make_step_s": first,
            "nlp_variables": int(mpc.nlp["x"].shape[0]),
            "nlp_constraints": int(mpc.nlp["g"].shape[0]),
            "costs": np.array(costs), "u0": np.array(u0)}


def first_solve() -> dict:
    """Construction (with code generation and compilation) and the first solve from x0."""
    out = {}
    with tempfile.TemporaryDirectory() as cache:
        for label in ("empty_cache", "filled_cache"):
            t0 = time.perf_counter()
            ocp = apmpc_ocp(jit_cache=cache)
            build = time.perf_counter() - t0
            sol = ocp.solve(X0)
            out[label] = {"construction_s": build, "compile_s": ocp.jit_info.get("compile_time"),
                          "first_solve_s": sol.solve_time, "iterations": sol.iterations,
                          "total_s": build + sol.solve_time, "jit": ocp.jit_active}
    t0 = time.perf_counter()
    ocp = apmpc_ocp(jit=False)
    build = time.perf_counter() - t0
    sol = ocp.solve(X0)
    out["no_jit"] = {"construction_s": build, "first_solve_s": sol.solve_time,
                     "iterations": sol.iterations, "total_s": build + sol.solve_time}
    return out


def line(name: str, s: dict) -> str:
    return (f"| {name} | {1e3 * s['median']:.2f} ms | {1e3 * s['p10']:.2f} ms | "
            f"{1e3 * s['p90']:.2f} ms | {1e3 * s['max']:.1f} ms |")


def time_algorithm_4_2(repeats: int, periodic_states: np.ndarray) -> dict:
    """Wall times of Algorithm 4.2's decisions with the local and the global-estimate L_J: on
    the reports of its own closed loop, and on the periodic loop's states (every delta)."""
    from apmpc.scenario.loading import scenario_from_dict
    from apmpc.scenario.thesis_examples import ALG_4_2_EX_4_2, example

    def strategy(L_J: str):
        table = example("example-4.2", {**ALG_4_2_EX_4_2, "controller.L_J": L_J})
        return scenario_from_dict(table, source="<example-4.2>")

    sc = strategy("local")
    res = sc.run()
    own = [(d["t"], np.asarray(d["x"])) for d in res.decisions if d["mode"] == "mpc"]
    inside = sc.strategy.terminal.contains
    grid = [(DELTA * k, x) for k, x in enumerate(periodic_states) if not inside(x)]
    out = {"transmissions_local": res.metrics["transmissions"],
           "own_loop": _decide_times(strategy, own, repeats),
           "periodic_states": _decide_times(strategy, grid, max(1, repeats // 8))}
    out["target"] = {"within": 0.2, "met": all(
        out[k]["ratio_local_over_estimate"]["median"] <= 1.2
        for k in ("own_loop", "periodic_states"))}
    return out


def _decide_times(strategy, seq: list, repeats: int) -> dict:
    """decide() on the sequence of (t, x), both L_J methods interleaved, first excluded."""
    out: dict = {"decisions_per_pass": len(seq), "repeats": repeats}
    samples: dict[str, list[float]] = {"local": [], "estimate": []}
    overhead: dict[str, list[float]] = {"local": [], "estimate": []}
    strategies = {name: strategy(name).strategy for name in samples}
    for _ in range(repeats):
        for name, s in strategies.items():       # interleaved: the same machine state
            s.reset()
            for k, (t, x) in enumerate(seq):
                t0 = time.perf_counter()
                s.decide(t, x)
                wall = time.perf_counter() - t0
                if k > 0:
                    samples[name].append(wall)
                    overhead[name].append(wall - s.last_solution.solve_time)
    for name, v in samples.items():
        out[name] = summary(v)
        out[f"{name}_beyond_ipopt"] = summary(overhead[name])
    out["ratio_local_over_estimate"] = {k: out["local"][k] / out["estimate"][k]
                                        for k in ("median", "p90")}
    return out


def print_algorithm_4_2(a: dict) -> None:
    for key, what in (("own_loop", "the reports of its own closed loop"),
                      ("periodic_states", "the periodic loop's states, every delta = 0.1")):
        b = a[key]
        print(f"Algorithm 4.2 decisions (Example 4.2) on {what}: {b['decisions_per_pass']} "
              f"per pass x {b['repeats']}, the first of each pass excluded")
        print("| decide (wall) | median | p10 | p90 | max |")
        print("| --- | --- | --- | --- | --- |")
        print(line("local L_J (default)", b["local"]))
        print(line("global estimate of L_J (previous default)", b["estimate"]))
        print(line("local L_J: decide minus the IPOPT call", b["local_beyond_ipopt"]))
        print(line("global estimate: decide minus the IPOPT call", b["estimate_beyond_ipopt"]))
        r = b["ratio_local_over_estimate"]
        print(f"ratio local / estimate: median {r['median']:.2f}, p90 {r['p90']:.2f}")
    print(f"target: within 20 % {'met' if a['target']['met'] else 'NOT met'}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true",
                    help="a 3 s loop, one repeat, no variants")
    ap.add_argument("--alg42", action="store_true",
                    help="only Algorithm 4.2's decisions (local against estimated L_J)")
    args = ap.parse_args()
    warnings.filterwarnings("ignore")
    if args.alg42:
        a = time_algorithm_4_2(40, closed_loop(10.0)[0])
        print_algorithm_4_2(a)
        path = Path(__file__).parent / "results" / "ocp_unicycle.json"
        old = json.loads(path.read_text()) if path.exists() else {}
        old["algorithm_4_2"] = a
        old.setdefault("machine", machine())
        write_results("ocp_unicycle", old)
        return
    duration, repeats = (3.0, 1) if args.quick else (10.0, 3)
    with contextlib.redirect_stdout(io.StringIO()):          # do-mpc's import chatter
        import do_mpc  # noqa: F401
    out: dict = {"machine": machine(), "settings": {
        "T_p": T_P, "intervals": N, "delta": DELTA, "duration": duration, "x0": X0,
        "u_max": [2, 1], "K_u": K_U, "level_f": LEVEL_F, "ipopt": IPOPT, "repeats": repeats,
        "apmpc": "multiple shooting, RK4 x 4, piecewise-linear input, defaults",
        "do_mpc": "orthogonal collocation, Radau degree 2, 1 element per interval"}}
    out["machine"]["versions"]["do_mpc"] = metadata.version("do_mpc")
    out["first_solve"] = first = first_solve()
    states, loop = closed_loop(duration)
    out["closed_loop"] = loop
    ocp = apmpc_ocp()
    ap_res = time_apmpc(ocp, states, repeats)
    dm_res = time_dompc(states, repeats)
    dm_warm = time_dompc(states, repeats, warm_options=IPOPT_WARM)
    rel = np.abs(ap_res["costs"] - dm_res["costs"]) / np.abs(ap_res["costs"])
    agreement = {"cost_rel_diff_median": float(np.median(rel)),
                 "cost_rel_diff_max": float(rel.max()),
                 "u0_abs_diff_max": float(np.abs(ap_res["u0"] - dm_res["u0"]).max())}
    for r in (ap_res, dm_res, dm_warm):
        del r["costs"], r["u0"]
    ratio = {k: dm_res["wall"][k] / ap_res["wall"][k] for k in ("median", "p90", "max")}
    ratio_solver = {k: dm_res["solver"][k] / ap_res["solver"][k] for k in ("median", "p90", "max")}
    out["apmpc"] = ap_res
    out["apmpc"]["nlp_variables"] = ocp.num_variables
    out["apmpc"]["jit_info"] = ocp.jit_info
    out["do_mpc"] = dm_res
    out["do_mpc_with_apmpc_warm_options"] = dm_warm
    out["agreement"] = agreement
    out["ratio_do_mpc_over_apmpc"] = ratio
    out["ratio_solver_only"] = ratio_solver
    out["targets"] = {"median_s": 5e-3, "meets_median": ap_res["wall"]["median"] <= 5e-3,
                      "ratio": 3.0, "meets_ratio": ratio["median"] >= 3.0}
    if not args.quick:
        variants = {
            "no JIT (CasADi virtual machine)": {"jit": False},
            "no dual warm start": {"warm_start_duals": False},
            "derivatives='ad' (CasADi AD of the inlined NLP)": {"derivatives": "ad"},
            "previous formulation (ad, primal warm start, monotone mu)": {
                "derivatives": "ad", "warm_start_duals": False,
                "solver_options": {"ipopt.mu_strategy": "monotone"}},
        }
        out["variants"] = {}
        for name, opts in variants.items():
            res = time_apmpc(apmpc_ocp(**opts), states, 1)
            del res["costs"], res["u0"]
            out["variants"][name] = res

    n_dec = loop["decisions"]["n"]
    print(f"Example 4.2 OCP (unicycle, T_p = {T_P:g}, {N} intervals, {n_dec} warm-started "
          f"decisions x {repeats}; apmpc {ocp.num_variables} NLP variables, do-mpc "
          f"{dm_res['nlp_variables']}):")
    print("| solve (wall, warm-started) | median | p10 | p90 | max |")
    print("| --- | --- | --- | --- | --- |")
    print(line("apmpc warm_start + solve", ap_res["wall"]))
    print(line("apmpc IPOPT call", ap_res["solver"]))
    print(line("do-mpc make_step", dm_res["wall"]))
    print(line("do-mpc IPOPT call", dm_res["solver"]))
    print(line("do-mpc make_step, apmpc's warm IPOPT options", dm_warm["wall"]))
    if "variants" in out:
        for name, res in out["variants"].items():
            print(line(f"apmpc, {name}", res["wall"]))
    print(f"IPOPT iterations median: apmpc {ap_res['iterations_median']:g}, do-mpc "
          f"{dm_res['iterations_median']:g} (with apmpc's options "
          f"{dm_warm['iterations_median']:g}); failures: do-mpc {dm_res['failures']}, "
          f"closed loop {loop['failures']}; apmpc warm solves repeated cold: "
          f"{ap_res['counters']['fallbacks']}")
    print(f"ratio do-mpc / apmpc: median {ratio['median']:.1f}, p90 {ratio['p90']:.1f}, max "
          f"{ratio['max']:.1f} (IPOPT call only: median {ratio_solver['median']:.1f})")
    print(f"closed-loop decisions (PeriodicNonlinearMPC.decide's solve): "
          f"{ms(loop['decisions'])}")
    print(f"agreement: optimal costs within {agreement['cost_rel_diff_max']:.1e} (relative, "
          f"median {agreement['cost_rel_diff_median']:.1e}), u*(t_k) within "
          f"{agreement['u0_abs_diff_max']:.1e}")
    e, f = first["empty_cache"], first["filled_cache"]
    print(f"first solve: construction {e['construction_s']:.2f} s (compilation "
          f"{e['compile_s']:.2f} s) + solve {1e3 * e['first_solve_s']:.0f} ms with an empty "
          f"cache; {f['construction_s']:.2f} s + {1e3 * f['first_solve_s']:.0f} ms cached; "
          f"without JIT {first['no_jit']['construction_s']:.2f} s + "
          f"{1e3 * first['no_jit']['first_solve_s']:.0f} ms; do-mpc setup "
          f"{dm_res['setup_s']:.2f} s + first make_step {1e3 * dm_res['first_make_step_s']:.0f} ms")
    out["algorithm_4_2"] = a = time_algorithm_4_2(10 if args.quick else 40, states)
    print_algorithm_4_2(a)
    t = out["targets"]
    print(f"targets: median <= 5 ms {'met' if t['meets_median'] else 'NOT met'}; >= 3x faster "
          f"than do-mpc {'met' if t['meets_ratio'] else 'NOT met'}")
    write_results("ocp_unicycle", out)


if __name__ == "__main__":
    main()
