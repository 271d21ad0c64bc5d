"""Chapter 4 targets: Examples 4.1 (cart-pendulum, l = 3) and 4.2 (unicycle) under
Algorithm 4.2, the periodic baseline, and Algorithm 3.1 (Tables 4.1-4.3, Figs. 4.5-4.13).

**L_J.**  Sound constants make (4.26) extremely conservative here: L_J of (4.17) grows like
e^{L_phi T_p} (1e20 for Example 4.1, 1e7 for Example 4.2), and the first interval of
Algorithm 4.2 shrinks accordingly (reported as "[sound constants]": the check before sending
then lengthens the intervals to the ones it verifies, at least the OCP grid).  The closed loops
run with the default ``L_J = "local"`` (:mod:`apmpc.numerics.value_bounds`): at every decision
the largest ||grad J*|| along the prediction up to t_{k+1} (from the OCP's multipliers) plus
the ball of radius E_x, with Theorem 4.1's decrease verified before sending and checked again
at the next report.  The global estimate of the previous
releases (one value along the first prediction, ``"estimate"``) is kept as a row, so that
each choice's effect on the count is visible.
"""

from __future__ import annotations

import itertools
import math
from typing import Any

import numpy as np

from ..loop.result import Result
from ..numerics.lipschitz import lipschitz_value_function
from ..numerics.sample_selection import h_x
from ..plotting import plot_series, plot_vehicle_path
from ..scenario.loading import scenario_from_dict
from ..scenario.thesis_examples import ALG_4_2_EX_4_1, ALG_4_2_EX_4_2, example
from ..strategies.adaptive_samples import AdaptiveSamples
from .base import MATCH_TOLERANCE, TargetOptions, TargetResult, claim, register_target
from .common import (
    comparison_figure,
    round_or_none,
    table_figures,
    trajectory_target,
    transmissions_until,
)
from .runs import run_table, run_tables

LOCAL_NOTE = ("Algorithm 4.2 runs with its defaults: L_J local per decision (the largest "
              "||grad J*|| along the prediction to t_k+1 from the OCP's multipliers, plus the "
              "ball of radius E_x), Theorem 4.1's decrease checked at every report, Remark "
              "4.3's K_u*(t_k), the sharp error bound (half of (4.24) as printed), no floor, "
              "and every interval verified before sending: Theorem 4.1's decrease evaluated "
              "at the state predicted under the samples sent (the interval of (4.26) first, "
              "then up to twice it (at least delta), or shorter ones down to delta, by "
              "bisection).")
#: The rows of Tables 4.1 and 4.2 that vary those defaults (only the targets with the rows).
VARIANTS_NOTE = ("[global estimate of L_J] is the previous default (one L_J, the largest "
                 "||grad J*|| along the first prediction); [printed (4.24)] uses the printed "
                 "factor 2; [sound constants] uses (4.17).")


# the settings of Algorithm 4.2 before the local L_J: one global estimate of L_J, (4.24) as
# printed, the constant K_u and no floor (the thesis's algorithm with an estimated L_J)
PREVIOUS_DEFAULT = {"controller.L_J": "estimate", "controller.error_bound": "printed",
                    "controller.adaptive_K_u": False, "controller.min_interval": 0.0}


def _alg42(name: str, over: dict[str, Any], **extra: Any) -> dict[str, Any]:
    return example(name, {**over, **extra})


def _sound(table: dict[str, Any], opts: TargetOptions, label: str
           ) -> tuple[dict[str, Any], str]:
    """Algorithm 4.2 with the sound constants of (4.17): the first interval (4.26) admits at
    x0, the one the check before sending verified there, the transmissions of the closed loop,
    and a note with the constants."""
    res = _sound_run(table, opts, label)
    first = res.decisions[0]["certificate"]
    c = res.constants
    condition = float(first["a_priori"]["condition_interval"])
    sent = float(np.sum(first["intervals"]))
    note = ("Sound constants over the region " + str(table["controller"]["region"]) + ": "
            + ", ".join(f"{k} = {c[k]:.4g}" for k in ("L_phi", "L_G", "L_F", "L_Vf", "L_J"))
            + f"; (4.26) admits {condition:.3g} s at x0, and the check before sending "
              f"verified {sent:.3g} s ({first['a_priori']['interval_bound']}).")
    return {"first interval (4.26)": condition, "first interval sent": sent,
            **_row_until(res)}, note


def _sound_run(table: dict[str, Any], opts: TargetOptions, label: str) -> Result:
    """The run of ``table`` with the sound constants of (4.17) (computed once)."""
    sound = {**table, "controller": {**table["controller"], "L_J": "sound"}}
    return run_table(sound, opts, label + " [sound constants]")


def decrease_summary(res: Result) -> dict[str, Any]:
    """The decrease checks of a run of Algorithm 4.2: how many decisions were verified before
    sending, how many after-the-fact checks there were and how many held, the range of the L_J
    used, and the decisions at the floor."""
    mpc = [d["certificate"] for d in res.decisions if d["mode"] == "mpc"]
    checks = [d["certificate"]["decrease_check"] for d in res.decisions
              if d["certificate"].get("decrease_check") is not None]
    L_J = [c["L_J"] for c in mpc]
    return {"verified before sending": sum(
                1 for c in mpc if c.get("a_priori", {}).get("verified_before_sending")),
            "decrease checks": len(checks),
            "checks held": sum(1 for c in checks if c["holds"]),
            "L_J range": [round(min(L_J), 4), round(max(L_J), 4)] if L_J else None,
            "floored decisions": sum(1 for c in mpc if "floor" in c)}


def _ex41(opts: TargetOptions) -> dict[str, Any]:
    periodic = run_table(example("example-4.1"), opts, "Example 4.1, periodic, delta = 0.1")
    alg = run_table(_alg42("example-4.1", ALG_4_2_EX_4_1), opts,
                    "Example 4.1, Algorithm 4.2")
    return {"periodic": periodic, "alg42": alg, "periodic_table": example("example-4.1")}


@register_target("table-4.1", "Table 4.1 (Example 4.1, cart-pendulum l = 3): convergence time "
                              "and transmission instants",
                 seconds=25.5)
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
    variants: dict[str, dict[str, Any]] = {
        "Algorithm 4.2 [printed epsilon = 0.43, epsilon_f = 0.2]": {
            "terminal.epsilon": 0.43, "terminal.epsilon_f": 0.2},
        "Algorithm 4.2 [global estimate of L_J]": {"controller.L_J": "estimate"},
        "Algorithm 4.2 [printed (4.24)]": {"controller.error_bound": "printed"},
        "Algorithm 4.2 [constant K_u]": {"controller.adaptive_K_u": False},
        "Algorithm 4.2 [previous default]": PREVIOUS_DEFAULT,
        "Algorithm 4.2 [previous default, printed epsilon]": {
            **PREVIOUS_DEFAULT, "terminal.epsilon": 0.43, "terminal.epsilon_f": 0.2},
    }
    runs: dict[str, Result] = {"Algorithm 4.2": r["alg42"], "Periodic (0.1)": r["periodic"],
                               "Algorithm 3.1": alg31}
    for row, over in variants.items():
        runs[row] = run_table(_alg42("example-4.1", {**ALG_4_2_EX_4_1, **over}), opts,
                              f"Example 4.1, {row}")
    results: dict[str, Any] = {}
    for row, res in runs.items():
        conv = res.metrics["convergence_time"]
        results[row] = {"Convergence time": round_or_none(conv),
                        "Transmission instants": res.metrics["transmissions"],
                        "until convergence": transmissions_until(res, conv),
                        "entry into Phi": round_or_none(res.metrics["terminal_entry_time"])}
        if res.strategy == "adaptive-samples":
            results[row] |= decrease_summary(res)
    results["Algorithm 4.2 [sound constants]"], sound = _sound(
        _alg42("example-4.1", ALG_4_2_EX_4_1), opts, "Example 4.1, Algorithm 4.2")
    notes = [LOCAL_NOTE, VARIANTS_NOTE, sound,
             "docs/thesis-notes.md: 201 instants 'during [0, 30]' does not fit sampling every 0.1 "
             "(301 in [0, 30]); the count until convergence is given too.",
             "The dual mode runs K x at the plant once x is in Phi (Remark 4.1, second option): "
             "no transmissions follow.",
             "The printed P_f (4.44) violates Assumption 4.2 for l = 3; see the scenario's "
             "description.  The default run uses that P (A_K'P + P A_K = -2 (Q + K'RK)) with "
             "epsilon = 4.0; [printed epsilon] keeps the same P with the printed epsilon = 0.43 "
             "and epsilon_f = 0.2: Phi is entered later, so more transmissions precede it.",
             "Algorithm 3.1 runs on the same plant (l = 3; the thesis's column repeats Table "
             "3.2, l = 2)."]
    figures = table_figures(opts, "table-4.1", results, thesis, {
        **runs, "Algorithm 4.2 [sound constants]": _sound_run(
            _alg42("example-4.1", ALG_4_2_EX_4_1), opts, "Example 4.1, Algorithm 4.2")},
        "Table 4.1: Example 4.1")
    return TargetResult("table-4.1", "", "table", results, thesis, notes=notes,
                        figures=figures, runs=runs,
                        reason="local L_J and the check before sending double each interval; "
                               "201 misfits 0.1",
                        settings={"algorithm_4_2": _alg42("example-4.1", ALG_4_2_EX_4_1),
                                  "periodic": r["periodic_table"], "algorithm_3_1": alg31_t,
                                  "variants": variants})


def _traj41(name: str, states: list[int] | None, opts: TargetOptions, title: str
            ) -> TargetResult:
    r = _ex41(opts)
    return trajectory_target(name, {"Algorithm 4.2": r["alg42"],
                                     "Periodic (0.1)": r["periodic"]},
                              states, states is None, opts, title, [LOCAL_NOTE], {})


@register_target("fig-4.5", "Fig. 4.5 (Example 4.1): x1 and x2, Algorithm 4.2 and periodic",
                 seconds=0.0)
def fig_4_5(opts: TargetOptions) -> TargetResult:
    return _traj41("fig-4.5", [0, 1], opts, "Fig. 4.5: Example 4.1, x1 and x2")


@register_target("fig-4.6", "Fig. 4.6 (Example 4.1): x3 and x4, Algorithm 4.2 and periodic",
                 seconds=0.0)
def fig_4_6(opts: TargetOptions) -> TargetResult:
    return _traj41("fig-4.6", [2, 3], opts, "Fig. 4.6: Example 4.1, x3 and x4")


@register_target("fig-4.7", "Fig. 4.7 (Example 4.1): applied inputs",
                 seconds=0.0)
def fig_4_7(opts: TargetOptions) -> TargetResult:
    return _traj41("fig-4.7", None, opts, "Fig. 4.7: Example 4.1, inputs")


def _periodic_41(delta: float, sampled_data: bool) -> tuple[dict[str, Any], str]:
    """Periodic MPC on Example 4.1 with interval delta over [0, 60]: (table, label)."""
    over: dict[str, Any] = {"controller.delta": delta, "simulation.duration": 60.0,
                            "simulation.output_step": 0.05}
    if sampled_data:      # the OCP on the delta grid with a held input (T_p / delta intervals)
        over |= {"controller.intervals": round(10.0 / delta),
                 "controller.parametrization": "hold", "constraints.du_max": None}
        label = f"Example 4.1, periodic, OCP grid = hold = {delta:g}"
    else:                 # the OCP on its 0.1 grid, u*(t_k) held for delta
        over |= {"controller.intervals": 100}
        label = f"Example 4.1, periodic, u*(t_k) held for {delta:g}"
    return example("example-4.1", over), label


def _converges(delta: float, opts: TargetOptions, sampled_data: bool) -> bool:
    """Periodic MPC with interval delta: does ||x(60)|| reach 1e-3 without failures?"""
    table, label = _periodic_41(delta, sampled_data)
    res = run_table(table, opts, label)
    return bool(not res.failures and np.linalg.norm(res.x[-1]) <= 1e-3)


@register_target("critical-interval-4.1", "Example 4.1: the largest periodic interval that "
                                          "still stabilises (the thesis finds about 2.5)",
                 seconds=202.6)
def critical_interval(opts: TargetOptions) -> TargetResult:
    # reading 1: the OCP's grid is delta (T_p / delta intervals, input held on each)
    divisors = [10.0 / n for n in (20, 10, 8, 5, 4, 3, 2)]
    run_tables([_periodic_41(d, True) for d in divisors], opts)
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
    found = max(good) if good else None
    return TargetResult("critical-interval-4.1", "", "figure", results,
                        {"critical interval": 2.5}, notes=notes, verdict=claim(
                            found is not None and abs(found - 2.5) <= MATCH_TOLERANCE * 2.5,
                            f"critical interval {found} with the OCP on the delta grid "
                            "(about 2.5 in the thesis)"))


def _ex42(opts: TargetOptions, N: int = 1, duration: float | None = None) -> dict[str, Any]:
    periodic = run_table(example("example-4.2"), opts, "Example 4.2, periodic, delta = 0.1")
    extra: dict[str, Any] = {"controller.N": N}
    if duration is not None:
        extra |= {"simulation.duration": duration, "simulation.output_step": 0.05}
    alg = run_table(_alg42("example-4.2", ALG_4_2_EX_4_2, **extra), opts,
                    f"Example 4.2, Algorithm 4.2, N = {N}")
    return {"periodic": periodic, "alg42": alg}


# Example 4.2's printed constants and the first transmission the text reports (t = 1.1)
PRINTED_EX_4_2 = {"L_phi": 2.0 * math.sqrt(2.0), "L_G": 1.0, "first transmission": 1.1}


def _implied_LJ() -> tuple[float, float]:
    """The L_J for which (4.26) with Example 4.2's printed L_phi = sqrt(2) v_max and L_G = 1
    places the first transmission at 1.1: sigma int_0^1.1 F(x*, u*) / E_x(1.1); and (4.17)
    with the printed L_phi and the sound L_F, L_Vf, for comparison."""
    sc = scenario_from_dict(_alg42("example-4.2", ALG_4_2_EX_4_2), source="<example-4.2>")
    s = sc.strategy
    assert isinstance(s, AdaptiveSamples)
    t1 = PRINTED_EX_4_2["first transmission"]
    E = float(h_x(t1, s.K_u, PRINTED_EX_4_2["L_G"], PRINTED_EX_4_2["L_phi"]))
    c = s.lipschitz
    formula = lipschitz_value_function(c["L_F"], c["L_Vf"], PRINTED_EX_4_2["L_phi"], s.horizon)
    return s.sigma * float(s.ocp.solve(sc.x0).running_cost(t1)) / E, formula


def _ex42_printed(opts: TargetOptions, LJ: float, N: int) -> Result:
    return run_table(example("example-4.2", {
        **ALG_4_2_EX_4_2, "controller.N": N, "controller.L_J": LJ,
        "controller.L_phi": PRINTED_EX_4_2["L_phi"], "controller.L_G": PRINTED_EX_4_2["L_G"],
        "controller.error_bound": "printed", "controller.adaptive_K_u": False}),
        opts, f"Example 4.2, Algorithm 4.2, N = {N}, printed L_phi, L_G, implied L_J")


def _printed_note(LJ: tuple[float, float]) -> str:
    return (f"[printed constants]: L_phi = {PRINTED_EX_4_2['L_phi']:.4g} and L_G = 1 as printed, "
            f"and L_J = {LJ[0]:.4g}, the value for which (4.26) puts the first transmission at "
            "1.1 as the text of Fig. 4.10 reports (computed from this OCP at x0, with (4.24) as "
            "printed and the constant K_u); the thesis "
            f"does not print its L_J, and (4.17) with the printed L_phi gives {LJ[1]:.2g}.")


UNTIL_NOTE = ("counted until the convergence time, which is not reached (see 'transmissions "
              "until entry')")


def _stalled(res: Result, local: bool) -> str:
    """Why a unicycle run does not reach ||chi|| <= 1e-3 (Table 4.2's convergence cells)."""
    why = ("the unicycle's local controller keeps Phi invariant but cannot remove a lateral "
           "offset (no smooth feedback can; docs/thesis-notes.md)" if local else
           "with no local controller the NMPC stalls the same way (a sideways manoeuvre "
           "costs more than the offset)")
    return f"||chi|| stays above 1e-3 to t = {res.t[-1]:g} (column final ||chi||): {why}"


def _explain_stalls(target: TargetResult, runs: dict[str, Result]) -> None:
    """The footnotes of the unicycle's convergence cells that are not reached, and the
    offset each such row keeps to the end (a column "final ||chi||")."""
    for row, res in runs.items():
        cells = target.results[row]
        if cells.get("Convergence time") is None:
            cells.setdefault("final ||chi||", float(np.linalg.norm(res.x[-1])))
            target.footnote(row, "Convergence time",
                            _stalled(res, res.strategy == "adaptive-samples"))
            if "Transmission instants" in cells and cells["Transmission instants"] is None:
                target.footnote(row, "Transmission instants", UNTIL_NOTE)


def _row_until(res: Result) -> dict[str, Any]:
    conv = res.metrics["convergence_time"]
    entry = res.metrics["terminal_entry_time"]
    return {"Convergence time": round_or_none(conv),
            "Transmission instants": transmissions_until(res, conv),
            "entry into Phi": round_or_none(entry),
            "transmissions until entry": transmissions_until(res, entry)}


@register_target("table-4.2", "Table 4.2 (Example 4.2, unicycle): convergence time and "
                              "transmission instants until convergence",
                 seconds=21.6)
def table_4_2(opts: TargetOptions) -> TargetResult:
    thesis = {"Algorithm 4.2": {"Convergence time": 8.9, "Transmission instants": 11},
              "Periodic (0.1)": {"Convergence time": 7.2, "Transmission instants": 72}}
    r = _ex42(opts)
    p088 = run_table(example("example-4.2", {"controller.delta": 0.88,
                                             "controller.intervals": 60}), opts,
                     "Example 4.2, periodic, delta = 0.88")
    estimate = run_table(_alg42("example-4.2", {**ALG_4_2_EX_4_2, "controller.L_J": "estimate"}),
                         opts, "Example 4.2, Algorithm 4.2 [global estimate of L_J]")
    printed_bound = run_table(_alg42("example-4.2", {**ALG_4_2_EX_4_2,
                                                     "controller.error_bound": "printed"}),
                              opts, "Example 4.2, Algorithm 4.2 [printed (4.24)]")
    sound_row, sound = _sound(_alg42("example-4.2", ALG_4_2_EX_4_2), opts,
                              "Example 4.2, Algorithm 4.2")
    results = {"Algorithm 4.2": _row_until(r["alg42"]) | decrease_summary(r["alg42"]),
               "Periodic (0.1)": _row_until(r["periodic"]),
               "Periodic (0.88)": {**_row_until(p088),
                                   "final ||chi||": float(np.linalg.norm(p088.x[-1]))},
               "Algorithm 4.2 [global estimate of L_J]": _row_until(estimate)
               | decrease_summary(estimate),
               "Algorithm 4.2 [printed (4.24)]": _row_until(printed_bound)
               | decrease_summary(printed_bound),
               "Algorithm 4.2 [sound constants]": sound_row}
    LJ = _implied_LJ()
    printed = _ex42_printed(opts, LJ[0], 1)
    results["Algorithm 4.2 [printed constants]"] = {
        **_row_until(printed), "first interval": float(
            printed.decisions[0]["certificate"]["intervals"][0])}
    notes = [LOCAL_NOTE, VARIANTS_NOTE, sound, _printed_note(LJ),
             "Counts until the convergence time, as the thesis counts them; 'not reached' "
             "where ||chi|| <= 1e-3 is not reached.  The unicycle's local controller "
             "(apmpc.models.plants.unicycle_local_controller) keeps Phi invariant but cannot "
             "remove a lateral offset (no smooth controller can satisfy Assumption 4.2 with "
             "V_f = chi'chi), so the entry into Phi and the transmissions until then are given.",
             "The periodic runs have no local controller (the OCP is solved every delta)."]
    figures = []
    if opts.plots is not None:
        for name, runs in (("fig-4.9", {"Algorithm 4.2": r["alg42"]}),
                           ("fig-4.11", {"Periodic (0.88)": p088}),
                           ("fig-4.12", {"Periodic (0.1)": r["periodic"]})):
            path = opts.figure_path(name)
            plot_vehicle_path(runs, path, title=f"{name}: Example 4.2")
            figures.append(path)
        figures += comparison_figure(opts, "fig-4.10.png", {"Algorithm 4.2": r["alg42"]},
                                     title="Fig. 4.10: Example 4.2, inputs", states=[])
        figures += table_figures(opts, "table-4.2", results, thesis, {
            "Algorithm 4.2": r["alg42"], "Periodic (0.1)": r["periodic"],
            "Periodic (0.88)": p088, "Algorithm 4.2 [global estimate of L_J]": estimate,
            "Algorithm 4.2 [printed (4.24)]": printed_bound,
            "Algorithm 4.2 [sound constants]": _sound_run(
                _alg42("example-4.2", ALG_4_2_EX_4_2), opts, "Example 4.2, Algorithm 4.2"),
            "Algorithm 4.2 [printed constants]": printed}, "Table 4.2: Example 4.2",
            paths=True)
    out = TargetResult("table-4.2", "", "table", results, thesis, notes=notes,
                       reason="||chi|| <= 1e-3 is out of reach with the unicycle's local "
                              "controller (footnotes)",
                       figures=figures, runs={"Algorithm 4.2": r["alg42"],
                                              "Periodic (0.1)": r["periodic"],
                                              "Periodic (0.88)": p088,
                                              "Algorithm 4.2 [global estimate of L_J]":
                                                  estimate,
                                              "Algorithm 4.2 [printed (4.24)]": printed_bound},
                       settings={"algorithm_4_2": _alg42("example-4.2", ALG_4_2_EX_4_2),
                                 "periodic": example("example-4.2")})
    _explain_stalls(out, {**out.runs, "Algorithm 4.2 [printed constants]": printed,
                          "Algorithm 4.2 [sound constants]": _sound_run(
                              _alg42("example-4.2", ALG_4_2_EX_4_2), opts,
                              "Example 4.2, Algorithm 4.2")})
    p088_chi = results["Periodic (0.88)"]["final ||chi||"]
    if results["Periodic (0.88)"]["Convergence time"] is None:
        out.footnote("Periodic (0.88)", "Convergence time",
                     f"does not converge, as in the thesis (Fig. 4.11): ||chi|| = "
                     f"{p088_chi:.2g} at t = {p088.t[-1]:g}")
    return out


@register_target("table-4.3", "Table 4.3 (Example 4.2): convergence time and transmission "
                              "instants in [0, 10] for N = 1 and N = 5",
                 seconds=5.7)
def table_4_3(opts: TargetOptions) -> TargetResult:
    thesis = {"Algorithm 4.2 (N = 1)": {"Convergence time": 9.7, "Transmission instants": 12},
              "Algorithm 4.2 (N = 5)": {"Convergence time": 9.8, "Transmission instants": 7}}
    results = {}
    runs = {}
    LJ = _implied_LJ()
    for N in (1, 5):
        for tag, res in (("", _ex42(opts, N=N)["alg42"]),
                         (" [printed constants]", _ex42_printed(opts, LJ[0], N))):
            label = f"Algorithm 4.2 (N = {N}){tag}"
            runs[label] = res
            results[label] = {
                "Convergence time": round_or_none(res.metrics["convergence_time"]),
                "Transmission instants": sum(1 for t in set(res.report_times)
                                             if t <= 10.0 + 1e-9),
                "entry into Phi": round_or_none(res.metrics["terminal_entry_time"])}
    figures = table_figures(opts, "table-4.3", results, thesis, runs,
                            "Table 4.3: Example 4.2", paths=True)
    out = TargetResult("table-4.3", "", "table", results, thesis, figures=figures,
                       notes=[LOCAL_NOTE, _printed_note(LJ)], runs=runs,
                       reason="||chi|| <= 1e-3 is out of reach (Table 4.2); the local L_J "
                              "sends fewer packets",
                       settings={"algorithm_4_2": _alg42("example-4.2", ALG_4_2_EX_4_2),
                                 "N": [1, 5]})
    _explain_stalls(out, runs)
    return out


@register_target("fig-4.13", "Fig. 4.13 (Example 4.2): transmission instants in [0, 100] "
                             "against N = 1..100",
                 seconds=280.5)
def fig_4_13(opts: TargetOptions) -> TargetResult:
    Ns = list(range(1, 101))
    run_table(example("example-4.2"), opts, "Example 4.2, periodic, delta = 0.1")
    runs = run_tables([(_alg42("example-4.2", ALG_4_2_EX_4_2, **{
        "controller.N": N, "simulation.duration": 100.0, "simulation.output_step": 0.05}),
        f"Example 4.2, Algorithm 4.2, N = {N}") for N in Ns], opts)
    counts = [sum(1 for t in set(res.report_times) if t <= 100.0 + 1e-9) for res in runs]
    figures = []
    if opts.plots is not None:
        path = opts.figure_path("fig-4.13")
        plot_series(Ns, {"Example 4.2": counts}, path, xlabel="N",
                    ylabel="transmission instants in [0, 100]", bars=True)
        figures.append(path)
    increases = sum(1 for a, b in itertools.pairwise(counts) if b > a)
    notes = [LOCAL_NOTE, f"The count increases from N to N + 1 at {increases} of 99 steps "
             "(the thesis: it tends to decrease with N)."]
    return TargetResult("fig-4.13", "", "figure", {"N": Ns, "transmissions": counts},
                        {"trend": "fewer transmissions for larger N"}, notes=notes,
                        figures=figures, verdict=claim(
                            counts[-1] < counts[0],
                            f"{counts[0]} at N = 1, {counts[-1]} at N = 100; the count "
                            f"increases at {increases} of 99 steps"))
