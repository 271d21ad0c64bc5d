"""Chapter 3 targets (linear plants): Tables 3.1-3.2 and Figs. 3.4-3.10 (Algorithm 3.1 and the
periodic baseline)."""

from __future__ import annotations

import itertools
from typing import Any

import numpy as np

from ..plotting import plot_series
from ..scenario.thesis_examples import P_F_PRINTED, example
from .base import MATCH_TOLERANCE, TargetOptions, TargetResult, claim, register_target
from .common import round_or_none, table_figures, trajectory_target
from .runs import run_table, run_tables

ALG31 = {"controller.strategy": "multiple-discretizations", "controller.M": 30,
         "controller.beta": 1.0, "controller.gamma": 0.5}
DELTA_NOTE = ("docs/thesis-notes.md: Example 3.1 gives delta = 0.2 but a transmission interval of "
              "3.0 = M delta (delta = 0.1), and its periodic column 'with 0.1' has 251 "
              "instants in [0, 50], which is sampling every 0.2.  Both readings are run.")
PF_NOTE = ("The printed P_f (3.22) violates Assumption 3.1 for this plant (the best local gain "
           "leaves the decrease residual of (3.10) with an eigenvalue of +16.5), so the main "
           "rows use the sampled-data LQR P_f (DARE of A_delta, B_delta with the blocks of "
           "Gamma(0.1)); rows marked [printed P_f] use (3.22) as printed with the check "
           "switched off ([terminal] verify = false), for comparison.")


def _row(res: Any) -> dict[str, Any]:
    return {"Convergence time": round_or_none(res.metrics["convergence_time"]),
            "Transmission instants": res.metrics["transmissions"]}


def _ex31(delta: float, alg: bool) -> dict[str, Any]:
    return example("example-3.1", {**(ALG31 if alg else {}), "controller.delta": delta})


def _ex32(alg: bool, printed: bool = False) -> dict[str, Any]:
    over: dict[str, Any] = dict(ALG31) if alg else {}
    if printed:
        over |= {"terminal.P": P_F_PRINTED, "terminal.verify": False}
    return example("example-3.2", over)


def _tail_interval(res: Any, after: float) -> float | None:
    tk = np.array(sorted(set(res.report_times)))
    gaps = np.diff(tk)[tk[:-1] >= after]
    return float(np.median(gaps)) if gaps.size else None


@register_target("table-3.1", "Table 3.1 (Example 3.1, spring-mass-damper): convergence time "
                              "and transmission instants in [0, 50]",
                 seconds=3.6)
def table_3_1(opts: TargetOptions) -> TargetResult:
    thesis = {"Algorithm 3.1": {"Convergence time": 35.8, "Transmission instants": 12},
              "Periodic (0.1)": {"Convergence time": 29.0, "Transmission instants": 251}}
    runs = {
        "Algorithm 3.1": run_table(_ex31(0.2, True), opts, "Example 3.1, Algorithm 3.1, 0.2"),
        "Algorithm 3.1 [delta = 0.1]": run_table(_ex31(0.1, True), opts,
                                                 "Example 3.1, Algorithm 3.1, delta = 0.1"),
        "Periodic (0.1)": run_table(_ex31(0.1, False), opts, "Example 3.1, periodic, 0.1"),
        "Periodic (0.1) [delta = 0.2]": run_table(_ex31(0.2, False), opts,
                                                  "Example 3.1, periodic, delta = 0.2"),
    }
    results = {k: _row(v) for k, v in runs.items()}
    notes = [DELTA_NOTE,
             "No input constraint is stated; P_f (3.20) and epsilon = 1 are used as printed "
             "(they satisfy Assumption 3.1 for both deltas).  M = 30, beta = 1, gamma = 0.5.",
             "See docs/reproduction.md for the differences (the thesis's convergence times are "
             "not reproduced)."]
    figures = table_figures(opts, "table-3.1", results, thesis, runs,
                            "Table 3.1: Example 3.1")
    return TargetResult("table-3.1", "", "table", results, thesis,
                        settings={"algorithm_3_1": _ex31(0.2, True),
                                  "periodic": _ex31(0.1, False)},
                        notes=notes, figures=figures, runs=runs,
                        reason="periodic MPC damps in 7 s, (3.18) holds 2.2 s intervals; the "
                               "settings are open")


def _ex31_runs(opts: TargetOptions) -> dict[str, Any]:
    return {"Algorithm 3.1": run_table(_ex31(0.1, True), opts, "Example 3.1, Algorithm 3.1"),
            "Periodic (0.1)": run_table(_ex31(0.1, False), opts, "Example 3.1, periodic")}


@register_target("fig-3.4", "Fig. 3.4 (Example 3.1): state trajectories, Algorithm 3.1 and "
                            "periodic MPC (delta = 0.1)",
                 seconds=0.0)
def fig_3_4(opts: TargetOptions) -> TargetResult:
    return trajectory_target("fig-3.4", _ex31_runs(opts), [0, 1], False, opts,
                              "Fig. 3.4: Example 3.1, Algorithm 3.1 vs periodic", [DELTA_NOTE],
                              {})


@register_target("fig-3.5", "Fig. 3.5 (Example 3.1): applied inputs, and the transmission "
                            "interval after t = 6",
                 seconds=0.0)
def fig_3_5(opts: TargetOptions) -> TargetResult:
    runs = _ex31_runs(opts)
    res = trajectory_target("fig-3.5", runs, None, True, opts,
                             "Fig. 3.5: Example 3.1, inputs", [DELTA_NOTE],
                             {"interval after t = 6": 3.0})
    res.results["interval after t = 6"] = _tail_interval(runs["Algorithm 3.1"], 6.0)
    res.notes.append("The thesis says the interval is always 3.0 (i_k = M = 30) after t = 6; "
                     "the computed value is the median interval after t = 6.")
    res.reason = (f"(3.18) binds: the interval after t = 6 is "
                  f"{res.results['interval after t = 6']:.2g} s, not M delta = 3.0")
    return res


def _sweep_runs(name: str, Ms: list[int]) -> list[tuple[dict[str, Any], str]]:
    """The (table, label) of Algorithm 3.1 on example ``name`` over [0, 300] for each M."""
    return [(example(name, {**ALG31, "controller.M": M, "controller.delta": 0.1,
                            "controller.selection": "scan", "simulation.duration": 300.0}),
             f"{name}, Algorithm 3.1, M = {M}, [0, 300]") for M in Ms]


def _sweep(name: str, Ms: list[int], opts: TargetOptions) -> dict[str, list[Any]]:
    return _sweep_data(run_tables(_sweep_runs(name, Ms), opts), Ms)


def _sweep_data(runs: list[Any], Ms: list[int]) -> dict[str, list[Any]]:
    """Transmissions and decision times (mean, std) against M."""
    tx, mean, std = [], [], []
    for res in runs:
        times = np.array([d["decision_time"] for d in res.decisions])
        tx.append(res.metrics["transmissions"])
        mean.append(float(times.mean()))
        std.append(float(times.std()))
    return {"M": Ms, "transmissions": tx, "decision_time_mean": mean, "decision_time_std": std}


SWEEP_MS = [10, 20, 30, 40, 50, 60, 70, 80, 90, 99]
SWEEP_NOTE = ("M = 100 is not allowed by (3.3) (M < N_p = T_p / delta = 100); the last point "
              "is M = 99.  delta = 0.1 (the reading of Example 3.1 that lets the interval reach "
              "M delta = 3.0).  Decision times are the wall time of the controller's decision "
              "with selection = 'scan' (all M patterns solved, as in the thesis); see "
              "benchmarks/ for careful timings.")


@register_target("fig-3.6", "Fig. 3.6 (Example 3.1): transmission instants in [0, 300] and "
                            "mean decision time against M",
                 seconds=70.9)
def fig_3_6(opts: TargetOptions) -> TargetResult:
    data = _sweep("example-3.1", SWEEP_MS, opts)
    figures = []
    if opts.plots is not None:
        path = opts.figure_path("fig-3.6a")
        plot_series(data["M"], {"Example 3.1": data["transmissions"]}, path, xlabel="M",
                    ylabel="transmission instants in [0, 300]", bars=True)
        path2 = opts.figure_path("fig-3.6b")
        plot_series(data["M"], {"Example 3.1": [1e3 * v for v in data["decision_time_mean"]]},
                    path2, xlabel="M", ylabel="mean decision time [ms]")
        figures = [path, path2]
    tx = data["transmissions"]
    mono = all(b <= a for a, b in itertools.pairwise(tx))
    notes = [SWEEP_NOTE, f"transmissions non-increasing in M: {mono} (the thesis: "
                         "'monotonically decreasing as M is selected larger')."]
    times = data["decision_time_mean"]
    return TargetResult("fig-3.6", "", "figure", {"Example 3.1": data},
                        {"Example 3.1": "monotonically decreasing transmissions, increasing "
                                        "calculation time (values not printed)"},
                        notes=notes, figures=figures, verdict=claim(
                            mono and times[-1] > times[0],
                            f"transmissions {'non-increasing' if mono else 'not monotone'} in "
                            f"M ({tx[0]} to {tx[-1]}), mean decision time "
                            f"{1e3 * times[0]:.2g} to {1e3 * times[-1]:.2g} ms"))


@register_target("table-3.2", "Table 3.2 (Example 3.2, cart-pendulum l = 2): convergence time "
                              "and transmission instants in [0, 30]",
                 seconds=4.2)
def table_3_2(opts: TargetOptions) -> TargetResult:
    thesis = {"Algorithm 3.1": {"Convergence time": 20.1, "Transmission instants": 15},
              "Periodic (0.1)": {"Convergence time": 17.8, "Transmission instants": 301}}
    runs = {
        "Algorithm 3.1": run_table(_ex32(True), opts, "Example 3.2, Algorithm 3.1"),
        "Algorithm 3.1 [printed P_f]": run_table(_ex32(True, True), opts,
                                                 "Example 3.2, Algorithm 3.1, printed P_f"),
        "Periodic (0.1)": run_table(_ex32(False), opts, "Example 3.2, periodic"),
        "Periodic (0.1) [printed P_f]": run_table(_ex32(False, True), opts,
                                                  "Example 3.2, periodic, printed P_f"),
    }
    results = {k: _row(v) for k, v in runs.items()}
    notes = ["Q = I4 (the thesis prints I2 for a four-state plant).  M = 30, beta = 1, "
             "gamma = 0.5, epsilon = 0.01.", PF_NOTE,
             "A convergence time 'not reached' means ||x|| <= 1e-3 is not reached within "
             "[0, 30]; 'n/a' marks a value the thesis does not print."]
    figures = table_figures(opts, "table-3.2", results, thesis, runs,
                            "Table 3.2: Example 3.2")
    return TargetResult("table-3.2", "", "table", results, thesis,
                        settings={"algorithm_3_1": _ex32(True), "periodic": _ex32(False),
                                  "printed_P_f": P_F_PRINTED},
                        notes=notes, figures=figures, runs=runs,
                        reason="printed P_f fails Assumption 3.1 (its row matches); periodic "
                               "MPC faster (open)")


def _ex32_runs(opts: TargetOptions) -> dict[str, Any]:
    return {"Algorithm 3.1": run_table(_ex32(True, True), opts,
                                       "Example 3.2, Algorithm 3.1, printed P_f"),
            "Periodic (0.1)": run_table(_ex32(False), opts, "Example 3.2, periodic")}


@register_target("fig-3.7", "Fig. 3.7 (Example 3.2): x1 and x2, Algorithm 3.1 and periodic",
                 seconds=0.0)
def fig_3_7(opts: TargetOptions) -> TargetResult:
    return trajectory_target("fig-3.7", _ex32_runs(opts), [0, 1], False, opts,
                              "Fig. 3.7: Example 3.2, x1 and x2", [PF_NOTE], {})


@register_target("fig-3.8", "Fig. 3.8 (Example 3.2): x3 and x4, Algorithm 3.1 and periodic",
                 seconds=0.0)
def fig_3_8(opts: TargetOptions) -> TargetResult:
    return trajectory_target("fig-3.8", _ex32_runs(opts), [2, 3], False, opts,
                              "Fig. 3.8: Example 3.2, x3 and x4", [PF_NOTE], {})


@register_target("fig-3.9", "Fig. 3.9 (Example 3.2): applied inputs",
                 seconds=0.0)
def fig_3_9(opts: TargetOptions) -> TargetResult:
    return trajectory_target("fig-3.9", _ex32_runs(opts), None, True, opts,
                              "Fig. 3.9: Example 3.2, inputs", [PF_NOTE], {})


@register_target("fig-3.10", "Fig. 3.10 (Examples 3.1 and 3.2): transmission instants in "
                             "[0, 300] and mean decision time against M",
                 seconds=55.4)
def fig_3_10(opts: TargetOptions) -> TargetResult:
    both = run_tables(_sweep_runs("example-3.1", SWEEP_MS)       # both sweeps together
                      + _sweep_runs("example-3.2", SWEEP_MS), opts)
    data = {"Example 3.1": _sweep_data(both[:len(SWEEP_MS)], SWEEP_MS),
            "Example 3.2": _sweep_data(both[len(SWEEP_MS):], SWEEP_MS)}
    figures = []
    if opts.plots is not None:
        path = opts.figure_path("fig-3.10a")
        plot_series(SWEEP_MS, {k: v["transmissions"] for k, v in data.items()}, path,
                    xlabel="M", ylabel="transmission instants in [0, 300]", bars=True)
        path2 = opts.figure_path("fig-3.10b")
        plot_series(SWEEP_MS, {k: [1e3 * t for t in v["decision_time_mean"]]
                               for k, v in data.items()}, path2, xlabel="M",
                    ylabel="mean decision time [ms]")
        figures = [path, path2]
    tx1, tx2 = data["Example 3.1"]["transmissions"], data["Example 3.2"]["transmissions"]
    # "no decrease for M > 30": within the tolerance every comparison with the thesis uses
    flat = tx2[2] - min(tx2[2:]) <= MATCH_TOLERANCE * tx2[2]
    never_fewer = all(b >= a for a, b in zip(tx1, tx2, strict=True))
    equal: list[Any] = [M for M, a, b in zip(SWEEP_MS, tx1, tx2, strict=True) if a == b] \
        or ["none"]
    decreasing = all(b <= a for a, b in itertools.pairwise(tx1))
    notes = [SWEEP_NOTE,
             f"Example 3.2: transmissions for M > 30: {tx2[3:]}, at M = 30: {tx2[2]} (the "
             "thesis: no decrease for M > 30, more transmissions than Example 3.1 for all M)."]
    return TargetResult("fig-3.10", "", "figure", data,
                        {"Example 3.1": "decreasing in M", "Example 3.2": "larger than "
                         "Example 3.1 for all M, no decrease for M > 30"},
                        notes=notes, figures=figures, verdict=claim(
                            flat and never_fewer and decreasing,
                            "Example 3.2 " + ("never below" if never_fewer else "below")
                            + f" Example 3.1 (equal at M = {', '.join(map(str, equal))}), "
                            f"{tx2[2]} at M = 30, {min(tx2[2:])} beyond"))
