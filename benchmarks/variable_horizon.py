"""Decision times of Algorithms 5.1 and 5.2 on Example 5.2 (the disturbed unicycle) along
their closed loops, next to the same OCPs solved cold from the same states, in one process.

Scenario: ``apmpc.scenario.thesis_examples.example("example-5.2")`` built by
``apmpc.scenario_from_dict`` exactly as the Chapter 5 targets build it (``strategy =
"intermittent-event"`` for Algorithm 5.1, ``"variable-horizon"`` without gamma for Algorithm
5.2): unicycle (5.29), Q = I3, R = I2, T_0 = 10 on N = 100 intervals (the grid refines as T_k
shrinks), alpha = 0.8, gamma = 0.5, piecewise-linear input, |v| <= 2, |omega| <= 1, Phi_f =
{chi'chi <= 0.16}, the dual mode in Phi = {chi'chi <= 0.64}, x0 = (-10, -5, pi/2), 20 s,
w uniform in ||w||_{P_f} <= 1.5e-3.  One loop has only 3 or 4 MPC-mode decisions, so the loop is
run with the disturbance seeds 0, 1, ... (seed 0 is the run of Tables 5.2 and 5.3) on one
strategy object built once (``simulate`` resets it, and its OCP, at the start of each run).
The disturbance is small: the decision states of different seeds differ by about 1e-3 and the
decision instants not at all, so the seeds act as repeats of the same 4 (Algorithm 5.1) or 3
(Algorithm 5.2) decisions, each on slightly different data.

Timed (``time.perf_counter``, wall), at every MPC-mode decision (x outside Phi), by wrapping
the strategy's ``decide`` and its OCP's ``warm_start`` and ``solve`` for the loop:

* **decision** -- the whole ``strategy.decide(t, x)``: the Theorem 5.1 check, the shifted
  primal-dual warm start (resampled onto the shrunk horizon T_k), the OCP solve, the dense
  prediction and T_k* (``DensePrediction.first_entry``), Delta_k^min (5.22), the report rule
  (Algorithm 5.1: the checks x*(t_k + m delta_k*) and the threshold of (5.24)), the schedule
  and the packet.
* **IPOPT** -- the solver call(s) alone (``OCPSolution.solve_time``); **OCP** -- the
  ``warm_start`` and ``solve`` calls (IPOPT plus the argument set-up, the fine-grid
  evaluation and the solution object).
* **the rest, split** -- after the loops, each decision is replayed with the OCP stubbed (its
  ``solve`` returns the recorded solution, ``warm_start`` does nothing, ``_prev`` is the
  recorded previous decision): the replayed ``decide`` is everything but the OCP, and
  ``DensePrediction(...)``, ``.first_entry`` and ``Delta_min`` are timed alone on the same
  solution (median of the repeats per decision); "packet" is the replay minus those three.
* **cold baseline** -- the same OCP object after the loops: ``ocp.reset()`` (no primal or dual
  warm start) and ``ocp.solve(x, horizon=T_k)`` from every recorded decision state with its
  horizon; ocp.solve's cold path (IPOPT's adaptive barrier from the guess x(t) = x, u = 0,
  then IPOPT's defaults if that fails).  Its optimal costs are compared with the warm ones.

The first decision of each loop (t = 0, T_0 = 10, no previous solution: necessarily cold) is
reported apart from the warm-started ones (k >= 1) and together with them ("all").  The load
average is recorded before and after (a second heavy process may share the 2 cores).

Run:  ``python benchmarks/variable_horizon.py [--quick]``; results go to
benchmarks/results/variable_horizon.json.
"""

from __future__ import annotations

import argparse
import os
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from _stats import machine, ms, summary, write_results

from apmpc import simulate
from apmpc.errors import InfeasibleProblem, SolverFailure
from apmpc.numerics.prediction import DensePrediction
from apmpc.scenario.loading import build_disturbance, scenario_from_dict
from apmpc.scenario.thesis_examples import example

ALGORITHMS = {"Algorithm 5.1": "intermittent-event", "Algorithm 5.2": "variable-horizon"}
TARGET_S = 10e-3


@dataclass
class Record:
    """One MPC-mode decision of a loop."""

    seed: int
    k: int                       # index among the loop's MPC-mode decisions (0: t = 0)
    t: float
    x: np.ndarray
    prev: Any                    # the strategy's _Decision before this one (None at k = 0)
    decision: float = 0.0
    warm_start: float = 0.0
    solve: float = 0.0
    ipopt: float = 0.0
    iterations: int = 0
    attempts: list[str] = field(default_factory=list)
    horizon: float = 0.0
    T_star: float = 0.0
    delta_min: float = 0.0
    case: str | None = None
    solution: Any = None
    replay: dict[str, float] = field(default_factory=dict)


def load() -> list[float]:
    return [round(v, 2) for v in os.getloadavg()]


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return ""


def scenario(strategy: str) -> Any:
    over: dict[str, Any] = {"controller.strategy": strategy}
    if strategy != "intermittent-event":
        over["controller.gamma"] = None
    return scenario_from_dict(example("example-5.2", over), source="<example-5.2>")


def closed_loops(sc: Any, seeds: range) -> tuple[list[Record], dict]:
    """Run the loop once per disturbance seed with ``decide``, ``warm_start`` and ``solve``
    timed; the MPC-mode decisions as Records."""
    strat, ocp = sc.strategy, sc.strategy.ocp
    decide, warm_start, solve = strat.decide, ocp.warm_start, ocp.solve
    records: list[Record] = []
    current: dict[str, Any] = {}

    def timed_warm_start(*args: Any, **kwargs: Any) -> None:
        t0 = time.perf_counter()
        warm_start(*args, **kwargs)
        current["warm_start"] = time.perf_counter() - t0

    def timed_solve(*args: Any, **kwargs: Any) -> Any:
        t0 = time.perf_counter()
        sol = solve(*args, **kwargs)
        current["solve"] = time.perf_counter() - t0
        current["solution"] = sol
        return sol

    def timed_decide(t: float, x: np.ndarray) -> Any:
        current.clear()
        prev = strat._prev
        t0 = time.perf_counter()
        packet = decide(t, x)
        dt = time.perf_counter() - t0
        if packet.mode == "mpc":
            c, sol = packet.certificate, current["solution"]
            k = sum(1 for r in records if r.seed == current_seed[0])
            records.append(Record(
                seed=current_seed[0], k=k, t=float(t), x=np.array(x, float), prev=prev,
                decision=dt, warm_start=current.get("warm_start", 0.0), solve=current["solve"],
                ipopt=sol.solve_time, iterations=int(c["iterations"]),
                attempts=list(sol.raw["attempts"]), horizon=float(c["horizon"]),
                T_star=float(c["time_to_terminal"]), delta_min=float(c["delta_min"]),
                case=c.get("case"), solution=sol))
        return packet

    strat.decide, ocp.warm_start, ocp.solve = timed_decide, timed_warm_start, timed_solve
    current_seed = [0]
    loops = {"failures": 0, "terminal_entry_time": [], "transmissions": [],
             "mpc_decisions": [], "local_decisions": []}
    try:
        for seed in seeds:
            current_seed[0] = seed
            dist = build_disturbance({**example("example-5.2")["disturbance"], "seed": seed},
                                     strat.model, strat.terminal, strat.disturbance_bound,
                                     strat.name)
            res = simulate(sc.model, strat, sc.x0, sc.duration, disturbance=dist)
            loops["failures"] += len(res.failures)
            loops["terminal_entry_time"].append(res.metrics["terminal_entry_time"])
            loops["transmissions"].append(res.metrics["transmissions"])
            modes = [d["mode"] for d in res.decisions]
            loops["mpc_decisions"].append(modes.count("mpc"))
            loops["local_decisions"].append(modes.count("local"))
    finally:
        del strat.decide, ocp.warm_start, ocp.solve
    return records, loops


def replay(sc: Any, records: list[Record], repeats: int) -> None:
    """Time the decision without the OCP, and its parts, on the recorded solutions."""
    strat, ocp = sc.strategy, sc.strategy.ocp
    f, P, level = strat._f, strat.terminal.P, strat.terminal.level_f
    current: dict[str, Any] = {}
    ocp.warm_start = lambda *args, **kwargs: None
    ocp.solve = lambda *args, **kwargs: current["solution"]
    try:
        for r in records:
            current["solution"] = r.solution
            rest, dense, entry, dmin = [], [], [], []
            for _ in range(repeats):
                strat._prev = r.prev
                t0 = time.perf_counter()
                strat.decide(r.t, r.x)
                rest.append(time.perf_counter() - t0)
                t0 = time.perf_counter()
                pred = DensePrediction(r.solution, f)
                t1 = time.perf_counter()
                T_star = pred.first_entry(P, level)
                t2 = time.perf_counter()
                strat.Delta_min(T_star)
                t3 = time.perf_counter()
                dense.append(t1 - t0)
                entry.append(t2 - t1)
                dmin.append(t3 - t2)
                if T_star != r.T_star:
                    raise RuntimeError("the replay does not reproduce T_k*")
            r.replay = {"without_ocp": float(np.median(rest)),
                        "dense_prediction": float(np.median(dense)),
                        "first_entry": float(np.median(entry)),
                        "delta_min": float(np.median(dmin))}
            r.replay["packet_and_checks"] = r.replay["without_ocp"] - (
                r.replay["dense_prediction"] + r.replay["first_entry"] + r.replay["delta_min"])
    finally:
        del ocp.warm_start, ocp.solve
        strat.reset()
        strat.solves.drain()


def cold(sc: Any, records: list[Record]) -> dict:
    """The same OCPs from the same states and horizons, without any warm start."""
    ocp = sc.strategy.ocp
    wall, ipopt, iters, rel, fails = [], [], [], [], 0
    for r in records:
        ocp.reset()
        t0 = time.perf_counter()
        try:
            sol = ocp.solve(r.x, horizon=r.horizon)
        except (InfeasibleProblem, SolverFailure):
            fails += 1
            continue
        wall.append(time.perf_counter() - t0)
        ipopt.append(sol.solve_time)
        iters.append(sol.iterations)
        rel.append(abs(sol.cost - r.solution.cost) / abs(r.solution.cost))
    ocp.reset()
    return {"ocp": summary(wall), "ipopt": summary(ipopt),
            "iterations_median": float(np.median(iters)), "iterations_max": int(max(iters)),
            "failures": fails, "cost_rel_diff_max": float(max(rel)),
            "cost_rel_diff_median": float(np.median(rel))}


def group(records: list[Record]) -> dict:
    """Summaries of a set of decisions."""
    dec = [r.decision for r in records]
    ip = [r.ipopt for r in records]
    ocp = [r.warm_start + r.solve for r in records]
    share = float(np.sum(ip) / np.sum(dec))
    out = {"decision": summary(dec), "ipopt": summary(ip), "ocp": summary(ocp),
           "rest": summary([r.decision - r.ipopt for r in records]),
           "ipopt_share_of_total": share,
           "ipopt_share_median": float(np.median([r.ipopt / r.decision for r in records])),
           "iterations": summary([float(r.iterations) for r in records]),
           "iterations_max": int(max(r.iterations for r in records)),
           "attempts": sorted({"+".join(r.attempts) for r in records}),
           "horizon": summary([r.horizon for r in records])}
    out["warm_start"] = summary([r.warm_start for r in records])
    out["solve_outside_ipopt"] = summary([r.solve - r.ipopt for r in records])
    out["outside_ocp_in_loop"] = summary([r.decision - r.warm_start - r.solve
                                          for r in records])
    if records[0].replay:
        out["replayed"] = {key: summary([r.replay[key] for r in records])
                           for key in records[0].replay}
    return out


def line(name: str, s: dict, n: bool = True) -> str:
    return (f"| {name} | {1e3 * s['median']:.2f} ms | {1e3 * s['p10']:.2f} ms | "
            f"{1e3 * s['p90']:.2f} ms | {1e3 * s['max']:.1f} ms |" + (f" {s['n']} |" if n else ""))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="5 loops per algorithm, 1 replay")
    args = ap.parse_args()
    warnings.filterwarnings("ignore")
    n_seeds, repeats = (5, 1) if args.quick else (100, 5)
    out: dict[str, Any] = {"machine": {**machine(), "cpu": cpu_model(),
                                       "load_average_before": load()}}
    out["settings"] = {"scenario": "example-5.2", "disturbance_seeds": f"0..{n_seeds - 1}",
                       "replay_repeats": repeats, "table": example("example-5.2")}
    results: dict[str, dict] = {}
    for label, strategy in ALGORITHMS.items():
        t0 = time.perf_counter()
        sc = scenario(strategy)
        build = time.perf_counter() - t0
        records, loops = closed_loops(sc, range(n_seeds))
        replay(sc, records, repeats)
        warm = [r for r in records if r.prev is not None]
        first = [r for r in records if r.prev is None]
        res: dict[str, Any] = {
            "strategy": strategy, "construction_s": build, "ocp_nlp_variables":
            sc.strategy.ocp.num_variables, "jit": sc.strategy.ocp.jit_active,
            "constants": sc.strategy.constants(),
            "loops": {"n": n_seeds, "failures": loops["failures"],
                      "mpc_decisions_per_loop": summary(loops["mpc_decisions"]),
                      "terminal_entry_time": summary(
                          [v for v in loops["terminal_entry_time"] if v is not None]),
                      "transmissions": summary(loops["transmissions"])},
            "warm": group(warm), "first": group(first), "all": group(records),
            "by_k": {str(k): {"n": len(rs), "horizon": rs[0].horizon,
                              "decision_median_s": float(np.median([r.decision for r in rs])),
                              "ipopt_median_s": float(np.median([r.ipopt for r in rs])),
                              "iterations_median": float(np.median([r.iterations for r in rs]))}
                     for k in sorted({r.k for r in records})
                     for rs in [[r for r in records if r.k == k]]},
            "seed_0_decisions": [
                {"t": r.t, "horizon": r.horizon, "T_star": r.T_star, "delta_min": r.delta_min,
                 "case": r.case, "iterations": r.iterations, "decision_s": r.decision,
                 "ipopt_s": r.ipopt} for r in records if r.seed == 0]}
        if strategy == "intermittent-event":
            res["warm"]["cases"] = {c: sum(1 for r in warm if r.case == c) for c in ("a", "b")}
        res["cold_baseline"] = cb = cold(sc, warm)
        res["ratio_cold_over_warm"] = {
            "ocp": cb["ocp"]["median"] / res["warm"]["ocp"]["median"],
            "ipopt": cb["ipopt"]["median"] / res["warm"]["ipopt"]["median"],
            "decision": cb["ocp"]["median"] / res["warm"]["decision"]["median"]}
        res["target"] = {"median_s": TARGET_S,
                         "meets_warm": res["warm"]["decision"]["median"] <= TARGET_S,
                         "meets_all": res["all"]["decision"]["median"] <= TARGET_S}
        results[label] = res
    out["results"] = results
    out["machine"]["load_average_after"] = load()

    print(f"Example 5.2 (unicycle, T_0 = 10, N = 100), {n_seeds} loops per algorithm; load "
          f"average before {out['machine']['load_average_before']}, after "
          f"{out['machine']['load_average_after']} on {out['machine']['cores']} cores")
    print("| what | median | p10 | p90 | max | n |")
    print("| --- | --- | --- | --- | --- | --- |")
    for label, res in results.items():
        w, f, a = res["warm"], res["first"], res["all"]
        print(line(f"{label}, decide, warm-started (k >= 1)", w["decision"]))
        print(line(f"{label}, decide, first (t = 0, cold)", f["decision"]))
        print(line(f"{label}, decide, all MPC-mode", a["decision"]))
        print(line(f"{label}, IPOPT alone (k >= 1)", w["ipopt"]))
        print(line(f"{label}, warm_start + solve (k >= 1)", w["ocp"]))
        print(line(f"{label}, same OCPs cold (baseline)", res["cold_baseline"]["ocp"]))
    for label, res in results.items():
        print(f"{label} by decision index k (median decide / IPOPT / iterations): " + "; ".join(
            f"k = {k}: {1e3 * b['decision_median_s']:.2f} / {1e3 * b['ipopt_median_s']:.2f} ms "
            f"/ {b['iterations_median']:g} (T_k = {b['horizon']:.2f})"
            for k, b in res["by_k"].items()))
    for label, res in results.items():
        w, rp = res["warm"], res["warm"]["replayed"]
        cb, ra = res["cold_baseline"], res["ratio_cold_over_warm"]
        print(f"{label} (k >= 1): IPOPT {100 * w['ipopt_share_of_total']:.0f}% of the decision "
              f"time; outside IPOPT {ms(w['rest'])}")
        print(f"  of which: warm_start {1e3 * w['warm_start']['median']:.3f} ms, solve outside "
              f"IPOPT {1e3 * w['solve_outside_ipopt']['median']:.3f} ms, decide outside the OCP "
              f"{1e3 * w['outside_ocp_in_loop']['median']:.3f} ms "
              f"(replayed {1e3 * rp['without_ocp']['median']:.3f}: DensePrediction "
              f"{1e3 * rp['dense_prediction']['median']:.3f}, first_entry "
              f"{1e3 * rp['first_entry']['median']:.3f}, Delta_min "
              f"{1e3 * rp['delta_min']['median']:.4f}, packet and checks "
              f"{1e3 * rp['packet_and_checks']['median']:.3f}) [medians]")
        print(f"  IPOPT iterations warm median {w['iterations']['median']:g} (max "
              f"{w['iterations_max']}), first {res['first']['iterations']['median']:g}, cold "
              f"baseline {cb['iterations_median']:g} (max {cb['iterations_max']}); attempts "
              f"{w['attempts']}")
        print(f"  ratio cold / warm: OCP {ra['ocp']:.2f}, IPOPT alone {ra['ipopt']:.2f}, cold "
              f"OCP / warm decision {ra['decision']:.2f}; costs agree within "
              f"{cb['cost_rel_diff_max']:.1e}; cold failures {cb['failures']}")
        print(f"  loops: {res['loops']['failures']} failures, "
              f"{res['loops']['mpc_decisions_per_loop']['mean']:.2f} MPC decisions per loop, "
              f"entry into Phi median {res['loops']['terminal_entry_time']['median']:.2f} s")
        t = res["target"]
        print(f"  target median <= 10 ms: warm-started {'met' if t['meets_warm'] else 'NOT met'}"
              f", all MPC-mode decisions {'met' if t['meets_all'] else 'NOT met'}")
    write_results("variable_horizon", out)


if __name__ == "__main__":
    main()
