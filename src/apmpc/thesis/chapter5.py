"""Chapter 5 targets: Examples 5.1 (linearised cart-pendulum, l = 2) and 5.2 (unicycle) under
Algorithms 5.1 and 5.2, their periodic baseline, and Algorithm 4.2 with Remark 4.5 (Tables
5.1-5.3, Figs. 5.4-5.11).

**Periodic baseline.**  The thesis does not define it.  Its Table 5.1 counts 84 transmissions
"during [0, 30]" at 0.1 with the entry into Phi at 7.96: about 80 before the entry and a few
after, so the baseline switches to the local controller in Phi like the proposed schemes.  It
is run here as Problem 5.1 solved every delta (``strategy = "variable-horizon"`` with
``period = delta``) with the same dual mode.

**Constants.**  L_phi is the sound P_f-norm bound of (5.8) (||A||_P for the LTI plant of
Example 5.1; interval branch and bound over the region for the unicycle); lambda_min(Q^_P),
w^_max, w~_max and T_0* are computed for each scenario.  The disturbances are the thesis's
(uniform in the P_f-norm ball), which exceed the computed w~_max: the runs test the schemes
beyond what Theorem 5.1 guarantees, as the thesis's own runs do (see the notes).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from ..loop.result import Result
from ..plotting import plot_vehicle_path
from ..scenario.thesis_examples import ALG_4_2_EX_4_2, example
from .base import TargetOptions, TargetResult, claim, register_target
from .common import (
    comparison_figure,
    round_or_none,
    table_figures,
    trajectory_target,
    transmissions_until,
)
from .runs import run_table

PERIODIC_NOTE = ("Periodic (delta): Problem 5.1 solved every delta with the same dual mode (the "
                 "thesis does not define its baseline; its 84 transmissions in [0, 30] at 0.1 "
                 "with the entry at 7.96 imply one).")


def _table(name: str, strategy: str, **over: Any) -> dict[str, Any]:
    extra: dict[str, Any] = {"controller.strategy": strategy}
    if strategy != "intermittent-event":
        extra["controller.gamma"] = None
    return example(name, {**extra, **over})


def _run(opts: TargetOptions, name: str, strategy: str, label: str, **over: Any) -> Result:
    return run_table(_table(name, strategy, **over), opts, label)


def _periodic(opts: TargetOptions, name: str, delta: float, **over: Any) -> Result:
    return _run(opts, name, "variable-horizon", f"{name}, periodic Problem 5.1, {delta:g}",
                **{"controller.period": delta, **over})


def _checks(res: Result) -> list[dict[str, Any]]:
    """Theorem 5.1's check of (5.13) at every MPC decision after the first."""
    return [d["certificate"]["theorem_5_1"] for d in res.decisions
            if d["mode"] == "mpc" and "theorem_5_1" in d["certificate"]]


def _theorem_5_1(res: Result) -> str:
    checks = _checks(res)
    if not checks:
        return "no second decision"
    held = sum(1 for c in checks if c["holds"])
    worst = max(c["error"] / c["bound"] for c in checks)
    return f"{held} of {len(checks)} (largest error / bound {worst:.3g})"


def _row(res: Result, T0_over_alpha: float, *, until_entry: bool,
         window: float | None = None) -> dict[str, Any]:
    c = res.constants
    entry = res.metrics["terminal_entry_time"]
    row: dict[str, Any] = {"T_0/alpha": T0_over_alpha,
                           "T_0*/alpha": round_or_none(c.get("convergence_bound")),
                           "Convergence time": round_or_none(entry)}
    if until_entry:
        row["Transmission instants"] = transmissions_until(res, entry)
    else:
        assert window is not None, "a window, or until_entry"
        row["Transmission instants"] = sum(1 for t in set(res.report_times)
                                           if t <= window + 1e-9)
        row["until the entry into Phi"] = transmissions_until(res, entry)
    row["OCP solves"] = res.metrics["ocp_solves"]
    row["Theorem 5.1 holds"] = _theorem_5_1(res)
    return row


def _explain(target: TargetResult) -> None:
    """The footnotes of Chapter 5's tables: why a check of Theorem 5.1 did not hold (the
    disturbance against w~_max), and an entry into Phi ("Convergence time") not reached."""
    for row, res in target.runs.items():
        cells = target.results.get(row, {})
        checks = _checks(res)
        if "Theorem 5.1 holds" in cells and sum(c["holds"] for c in checks) < len(checks):
            bound = (res.settings.get("disturbance") or {}).get("bound")
            w = res.constants.get("w_tilde_max")
            target.footnote(row, "Theorem 5.1 holds", (
                f"the thesis's disturbance ||w|| <= {bound:g} exceeds w~_max = {w:.2g} of "
                "(5.16): Theorem 5.1 assumes ||w|| <= w~_max, so (5.13) is not guaranteed"
                if bound is not None and w is not None and bound > w else
                "the error exceeded the bound (5.13) with ||w|| <= w~_max"))
        if "Convergence time" in cells and cells["Convergence time"] is None:
            target.footnote(row, "Convergence time",
                            f"x does not enter Phi before t = {res.t[-1]:g}")


def _constants_note(res: Result, printed: dict[str, float]) -> str:
    c = res.constants
    parts = [f"{k} = {c[k]:.3g} (thesis {printed[k]:.3g})" if k in printed
             else f"{k} = {c[k]:.3g}" for k in ("L_phi", "lambda_min", "w_hat_max",
                                              "w_tilde_max", "T0_star")]
    return "Computed constants: " + ", ".join(parts) + "."


# ---- Example 5.1 ----------------------------------------------------------------------------

PRINTED_5_1 = {"L_phi": 5.28, "w_hat_max": 2.0e-3, "w_tilde_max": 8.3e-4}
PRINTED_5_2 = {"L_phi": 2.0, "w_hat_max": 1.5e-3, "w_tilde_max": 2.0e-3}


def _ex51(opts: TargetOptions) -> dict[str, Result]:
    return {"Algorithm 5.1": _run(opts, "example-5.1", "intermittent-event",
                                  "Example 5.1, Algorithm 5.1"),
            "Periodic (0.1)": _periodic(opts, "example-5.1", 0.1)}


@register_target("table-5.1", "Table 5.1 (Example 5.1, cart-pendulum l = 2, disturbed): entry "
                              "into Phi and transmission instants in [0, 30]",
                 seconds=11.9)
def table_5_1(opts: TargetOptions) -> TargetResult:
    thesis = {"Algorithm 5.1": {"T_0/alpha": 12.5, "Convergence time": 7.98,
                                "Transmission instants": 5},
              "Periodic (0.1)": {"T_0/alpha": 12.5, "Convergence time": 7.96,
                                 "Transmission instants": 84}}
    runs = _ex51(opts)
    results = {label: _row(res, 12.5, until_entry=False, window=30.0)
               for label, res in runs.items()}
    notes = [_constants_note(runs["Algorithm 5.1"], PRINTED_5_1),
             "The thesis's disturbance bound 8.3e-4 exceeds the computed w~_max, so Theorem "
             "5.1's condition (5.13) is not met (column 'Theorem 5.1 holds'); the schemes "
             "still reach Phi before T_0*/alpha.",
             "Q = I4, R = 0.1 (not printed for this example; as in Examples 3.2 and 4.1); the "
             "terminal ingredients are computed (Lemma 5.1) and epsilon = 0.08 certified.",
             "docs/thesis-notes.md: the table gives 5 transmissions for Algorithm 5.1, the text 9.",
             PERIODIC_NOTE]
    figures = table_figures(opts, "table-5.1", results, thesis, runs, "Table 5.1: Example 5.1")
    out = TargetResult("table-5.1", "", "table", results, thesis, notes=notes, runs=runs,
                       figures=figures, reason="R and P_f are not printed: Phi entered "
                                               "sooner, periodic MPC sends fewer packets")
    _explain(out)
    return out


def _traj51(name: str, states: list[int] | None, opts: TargetOptions, title: str
            ) -> TargetResult:
    return trajectory_target(name, _ex51(opts), states, states is None, opts, title,
                             [PERIODIC_NOTE], {})


@register_target("fig-5.4", "Fig. 5.4 (Example 5.1): x1 and x2, Algorithm 5.1 and periodic",
                 seconds=0.0)
def fig_5_4(opts: TargetOptions) -> TargetResult:
    return _traj51("fig-5.4", [0, 1], opts, "Fig. 5.4: Example 5.1, x1 and x2")


@register_target("fig-5.5", "Fig. 5.5 (Example 5.1): x3 and x4, Algorithm 5.1 and periodic",
                 seconds=0.0)
def fig_5_5(opts: TargetOptions) -> TargetResult:
    return _traj51("fig-5.5", [2, 3], opts, "Fig. 5.5: Example 5.1, x3 and x4")


@register_target("fig-5.6", "Fig. 5.6 (Example 5.1): the applied input trajectories u*(t)",
                 seconds=0.0)
def fig_5_6(opts: TargetOptions) -> TargetResult:
    return _traj51("fig-5.6", None, opts, "Fig. 5.6: Example 5.1, inputs")


# ---- Example 5.2 ----------------------------------------------------------------------------

def _ex52(opts: TargetOptions, strategy: str = "intermittent-event", **over: Any) -> Result:
    name = {"intermittent-event": "Algorithm 5.1", "variable-horizon": "Algorithm 5.2"}[strategy]
    changes = ", ".join(f"{k.split('.')[-1]} = {v:g}" for k, v in over.items())
    return _run(opts, "example-5.2", strategy, f"Example 5.2, {name} {changes}".rstrip(),
                **over)


def _paths(opts: TargetOptions, figures: dict[str, dict[str, Result]]) -> list[str]:
    out = []
    if opts.plots is not None:
        for name, runs in figures.items():
            path = opts.figure_path(name)
            plot_vehicle_path(runs, path, title=f"{name}: Example 5.2")
            out.append(path)
    return out


@register_target("table-5.2", "Table 5.2 (Example 5.2, unicycle, disturbed): entry into Phi "
                              "and transmissions until then; Figs. 5.7-5.9 and 5.11",
                 seconds=9.8)
def table_5_2(opts: TargetOptions) -> TargetResult:
    thesis = {"Algorithm 5.1": {"Convergence time": 9.0, "Transmission instants": 11},
              "Periodic (0.1)": {"Convergence time": 6.7, "Transmission instants": 67}}
    alg = _ex52(opts)
    p01 = _periodic(opts, "example-5.2", 0.1)
    p10 = _periodic(opts, "example-5.2", 1.0)
    calm = _periodic(opts, "example-5.2", 0.1, **{"disturbance.bound": 0.0})
    results = {"Algorithm 5.1": _row(alg, 12.5, until_entry=True),
               "Periodic (0.1)": _row(p01, 12.5, until_entry=True),
               "Periodic (1.0)": {**_row(p10, 12.5, until_entry=True),
                                  "final ||chi||": float(np.linalg.norm(p10.x[-1]))}}
    figures = _paths(opts, {"fig-5.7": {"Algorithm 5.1": alg},
                            "fig-5.9": {"Periodic (1.0)": p10},
                            "fig-5.11": {"Periodic (0.1)": p01}})
    if opts.plots is not None:
        figures += comparison_figure(opts, "fig-5.8.png",
                                     {"Algorithm 5.1": alg, "Periodic (0.1), w = 0": calm},
                                     title="Fig. 5.8: Example 5.2, inputs", states=[])
        figures += table_figures(opts, "table-5.2", results, thesis, {
            "Algorithm 5.1": alg, "Periodic (0.1)": p01, "Periodic (1.0)": p10},
            "Table 5.2: Example 5.2", paths=True)
    notes = [_constants_note(alg, PRINTED_5_2),
             "Convergence time = entry into Phi = {chi'chi <= 0.64}, as the thesis counts it "
             "for this table; transmissions until then.",
             "The local controller is apmpc.models.plants.unicycle_local_controller (the "
             "thesis's [68] is not available; see Table 4.2's notes): Lemma 5.1's decrease "
             "(5.6) is not certified for it, and lambda_min(Q^_P) is taken from Q alone.",
             "Fig. 5.9: the thesis's periodic 1.0 run does not converge; here Problem 5.1 "
             "solved every 1.0 still reaches Phi (its horizon keeps shrinking).",
             "docs/thesis-notes.md: the text gives 9 transmissions for Algorithm 5.1, the "
             "table 11.",
             PERIODIC_NOTE]
    out = TargetResult("table-5.2", "", "table", results, thesis, notes=notes,
                       figures=figures, runs={"Algorithm 5.1": alg, "Periodic (0.1)": p01,
                                              "Periodic (1.0)": p10},
                       reason="|v| <= 2 fixes the entry time; under the thesis's w (5.24) "
                              "fails at once (open)")
    _explain(out)
    return out


@register_target("fig-5.10", "Fig. 5.10 (Example 5.2): Algorithm 5.1 under the larger "
                             "disturbances ||w||_{P_f} <= 6e-3 and 1e-2",
                 seconds=4.7)
def fig_5_10(opts: TargetOptions) -> TargetResult:
    over: list[dict[str, Any]] = [{"disturbance.bound": b, "simulation.duration": 30.0}
                                  for b in (6e-3, 1e-2)]
    runs = {f"||w|| <= {o['disturbance.bound']:g}": _ex52(opts, **o) for o in over}
    results = {label: {"entry into Phi": round_or_none(res.metrics["terminal_entry_time"]),
                       "transmissions until then": transmissions_until(
                           res, res.metrics["terminal_entry_time"]),
                       "failures": len(res.failures),
                       "final ||chi||": float(np.linalg.norm(res.x[-1]))}
               for label, res in runs.items()}
    thesis = {"||w|| <= 0.006": "enters Phi", "||w|| <= 0.01": "does not enter Phi in finite time"}
    figures = _paths(opts, {"fig-5.10": runs})
    entered = [results[label]["entry into Phi"] is not None for label in runs]
    notes = ["Both bounds exceed w~_max.  A failed OCP (an infeasible horizon) would be "
             "recorded and the strategy would restart from T_0 at the next report (keeping "
             "the run's T_0*); 'failures' counts them.",
             "Transmissions are counted until the entry into Phi, as in Table 5.2 (the report "
             "after the entry, at which the controller switches to kappa, is not counted)."]
    return TargetResult("fig-5.10", "", "figure", results, thesis, notes=notes,
                        figures=figures, runs=runs, verdict=claim(
                            entered == [True, False], "Phi entered for "
                            + (", ".join(b for e, b in zip(entered, runs, strict=True) if e)
                               or "neither") + " (the thesis: for ||w|| <= 0.006 only)"))


@register_target("table-5.3", "Table 5.3 (Example 5.2, disturbed): Algorithms 5.1, 5.2 and 4.2 "
                              "(Remark 4.5), entry into Phi and transmissions until then",
                 seconds=5.0)
def table_5_3(opts: TargetOptions) -> TargetResult:
    thesis = {"Algorithm 5.1": {"T_0/alpha": 12.0, "Convergence time": 9.5,
                                "Transmission instants": 12},
              "Algorithm 5.2": {"T_0/alpha": 12.0, "Convergence time": 9.5,
                                "Transmission instants": 18},
              "Algorithm 4.2": {"Convergence time": 9.4, "Transmission instants": 25}}
    a51 = _ex52(opts)
    a52 = _ex52(opts, "variable-horizon")
    dist = example("example-5.2")["disturbance"]
    a42 = run_table(example("example-4.2", {
        **ALG_4_2_EX_4_2, "controller.w_max": dist["bound"],
        **{f"disturbance.{k}": v for k, v in dist.items()}}), opts,
        "Example 4.2, Algorithm 4.2 with Remark 4.5")
    results = {"Algorithm 5.1": _row(a51, 12.5, until_entry=True),
               "Algorithm 5.2": _row(a52, 12.5, until_entry=True),
               "Algorithm 4.2": {
                   "Convergence time": round_or_none(a42.metrics["terminal_entry_time"]),
                   "Transmission instants": transmissions_until(
                       a42, a42.metrics["terminal_entry_time"]),
                   "OCP solves": a42.metrics["ocp_solves"]}}
    notes = ["T_0/alpha = 10 / 0.8 = 12.5 (the thesis prints 12); Theorem 5.2's bound is "
             "T_0*/alpha with T_0* the time the first prediction reaches Phi_f.",
             "Algorithm 4.2 runs Example 4.2's set-up (T_p = 6, K_u = 1.5, sigma = 0.99, N = 1, "
             "Phi = {chi'chi <= 0.8}) with w_max = 1.5e-3 in E_x-hat (Remark 4.5) and the same "
             "disturbance; its L_J is local, per decision (see Table 4.1).",
             _constants_note(a51, PRINTED_5_2)]
    runs = {"Algorithm 5.1": a51, "Algorithm 5.2": a52, "Algorithm 4.2": a42}
    figures = table_figures(opts, "table-5.3", results, thesis, runs, "Table 5.3: Example 5.2",
                            paths=True)
    out = TargetResult("table-5.3", "", "table", results, thesis, notes=notes,
                       runs=runs, figures=figures,
                       reason="as Table 5.2; Algorithm 4.2's verified intervals send fewer "
                              "packets")
    _explain(out)
    return out
