"""Chapter 4 targets: the periodic columns of Tables 4.1 and 4.2."""

from __future__ import annotations

from . import TargetOptions, TargetResult, register_target
from .common import comparison_figure, round_or_none, run_table, transmissions_until
from .examples import example

NOT_YET = "not implemented yet"


@register_target("table-4.1", "Table 4.1 (Example 4.1, cart-pendulum l = 3): convergence time "
                              "and transmission instants")
def table_4_1(opts: TargetOptions) -> TargetResult:
    thesis = {"Algorithm 4.2": {"Convergence time": 16.23, "Transmission instants": 74},
              "Periodic (0.1)": {"Convergence time": 16.24, "Transmission instants": 201},
              "Algorithm 3.1": {"Convergence time": 20.1, "Transmission instants": 15}}
    table = example("example-4.1")
    res = run_table(table, opts, "Example 4.1, periodic, delta = 0.1 (continuous-time OCP)")
    conv = res.metrics["convergence_time"]
    results = {
        "Periodic (0.1)": {"Convergence time": round_or_none(conv),
                           "Transmission instants": res.metrics["transmissions"]},
        "Periodic (0.1) [until convergence]": {"Convergence time": round_or_none(conv),
                                               "Transmission instants":
                                                   transmissions_until(res, conv)},
        "Algorithm 4.2": {"Convergence time": NOT_YET, "Transmission instants": NOT_YET},
        "Algorithm 3.1": {"Convergence time": NOT_YET, "Transmission instants": NOT_YET},
    }
    notes = [
        "The periodic baseline solves Problem 4.1 (multiple shooting on a 0.1 grid, "
        "piecewise-linear input with |du/dt| <= K_u = 1, terminal constraint x'P_f x <= "
        "epsilon_f = 0.2 with the printed P_f (4.44)) every 0.1 and holds u*(t_k).",
        "thesis-notes: 201 instants 'during [0, 30]' does not fit sampling every 0.1 (301); "
        "both the count in [0, 30] and the count until convergence are given.",
        "The Algorithm 3.1 column of the thesis repeats Table 3.2 (l = 2).",
    ]
    figures = comparison_figure(
        opts, "table-4.1-periodic.png", {"Periodic (0.1)": res},
        title="Example 4.1: periodic MPC")
    return TargetResult("table-4.1", "", "table", results, thesis, settings={"scenario": table},
                        notes=notes, figures=figures, runs={"Periodic (0.1)": res})


@register_target("table-4.2", "Table 4.2 (Example 4.2, unicycle): convergence time and "
                              "transmission instants until convergence")
def table_4_2(opts: TargetOptions) -> TargetResult:
    thesis = {"Algorithm 4.2": {"Convergence time": 8.9, "Transmission instants": 11},
              "Periodic (0.1)": {"Convergence time": 7.2, "Transmission instants": 72}}
    table = example("example-4.2")
    res = run_table(table, opts, "Example 4.2, periodic, delta = 0.1")
    conv = res.metrics["convergence_time"]
    entry = res.metrics["terminal_entry_time"]
    results = {
        "Periodic (0.1)": {"Convergence time": round_or_none(conv),
                           "Transmission instants": transmissions_until(res, conv)},
        "Periodic (0.1) [entry into Phi]": {"Convergence time": round_or_none(entry),
                                            "Transmission instants":
                                                transmissions_until(res, entry)},
        "Algorithm 4.2": {"Convergence time": NOT_YET, "Transmission instants": NOT_YET},
    }
    notes = [
        "The periodic baseline solves Problem 4.1 (T_p = 6, grid 0.1, piecewise-linear input "
        "with ||du/dt|| <= K_u = 1.5, V_f = chi'chi <= epsilon_f = 0.4) every 0.1 and holds "
        "u*(t_k), without a local controller.",
        "Without the local controller of [68] the periodic NMPC approaches the origin only "
        "slowly inside Phi (a unicycle cannot be moved sideways cheaply), so ||chi|| <= 1e-3 "
        "may not be reached within the run; the entry time into Phi is given as well.",
    ]
    figures = comparison_figure(
        opts, "table-4.2-periodic.png", {"Periodic (0.1)": res},
        title="Example 4.2: periodic MPC", state_names=["x", "y", "theta"],
        input_names=["v", "omega"])
    return TargetResult("table-4.2", "", "table", results, thesis, settings={"scenario": table},
                        notes=notes, figures=figures, runs={"Periodic (0.1)": res})
