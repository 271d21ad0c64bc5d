"""Chapter 3 targets (linear plants): Tables 3.1 and 3.2 and their figures.

The periodic columns are computed here; the Algorithm 3.1 / 3.2 columns are added by the
issues that build those strategies.
"""

from __future__ import annotations

from ..plotting import plot_comparison
from . import TargetOptions, TargetResult, register_target
from .common import round_or_none, run_table
from .examples import example

NOT_YET = "not implemented yet"


@register_target("table-3.1", "Table 3.1 (Example 3.1, spring-mass-damper): convergence time "
                              "and transmission instants in [0, 50]")
def table_3_1(opts: TargetOptions) -> TargetResult:
    thesis = {"Algorithm 3.1": {"Convergence time": 35.8, "Transmission instants": 12},
              "Periodic (0.1)": {"Convergence time": 29.0, "Transmission instants": 251}}
    results, runs = {}, {}
    for delta in (0.1, 0.2):
        table = example("example-3.1", {"controller.delta": delta})
        res = run_table(table, opts, f"Example 3.1, periodic, delta = {delta}")
        row = "Periodic (0.1)" if delta == 0.1 else "Periodic (0.1) [delta = 0.2]"
        results[row] = {"Convergence time": round_or_none(res.metrics["convergence_time"]),
                        "Transmission instants": res.metrics["transmissions"]}
        runs[row] = res
    results["Algorithm 3.1"] = {"Convergence time": NOT_YET, "Transmission instants": NOT_YET}
    notes = [
        "thesis-notes: the text gives delta = 0.2 but a transmission interval of 3.0 = M delta "
        "(delta = 0.1), and the periodic column 'with 0.1' has 251 instants in [0, 50], which "
        "is sampling every 0.2.  Both readings are run; 251 is reproduced by delta = 0.2.",
        "No input constraint is stated; P_f (3.20) and epsilon = 1 are used as printed (they "
        "satisfy Assumption 3.1 for both deltas).",
    ]
    figures = []
    if opts.plots is not None:
        path = str(opts.plots / "table-3.1-periodic.png")
        plot_comparison(runs, path, title="Example 3.1: periodic MPC, delta = 0.1 and 0.2")
        figures.append(path)
    return TargetResult("table-3.1", "", "table", results, thesis,
                        settings={"scenario": example("example-3.1")}, notes=notes,
                        figures=figures, runs=runs)


@register_target("table-3.2", "Table 3.2 (Example 3.2, cart-pendulum l = 2): convergence time "
                              "and transmission instants in [0, 30]")
def table_3_2(opts: TargetOptions) -> TargetResult:
    thesis = {"Algorithm 3.1": {"Convergence time": 20.1, "Transmission instants": 15},
              "Periodic (0.1)": {"Convergence time": 17.8, "Transmission instants": 301}}
    table = example("example-3.2")
    res = run_table(table, opts, "Example 3.2, periodic, delta = 0.1")
    results = {"Periodic (0.1)": {"Convergence time": round_or_none(res.metrics[
                   "convergence_time"]), "Transmission instants": res.metrics["transmissions"]},
               "Algorithm 3.1": {"Convergence time": NOT_YET, "Transmission instants": NOT_YET}}
    notes = [
        "Q = I4 (the thesis prints I2 for a four-state plant).",
        "The printed P_f (3.22) does not satisfy Assumption 3.1 for this plant (the decrease "
        "(3.10) fails along one direction: residual eigenvalue +16.5), so P_f and K are the "
        "sampled-data LQR (DARE with the blocks of Gamma(0.1)); epsilon = 0.01 as printed.  "
        "This terminal cost is smaller than the printed one, and the periodic loop converges "
        "faster than the thesis's 17.8.",
    ]
    figures = []
    if opts.plots is not None:
        path = str(opts.plots / "table-3.2-periodic.png")
        plot_comparison({"Periodic (0.1)": res}, path, title="Example 3.2: periodic MPC")
        figures.append(path)
    return TargetResult("table-3.2", "", "table", results, thesis,
                        settings={"scenario": table}, notes=notes, figures=figures,
                        runs={"Periodic (0.1)": res})
