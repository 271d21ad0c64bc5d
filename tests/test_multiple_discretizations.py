"""Algorithm 3.1 (Section 3.1): Lemma 3.1 at many states, Theorem 3.1 along closed loops,
bisection = scan, constraints, Remarks 3.2 and 3.3, and a plant that is not in the thesis."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from apmpc import (
    Channel,
    Constraints,
    UniformDisturbance,
    cart_pendulum,
    load_scenario,
    scenario_from_dict,
    simulate,
    spring_mass_damper,
)
from apmpc.errors import InfeasibleProblem, InputError
from apmpc.numerics.terminal import discrete_terminal
from apmpc.scenario.thesis_examples import example
from apmpc.strategies.multiple_discretizations import MultipleDiscretizations

ROOT = Path(__file__).parent.parent


def alg31(name: str, **controller: object) -> dict:
    over = {"controller.strategy": "multiple-discretizations", "controller.M": 30,
            "controller.beta": 1.0, "controller.gamma": 0.5}
    over.update({f"controller.{k}": v for k, v in controller.items()})
    return example(name, over)


def run(table: dict):
    return scenario_from_dict(table).run()


def check_theorem_3_1(res, strategy: MultipleDiscretizations, slack: float = 0.0) -> None:
    """Theorem 3.1 at every decision: pattern 1 satisfies (3.17)-(3.18), and the chosen cost
    satisfies J*_{i_k}(x_k) <= J*_{i_{k-1}}(x_{k-1}) - gamma F + slack."""
    prev = None
    for d in res.decisions:
        c = d["certificate"]
        assert "theorem_3_1_violation" not in c
        J1 = c["costs"]["1"]
        assert c["cost"] <= J1 + strategy.beta + 1e-9 * max(1, J1)
        if prev is not None:
            assert c["bound"] + 1e-9 * max(1.0, J1) >= J1
            assert c["cost"] <= prev["cost"] - strategy.gamma * prev["stage_cost"] \
                + c["disturbance_term"] + slack + 1e-9 * max(1.0, prev["cost"])
        prev = c


@pytest.mark.parametrize(("name", "delta"), [("example-3.1", 0.2), ("example-3.1", 0.1),
                                             ("example-3.2", 0.1)])
def test_theorem_3_1_and_bisection_equals_scan(name: str, delta: float) -> None:
    """Along the thesis's runs Theorem 3.1 holds at every decision, and bisection over the
    patterns chooses exactly the i_k of the full scan (Lemma 3.1: admissible patterns form a
    prefix), with far fewer QP solves."""
    runs = {}
    for sel in ("bisection", "scan"):
        sc = scenario_from_dict(alg31(name, delta=delta, selection=sel))
        runs[sel] = (sc.run(), sc.strategy)
    (rb, sb), (rs, _) = runs["bisection"], runs["scan"]
    assert [d["certificate"]["pattern"] for d in rb.decisions] == \
        [d["certificate"]["pattern"] for d in rs.decisions]
    assert rb.metrics["ocp_solves"] < rs.metrics["ocp_solves"] / 3
    check_theorem_3_1(rb, sb)
    assert not any("non_prefix_admissible" in d["certificate"] for d in rs.decisions)
    assert max(d["certificate"]["pattern"] for d in rb.decisions) > 5
    assert rb.metrics["transmissions"] < rb.settings["duration"] / delta / 5
    assert rb.metrics["max_constraint_violation"] <= 1e-9


def test_cart_pendulum_converges_within_bounds() -> None:
    """Example 3.2 under Algorithm 3.1: it converges, |u| <= 10, far fewer transmissions than
    periodic (Table 3.2)."""
    res = run(alg31("example-3.2", **{}) | {"simulation": {"x0": [1.0, 0, 0, 0],
                                                           "duration": 45.0}})
    assert res.metrics["convergence_time"] is not None
    assert np.max(np.abs(res.u)) <= 10 + 1e-9
    assert res.metrics["transmissions"] < 40


def states_along(name: str, count: int) -> np.ndarray:
    res = run(example(name, {"controller.delta": 0.1}))
    idx = np.linspace(0, len(res.t) - 1, count).astype(int)
    rng = np.random.default_rng(4)
    return res.x[idx] * rng.uniform(0.5, 1.5, size=(count, 1))


@pytest.mark.parametrize(("plant", "umax", "P", "eps", "x_name"), [
    (spring_mass_damper(), None, [[6.82, 1.23], [1.23, 2.43]], 1.0, "example-3.1"),
    (cart_pendulum(l=2.0), 10.0, None, 0.01, "example-3.2"),
])
def test_lemma_3_1_at_many_states(plant, umax, P, eps, x_name) -> None:
    """Lemma 3.1: J_1* <= J_2* <= ... <= J_M* at many feasible states, and if pattern i is
    feasible so is i - 1 (also on a short horizon, where long holds become infeasible)."""
    n = plant.n
    cons = Constraints(n, 1) if umax is None else Constraints(n, 1, u_min=-umax, u_max=umax)
    term = discrete_terminal(plant, np.eye(n), [[0.1]], 0.1, cons, P=P, epsilon=eps)
    states = states_along(x_name, 25)
    infeasible_seen = False
    for horizon in (10.0, 3.0):
        strat = MultipleDiscretizations(plant, np.eye(n), [[0.1]], horizon=horizon, delta=0.1,
                                        M=20, constraints=cons, terminal=term)
        for x in states:
            costs = []
            for i in range(1, 21):
                try:
                    costs.append(strat.problem.qp(i).solve(x).cost)
                except InfeasibleProblem:
                    costs.append(np.inf)
            costs = np.array(costs)
            feasible = np.isfinite(costs)
            if not feasible.all():          # the infeasible patterns form a suffix
                infeasible_seen = True
                assert feasible[0] or not feasible.any()
                first_bad = int(np.argmin(feasible))
                assert not feasible[first_bad:].any()
            c = costs[feasible]
            assert np.all(np.diff(c) >= -1e-9 * np.maximum(1.0, c[:-1]))
    assert infeasible_seen or umax is None


def test_remark_3_2_delay_compensation_keeps_the_decrease() -> None:
    """With a bounded channel delay and forward prediction the packet starts d delta later,
    the plant holds the input meanwhile, and Theorem 3.1's decrease holds on the real loop."""
    table = alg31("example-3.2")
    table["channel"] = {"delay": [0.01, 0.04]}
    sc = scenario_from_dict(table)
    assert sc.strategy.d == 1      # tau_d = 0.08 -> one base interval
    res = sc.run()
    assert not res.failures
    check_theorem_3_1(res, sc.strategy)
    assert all(p <= sc.strategy.N_p - 1 - sc.strategy.d
               for p in (d["certificate"]["pattern"] for d in res.decisions))
    assert res.metrics["convergence_time"] is not None or np.linalg.norm(res.x[-1]) < 1e-2


def test_remark_3_3_disturbed_run_still_decreases() -> None:
    """Remark 3.3 with ||w|| <= w_max = 1e-4: without the term L_v w_max, pattern 1 violates
    (3.18) at some decisions (the rule is not implementable); with it, pattern 1 is admissible
    at every decision and the cost falls by more than two orders of magnitude (to a
    neighbourhood of the origin whose size grows with w_max)."""
    plant = cart_pendulum(l=2.0)
    cons = Constraints(4, 1, u_min=-10, u_max=10)
    w_max = 1e-4
    runs = {}
    for with_term in (True, False):
        strat = MultipleDiscretizations(plant, np.eye(4), [[0.1]], horizon=10.0, delta=0.1,
                                        M=30, constraints=cons,
                                        w_max=w_max if with_term else 0.0)
        runs[with_term] = (strat, simulate(plant, strat, [1.0, 0, 0, 0], 40.0,
                                           disturbance=UniformDisturbance(4, w_max, "2",
                                                                          seed=3)))
    strat, res = runs[True]
    costs = [d["certificate"]["cost"] for d in res.decisions]
    assert all(d["certificate"]["disturbance_term"] > 0 for d in res.decisions[1:])
    check_theorem_3_1(res, strat)
    assert costs[-1] < 1e-2 * costs[0]
    _, res_plain = runs[False]
    assert any("theorem_3_1_violation" in d["certificate"] for d in res_plain.decisions)


def test_three_state_example_not_in_the_thesis() -> None:
    """src/apmpc/examples/three-state-multiple-discretizations.toml (unstable, 3 states, 2
    inputs, input and state constraints): Theorem 3.1, bisection = scan, constraints,
    convergence."""
    sc = load_scenario(ROOT / "src" / "apmpc" / "examples"
                       / "three-state-multiple-discretizations.toml")
    res = sc.run()
    check_theorem_3_1(res, sc.strategy)
    assert res.metrics["convergence_time"] is not None
    assert res.metrics["max_constraint_violation"] <= 1e-9
    sc.strategy.selection = "scan"
    res_scan = sc.run()
    assert [d["certificate"]["pattern"] for d in res.decisions] == \
        [d["certificate"]["pattern"] for d in res_scan.decisions]


def test_bad_parameters() -> None:
    """M beyond the horizon, gamma outside (0, 1], beta < 0 are refused with the key named."""
    plant = cart_pendulum()
    cons = Constraints(4, 1, u_min=-10, u_max=10)
    for kwargs, key in (({"M": 100}, "M"), ({"M": 10, "gamma": 0.0}, "gamma"),
                        ({"M": 10, "beta": -1.0}, "beta"),
                        ({"M": 10, "tau_d": 9.95}, "tau_d")):
        with pytest.raises(InputError, match=key):
            MultipleDiscretizations(plant, np.eye(4), [[0.1]], horizon=10.0, delta=0.1,
                                    constraints=cons, **kwargs)


def test_lossy_channel_reinitialises() -> None:
    """A lost packet makes the next report arrive off schedule: the strategy restarts from its
    initialisation (pattern 1) instead of comparing with a decision the plant never applied."""
    table = alg31("example-3.2")
    res = simulate(*(lambda sc: (sc.model, sc.strategy))(scenario_from_dict(table)),
                   [1.0, 0, 0, 0], 30.0, uplink=Channel(loss=0.3, seed=2),
                   downlink=Channel(loss=0.3, seed=3))
    assert res.completed and res.ledger.balanced()
    assert res.ledger.packets_lost + res.ledger.reports_lost > 0
    assert any(d["certificate"]["initial"] for d in res.decisions[1:])
