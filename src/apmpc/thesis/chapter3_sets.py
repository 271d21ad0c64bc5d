"""Section 3.2 targets: the contractive sets of Example 3.3 (Fig. 3.11), the decision-variable
counts (Table 3.3, Fig. 3.12), Example 3.4 under Algorithms 3.2 and 3.1 (Table 3.4,
Figs. 3.13-3.15) and their decision times against M (Table 3.5, Fig. 3.16)."""

from __future__ import annotations

import itertools
from typing import Any

import numpy as np

from ..models import cart_pendulum, spring_mass_damper
from ..numerics.discretization import SampledData, zoh
from ..numerics.terminal import discrete_terminal
from ..ocp import SampledDataQP
from ..plotting import plot_series, plot_sets
from ..scenario.thesis_examples import example
from ..sets import Polytope
from ..sets.contractive import lambda_contractive_set
from .base import TargetOptions, TargetResult, claim, register_target
from .common import round_or_none, table_figures, trajectory_target
from .runs import run_table, run_tables

X_NOTE = ("Example 3.4 states no state constraint set X; the box |x1| <= 2, |x2| <= 2, "
          "|x3| <= 0.5, |x4| <= 2 is chosen (compact, contains x0 = (1, 0, 0, 0) in S).")


def _example_3_3_sets(lams: tuple[float, ...] = (1.0, 0.9, 0.8)) -> dict[float, Any]:
    plant = spring_mass_damper()
    A, B = zoh(plant.A, plant.B, 0.2)
    X = Polytope.from_bounds([-4.0, -4.0], [4.0, 4.0])
    U = Polytope.from_bounds([-2.0], [2.0])
    return {lam: lambda_contractive_set(A, B, X, U, lam, delta=0.2) for lam in lams}


@register_target("fig-3.11", "Fig. 3.11 (Example 3.3): lambda-contractive sets for lambda = "
                             "1.0, 0.9, 0.8",
                 seconds=0.1)
def fig_3_11(opts: TargetOptions) -> TargetResult:
    if opts.progress:
        opts.progress("Example 3.3, lambda-contractive sets")
    sets = _example_3_3_sets()
    results: dict[str, Any] = {}
    for lam, cs in sets.items():
        results[f"S (lambda = {lam:g})"] = {
            "facets": int(cs.S.n_facets), "vertices": len(cs.S.vertices),
            "lambda_bar": cs.lam_bar, "iterations": cs.iterations, "converged": cs.converged,
            "area": round(cs.S.volume(), 4), "seconds": round(cs.seconds, 3)}
    ordered = [sets[lam].S for lam in sorted(sets, reverse=True)]
    nested = all(a.contains_polytope(b, tol=1e-7) for a, b in itertools.pairwise(ordered))
    results["nested as lambda decreases"] = nested
    figures = []
    if opts.plots is not None:
        path = opts.figure_path("fig-3.11")
        plant = spring_mass_damper()
        plot_sets({rf"$S$ ($\lambda$ = {lam:g})": cs.S for lam, cs in sets.items()}, path,
                  outer=Polytope.from_bounds([-4.0, -4.0], [4.0, 4.0]),
                  outer_label="$X$", state_names=plant.state_names,
                  state_units=plant.state_units,
                  title="Fig. 3.11: lambda-contractive sets of Example 3.3")
        figures.append(path)
    notes = ["For lambda < 1 the iteration (3.31) converges only asymptotically; it stops at "
             "the first Omega_j whose contraction factor, verified by one LP per vertex, is "
             "within 2e-3 of lambda (the footnote of Section 3.2); lambda_bar is reported."]
    ex = example("example-3.3")
    settings = {"plant": ex["plant"], "constraints": ex["constraints"], "delta": 0.2,
                "lambdas": sorted(sets, reverse=True), "method": "outside-in",
                "max_iterations": 200, "max_facets": 4000, "lambda_tol": 2e-3}
    return TargetResult("fig-3.11", "", "figure", results,
                        {"sets": "S shrinks as lambda decreases (figure only)"}, notes=notes,
                        figures=figures, settings=settings, verdict=claim(
                            nested, "the sets are " + ("" if nested else "not ") + "nested "
                            "as lambda decreases, as in the figure"))


@register_target("table-3.3", "Table 3.3 / Fig. 3.12: decision variables of Problem 3.1 "
                              "(N_p = 50) and Problem 3.2 against M",
                 seconds=2.0)
def table_3_3(opts: TargetOptions) -> TargetResult:
    plant = cart_pendulum(l=3.0)
    n, m, N_p, delta = plant.n, plant.m, 50, 0.1
    Q, R = np.eye(n), np.array([[1.0]])
    sd = SampledData(plant.A, plant.B, Q, R)
    term = discrete_terminal(plant, Q, R, delta, None, epsilon=0.01)
    Ms = [10, 20, 30, 40, 50]
    thesis = {"Algorithm 3.1": {str(M): 2 * M * N_p - M * M for M in Ms},
              "Algorithm 3.2": {str(M): 2 * M for M in Ms}}
    assert term.P is not None and term.K is not None
    sizes = {i: SampledDataQP(sd, term.P, term.K, delta, N_p, i, None, None)
             for i in range(1, max(Ms) + 1)}
    condensed = {str(M): sum(sizes[i].num_variables for i in range(1, M + 1)) for M in Ms}
    sparse = {str(M): sum(sizes[i].num_sparse_variables for i in range(1, M + 1)) for M in Ms}
    per_step = {str(M): sum(sizes[i].N * 2 for i in range(1, M + 1)) for M in Ms}
    lp = {str(M): M * (m + 1) for M in Ms}
    results = {"Algorithm 3.1 [one state and one input per step]": per_step,
               "Algorithm 3.1 [built: condensed QP, inputs only]": condensed,
               "Algorithm 3.1 [built: sparse form, n + m per step]": sparse,
               "Algorithm 3.2 [built: u and eps per LP]": lp}
    figures = []
    if opts.plots is not None:
        path = opts.figure_path("fig-3.12")
        plot_series(Ms, {row: list(vals.values()) for row, vals in results.items()}, path,
                    xlabel="M", ylabel="decision variables", log=True,
                    thesis={row: list(vals.values()) for row, vals in thesis.items()})
        figures.append(path)
    notes = ["The thesis counts one state and one input per step, 2 (N_p - i + 1) per pattern, "
             "so 2 M N_p - M^2 in all (Table 3.3); for the four-state plant the sparse form has "
             "n + m = 5 per step, and apmpc's condensed QP keeps only the inputs (m = 1 per "
             "step).  Problem 3.2 has m + 1 = 2 variables per LP, as the thesis counts.",
             "M = 50 = N_p is counted although (3.3) requires M < N_p for Algorithm 3.1."]
    return TargetResult("table-3.3", "", "table", {**results},
                        {"Algorithm 3.1": thesis["Algorithm 3.1"],
                         "Algorithm 3.2": thesis["Algorithm 3.2"]}, notes=notes,
                        figures=figures, settings={
                            "plant": {"model": "cart-pendulum", "parameters": {"l": 3.0}},
                            "N_p": N_p, "n": n, "m": m, "delta": delta, "M": Ms,
                            "Q": Q.tolist(), "R": R.tolist(), "terminal": {"epsilon": 0.01}})


def _alg31_for_3_4(M: int = 30, selection: str = "bisection") -> dict[str, Any]:
    return example("example-3.4", {"controller.strategy": "multiple-discretizations",
                                   "controller.horizon": 10.0, "controller.M": M,
                                   "controller.beta": 1.0, "controller.gamma": 0.5,
                                   "controller.selection": selection,
                                   "controller.lambda": None, "controller.beta2": None,
                                   "controller.gamma2": None, "controller.set_method": None,
                                   "controller.max_iterations": None,
                                   "terminal.epsilon": 0.01})


def _runs_3_4(opts: TargetOptions) -> dict[str, Any]:
    return {"Algorithm 3.2": run_table(example("example-3.4"), opts,
                                       "Example 3.4, Algorithm 3.2"),
            "Algorithm 3.1": run_table(_alg31_for_3_4(), opts, "Example 3.4, Algorithm 3.1")}


@register_target("table-3.4", "Table 3.4 (Example 3.4): convergence time and transmission "
                              "instants in [0, 30], Algorithms 3.2 and 3.1",
                 seconds=6.7)
def table_3_4(opts: TargetOptions) -> TargetResult:
    thesis = {"Algorithm 3.2": {"Convergence time": 19.9, "Transmission instants": 118},
              "Algorithm 3.1": {"Convergence time": 20.1, "Transmission instants": 120}}
    runs = _runs_3_4(opts)
    results = {k: {"Convergence time": round_or_none(r.metrics["convergence_time"]),
                   "Transmission instants": r.metrics["transmissions"]}
               for k, r in runs.items()}
    notes = [X_NOTE,
             "M = 30 for both (the thesis does not say which M Table 3.4 uses).  Algorithm 3.1 "
             "with Q = I4, R = 1, T_p = 10 as printed, beta = 1, gamma = 0.5, epsilon = 0.01 "
             "and the sampled-data LQR P_f."]
    figures = table_figures(opts, "table-3.4", results, thesis, runs,
                            "Table 3.4: Example 3.4")
    return TargetResult("table-3.4", "", "table", results, thesis, notes=notes,
                        figures=figures, runs=runs,
                        reason="X is not printed (a box is chosen); the Algorithm 3.1 column "
                               "contradicts Table 3.2",
                        settings={"algorithm_3_2": example("example-3.4"),
                                  "algorithm_3_1": _alg31_for_3_4()})


def _traj(name: str, states: list[int] | None, opts: TargetOptions, title: str
          ) -> TargetResult:
    return trajectory_target(name, _runs_3_4(opts), states, states is None, opts, title,
                             [X_NOTE], {})


@register_target("fig-3.13", "Fig. 3.13 (Example 3.4): x1 and x2, Algorithms 3.2 and 3.1",
                 seconds=0.0)
def fig_3_13(opts: TargetOptions) -> TargetResult:
    return _traj("fig-3.13", [0, 1], opts, "Fig. 3.13: Example 3.4, x1 and x2")


@register_target("fig-3.14", "Fig. 3.14 (Example 3.4): x3 and x4, Algorithms 3.2 and 3.1",
                 seconds=0.0)
def fig_3_14(opts: TargetOptions) -> TargetResult:
    return _traj("fig-3.14", [2, 3], opts, "Fig. 3.14: Example 3.4, x3 and x4")


@register_target("fig-3.15", "Fig. 3.15 (Example 3.4): applied inputs, Algorithms 3.2 and 3.1",
                 seconds=0.0)
def fig_3_15(opts: TargetOptions) -> TargetResult:
    return _traj("fig-3.15", None, opts, "Fig. 3.15: Example 3.4, inputs")


@register_target("table-3.5", "Table 3.5 / Fig. 3.16 (Example 3.4): decision times against M, "
                              "Algorithms 3.1 and 3.2, measured in one run",
                 seconds=36.3)
def table_3_5(opts: TargetOptions) -> TargetResult:
    Ms = [10, 30, 50, 70, 90]
    thesis = {"Algorithm 3.1": dict(zip(map(str, Ms), [1.70, 5.42, 9.55, 13.0, 16.3],
                                        strict=True)),
              "Algorithm 3.2": dict(zip(map(str, Ms), [0.0801, 0.402, 0.815, 1.158, 1.493],
                                        strict=True))}
    rows = [(label, M, table) for M in Ms for label, table in (
        ("Algorithm 3.1", _alg31_for_3_4(M, "scan")),
        ("Algorithm 3.2", example("example-3.4", {"controller.M": M})))]
    runs = run_tables([(table, f"Example 3.4, {label}, M = {M}") for label, M, table in rows],
                      opts)
    results: dict[str, dict[str, float]] = {"Algorithm 3.1": {}, "Algorithm 3.2": {}}
    for (label, M, _), res in zip(rows, runs, strict=True):
        results[label][str(M)] = float(np.mean([d["decision_time"] for d in res.decisions]))
    figures = []
    if opts.plots is not None:
        path = opts.figure_path("fig-3.16")
        plot_series(Ms, {k: [1e3 * v for v in d.values()] for k, d in results.items()}, path,
                    xlabel="M", ylabel="mean decision time [ms]", log=True,
                    thesis={k: [1e3 * v for v in d.values()] for k, d in thesis.items()})
        figures.append(path)
    notes = ["Mean decision time in seconds over the decisions of a 30 s run; Algorithm 3.1 "
             "with selection = 'scan' (all M patterns, as in the thesis).  The thesis's "
             "values are MATLAB on a 2.4 GHz laptop; see benchmarks/ for careful timings.",
             X_NOTE]
    return TargetResult("table-3.5", "", "table", results, thesis, notes=notes,
                        figures=figures, settings={"M": Ms},
                        reason="this machine's solver times, not the thesis's MATLAB (compare "
                               "the trend)")
