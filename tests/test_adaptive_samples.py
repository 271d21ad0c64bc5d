"""Algorithms 4.1 and 4.2: Lemma 4.5, the error bound of Lemmas 4.3-4.4 against the realised
error, Theorem 4.1's decrease of J*, constraints, the dual mode, and N on Example 4.2.

The closed loops use the default local L_J (per decision, from the OCP's costates, apmpc.
value_bounds): with the sound constant of (4.17) the intervals are about 1e-20 s (see
docs/reproduction.md).  Theorem 4.1's decrease is then a property to be checked, not one that
is guaranteed: the strategy verifies it before sending (tests/test_adaptive_samples_a_priori.py)
and again after the fact, and these tests check it independently.
"""

from __future__ import annotations

import itertools
import math
import tomllib
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from apmpc.errors import InputError
from apmpc.numerics.sample_selection import (
    ERROR_BOUNDS,
    choose_intervals,
    error_bound,
    error_bound_at,
    first_violation,
    h_x,
    optimal_split,
)
from apmpc.scenario.loading import load_scenario, scenario_from_dict
from apmpc.scenario.thesis_examples import ALG_4_2_EX_4_1, ALG_4_2_EX_4_2, example
from apmpc.strategies.adaptive_samples import AdaptiveSamples

EXAMPLES = Path(__file__).resolve().parents[1] / "src" / "apmpc" / "examples"
PENDULUM = EXAMPLES / "pendulum-adaptive-samples.toml"
CARTPOLE = EXAMPLES / "cartpole-adaptive-samples.toml"


# ---------------------------------------------------------------------------------------------
# Algorithm 4.1 and Lemma 4.5


@pytest.mark.parametrize("tau", [1e-4, 0.05, 0.5, 2.0, 7.0])
@pytest.mark.parametrize("L_phi", [1e-9, 0.3, 2.83, 9.8])
def test_lemma_4_5_split_maximises_4_33(tau: float, L_phi: float) -> None:
    """delta* lies in (0, tau_n) and maximises delta (e^{L_phi (tau - delta)} - 1) of (4.33),
    compared with a grid of 20001 points."""
    d = optimal_split(tau, L_phi)
    assert 0.0 < d < tau

    def g(v: np.ndarray) -> np.ndarray:
        return v * np.expm1(L_phi * (tau - v))

    grid = np.linspace(0.0, tau, 20001)
    best = grid[np.argmax(g(grid))]
    assert abs(d - best) <= 2 * tau / 20000
    assert g(np.array(d)) >= g(grid).max() * (1 - 1e-9)


def test_h_x_and_error_bound_recursion() -> None:
    """(4.24) matches its series near L_phi = 0 and solves the comparison ODE
    e' = L_phi e + 2 K_u L_G t; the sharp bound (factor 1) solves e' = L_phi e + K_u L_G t, the
    comparison equation of (4.21); (4.23) chains the samples; error_bound_at agrees with both at
    the sample instants and grows between them."""
    K_u, L_G = 1.5, 1.05
    t = np.linspace(0, 2, 9)
    assert np.allclose(h_x(t, K_u, L_G, 1e-7), 2 * K_u * L_G * t**2 / 2, rtol=1e-5)
    assert np.allclose(h_x(t, K_u, L_G, 1e-7, ERROR_BOUNDS["sharp"]), K_u * L_G * t**2 / 2,
                       rtol=1e-5)
    L = 2.1
    tf_ = np.linspace(0, 2, 4001)
    hs = h_x(tf_, K_u, L_G, L, ERROR_BOUNDS["sharp"])
    dhs = np.gradient(hs, tf_, edge_order=2)
    assert np.allclose(dhs[1:-1], L * hs[1:-1] + K_u * L_G * tf_[1:-1], rtol=1e-5, atol=1e-6)
    # e(t) = 2 K_u L_G (e^{Lt} - 1 - Lt) / L^2 solves e' = L e + 2 K_u L_G t, e(0) = 0
    tf = np.linspace(0, 2, 4001)
    h = h_x(tf, K_u, L_G, L)
    dh = np.gradient(h, tf, edge_order=2)
    assert h[0] == 0.0
    assert np.allclose(dh[1:-1], L * h[1:-1] + 2 * K_u * L_G * tf[1:-1], rtol=1e-5, atol=1e-6)
    deltas = [0.3, 0.2, 0.4]
    E = error_bound(deltas, K_u, L_G, L)
    E2 = (h_x(0.3, K_u, L_G, L) * math.exp(L * 0.2) + h_x(0.2, K_u, L_G, L)) * math.exp(L * 0.4)
    assert pytest.approx(E2 + h_x(0.4, K_u, L_G, L), rel=1e-12) == E
    at = error_bound_at(np.cumsum(deltas), deltas, K_u, L_G, L)
    assert at[-1] == pytest.approx(E, rel=1e-12)
    assert at[0] == pytest.approx(error_bound(deltas[:1], K_u, L_G, L), rel=1e-12)
    s = np.linspace(0, 0.9, 200)
    assert np.all(np.diff(error_bound_at(s, deltas, K_u, L_G, L)) > 0)


def test_first_violation_resolves_tiny_and_ordinary_crossings() -> None:
    """tau_1 of Algorithm 4.1 is the crossing of E_x and the right-hand side of (4.26), also
    when it lies twenty orders of magnitude below the search grid (sound constants)."""
    K_u, L_G = 1.0, 0.25
    for slope in (1e-17, 1e-3, 0.4):
        def R(s: np.ndarray, E: np.ndarray, slope: float = slope) -> np.ndarray:
            return slope * np.asarray(s)
        tau, capped = first_violation(0.0, 0.0, R, K_u, L_G, 1e-12, 10.0)
        assert not capped
        # with L_phi -> 0, E_x = K_u L_G tau^2 = slope tau at tau = slope / (K_u L_G)
        assert tau == pytest.approx(slope / (K_u * L_G), rel=1e-6)
        assert h_x(tau, K_u, L_G, 1e-12) < R(tau, 0.0)


def test_first_violation_with_a_state_dependent_rhs() -> None:
    """With R(s, E) = sigma int F / (L(s) + H E) (a local L_J) the crossing is where
    E (L + H E) = sigma int F, the exact condition, found to the solver's tolerance."""
    K_u, L_G, L_phi, H = 1.0, 0.5, 0.7, 3.0

    def R(s: np.ndarray, E: np.ndarray) -> np.ndarray:
        s = np.asarray(s)
        return 0.2 * s / (2.0 - s / 10.0 + H * np.asarray(E))

    tau, capped = first_violation(0.0, 0.0, R, K_u, L_G, L_phi, 10.0, factor=1.0)
    assert not capped
    E = float(h_x(tau, K_u, L_G, L_phi, 1.0))
    assert float(R(tau, E)) > E
    E2 = float(h_x(tau * (1 + 1e-6), K_u, L_G, L_phi, 1.0))
    assert float(R(tau * (1 + 1e-6), E2)) <= E2


def test_choose_intervals_keeps_4_26_and_grows_with_N() -> None:
    """The intervals keep (4.26) at t_{k+1}, each of tau_n is where it would fail, and more
    samples never shorten the time to the next transmission."""
    K_u, L_G, L_phi = 1.5, 1.05, 2.1
    def R(s: np.ndarray, E: np.ndarray) -> np.ndarray:   # the integral of a decaying cost
        return 0.05 * (1 - np.exp(-np.asarray(s)))
    for factor in ERROR_BOUNDS.values():
        totals = []
        for N in (1, 2, 3, 5, 10):
            iv = choose_intervals(N, R, K_u, L_G, L_phi, 6.0, factor=factor)
            assert len(iv.deltas) == N and all(d > 0 for d in iv.deltas)
            assert iv.error_bound < iv.rhs
            assert iv.error_bound == pytest.approx(error_bound(iv.deltas, K_u, L_G, L_phi,
                                                               factor=factor))
            s = np.linspace(0, iv.total, 400)
            assert np.all(error_bound_at(s, iv.deltas, K_u, L_G, L_phi, factor=factor)
                          <= R(s, 0.0) + 1e-12)
            totals.append(iv.total)
        assert all(b >= a * (1 - 1e-9) for a, b in itertools.pairwise(totals))


def test_floor_lengthens_the_last_interval_and_says_so() -> None:
    iv = choose_intervals(2, lambda s, E: 1e-6 * np.asarray(s), 1.0, 1.0, 1.0, 5.0)
    floored = iv.with_floor(0.05)
    assert floored.floored and not iv.floored
    assert floored.total == pytest.approx(0.05) and floored.requested == pytest.approx(iv.total)
    assert floored.deltas[:-1] == iv.deltas[:-1]
    assert iv.with_floor(iv.total / 2) is iv


# ---------------------------------------------------------------------------------------------
# Closed loops, stepped here with an independent integrator


class Replay:
    """Algorithm 4.2 stepped decision by decision without the network: at each t_k the packet's
    samples are applied to the plant (CVODES, tight tolerances), and x*(t) is re-integrated from
    x(t_k) under the optimal piecewise-linear u*(t), so that ||x - x*|| is realised exactly."""

    def __init__(self, strategy: AdaptiveSamples):
        self.s = strategy
        f = strategy.model.casadi_function
        n, m = strategy.model.n, strategy.model.m
        x, u0, slope, tau, r = (ca.SX.sym(k, d) for k, d in
                                (("x", n), ("u0", m), ("slope", m), ("tau", 1), ("r", 1)))
        dae = {"x": x, "t": r, "p": ca.vertcat(u0, slope, tau),
               "ode": tau * f(x, u0 + slope * tau * r)}
        self.step = ca.integrator("replay", "cvodes", dae, 0.0, 1.0,
                                  {"abstol": 1e-12, "reltol": 1e-11})

    def advance(self, x: np.ndarray, u0: np.ndarray, slope: np.ndarray, dt: float) -> np.ndarray:
        p = np.concatenate([u0, slope, [dt]])
        return np.asarray(self.step(x0=x, p=p)["xf"]).ravel()

    def check_decision(self, x: np.ndarray, packet, checks: int = 40) -> tuple[np.ndarray, float]:
        """The realised state at t_{k+1}, and the largest ratio ||x - x*|| / E_x seen."""
        sol = self.s.last_solution
        cert = packet.certificate
        deltas = cert["intervals"]
        samples = packet.schedule.values
        ends = np.cumsum(deltas)
        times = np.unique(np.concatenate([np.linspace(0, ends[-1], checks + 1)[1:], ends]))
        breaks = np.unique(np.concatenate([times, sol.nodes[sol.nodes < ends[-1]], [0.0]]))
        xs, xo = x.copy(), x.copy()
        worst = 0.0
        for a, b in itertools.pairwise(breaks):
            j = min(int(np.searchsorted(sol.nodes, a, side="right")) - 1, len(sol.nodes) - 2)
            h = sol.nodes[j + 1] - sol.nodes[j]
            slope = (sol.u[j + 1] - sol.u[j]) / h
            xs = self.advance(xs, sol.input_at(a), slope, b - a)           # x* under u*
            n = min(int(np.searchsorted(ends, a, side="right")), len(deltas) - 1)
            xo = self.advance(xo, samples[n], np.zeros_like(samples[n]), b - a)   # held samples
            if np.any(np.isclose(b, times)):
                E = float(error_bound_at(b, deltas, cert["K_u"], self.s.lipschitz["L_G"],
                                         self.s.lipschitz["L_phi"],
                                         factor=ERROR_BOUNDS[self.s.error_bound])[0])
                worst = max(worst, float(np.linalg.norm(xo - xs)) / E)
        return xo, worst


def replay(table: dict, decisions: int) -> tuple[AdaptiveSamples, list[dict]]:
    sc = scenario_from_dict(table, source=f"<{table['name']}>")
    s = sc.strategy
    assert isinstance(s, AdaptiveSamples)
    rp = Replay(s)
    x, t = np.asarray(sc.x0, float), 0.0
    rows = []
    for _ in range(decisions):
        packet = s.decide(t, x)
        if packet.mode != "mpc":
            break
        sol = s.last_solution
        x_next, worst = rp.check_decision(x, packet)
        rows.append({"t": t, "x": x, "cost": packet.certificate["cost"], "worst": worst,
                     "total": float(np.sum(packet.certificate["intervals"])), "sol": sol})
        t += rows[-1]["total"]
        x = x_next
    return s, rows


def _example_file(path: Path, module: str) -> dict:
    table = tomllib.loads(path.read_text()) | {"name": path.stem}
    table["plant"]["dynamics"] = str(EXAMPLES / module)
    return table


CASES = {
    "example-4.1": example("example-4.1", ALG_4_2_EX_4_1),
    "example-4.2 (N = 3)": example("example-4.2", {**ALG_4_2_EX_4_2, "controller.N": 3}),
    "pendulum": _example_file(PENDULUM, "pendulum.py:pendulum"),
    "cart-pole": _example_file(CARTPOLE, "cartpole.py:cartpole"),
}


@pytest.fixture(scope="module", params=list(CASES))
def replayed(request: pytest.FixtureRequest) -> tuple[AdaptiveSamples, list[dict]]:
    return replay(CASES[request.param], 12)


def test_realised_error_never_exceeds_E_x(replayed) -> None:
    """Lemmas 4.3-4.4: ||x(t) - x*(t)|| <= E_x(t) at 40+ instants of every interval."""
    _, rows = replayed
    assert rows
    for r in rows:
        assert r["worst"] <= 1.0, r


def test_theorem_4_1_cost_decreases(replayed) -> None:
    """Theorem 4.1: J*(x(t_{k+1})) < J*(x(t_k)) at every decision outside Phi, and by at least
    what (4.14) promises, (1 - sigma) int_0^{Delta} F(x*, u*) ds."""
    s, rows = replayed
    for a, b in itertools.pairwise(rows):
        promised = (1 - s.sigma) * float(a["sol"].running_cost(a["total"]))
        assert b["cost"] < a["cost"] - promised + 1e-7 * a["cost"], (a["t"], b["t"])


def test_optimal_inputs_respect_bounds_and_slope(replayed) -> None:
    """Problem 4.1's u* keeps the input bounds and ||du/dt|| <= K_u (4.7) on the whole
    horizon, and the transmitted samples are values of u*."""
    s, rows = replayed
    lo, hi = s.constraints.u_min, s.constraints.u_max
    for r in rows:
        u = r["sol"].u
        assert np.all(u >= lo - 1e-7) and np.all(u <= hi + 1e-7)
        slopes = np.linalg.norm(np.diff(u, axis=0), axis=1) / np.diff(r["sol"].nodes)
        assert slopes.max() <= s.K_u * (1 + 1e-6)


@pytest.fixture(scope="module", params=list(CASES))
def closed_loop(request: pytest.FixtureRequest):
    table = CASES[request.param]
    sc = scenario_from_dict(table, source=f"<{table['name']}>")
    return sc.strategy, sc.run()


def test_closed_loop_enters_phi_and_stays(closed_loop) -> None:
    """Over the network (simulate): J* decreases at every MPC decision, inputs stay in their
    bounds, the state enters Phi and stays there under the plant-side local controller, and
    nothing is transmitted after the entry (Remark 4.1, second option)."""
    s, res = closed_loop
    assert not res.failures
    costs = [d["certificate"]["cost"] for d in res.decisions if d["mode"] == "mpc"]
    assert len(costs) >= 2 and np.all(np.diff(costs) < 0)
    assert res.metrics["max_constraint_violation"] <= 1e-6
    entry = res.metrics["terminal_entry_time"]
    assert entry is not None
    after = res.t >= entry
    V = np.einsum("ij,jk,ik->i", res.x[after], s.terminal.P, res.x[after])
    assert V.max() <= s.terminal.level * (1 + 1e-6)
    modes = [d["mode"] for d in res.decisions]
    assert modes[-1] == "local" and modes.count("local") == 1
    assert max(res.report_times) == pytest.approx(res.decisions[-1]["t"])


def test_more_samples_fewer_transmissions_on_example_4_2() -> None:
    """Example 4.2: the number of transmissions does not increase with N (Fig. 4.13)."""
    counts = []
    for N in (1, 2, 5, 20):
        table = example("example-4.2", {**ALG_4_2_EX_4_2, "controller.N": N})
        counts.append(scenario_from_dict(table, source="<ex-4.2>").run().metrics["transmissions"])
    assert all(b <= a for a, b in itertools.pairwise(counts)), counts
    assert counts[-1] < counts[0]


def test_network_dual_mode_samples_kappa() -> None:
    """Remark 4.1, first option: inside Phi, kappa(x) is sent every delta_l; with a small
    delta_l (0.1) the state stays in Phi and the MPC is not needed again."""
    table = example("example-4.1", {**ALG_4_2_EX_4_1,
                                     "controller.local_mode": "network",
                                     "controller.delta_l": 0.1, "simulation.duration": 20.0})
    sc = scenario_from_dict(table, source="<ex-4.1>")
    res = sc.run()
    modes = [d["mode"] for d in res.decisions]
    first = modes.index("local")
    assert set(modes[first:]) == {"local"} and len(modes) - first >= 100
    local_t = [d["t"] for d in res.decisions[first:]]
    assert np.allclose(np.diff(local_t), 0.1, atol=1e-9)
    after = res.t >= local_t[0]
    V = np.einsum("ij,jk,ik->i", res.x[after], sc.strategy.terminal.P, res.x[after])
    assert V.max() <= sc.strategy.terminal.level


def test_pendulum_scenario_file_loads() -> None:
    sc = load_scenario(PENDULUM)
    assert isinstance(sc.strategy, AdaptiveSamples) and sc.strategy.N == 2


def test_bad_inputs_are_named() -> None:
    for key, value, needle in (("controller.sigma", 1.5, "sigma"),
                               ("constraints.du_max", None, "du_max"),
                               ("terminal.epsilon_f", 5.0, r"epsilon_f.*epsilon = 4\b"),
                               ("controller.L_J", "guess", "L_J"),
                               ("controller.L_J_factor", 0.0, "L_J_factor"),
                               ("controller.error_bound", "loose", "error_bound"),
                               ("controller.min_interval", 10.0, "min_interval")):
        table = example("example-4.1", {**ALG_4_2_EX_4_1, key: value})
        with pytest.raises(InputError, match=needle):
            scenario_from_dict(table, source="<bad>")


def test_value_gradient_matches_finite_differences() -> None:
    """grad J* from the OCP's multipliers (used by the local and the estimated L_J) against
    central differences of J* (re-solved at x0 +- h e_i)."""
    sc = scenario_from_dict(CASES["example-4.2 (N = 3)"], source="<ex-4.2>")
    ocp = sc.strategy.ocp
    x0 = np.array([-3.0, -1.5, 1.0])
    g = ocp.solve(x0).value_gradient
    assert np.allclose(g, _fd_gradient(ocp, x0, 1e-4), rtol=1e-4, atol=1e-6)


def _fd_gradient(ocp, x: np.ndarray, h: float) -> np.ndarray:
    """grad J*(x) by central differences of cold re-solves of the OCP."""
    fd = np.zeros(x.size)
    for i in range(x.size):
        e = np.zeros(x.size)
        e[i] = h
        ocp.reset()
        fd[i] = (ocp.solve(x + e).cost - ocp.solve(x - e).cost) / (2 * h)
    return fd


def test_remark_4_4_delay_compensation() -> None:
    """With a channel delay (0.02 each way, tau_d = 0.04 by default), each packet starts at
    t_k + tau_d from the predicted state; J* still decreases at every decision, the state enters
    Phi, and every interval respects (4.35), Delta_N < T_p - tau_d."""
    table = example("example-4.1", {**ALG_4_2_EX_4_1,
                                     "channel.delay": 0.02, "simulation.duration": 20.0})
    sc = scenario_from_dict(table, source="<ex-4.1 delayed>")
    assert sc.strategy.tau_d == pytest.approx(0.04)
    res = sc.run()
    assert not res.failures
    mpc = [d for d in res.decisions if d["mode"] == "mpc"]
    costs = [d["certificate"]["cost"] for d in mpc]
    assert len(costs) >= 5 and np.all(np.diff(costs) < 0)
    assert all("predicted_state" in d["certificate"] for d in mpc)
    assert all(sum(d["certificate"]["intervals"]) < 10.0 - 0.04 for d in mpc)
    assert res.metrics["terminal_entry_time"] is not None


def test_remark_4_5_disturbed_run_still_decreases() -> None:
    """With ||w|| <= w_max = 0.002 (uniform in the 2-ball, piecewise constant) the error bound
    becomes E_x-hat: the intervals are shorter than undisturbed ones and J* still decreases at
    every decision."""
    base = {**ALG_4_2_EX_4_1, "simulation.duration": 20.0}
    table = example("example-4.1", {**base, "disturbance.bound": 0.002,
                                     "disturbance.norm": "2", "disturbance.seed": 3})
    sc = scenario_from_dict(table, source="<ex-4.1 disturbed>")
    assert sc.strategy.w_max == pytest.approx(0.002)
    res = sc.run()
    assert not res.failures
    costs = [d["certificate"]["cost"] for d in res.decisions if d["mode"] == "mpc"]
    assert len(costs) >= 5 and np.all(np.diff(costs) < 0)
    first = _requested(res.decisions[0]["certificate"])
    calm = scenario_from_dict(example("example-4.1", base), source="<ex-4.1>").strategy
    assert first < _requested(calm.decide(0.0, sc.x0).certificate)


def _requested(cert: dict) -> float:
    """t_{k+1} - t_k as (4.26) admits it (before a floor)."""
    return cert["floor"]["requested"] if "floor" in cert else float(np.sum(cert["intervals"]))


# ---------------------------------------------------------------------------------------------
# The local L_J, the decrease check, the floor


def _checks(res) -> list[dict]:
    return [d["certificate"]["decrease_check"] for d in res.decisions
            if d["certificate"].get("decrease_check") is not None]


def test_costates_are_the_gradient_of_J_star_along_the_prediction() -> None:
    """The costates lambda_j (multipliers of the shooting constraints) against central
    differences of J* re-solved over the full horizon at x*(t_j): the local L_J reads
    ||grad J*(x*(t_{k+1}))|| from them without another solve."""
    sc = scenario_from_dict(CASES["pendulum"], source="<pendulum>")
    ocp = sc.strategy.ocp
    sol = ocp.solve(sc.x0)
    assert sol.costates.shape == (len(sol.nodes), 2)
    assert np.allclose(sol.costates[0], sol.value_gradient)
    for j in (2, 8, 16):
        fd = _fd_gradient(ocp, sol.x[j], 1e-5)
        assert np.linalg.norm(sol.costates[j] - fd) <= 0.03 * np.linalg.norm(fd), (j, fd)


def test_local_L_J_bounds_grad_J_star_on_the_ball() -> None:
    """At each of the first decisions, ||grad J*(x)|| (re-solved, independent of the costates)
    at points of the ball of radius E_x around x*(t_{k+1}) stays below the L_J the decision
    used: the Lipschitz constant that (4.16) needs holds where it is needed."""
    sc = scenario_from_dict(CASES["example-4.1"], source="<ex-4.1>")
    s = sc.strategy
    rng = np.random.default_rng(0)
    x, t = np.asarray(sc.x0, float), 0.0
    probe = AdaptiveSamples(s.model, s.Q, s.R, horizon=s.horizon, delta=s.delta,
                            constraints=s.constraints, terminal=s.terminal,
                            constants=dict(s.lipschitz))
    for _ in range(4):
        packet = s.decide(t, x)
        cert = packet.certificate
        sol = s.last_solution
        total = float(np.sum(cert["intervals"]))
        centre = sol.state_at(total)
        for _ in range(6):
            d = rng.normal(size=s.model.n)
            pt = centre + cert["error_bound"] * rng.uniform() * d / np.linalg.norm(d)
            probe.ocp.reset()
            g = np.linalg.norm(probe.ocp.solve(pt).value_gradient)
            assert g <= cert["L_J"], (t, g, cert["L_J"])
        t += total
        x = centre          # the nominal continuation is enough to walk along the run


@pytest.mark.parametrize("case,x0s", [
    ("pendulum", [[1.0, 0.0], [-1.2, 0.5], [0.6, -1.5]]),
    ("example-4.1", [[1.0, 0.0, 0.0, 0.0], [-1.0, 0.0, 0.0, 0.0], [0.7, 0.2, 0.0, 0.0]]),
])
def test_theorem_4_1_decrease_check_holds_with_the_default_L_J(case: str, x0s: list) -> None:
    """The after-the-fact check of Theorem 4.1's decrease, J*(x(t_{k+1})) <= J*(x(t_k)) -
    (1 - sigma) int F, holds at every decision from several initial states with the default
    local L_J; the run enters Phi and the factor never had to grow."""
    for x0 in x0s:
        table = {**CASES[case], "simulation": {**CASES[case]["simulation"], "x0": x0}}
        res = scenario_from_dict(table, source=f"<{case}>").run()
        assert not res.failures
        checks = _checks(res)
        assert len(checks) >= 1
        assert all(c["holds"] for c in checks), [c for c in checks if not c["holds"]]
        for c in checks:       # recomputed from the recorded costs
            assert c["cost"] <= c["cost_k"] - c["required_decrease"] + 1e-6 * c["cost_k"]
        mpc = [d["certificate"] for d in res.decisions if d["mode"] == "mpc"]
        assert all(c["L_J_method"] == "local" and c["L_J_factor"] == 1.0 for c in mpc)
        assert res.metrics["terminal_entry_time"] is not None


def test_a_factor_forced_too_small_is_caught_before_sending() -> None:
    """With gamma_0 = 0.001 the intervals of (4.26) outgrow what the decrease allows: the check
    before sending rejects them and sends shorter ones (before it, the check at the next report
    failed here), so the after-the-fact monitor holds at every report."""
    table = example("example-4.1", {**ALG_4_2_EX_4_1, "controller.L_J_factor": 0.001})
    res = scenario_from_dict(table, source="<ex-4.1 small factor>").run()
    mpc = [d["certificate"] for d in res.decisions if d["mode"] == "mpc"]
    rejected = [c for c in mpc if c["a_priori"]["tried"][0][1] is False]
    assert rejected, [c["a_priori"] for c in mpc]
    for c in rejected:
        assert c["a_priori"]["interval_bound"] == "bisection: shorter"
        assert sum(c["intervals"]) < c["a_priori"]["condition_interval"]
    assert all(c["a_priori"]["verified_before_sending"] for c in mpc)
    assert all(c["holds"] for c in _checks(res))
    assert res.metrics["theorem_checks"]["violated_no_fault"] == 0


def test_sound_L_J_is_lengthened_by_the_check_before_sending() -> None:
    """L_J = "sound" (4.17): (4.26) admits intervals of microseconds; the check before sending
    verifies longer ones (at least the OCP grid) at every decision, with no floor and no
    warning, and the run is bounded by duration / delta decisions."""
    table = example("example-4.2", {**ALG_4_2_EX_4_2, "controller.L_J": "sound",
                                     "simulation.duration": 3.0})
    res = scenario_from_dict(table, source="<ex-4.2 sound>").run()
    assert res.completed and not res.failures
    mpc = [d["certificate"] for d in res.decisions if d["mode"] == "mpc"]
    assert len(mpc) <= 3.0 / 0.1 + 2
    for c in mpc:
        ap = c["a_priori"]
        assert ap["condition_interval"] < 1e-3 and ap["verified_before_sending"]
        assert sum(c["intervals"]) >= 0.1 - 1e-12 and "floor" not in c
    assert all(c["L_J_method"] == "sound" for c in mpc)
    assert not res.warnings


def test_decision_rate_guard_stops_collapsing_intervals() -> None:
    """With the sound L_J and a disturbance bound (w_max = 1e-6), the margin (4.17) puts on the
    check before sending soon leaves only the interval of (4.26) with the sound L_J,
    microseconds; without a floor (the default) the loop stops after a bounded number of
    decisions, records why, and keeps the trajectory."""
    table = example("example-4.2", {**ALG_4_2_EX_4_2, "controller.L_J": "sound",
                                     "disturbance.bound": 1e-6, "disturbance.norm": "2",
                                     "disturbance.seed": 1})
    res = scenario_from_dict(table, source="<ex-4.2 no floor>").run()
    assert not res.completed
    assert "DecisionRateExceeded" in res.failures[-1]["reason"]
    assert "min_interval" in res.failures[-1]["reason"]
    last = res.decisions[-1]["certificate"]
    assert last["a_priori"]["interval_bound"] in ("(4.26) sound L_J", "sound L_J (4.17)")
    assert sum(last["intervals"]) < 1e-3 and last["a_priori"]["margin"] > 0
    assert len(res.t) >= 1


def test_epsilon_f_defaults_to_half_epsilon() -> None:
    table = example("example-4.1", {**ALG_4_2_EX_4_1, "terminal.epsilon_f": None})
    s = scenario_from_dict(table, source="<ex-4.1>").strategy
    assert s.terminal.level_f == pytest.approx(s.terminal.level / 2)


def test_cartpole_and_pendulum_save_two_thirds_of_periodic_transmissions() -> None:
    """The two example plants that are not in the thesis, with the default settings: Algorithm
    4.2 converges with at most a third of periodic MPC's transmissions over the same duration,
    J* decreases at every decision (checked), the inputs keep their bounds and slope bound."""
    for case in ("pendulum", "cart-pole"):
        table = CASES[case]
        sc = scenario_from_dict(table, source=f"<{case}>")
        res = sc.run()
        assert not res.failures and res.completed
        assert res.metrics["convergence_time"] is not None
        checks = _checks(res)
        assert checks and all(c["holds"] for c in checks)
        assert res.metrics["max_constraint_violation"] <= 1e-6
        u = res.u
        K_u = sc.strategy.K_u
        for d in res.decisions:
            if d["mode"] == "mpc":
                assert d["certificate"]["K_u"] <= K_u * (1 + 1e-9)
        assert np.all(u >= sc.strategy.constraints.u_min - 1e-7)
        assert np.all(u <= sc.strategy.constraints.u_max + 1e-7)
        periodic = {**table, "controller": {"strategy": "periodic", "ocp": "continuous",
                                            "horizon": table["controller"]["horizon"],
                                            "delta": table["controller"]["delta"]}}
        base = scenario_from_dict(periodic, source=f"<{case} periodic>").run()
        assert res.metrics["transmissions"] * 3 <= base.metrics["transmissions"], case
