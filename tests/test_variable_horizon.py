"""Algorithms 5.1 and 5.2 (Chapter 5): Theorem 5.1's feasibility conditions at every update, the
shrinking horizons, Theorem 5.2's entry time, Lemma 5.1's invariance of Phi, the plant-side
checks (5.24)-(5.25) of Algorithm 5.1, T_k* against an independent integration, bad inputs, and
what the packet carries.

Most closed loops run on the forced Van der Pol of src/apmpc/examples/vanderpol-*.toml (not in
the thesis), from three initial states, with [disturbance] bound = "auto" (min(w^_max, w~_max)
of Theorem 5.2) drawn uniformly from the P_f-ball (three seeds) and as the constant worst case.
There L_phi T_0* is about 4.6, so w~_max (5.16) is about 3e-4: small, but the constant worst
case of that size uses up to 40 % of the (5.13) margin and makes Algorithm 5.1 report early.
Every realised error is measured against an independent integration of the nominal plant
(CVODES at 1e-13 / 1e-12) under the input trajectory the packet carried.

Example 5.2 (the unicycle) runs as printed but with Theorem 5.2's own bound, w~_max = 2.3e-8.
Its (5.13) margin at the first update, 4.6e-7, lies below the accuracy of the simulated plant
at the default tolerances (CVODES at 1e-10 / 1e-9 drifts by about 3e-6 per second at
|x| ~ 10), so these closed loops integrate the plant at 1e-13 / 1e-12.
"""

from __future__ import annotations

import functools
import itertools
import math
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np
import pytest
from scipy.optimize import brentq
from typer.testing import CliRunner

from apmpc.cli import app
from apmpc.loop.propagation import NONLINEAR_TOLERANCES
from apmpc.loop.protocol import (
    ControlPacket,
    GridTrajectory,
    LocalFeedback,
    PredictionErrorRule,
    Ramp,
    ReportAt,
    StateReport,
)
from apmpc.loop.result import Result
from apmpc.loop.simulation import simulate
from apmpc.loop.wire import encode
from apmpc.models import ConstantDisturbance, UniformDisturbance, worst_case_direction
from apmpc.numerics.feasibility_thresholds import delta_min, w_tilde_max
from apmpc.numerics.prediction import DensePrediction
from apmpc.scenario.loading import Scenario, scenario_from_dict

EXAMPLES = Path(__file__).resolve().parents[1] / "src" / "apmpc" / "examples"
STRATEGIES = ("intermittent-event", "variable-horizon")
SUCCESS = {"Solve_Succeeded", "Solved_To_Acceptable_Level"}
TIGHT = {"abstol": 1e-13, "reltol": 1e-12}
# the OCP's prediction is RK4 with 4 sub-steps of 0.025: ~1.5e-7 from the exact x*(t) (see
# test_dense_T_star_matches_independent_integration)
PREDICTION_ACCURACY = 2e-7


def vdp_table(strategy: str, x0: list[float] | None = None,
              disturbance: dict[str, Any] | None = None, **controller: Any) -> dict[str, Any]:
    """src/apmpc/examples/vanderpol-<strategy>.toml, with changes."""
    table = tomllib.loads((EXAMPLES / f"vanderpol-{strategy}.toml").read_text())
    table["plant"]["dynamics"] = f"{EXAMPLES / 'vanderpol.py'}:vanderpol"
    if x0 is not None:
        table["simulation"]["x0"] = x0
    if disturbance is not None:
        table["disturbance"] = disturbance
    table["controller"].update(controller)
    return table


def ex52_table(strategy: str, disturbance: dict[str, Any]) -> dict[str, Any]:
    """Example 5.2 with w~_max of its own Theorem 5.2, over [0, 9] (T_0*/alpha = 8.1)."""
    from apmpc.scenario.thesis_examples import example
    table = example("example-5.2", {"controller.strategy": strategy,
                                    "simulation.duration": 9.0})
    if strategy == "variable-horizon":
        table["controller"].pop("gamma")
    table["disturbance"] = disturbance
    return table


def uniform(seed: int) -> dict[str, Any]:
    return {"kind": "uniform", "bound": "auto", "norm": "P", "seed": seed}


WORST = {"kind": "constant", "bound": "auto", "norm": "P"}
VDP_X0 = {"x0 (1.5, 0)": None, "x0 (1.2, 1)": [1.2, 1.0], "x0 (-1.5, -0.5)": [-1.5, -0.5]}
VDP_W = {"uniform seed 0": uniform(0), "uniform seed 1": uniform(1), "uniform seed 2": uniform(2),
         "constant worst case": WORST}
CASES: dict[str, tuple[dict[str, Any], bool]] = {}
for _s, (_xn, _x0), (_wn, _w) in itertools.product(STRATEGIES, VDP_X0.items(), VDP_W.items()):
    CASES[f"vdp {_s} {_xn} {_wn}"] = (vdp_table(_s, _x0, _w), False)
for _s in STRATEGIES:
    CASES[f"ex5.2 {_s} uniform seed 0"] = (ex52_table(_s, uniform(0)), True)
    CASES[f"ex5.2 {_s} constant lateral"] = (ex52_table(_s, {**WORST, "direction": [0, 1, 0]}),
                                            True)
VDP_CASES = [c for c in CASES if c.startswith("vdp")]
ALG_5_1_CASES = [c for c in CASES if "intermittent-event" in c]


# ---------------------------------------------------------------------------------------------
# an independent nominal integration, and the closed loops


class Nominal:
    """x' = phi(x, u(t)) under a packet's input trajectory, integrated by CVODES at 1e-13 /
    1e-12 piece by piece (u is affine on every piece)."""

    def __init__(self, model: Any):
        f = model.casadi_function
        n, m = model.n, model.m
        x, u0, slope, tau, s = (ca.SX.sym(k, d) for k, d in
                                (("x", n), ("u0", m), ("slope", m), ("tau", 1), ("s", 1)))
        dae = {"x": x, "t": s, "p": ca.vertcat(u0, slope, tau),
               "ode": tau * f(x, u0 + slope * tau * s)}
        self.step = ca.integrator("nominal", "cvodes", dae, 0.0, 1.0, TIGHT)
        self.m = m

    def states(self, schedule: GridTrajectory, x0: Any, times: Any) -> np.ndarray:
        """x(times) from x(0) = x0 (times relative to the schedule's start)."""
        times = np.atleast_1d(np.asarray(times, float))
        pieces = schedule.pieces(0.0)
        starts = np.array([p[0] for p in pieces])
        cuts = np.unique(np.concatenate([[0.0], [p[1] for p in pieces], times]))
        xs = [np.asarray(x0, float)]
        for a, b in itertools.pairwise(cuts):
            law = pieces[max(int(np.searchsorted(starts, a, side="right")) - 1, 0)][2]
            slope = law.slope if isinstance(law, Ramp) else np.zeros(self.m)
            p = np.concatenate([law.value(a, xs[-1]), slope, [b - a]])
            xs.append(np.asarray(self.step(x0=xs[-1], p=p)["xf"]).ravel())
        return np.asarray(xs)[np.searchsorted(cuts, times)]


def pnorm(e: Any, P: np.ndarray) -> np.ndarray:
    e = np.asarray(e, float)
    return np.sqrt(np.maximum(np.einsum("...i,ij,...j->...", e, P, e), 0.0))


@dataclass
class Run:
    scenario: Scenario
    result: Result
    packets: list[ControlPacket]
    nominal: Nominal

    @property
    def strategy(self) -> Any:
        return self.scenario.strategy

    def updates(self) -> list[tuple[dict[str, Any], ControlPacket, float]]:
        """(decision, its packet, the time of the next decision or the end) of the MPC
        decisions."""
        res = self.result
        assert len(self.packets) == len(res.decisions)
        out = []
        for k, (d, p) in enumerate(zip(res.decisions, self.packets, strict=True)):
            if d["mode"] == "mpc":
                nxt = (res.decisions[k + 1]["t"] if k + 1 < len(res.decisions)
                       else float(res.t[-1]))
                out.append((d, p, nxt))
        return out

    def state_at(self, t: float) -> np.ndarray:
        i = int(np.argmin(np.abs(self.result.t - t)))
        assert abs(self.result.t[i] - t) < 1e-9, t
        return self.result.x[i]


def run_recorded(sc: Scenario, tight: bool = False) -> Run:
    """Run a scenario and keep every packet the strategy produced."""
    packets: list[ControlPacket] = []
    decide = sc.strategy.decide

    def recording(t: float, x: np.ndarray) -> ControlPacket:
        packet = decide(t, x)
        packets.append(packet)
        return packet

    sc.strategy.decide = recording  # type: ignore[method-assign]
    with pytest.MonkeyPatch.context() as mp:
        if tight:
            for k, v in TIGHT.items():
                mp.setitem(NONLINEAR_TOLERANCES, k, v)
        res = sc.run()
    return Run(sc, res, packets, Nominal(sc.model))


@functools.cache
def closed_loop(name: str) -> Run:
    table, tight = CASES[name]
    return run_recorded(scenario_from_dict(table, source=f"<{name}>"), tight)


def region_of(run: Run) -> tuple[np.ndarray, np.ndarray]:
    region = run.scenario.data["controller"]["region"]
    return np.asarray(region["x_min"], float), np.asarray(region["x_max"], float)


def largest_disturbance(run: Run) -> float:
    """The largest ||w(t)||_{P_f} over the run (every cell of the disturbance's grid)."""
    d = run.scenario.disturbance
    if isinstance(d, ConstantDisturbance):
        return float(d.size(d.vector))
    cells = range(math.ceil(run.scenario.duration / d.step) + 1)
    return max(d.size(d.cell(j)) for j in cells)


# ---------------------------------------------------------------------------------------------
# Theorem 5.1, (5.19) and (5.21)


@pytest.mark.parametrize("name", list(CASES))
def test_theorem_5_1_holds_at_every_update(name: str) -> None:
    """Theorem 5.1 at every update t_k, k >= 1, for the realised state: (5.13)
    ||x(t_k) - x*_{k-1}(t_k)||_{P_f} <= (eps - eps_f) e^{-L_phi T*_{k-1}}, (5.14)
    Delta_{k-1} <= T*_{k-1}, and (5.15) ||w(t)||_{P_f} <= w~_max for every value w took
    ("auto" = min(w^_max, w~_max), nonzero).  Its conclusion, Problem 5.1 solvable at t_k,
    holds: every decision succeeded.  The certificate's error agrees with the independent one."""
    r = closed_loop(name)
    s, res, c = r.strategy, r.result, r.result.constants
    P = s.terminal.P
    assert not res.failures
    bound_w = r.scenario.disturbance.bound
    assert bound_w == pytest.approx(min(c["w_hat_max"], c["w_tilde_max"]), rel=1e-12)
    assert bound_w > 0
    assert c["w_tilde_max"] == pytest.approx(
        c["lambda_min"] * (1 - s.alpha) * s.eps_f / (4 * math.exp(c["L_phi"] * c["T0_star"])),
        rel=1e-12)
    assert largest_disturbance(r) <= c["w_tilde_max"] * (1 + 1e-9)           # (5.15)
    updates = r.updates()
    assert updates and updates[0][0]["t"] == 0.0
    for (prev, packet, _), (cur, _, _) in itertools.pairwise(updates):
        dt = cur["t"] - prev["t"]
        T_prev = prev["certificate"]["time_to_terminal"]
        x_star = r.nominal.states(packet.schedule, prev["x"], dt)[0]
        error = float(pnorm(np.asarray(cur["x"]) - x_star, P))
        bound = (s.eps - s.eps_f) * math.exp(-c["L_phi"] * T_prev)
        th = cur["certificate"]["theorem_5_1"]
        assert th["error"] == pytest.approx(error, abs=PREDICTION_ACCURACY)
        assert th["bound"] == pytest.approx(bound, rel=1e-12)
        assert th["interval"] == pytest.approx(dt, rel=1e-12)
        assert th["previous_T_star"] == T_prev
        assert error <= bound, (cur["t"], error, bound)                        # (5.13)
        assert dt <= T_prev * (1 + 1e-12)                                       # (5.14)
        assert th["holds"]
    assert all(d["certificate"]["status"] in SUCCESS for d, _, _ in updates)


@pytest.mark.parametrize("name", list(CASES))
def test_error_between_updates_obeys_5_21_and_5_19(name: str) -> None:
    """On [t_k, t_{k+1}] (output grid and every event) the realised error to x*_k obeys the
    Gronwall bound (5.21), (w/L_phi)(e^{L_phi (t - t_k)} - 1) with w the disturbance's bound,
    and stays below the feasibility threshold (5.19): Delta_k^min (5.22) keeps it there in
    Algorithm 5.2 and up to Algorithm 5.1's first check, and the one-step-ahead check (5.24)
    after it, so feasibility is never lost between two measurements.  The states (realised and
    predicted) stay in the region over which L_phi (5.8) is bounded."""
    r = closed_loop(name)
    s, res, c = r.strategy, r.result, r.result.constants
    L, w, P = c["L_phi"], r.scenario.disturbance.bound, s.terminal.P
    lo, hi = region_of(r)
    # the simulated plant's own integration error: CVODES at reltol 1e-9 on |x| <= 1.7 (Van der
    # Pol; up to 1.5e-9 seen where the bound is ~1e-7, at an event just after t_k), at 1e-12
    # on Example 5.2
    slack = 1e-11 if CASES[name][1] else 1e-8
    for d, packet, t_next in r.updates():
        inside = (res.t >= d["t"] - 1e-12) & (res.t <= t_next + 1e-12)
        s_rel = res.t[inside] - d["t"]
        assert s_rel.size >= 2
        x_star = r.nominal.states(packet.schedule, d["x"], s_rel)
        error = pnorm(res.x[inside] - x_star, P)
        gronwall = w / L * np.expm1(L * s_rel)
        assert np.all(error <= gronwall + slack), (d["t"], np.max(error - gronwall))
        threshold = (s.eps - s.eps_f) * math.exp(-L * d["certificate"]["time_to_terminal"])
        assert error.max() <= threshold
        for xs in (res.x[inside], x_star):
            assert np.all(xs >= lo) and np.all(xs <= hi)


# ---------------------------------------------------------------------------------------------
# Problem 5.1's horizons and Theorem 5.2


@pytest.mark.parametrize("name", list(CASES))
def test_horizon_shrinks_by_alpha_delta(name: str) -> None:
    """T_0 at t_0, then T_k = T*_{k-1} - alpha Delta_{k-1}; 0 < T_k* <= T_k (the terminal
    constraint (5.11) reached within the horizon, first entry into Phi_f), so
    T_k* <= T*_{k-1} - alpha Delta_{k-1} < T*_{k-1}, and by the chain of Theorem 5.2's proof
    T_k* <= T_0* - alpha (t_k - t_0)."""
    r = closed_loop(name)
    s, c = r.strategy, r.result.constants
    updates = r.updates()
    first = updates[0][0]["certificate"]
    assert first["horizon"] == s.T0 and first.get("initial")
    assert first["time_to_terminal"] == pytest.approx(c["T0_star"], rel=1e-9)
    for (prev, _, _), (cur, _, _) in itertools.pairwise(updates):
        dt = cur["t"] - prev["t"]
        T_prev = prev["certificate"]["time_to_terminal"]
        T_k, T_star = cur["certificate"]["horizon"], cur["certificate"]["time_to_terminal"]
        assert T_k == pytest.approx(T_prev - s.alpha * dt, rel=1e-12)
        assert 0.0 < T_star <= T_k + 1e-12
        assert T_star <= T_prev - s.alpha * dt + 1e-12
        assert T_star <= c["T0_star"] - s.alpha * cur["t"] + 1e-9


@pytest.mark.parametrize("name", list(CASES))
def test_theorem_5_2_enters_phi_within_T0_star_over_alpha(name: str) -> None:
    """Theorem 5.2: x enters Phi before T_0*/alpha.  Its proof shows more: no update outside
    Phi happens at or after T_0*/alpha, and then t_{k+1} <= t_k + T_k* <= T_0* + (1 - alpha)
    t_k < T_0*/alpha, so the switch to kappa comes before it too; after the switch x stays in
    Phi (Lemma 5.1) and nothing is transmitted."""
    r = closed_loop(name)
    s, res, c = r.strategy, r.result, r.result.constants
    bound = c["convergence_bound"]
    assert bound == pytest.approx(c["T0_star"] / s.alpha, rel=1e-12)
    assert r.scenario.duration >= bound
    inside = s.terminal.contains(res.x)
    entry = res.metrics["terminal_entry_time"]
    assert entry is not None and entry == pytest.approx(res.t[np.argmax(inside)])
    assert entry <= bound
    modes = [d["mode"] for d in res.decisions]
    switch = modes.index("local")
    assert modes[:switch] == ["mpc"] * switch and len(modes) == switch + 1
    t_switch = res.decisions[switch]["t"]
    assert entry <= t_switch < bound
    assert np.all(inside[res.t >= t_switch])
    assert res.report_times[-1] == pytest.approx(t_switch)


def test_lemma_5_1_phi_is_invariant_under_kappa() -> None:
    """Lemma 5.1: Phi is invariant under kappa(x) = K x for ||w||_{P_f} <= w^_max =
    eps lambda_min / 4.  (a) With the worst w for V_f at every state, w = w^_max x / ||x||_P
    (the largest dV_f/dt), from 32 points of the boundary of Phi (independent CVODES); three
    times that disturbance does leave Phi, so the check has teeth.  (b) In the simulated loop,
    from inside Phi (the plant-side dual mode) under the constant worst case and uniform
    disturbances of size w^_max: one report, no transmission after it, x'P_f x <= eps^2 on the
    whole output grid."""
    sc = scenario_from_dict(vdp_table("variable-horizon"), source="<vdp>")
    s = sc.strategy
    P, K, eps, w_hat = s.terminal.P, s.terminal.K, s.eps, s.w_hat_max
    assert w_hat == pytest.approx(eps * s.lambda_min / 4, rel=1e-12)
    x, c = ca.SX.sym("x", 2), ca.SX.sym("c")
    ode = s.model.casadi_function(x, ca.mtimes(K, x)) + c * x / ca.sqrt(ca.bilin(P, x, x))
    grid = np.linspace(0.0, 4.0, 401)
    F = ca.integrator("lemma_5_1", "cvodes", {"x": x, "p": c, "ode": ode}, 0.0, grid, TIGHT)
    angles = np.linspace(0.0, 2 * np.pi, 32, endpoint=False)
    starts = [eps * v / pnorm(v, P) for v in np.c_[np.cos(angles), np.sin(angles)]]
    worst = {}
    for mult in (1.0, 3.0):
        worst[mult] = max(float(s.terminal.value(np.asarray(F(x0=x0, p=mult * w_hat)["xf"]).T)
                                .max()) for x0 in starts)
    assert worst[1.0] <= eps**2 * (1 + 1e-9)
    assert worst[3.0] > eps**2 * 1.01
    Af, Bf = s.model.linearization()
    disturbances = [ConstantDisturbance(2, w_hat, worst_case_direction(Af + Bf @ K, "P", P), "P",
                                        P=P)]
    disturbances += [UniformDisturbance(2, w_hat, "P", P=P, seed=seed) for seed in (0, 1)]
    for x0, w in itertools.product(starts[::8], disturbances):
        res = simulate(sc.model, s, 0.999 * x0, 3.0, disturbance=w)
        assert [d["mode"] for d in res.decisions] == ["local"]
        assert res.ledger.reports_sent == 1 and res.ledger.packets_sent == 1
        assert s.terminal.value(res.x).max() <= eps**2


# ---------------------------------------------------------------------------------------------
# Algorithm 5.1's plant-side checks


@pytest.mark.parametrize("name", ALG_5_1_CASES)
def test_algorithm_5_1_reports_exactly_when_5_24_or_5_25_fails(name: str) -> None:
    """Algorithm 5.1: case (a) T_k* >= Delta_k^min (5.22) gives checks every delta_k* =
    gamma Delta_k^min against the threshold of (5.24) and x*(t_k + m delta_k*) (independently
    recomputed); at every check before the report (5.24) and (5.25) both held, at the report
    one of them failed, and at every check the error is below the (5.13) bound.  Case (b)
    reports at t_k + T_k*.  No decision fails, and the plant counts one measurement per check
    that did not report."""
    r = closed_loop(name)
    s, res, c = r.strategy, r.result, r.result.constants
    P, L = s.terminal.P, c["L_phi"]
    assert not res.failures
    checks_passed = 0
    for d, packet, t_next in r.updates():
        cert = d["certificate"]
        T_star = cert["time_to_terminal"]
        D_min = delta_min(L, s.eps, s.eps_f, c["lambda_min"], s.alpha, c["T0_star"], T_star)
        assert cert["delta_min"] == pytest.approx(D_min, rel=1e-12)
        if cert["case"] == "b":
            assert T_star < D_min and isinstance(packet.next_report, ReportAt)
            assert t_next == pytest.approx(d["t"] + T_star, abs=1e-9)
            continue
        assert cert["case"] == "a" and T_star >= D_min
        rule = packet.next_report
        assert isinstance(rule, PredictionErrorRule)
        delta = rule.check_period
        assert delta == cert["check_period"]
        assert delta == pytest.approx(s.gamma * D_min, rel=1e-12)
        w_tilde = w_tilde_max(c["lambda_min"], L, c["T0_star"], s.alpha, s.eps_f)
        threshold = ((s.eps - s.eps_f) * math.exp(-L * (T_star + delta))
                     - w_tilde * (1 - math.exp(-L * delta)))
        assert rule.threshold == pytest.approx(threshold, rel=1e-12)
        M = len(rule.predicted)
        assert M * delta <= T_star * (1 + 1e-12) < (M + 1) * delta
        times = delta * np.arange(1, M + 1)
        assert np.allclose(rule.predicted, r.nominal.states(packet.schedule, d["x"], times),
                           rtol=0, atol=PREDICTION_ACCURACY)
        m_report = (t_next - d["t"]) / delta
        assert m_report == pytest.approx(round(m_report), abs=1e-9)
        m_report = round(m_report)
        assert 1 <= m_report <= M
        bound = (s.eps - s.eps_f) * math.exp(-L * T_star)
        for m in range(1, m_report + 1):
            error = float(pnorm(r.state_at(d["t"] + m * delta) - rule.predicted[m - 1], P))
            assert error <= bound                                       # still feasible
            holds = error < rule.threshold and (m + 1) * delta <= T_star * (1 + 1e-12)
            assert holds == (m < m_report), (d["t"], m, error, rule.threshold)
        checks_passed += m_report - 1
    assert res.ledger.measurements == checks_passed


def test_cases_exercise_the_theory() -> None:
    """The Van der Pol cases are not vacuous: they check Theorem 5.1 at 30 or more updates;
    the constant worst case uses a quarter or more of the (5.13) margin; Algorithm 5.1 reports
    because (5.24) fails and because (5.25) fails, and goes through case (b)."""
    updates, used, reasons, cases = 0, [], set(), set()
    for name in VDP_CASES:
        r = closed_loop(name)
        for d, packet, t_next in r.updates():
            th = d["certificate"].get("theorem_5_1")
            if th is not None:
                updates += 1
                if "constant" in name:
                    used.append(th["error"] / th["bound"])
            cases.add(d["certificate"].get("case"))
            rule = packet.next_report
            if isinstance(rule, PredictionErrorRule):
                m = round((t_next - d["t"]) / rule.check_period)
                reasons.add("5.25" if m == len(rule.predicted) else "5.24")
    assert updates >= 30
    assert max(used) >= 0.25
    assert reasons == {"5.24", "5.25"} and {"a", "b"} <= cases


def test_algorithm_5_1_needs_no_more_ocp_solves_than_5_2() -> None:
    """Section 5.6 (Table 5.3): the event-triggered Algorithm 5.1 updates less often than the
    self-triggered 5.2.  This is an observation, not a theorem: Algorithm 5.1 may report at its
    first check, after gamma Delta_k^min < Delta_k^min.  Measured on the twelve Van der Pol
    cases per algorithm (three initial states, three seeds and the constant worst case):
    1.8 against 3.0 solves on average (Example 5.2 with its own bound: 1.5 against 3)."""
    solves = {k: [closed_loop(n).result.metrics["ocp_solves"] for n in VDP_CASES if k in n]
              for k in STRATEGIES}
    assert len(solves["intermittent-event"]) == len(solves["variable-horizon"]) == 12
    mean = {k: float(np.mean(v)) for k, v in solves.items()}
    assert mean["intermittent-event"] <= mean["variable-horizon"], solves


# ---------------------------------------------------------------------------------------------
# T_k* and the packet


def reference_first_entry(nominal: Nominal, sol: Any, P: np.ndarray, level: float) -> float:
    """The first t with x(t)'P x(t) <= level for x' = phi(x, u*(t)) from x(0), by CVODES
    (scanned every 5e-3, refined by Brent's method); the horizon when x only reaches the level
    within the solver's tolerance at its end."""
    u_star = GridTrajectory(sol.nodes, sol.u, "linear")
    ts = np.arange(0.0, sol.horizon, 5e-3)
    xs = nominal.states(u_star, sol.x[0], ts)
    v = np.einsum("ij,jk,ik->i", xs, P, xs) - level
    hits = np.nonzero(v <= 0)[0]
    if hits.size == 0:
        x_end = nominal.states(u_star, sol.x[0], sol.horizon)[0]
        assert x_end @ P @ x_end - level <= 1e-7 * level
        return float(sol.horizon)
    j = int(hits[0])
    assert j > 0

    def g(t: float) -> float:
        x = nominal.states(u_star, sol.x[0], t)[0]
        return float(x @ P @ x) - level

    return float(brentq(g, ts[j - 1], ts[j], xtol=1e-13))


def test_dense_T_star_matches_independent_integration() -> None:
    """DensePrediction's T_k* (first entry into Phi_f) agrees with a CVODES integration of the
    same optimal input to 2e-6 (the OCP grid is 0.1, its RK4 sub-steps 0.025), from five states
    and two horizons of the Van der Pol plant and from Example 5.2's x0; the difference is the
    RK4 error of the OCP's prediction: eight sub-steps instead of four shrink it at least
    eightfold (fourth order: sixteenfold)."""
    from apmpc.scenario.thesis_examples import example
    cases = []
    sc = scenario_from_dict(vdp_table("variable-horizon"), source="<vdp>")
    states = [sc.x0, [1.2, 1.0], [-1.5, -0.5], [0.8, -0.6], [0.0, -1.5]]
    cases += [(sc.strategy, x0, T) for x0 in states for T in (3.0, 2.0)]
    ex = scenario_from_dict(example("example-5.2"), source="<ex-5.2>")
    cases.append((ex.strategy, ex.x0, 10.0))
    inside_horizon = 0
    for s, x0, T in cases:
        s.ocp.reset()
        sol = s.ocp.solve(np.asarray(x0, float), horizon=T)
        dense = DensePrediction(sol, s.model.casadi_function)
        got = dense.first_entry(s.terminal.P, s.terminal.level_f)
        want = reference_first_entry(Nominal(s.model), sol, s.terminal.P, s.terminal.level_f)
        assert got == pytest.approx(want, abs=2e-6), (x0, T)
        inside_horizon += want < T - 0.05
    assert inside_horizon >= 6
    errors = []
    for substeps in (4, 8):
        s = scenario_from_dict(vdp_table("variable-horizon", substeps=substeps),
                               source="<vdp>").strategy
        sol = s.ocp.solve(np.asarray(sc.x0, float), horizon=3.0)
        got = DensePrediction(sol, s.model.casadi_function).first_entry(s.terminal.P,
                                                                        s.terminal.level_f)
        errors.append(abs(got - reference_first_entry(Nominal(s.model), sol, s.terminal.P,
                                                      s.terminal.level_f)))
    assert errors[1] <= errors[0] / 8, errors


def test_packet_carries_u_star_on_a_grid_and_the_ledger_counts_it() -> None:
    """Each MPC packet carries u*(.) on [0, T_k*] as a piecewise-linear GridTrajectory: the OCP
    nodes below T_k* and T_k* itself, inside the input bounds, and the plant applies exactly
    those values.  The ledger's downlink bytes are the encoded packets' sizes, and every grid
    point costs 8 (1 + m) bytes (plus 8 n per predicted state of Algorithm 5.1's checks): a
    grid of 0.1 sends more than one of 0.2."""
    per_point = 8 * (1 + 1)
    sizes: dict[tuple[str, float], list[int]] = {}
    fixed: dict[tuple[str, str], set[int]] = {}
    for strategy, delta in itertools.product(STRATEGIES, (0.1, 0.2)):
        sc = scenario_from_dict(vdp_table(strategy, delta=delta), source="<vdp>")
        r = run_recorded(sc)
        s, res = r.strategy, r.result
        assert res.ledger.packets_sent == len(r.packets) == len(res.decisions)
        assert res.ledger.bytes_down == sum(len(encode(p)) for p in r.packets)
        report = StateReport(0, 0.0, np.asarray(sc.x0, float))
        assert res.ledger.bytes_up == res.ledger.reports_sent * len(encode(report))
        for d, packet, t_next in r.updates():
            g = packet.schedule
            T_star = d["certificate"]["time_to_terminal"]
            assert isinstance(g, GridTrajectory) and g.interpolation == "linear"
            nodes = np.linspace(0.0, d["certificate"]["horizon"], s.intervals + 1)
            assert np.allclose(g.times[:-1], nodes[nodes < T_star - 1e-12], rtol=0, atol=1e-12)
            assert g.times[-1] == T_star and np.all(np.diff(g.times) > 0)
            assert np.all(g.values >= -3.0 - 1e-6) and np.all(g.values <= 3.0 + 1e-6)
            applied = (res.t >= d["t"]) & (res.t < t_next - 1e-9)
            u_plan = np.interp(res.t[applied] - d["t"], g.times, g.values[:, 0])
            assert np.allclose(res.u[applied, 0], u_plan, rtol=0, atol=1e-12)
            size = len(encode(packet))
            rule = packet.next_report
            extra = 8 * 2 * len(rule.predicted) if isinstance(rule, PredictionErrorRule) else 0
            fixed.setdefault((strategy, type(rule).__name__), set()).add(
                size - per_point * len(g.times) - extra)
            sizes.setdefault((strategy, delta), []).append(size)
        local = [p for p, d in zip(r.packets, res.decisions, strict=True) if d["mode"] == "local"]
        assert local and all(isinstance(p.schedule, LocalFeedback) for p in local)
    assert all(len(v) == 1 for v in fixed.values()), fixed
    for strategy in STRATEGIES:
        assert sizes[(strategy, 0.1)][0] > sizes[(strategy, 0.2)][0]


# ---------------------------------------------------------------------------------------------
# bad inputs


BAD = [
    # (strategy, start of the line to change, its replacement, fragments of the message)
    ("intermittent-event", "alpha = 0.5", "alpha = 1.5", ["[controller] alpha", "(0, 1)"]),
    ("variable-horizon", "alpha = 0.5", "alpha = 0.0", ["[controller] alpha", "(0, 1)"]),
    ("intermittent-event", "gamma = 0.5", "gamma = 0", ["[controller] gamma", "(0, 1]"]),
    ("intermittent-event", "epsilon_f = 0.32 ", "epsilon_f = 0.4 ",
     ["[terminal] epsilon_f", "epsilon_f < epsilon"]),
    ("variable-horizon", "epsilon_f = 0.32 ", "epsilon_f = 0.5 ",
     ["[terminal] epsilon_f", "epsilon_f < epsilon"]),
    ("intermittent-event", "gamma = 0.5", "gamma = 0.5\nperiod = 0.5",
     ["[controller] period", "unknown key"]),
    ("variable-horizon", "T0 = 3.0", "T0 = 0.5", ["[controller] T0", "infeasible", "T0"]),
    ("variable-horizon", "delta = 0.1", "delta = 4.0", ["[controller] delta", "T0"]),
    ("intermittent-event", "region = ", "region = {x_min = [-1.0, -1.7], x_max = [1.0, 1.7]} #",
     ["[controller] region", "x0 = [1.5, 0.0] lies outside the region"]),
    ("variable-horizon", 'bound = "auto"', 'bound = "largest"', ["[disturbance] bound"]),
]


@pytest.mark.parametrize(("strategy", "old", "new", "fragments"), BAD,
                         ids=[f"{b[0]}: {b[2]}" for b in BAD])
def test_bad_inputs_exit_2_naming_file_and_key(tmp_path: Path, strategy: str, old: str,
                                               new: str, fragments: list[str]) -> None:
    """`apmpc run` on a broken Chapter 5 scenario exits 2 with one line naming the file and the
    key (no traceback)."""
    text = (EXAMPLES / f"vanderpol-{strategy}.toml").read_text()
    text = text.replace('dynamics = "vanderpol.py:vanderpol"',
                        f'dynamics = "{EXAMPLES / "vanderpol.py"}:vanderpol"')
    lines = text.splitlines()
    at = [i for i, line in enumerate(lines) if line.startswith(old)]
    assert len(at) == 1, old
    lines[at[0]] = lines[at[0]].replace(old, new, 1)
    path = tmp_path / "bad.toml"
    path.write_text("\n".join(lines) + "\n")
    res = CliRunner().invoke(app, ["run", str(path)])
    assert res.exit_code == 2, (res.output, res.exception)
    message = res.output.strip()
    assert "\n" not in message and "Traceback" not in message
    assert str(path) in message
    for fragment in fragments:
        assert fragment in message, (fragment, message)


def _slow_plant(strategy: str) -> Scenario:
    """x' = 0.5 x + u + w: L_phi = 0.5 < 1, where (5.24) as printed would not be sufficient."""
    return scenario_from_dict({
        "name": "slow", "plant": {"kind": "linear", "A": [[0.5]], "B": [[1.0]]},
        "constraints": {"u_min": [-5.0], "u_max": [5.0]},
        "cost": {"Q": [[1.0]], "R": [[0.1]]},
        "terminal": {"epsilon": 0.5, "epsilon_f": 0.3},
        "controller": {"strategy": strategy, "T0": 5.0, "delta": 0.1, "alpha": 0.5,
                       **({"gamma": 0.5} if strategy == "intermittent-event" else {})},
        "simulation": {"x0": [2.0], "duration": 6.0}}, source="<slow>")


def test_5_24_keeps_feasibility_one_check_ahead_for_L_phi_below_one() -> None:
    """(5.23)-(5.24): an error just below the event threshold at a check, grown over one check
    period by the Gronwall bound with the largest disturbance w~_max, stays below the
    feasibility threshold (5.19) of the next check -- for every T_k* and delta_k*, with
    L_phi = 0.5 < 1 (the printed (5.24) drops a 1/L_phi that matters there)."""
    s = _slow_plant("intermittent-event").strategy
    L, w = s.L_phi, s.w_tilde_max
    assert abs(L - 0.5) < 1e-12 and w > 0
    for T_star in (0.5, 1.0, 2.0, float(s.T0_star)):
        for check in (0.01, 0.1, 0.5, 1.0):
            e0 = s.event_threshold(T_star, check)
            if e0 <= 0:
                continue
            grown = math.exp(L * check) * e0 + w / L * math.expm1(L * check)
            assert grown <= s.feasibility_threshold(T_star) * (1 + 1e-12)
            # and the printed form would have been too loose
            printed = s.feasibility_threshold(T_star + check) - w * -math.expm1(-L * check)
            assert printed > e0


def test_a_restart_keeps_the_runs_T0_star() -> None:
    """After a failure the strategy restarts from T_0 at the current state; T_0* (and w~_max,
    the bound T_0*/alpha) stays that of t_0, and the decision records its own bound."""
    sc = _slow_plant("variable-horizon")
    s = sc.strategy
    T0_star = s.T0_star
    s.decide(0.0, sc.x0)
    s.restart()
    packet = s.decide(1.0, np.array([1.5]))
    assert s.T0_star == T0_star
    cert = packet.certificate
    assert cert["restart"] and cert["restart_bound"] == pytest.approx(
        1.0 + cert["time_to_terminal"] / s.alpha)


@pytest.mark.parametrize("strategy", ["intermittent-event", "variable-horizon"])
def test_constants_say_how_L_phi_was_obtained(strategy: str) -> None:
    """The sound bound of L_phi over the region, its method and the region reach the run
    result's constants (``how``), and a given L_phi is recorded as given."""
    s = scenario_from_dict(vdp_table(strategy), source="<vdp>").strategy
    how = s.constants()["how"]
    computed = how["computed"]
    assert how["given"] == [] and how["region"] == "given"
    assert computed["L_phi"] == s.L_phi and computed["L_phi_lower"] <= s.L_phi
    assert computed["region"]["x_min"] == [-1.7, -1.7] and "P-norm" in computed["method"]
    given = scenario_from_dict(vdp_table(strategy, L_phi=2.5), source="<vdp>").strategy
    assert given.constants()["how"] == {"given": ["L_phi"]} and given.L_phi == 2.5
