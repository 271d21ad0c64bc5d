"""Chapter 4 targets: Examples 4.1 (cart-pendulum, l = 3) and 4.2 (unicycle) under
Algorithm 4.2, the periodic baseline, and Algorithm 3.1 (Tables 4.1-4.3, Figs. 4.5-4.13).

**L_J.**  Sound constants make (4.26) extremely conservative here: L_J of (4.17) grows like
e^{L_phi T_p} (1e20 for Example 4.1, 1e7 for Example 4.2), and the first interval of
Algorithm 4.2 shrinks accordingly (reported as "[sound constants]").  The closed loops are
therefore run with ``L_J = "estimate"``: the largest ||grad J*(x)|| along the first optimal
prediction (the gradient from the OCP's multipliers), a local Lipschitz constant of J* near the
trajectories the trigger compares -- not a bound.
"""

from __future__ import annotations

import itertools
import math
from typing import Any

import numpy as np

from ..lipschitz import lipschitz_value_function
from ..plotting import plot_series, plot_vehicle_path
from ..sample_selection import h_x
from ..scenario import scenario_from_dict
from ..simulate import Result
from . import TargetOptions, TargetResult, register_target
from .common import (
    comparison_figure,
    round_or_none,
    run_table,
    trajectory_target,
    transmissions_until,
)
from .examples import ALG_4_2_EX_4_1, ALG_4_2_EX_4_2, example

ESTIMATE_NOTE = ("L_J is estimated as the largest ||grad J*(x)|| along the first optimal "
                 "prediction (L_J = \"estimate\", see the module docstring); with the sound "
                 "constants of (4.17) the first interval of Algorithm 4.2 is the one reported in "
                 "the row [sound constants].")


def _sound_first_interval(table: dict[str, Any]) -> tuple[dict[str, Any], str]:
    """Algorithm 4.2 with the sound constants: the first interval at x0 (a table row) and a
    note with the constants."""
    sc = scenario_from_dict(table, source=f"<{table['name']}>")
    packet = sc.strategy.decide(0.0, sc.x0)
    c = sc.strategy.lipschitz
    note = ("Sound constants over the region " + str(table["controller"]["region"]) + ": "
            + ", ".join(f"{k} = {c[k]:.4g}" for k in ("L_phi", "L_G", "L_F", "L_Vf", "L_J")))
    return {"first interval": float(packet.certificate["intervals"][0])}, note


def _alg42(name: str, over: dict[str, Any], **extra: Any) -> dict[str, Any]:
    return example(name, {**over, "controller.L_J": "estimate", **extra})


def _estimated(res: Result) -> float:
    return float(res.constants["L_J"])


def _ex41(opts: TargetOptions) -> dict[str, Any]:
    periodic = run_table(example("example-4.1"), opts, "Example 4.1, periodic, delta = 0.1")
    alg = run_table(_alg42("example-4.1", ALG_4_2_EX_4_1), opts,
                    "Example 4.1, Algorithm 4.2 (estimated L_J)")
    return {"periodic": periodic, "alg42": alg, "L_J": _estimated(alg),
            "periodic_table": example("example-4.1")}


@register_target("table-4.1", "Table 4.1 (Example 4.1, cart-pendulum l = 3): convergence time "
                              "and transmission instants")
def table_4_1(opts: TargetOptions) -> TargetResult:
    thesis = {"Algorithm 4.2": {"Convergence time": 16.23, "Transmission instants": 74},
              "Periodic (0.1)": {"Convergence time": 16.24, "Transmission instants": 201},
              "Algorithm 3.1": {"Convergence time": 20.1, "Transmission instants": 15}}
    r = _ex41(opts)
    alg31_t = example("example-4.1", {
        "controller.strategy": "multiple-discretizations", "controller.ocp": None,
        "controller.M": 30, "controller.beta": 1.0, "controller.gamma": 0.5,
        "constraints.du_max": None, "terminal.epsilon": 0.01, "terminal.epsilon_f": None})
    alg31 = run_table(alg31_t, opts, "Example 4.1's plant, Algorithm 3.1")
    results: dict[str, Any] = {}
    for row, res in (("Algorithm 4.2 [estimated L_J]", r["alg42"]),
                     ("Periodic (0.1)", r["periodic"]), ("Algorithm 3.1", alg31)):
        conv = res.metrics["convergence_time"]
        results[row] = {"Convergence time": round_or_none(conv),
                        "Transmission instants": res.metrics["transmissions"],
                        "until convergence": transmissions_until(res, conv)}
    results["Algorithm 4.2 [sound constants]"], sound = _sound_first_interval(
        example("example-4.1", ALG_4_2_EX_4_1))
    notes = [ESTIMATE_NOTE + f"  Estimated L_J = {r['L_J']:.4g}.", sound,
             "thesis-notes: 201 instants 'during [0, 30]' does not fit sampling every 0.1 "
             "(301 in [0, 30]); the count until convergence is given too.",
             "The dual mode runs K x at the plant once x is in Phi (Remark 4.1, second option): "
             "no transmissions follow.",
             "The printed P_f (4.44) violates Assumption 4.2 for l = 3; see the scenario's "
             "description.  Algorithm 3.1 runs on the same plant (l = 3; the thesis's column "
             "repeats Table 3.2, l = 2)."]
    figures = comparison_figure(opts, "table-4.1.png", {"Algorithm 4.2": r["alg42"],
                                                        "Periodic (0.1)": r["periodic"]},
                                title="Example 4.1")
    return TargetResult("table-4.1", "", "table", results, thesis, notes=notes,
                        figures=figures, runs={"Algorithm 4.2": r["alg42"],
                                               "Periodic (0.1)": r["periodic"],
                                               "Algorithm 3.1": alg31},
                        settings={"algorithm_4_2": _alg42("example-4.1", ALG_4_2_EX_4_1),
                                  "periodic": r["periodic_table"], "algorithm_3_1": alg31_t})


def _traj41(name: str, states: list[int] | None, opts: TargetOptions, title: str
            ) -> TargetResult:
    r = _ex41(opts)
    return trajectory_target(name, {"Algorithm 4.2": r["alg42"],
                                     "Periodic (0.1)": r["periodic"]},
                              states, states is None, opts, title, [ESTIMATE_NOTE], {})


@register_target("fig-4.5", "Fig. 4.5 (Example 4.1): x1 and x2, Algorithm 4.2 and periodic")
def fig_4_5(opts: TargetOptions) -> TargetResult:
    return _traj41("fig-4.5", [0, 1], opts, "Fig. 4.5: Example 4.1, x1 and x2")


@register_target("fig-4.6", "Fig. 4.6 (Example 4.1): x3 and x4, Algorithm 4.2 and periodic")
def fig_4_6(opts: TargetOptions) -> TargetResult:
    return _traj41("fig-4.6", [2, 3], opts, "Fig. 4.6: Example 4.1, x3 and x4")


@register_target("fig-4.7", "Fig. 4.7 (Example 4.1): applied inputs")
def fig_4_7(opts: TargetOptions) -> TargetResult:
    return _traj41("fig-4.7", None, opts, "Fig. 4.7: Example 4.1, inputs")


def _converges(delta: float, opts: TargetOptions, sampled_data: bool,
               duration: float = 60.0) -> bool:
    """Periodic MPC with interval delta: does ||x(60)|| reach 1e-3 without failures?"""
    over: dict[str, Any] = {"controller.delta": delta, "simulation.duration": duration,
                            "simulation.output_step": 0.05}
    if sampled_data:      # the OCP on the delta grid with a held input (T_p / delta intervals)
        over |= {"controller.intervals": round(10.0 / delta),
                 "controller.parametrization": "hold", "constraints.du_max": None}
        label = f"Example 4.1, periodic, OCP grid = hold = {delta:g}"
    else:                 # the OCP on its 0.1 grid, u*(t_k) held for delta
        over |= {"controller.intervals": 100}
        label = f"Example 4.1, periodic, u*(t_k) held for {delta:g}"
    res = run_table(example("example-4.1", over), opts, label)
    return bool(not res.failures and np.linalg.norm(res.x[-1]) <= 1e-3)


@register_target("critical-interval-4.1", "Example 4.1: the largest periodic interval that "
                                          "still stabilises (the thesis finds about 2.5)")
def critical_interval(opts: TargetOptions) -> TargetResult:
    # reading 1: the OCP's grid is delta (T_p / delta intervals, input held on each)
    divisors = [10.0 / n for n in (20, 10, 8, 5, 4, 3, 2)]
    sampled = {round(d, 4): _converges(d, opts, True) for d in divisors}
    good = [d for d, ok in sampled.items() if ok]
    # reading 2: the OCP stays on its 0.1 grid and u*(t_k) is held for delta, bisected to 0.02
    lo, hi = 0.1, 4.0
    held = {}
    while hi - lo > 0.02:
        mid = round(0.5 * (lo + hi), 4)
        held[mid] = _converges(mid, opts, False)
        lo, hi = (mid, hi) if held[mid] else (lo, mid)
    results = {"critical interval (OCP grid = delta)": max(good) if good else None,
               "converges (OCP grid = delta)": {f"{k:g}": v for k, v in sampled.items()},
               "critical interval (u*(t_k) held, OCP grid 0.1)": lo,
               "bisection (u*(t_k) held)": {f"{k:g}": v for k, v in sorted(held.items())}}
    notes = ["'converges' means ||x(60)|| <= 1e-3 without failures.  The thesis does not say "
             "how its periodic MPC is discretised for larger delta; with the OCP on the delta "
             "grid (sampled-data MPC, the input held between grid points, T_p / delta = 4 "
             "intervals at 2.5) the critical interval is the thesis's.  Holding u*(t_k) of the "
             "0.1-grid OCP for delta mismatches the model the OCP uses and loses stability much "
             "earlier."]
    return TargetResult("critical-interval-4.1", "", "figure", results,
                        {"critical interval": 2.5}, notes=notes)


def _ex42(opts: TargetOptions, N: int = 1, duration: float | None = None) -> dict[str, Any]:
    periodic = run_table(example("example-4.2"), opts, "Example 4.2, periodic, delta = 0.1")
    extra: dict[str, Any] = {"controller.N": N}
    if duration is not None:
        extra |= {"simulation.duration": duration, "simulation.output_step": 0.05}
    alg = run_table(_alg42("example-4.2", ALG_4_2_EX_4_2, **extra), opts,
                    f"Example 4.2, Algorithm 4.2, N = {N}")
    return {"periodic": periodic, "alg42": alg, "L_J": _estimated(alg)}


# Example 4.2's printed constants and the first transmission the text reports (t = 1.1)
PRINTED_EX_4_2 = {"L_phi": 2.0 * math.sqrt(2.0), "L_G": 1.0, "first transmission": 1.1}


def _implied_LJ() -> tuple[float, float]:
    """The L_J for which (4.26) with Example 4.2's printed L_phi = sqrt(2) v_max and L_G = 1
    places the first transmission at 1.1: sigma int_0^1.1 F(x*, u*) / E_x(1.1); and (4.17)
    with the printed L_phi and the sound L_F, L_Vf, for comparison."""
    sc = scenario_from_dict(_alg42("example-4.2", ALG_4_2_EX_4_2), source="<example-4.2>")
    s = sc.strategy
    t1 = PRINTED_EX_4_2["first transmission"]
    E = float(h_x(t1, s.K_u, PRINTED_EX_4_2["L_G"], PRINTED_EX_4_2["L_phi"]))
    c = s.lipschitz
    formula = lipschitz_value_function(c["L_F"], c["L_Vf"], PRINTED_EX_4_2["L_phi"], s.horizon)
    return s.sigma * float(s.ocp.solve(sc.x0).running_cost(t1)) / E, formula


def _ex42_printed(opts: TargetOptions, LJ: float, N: int) -> Result:
    return run_table(example("example-4.2", {
        **ALG_4_2_EX_4_2, "controller.N": N, "controller.L_J": LJ,
        "controller.L_phi": PRINTED_EX_4_2["L_phi"], "controller.L_G": PRINTED_EX_4_2["L_G"]}),
        opts, f"Example 4.2, Algorithm 4.2, N = {N}, printed L_phi, L_G, implied L_J")


def _printed_note(LJ: tuple[float, float]) -> str:
    return (f"[printed constants]: L_phi = {PRINTED_EX_4_2['L_phi']:.4g} and L_G = 1 as printed, "
            f"and L_J = {LJ[0]:.4g}, the value for which (4.26) puts the first transmission at "
            "1.1 as the text of Fig. 4.10 reports (computed from this OCP at x0); the thesis "
            f"does not print its L_J, and (4.17) with the printed L_phi gives {LJ[1]:.2g}.")


def _row_until(res: Result) -> dict[str, Any]:
    conv = res.metrics["convergence_time"]
    entry = res.metrics["terminal_entry_time"]
    return {"Convergence time": round_or_none(conv),
            "Transmission instants": transmissions_until(res, conv),
            "entry into Phi": round_or_none(entry),
            "transmissions until entry": transmissions_until(res, entry)}


@register_target("table-4.2", "Table 4.2 (Example 4.2, unicycle): convergence time and "
                              "transmission instants until convergence")
def table_4_2(opts: TargetOptions) -> TargetResult:
    thesis = {"Algorithm 4.2": {"Convergence time": 8.9, "Transmission instants": 11},
              "Periodic (0.1)": {"Convergence time": 7.2, "Transmission instants": 72}}
    r = _ex42(opts)
    p088 = run_table(example("example-4.2", {"controller.delta": 0.88,
                                             "controller.intervals": 60}), opts,
                     "Example 4.2, periodic, delta = 0.88")
    sound_row, sound = _sound_first_interval(example("example-4.2", ALG_4_2_EX_4_2))
    results = {"Algorithm 4.2 [estimated L_J]": _row_until(r["alg42"]),
               "Periodic (0.1)": _row_until(r["periodic"]),
               "Periodic (0.88)": {**_row_until(p088),
                                   "final ||chi||": float(np.linalg.norm(p088.x[-1]))},
               "Algorithm 4.2 [sound constants]": sound_row}
    LJ = _implied_LJ()
    printed = _ex42_printed(opts, LJ[0], 1)
    results["Algorithm 4.2 [printed constants]"] = {
        **_row_until(printed), "first interval": float(
            printed.decisions[0]["certificate"]["intervals"][0])}
    notes = [ESTIMATE_NOTE + f"  Estimated L_J = {r['L_J']:.4g}.", sound, _printed_note(LJ),
             "Counts until the convergence time, as the thesis counts them; '-' where "
             "||chi|| <= 1e-3 is not reached.  The unicycle's local controller "
             "(apmpc.models.plants.unicycle_local_controller) keeps Phi invariant but cannot "
             "remove a lateral offset (no smooth controller can satisfy Assumption 4.2 with "
             "V_f = chi'chi), so the entry into Phi and the transmissions until then are given.",
             "The periodic runs have no local controller (the OCP is solved every delta)."]
    figures = []
    if opts.plots is not None:
        for name, runs in (("fig-4.9", {"Algorithm 4.2": r["alg42"]}),
                           ("fig-4.11", {"Periodic (0.88)": p088}),
                           ("fig-4.12", {"Periodic (0.1)": r["periodic"]})):
            path = str(opts.plots / f"{name}.png")
            plot_vehicle_path(runs, path, title=f"{name}: Example 4.2")
            figures.append(path)
        figures += comparison_figure(opts, "fig-4.10.png", {"Algorithm 4.2": r["alg42"]},
                                     title="Fig. 4.10: Example 4.2, inputs", states=[],
                                     input_names=["v", "omega"])
    return TargetResult("table-4.2", "", "table", results, thesis, notes=notes,
                        figures=figures, runs={"Algorithm 4.2": r["alg42"],
                                               "Periodic (0.1)": r["periodic"],
                                               "Periodic (0.88)": p088})


@register_target("table-4.3", "Table 4.3 (Example 4.2): convergence time and transmission "
                              "instants in [0, 10] for N = 1 and N = 5")
def table_4_3(opts: TargetOptions) -> TargetResult:
    thesis = {"Algorithm 4.2 (N = 1)": {"Convergence time": 9.7, "Transmission instants": 12},
              "Algorithm 4.2 (N = 5)": {"Convergence time": 9.8, "Transmission instants": 7}}
    results = {}
    runs = {}
    LJ = _implied_LJ()
    for N in (1, 5):
        for tag, res in (("estimated L_J", _ex42(opts, N=N)["alg42"]),
                         ("printed constants", _ex42_printed(opts, LJ[0], N))):
            label = f"Algorithm 4.2 (N = {N}) [{tag}]"
            runs[label] = res
            results[label] = {
                "Convergence time": round_or_none(res.metrics["convergence_time"]),
                "Transmission instants": sum(1 for t in set(res.report_times)
                                             if t <= 10.0 + 1e-9),
                "entry into Phi": round_or_none(res.metrics["terminal_entry_time"])}
    return TargetResult("table-4.3", "", "table", results, thesis,
                        notes=[ESTIMATE_NOTE, _printed_note(LJ)], runs=runs)


@register_target("fig-4.13", "Fig. 4.13 (Example 4.2): transmission instants in [0, 100] "
                             "against N = 1..100")
def fig_4_13(opts: TargetOptions) -> TargetResult:
    Ns = list(range(1, 101))
    counts = []
    for N in Ns:
        res = _ex42(opts, N=N, duration=100.0)["alg42"]
        counts.append(sum(1 for t in set(res.report_times) if t <= 100.0 + 1e-9))
    figures = []
    if opts.plots is not None:
        path = str(opts.plots / "fig-4.13.png")
        plot_series(Ns, {"Example 4.2": counts}, path, xlabel="N",
                    ylabel="transmission instants in [0, 100]", bars=True)
        figures.append(path)
    increases = sum(1 for a, b in itertools.pairwise(counts) if b > a)
    notes = [ESTIMATE_NOTE, f"The count increases from N to N + 1 at {increases} of 99 steps "
             "(the thesis: it tends to decrease with N)."]
    return TargetResult("fig-4.13", "", "figure", {"N": Ns, "transmissions": counts},
                        {"trend": "fewer transmissions for larger N"}, notes=notes,
                        figures=figures)
