"""Soft state constraints in Problem 3.1 (issue 13): the exact penalty with slacks.

The plant is a cart on a rail heading for a position limit it cannot stop before
(``examples/cart-wall-soft.toml``, not in the thesis).  The relaxed QP is checked against an
independent sparse CVXPY formulation with explicit slack variables; on states where the hard
problem is feasible the soft and hard optima agree; the closed loop from a state where the
hard problem is infeasible at t_0 keeps the input bounds, drives the violation to zero and
keeps Theorem 3.1's decrease of the (penalised) optimal cost.
"""

from __future__ import annotations

import copy
import json
import tomllib
from pathlib import Path

import cvxpy as cp
import numpy as np
import pytest
from typer.testing import CliRunner

from apmpc import Constraints, MultipleDiscretizations, scenario_from_dict, simulate
from apmpc.cli import app
from apmpc.errors import InfeasibleProblem, InputError
from apmpc.models import LinearModel
from apmpc.numerics.discretization import SampledData
from apmpc.numerics.terminal import discrete_terminal
from apmpc.ocp import SampledDataQP
from apmpc.scenario.loading import EXAMPLES_DIR

EXAMPLE = EXAMPLES_DIR / "cart-wall-soft.toml"
DATA = tomllib.loads(EXAMPLE.read_text())
A = np.array(DATA["plant"]["A"], float)
B = np.array(DATA["plant"]["B"], float)
Q = np.array(DATA["cost"]["Q"], float)
R = np.array(DATA["cost"]["R"], float)
DELTA, N_P = 0.2, 30
BOX = {k: DATA["constraints"][k] for k in ("u_min", "u_max", "x_min", "x_max")}


def constraints(soft: bool | list[str] = False, weight: float = 1e4) -> Constraints:
    return Constraints(2, 1, **BOX, soft=soft, soft_weight=weight)


@pytest.fixture(scope="module")
def problem() -> dict:
    model = LinearModel(A, B)
    hard = constraints()
    terminal = discrete_terminal(model, Q, R, DELTA, hard)
    return {"sd": SampledData(A, B, Q, R), "terminal": terminal, "model": model}


def qp(problem: dict, cons: Constraints, pattern: int = 1) -> SampledDataQP:
    t = problem["terminal"]
    return SampledDataQP(problem["sd"], t.P, t.K, DELTA, N_P, pattern, cons, t.level)


def _sparse_soft_reference(problem: dict, cons: Constraints, x0: np.ndarray, pattern: int,
                           reference_sampled) -> tuple[float, np.ndarray, np.ndarray]:
    """Problem 3.1 with slack variables written out: states, inputs and slacks as variables,
    H_s x_j <= h_s + s_j, s_j >= 0, penalty c1 s + c2/2 s^2, solved by CLARABEL."""
    t = problem["terminal"]
    N = N_P - pattern + 1
    taus = [pattern * DELTA] + [DELTA] * (N - 1)
    Hs, hs = cons.soft_state_polytope()
    Ch, lo, hi = cons.hard_state_rows()
    c1, c2 = cons.soft_penalty_coefficients
    X = cp.Variable((N + 1, 2))
    U = cp.Variable((N, 1))
    S = cp.Variable((N, hs.size), nonneg=True)
    cost, cons_list = 0, [X[0] == x0]
    for j, tau in enumerate(taus):
        Ad, Bd, G = reference_sampled(A, B, Q, R, tau)
        lam, V = np.linalg.eigh(G)
        L = V * np.sqrt(np.clip(lam, 0.0, None))
        cost += cp.sum_squares(L.T @ cp.hstack([X[j], U[j]]))
        cons_list += [X[j + 1] == Ad @ X[j] + Bd @ U[j], U[j] <= 1.0, U[j] >= -1.0,
                      Hs @ X[j + 1] <= hs + S[j]]
        if Ch.size:
            fin_hi, fin_lo = np.isfinite(hi), np.isfinite(lo)
            cons_list += [Ch[fin_hi] @ X[j + 1] <= hi[fin_hi],
                          Ch[fin_lo] @ X[j + 1] >= lo[fin_lo]]
    Lp = np.linalg.cholesky(t.P)
    cost += cp.sum_squares(Lp.T @ X[N]) + c1 * cp.sum(S) + 0.5 * c2 * cp.sum_squares(S)
    cons_list.append(cp.sum_squares(Lp.T @ X[N]) <= t.level)
    prob = cp.Problem(cp.Minimize(cost), cons_list)
    prob.solve(solver="CLARABEL", tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10)
    assert prob.status == "optimal"
    return float(prob.value), U.value, S.value


@pytest.mark.parametrize("pattern", [1, 3])
@pytest.mark.parametrize("x0", [[0.0, 1.8], [1.2, 0.5], [-0.5, 2.5]])
def test_soft_qp_matches_a_sparse_formulation_with_slacks(problem, reference_sampled, x0,
                                                          pattern) -> None:
    """From states where the hard Problem 3.1 is infeasible, the relaxed QP's optimum, its
    first inputs and its slacks equal those of the sparse formulation with slack variables."""
    x0 = np.array(x0)
    with pytest.raises(InfeasibleProblem):
        qp(problem, constraints(), pattern).solve(x0)
    cons = constraints(soft=["x_max"], weight=100.0)
    sol = qp(problem, cons, pattern).solve(x0)
    cost, u, s = _sparse_soft_reference(problem, cons, x0, pattern, reference_sampled)
    assert sol.cost == pytest.approx(cost, rel=1e-6)
    assert np.max(np.abs(sol.u - u)) <= 1e-5
    assert np.max(np.abs(sol.slacks - s)) <= 1e-5
    assert sol.slacks.max() > 1e-3                      # the limit is really violated
    assert np.max(np.abs(sol.u)) <= 1.0 + 1e-9          # inputs stay hard


def test_slacks_are_the_violations_of_the_predicted_states(problem) -> None:
    """At the optimum s_j = max(0, H_s x_j - h_s) for j = 1..N: no slack is spent where the
    soft rows hold."""
    cons = constraints(soft=True)
    sol = qp(problem, cons).solve(np.array([0.0, 1.8]))
    Hs, hs = cons.soft_state_polytope()
    viol = np.maximum(0.0, sol.x[1:] @ Hs.T - hs)
    assert np.max(np.abs(sol.slacks - viol)) <= 1e-7
    assert sol.slacks.shape == (N_P, hs.size) and sol.slacks.max() > 0.1


@pytest.mark.parametrize("pattern", [1, 4])
def test_soft_equals_hard_where_the_hard_problem_is_feasible(problem, pattern) -> None:
    """On random states where the hard problem is feasible, the exact penalty changes nothing:
    costs, inputs and predicted states agree to 1e-6 and every slack is 0."""
    rng = np.random.default_rng(13)
    hard, soft = qp(problem, constraints(), pattern), qp(problem, constraints(soft=True),
                                                         pattern)
    compared = 0
    while compared < 15:
        x0 = rng.uniform([-1.0, -1.5], [1.0, 1.5])
        try:
            h = hard.solve(x0)
        except InfeasibleProblem:
            continue
        s = soft.solve(x0)
        assert s.cost == pytest.approx(h.cost, rel=1e-6, abs=1e-9)
        assert np.max(np.abs(s.u - h.u)) <= 1e-6
        assert np.max(np.abs(s.x - h.x)) <= 1e-6
        assert np.max(s.slacks) <= 1e-8
        compared += 1


@pytest.fixture(scope="module")
def runs() -> dict:
    out = {}
    for name, ctl in (("alg3.1", DATA["controller"]),
                      ("periodic", {"strategy": "periodic", "horizon": 10.0, "delta": 0.2})):
        data = copy.deepcopy(DATA)
        data["controller"] = dict(ctl)
        sc = scenario_from_dict(data, source=str(EXAMPLE))
        out[name] = (sc.run(), sc.strategy)
    return out


@pytest.mark.parametrize("name", ["alg3.1", "periodic"])
def test_infeasible_start_runs_soft_and_the_violation_goes_to_zero(runs, name) -> None:
    """The hard problem is infeasible at t_0; soft, the run completes, the force stays within
    |u| <= 1, the position limit is violated at first and the violation falls to zero after its
    peak and stays there; the cart converges."""
    res, _ = runs[name]
    assert res.completed and not res.failures
    assert np.max(np.abs(res.u)) <= 1.0 + 1e-9
    soft = res.metrics["soft_constraints"]
    v = res.violation
    assert v.shape == res.t.shape
    assert soft["max_violation"] == pytest.approx(v.max()) and v.max() > 0.3
    peak = int(np.argmax(v))
    assert np.all(np.diff(v[peak:]) <= 1e-9)            # decreasing after its peak
    assert soft["final_violation"] == 0.0
    assert soft["satisfied_from"] is not None and soft["satisfied_from"] < 5.0
    assert np.all(v[res.t >= soft["satisfied_from"]] <= 1e-9)
    assert res.metrics["convergence_time"] is not None
    # the overshoot is the least the force allows: braking at u = -1 from the start
    x_dot = res.x[:, 1]
    assert np.all(res.u[: int(np.argmax(x_dot < 0))] <= -1.0 + 1e-6)


def test_theorem_3_1_holds_for_the_penalised_cost(runs) -> None:
    """Algorithm 3.1 with soft rows: the chosen optimal cost (penalty included) decreases at
    every decision by gamma times the stage cost, J*_{i_k} <= J*_{i_{k-1}} - gamma F, and is
    bounded by pattern 1's plus beta F (3.17) -- the shifted candidate stays feasible for the
    relaxed problem, so the thesis's argument carries over."""
    res, strategy = runs["alg3.1"]
    prev = None
    for d in res.decisions:
        c = d["certificate"]
        assert "theorem_3_1_violation" not in c
        if prev is not None:
            assert c["cost"] <= prev["cost"] - strategy.gamma * prev["stage_cost"] \
                + 1e-9 * max(1.0, prev["cost"])
        prev = c


def test_algorithm_3_1_needs_fewer_transmissions_than_periodic(runs) -> None:
    assert runs["alg3.1"][0].metrics["transmissions"] < \
        runs["periodic"][0].metrics["transmissions"] / 3


def test_hard_limits_refuse_the_start_and_point_to_soft() -> None:
    """The same scenario with the limit hard: exit-2 bad input naming the horizon and the way
    out; an x0 outside a hard row is refused, outside a soft row accepted."""
    data = copy.deepcopy(DATA)
    del data["constraints"]["soft"]
    with pytest.raises(InputError) as err:
        scenario_from_dict(data).run()
    assert err.value.key == "[controller] horizon" and "soft" in str(err.value)
    data["simulation"]["x0"] = [1.2, 0.0]
    with pytest.raises(InputError) as err:
        scenario_from_dict(data)
    assert err.value.key == "[simulation] x0" and "[constraints] soft" in str(err.value)
    data["constraints"]["soft"] = ["x_max"]
    assert scenario_from_dict(data).run().metrics["soft_constraints"]["final_violation"] == 0.0


def test_soft_constraints_from_python_equal_the_scenario_file(runs) -> None:
    """Constraints(soft=...) with MultipleDiscretizations and simulate gives the TOML run."""
    ctl = DATA["controller"]
    cons = Constraints(2, 1, **BOX, soft=["x_max"], soft_weight=1e4)
    strategy = MultipleDiscretizations(LinearModel(A, B), Q, R, horizon=ctl["horizon"],
                                       delta=ctl["delta"], M=ctl["M"], constraints=cons)
    res = simulate(strategy.model, strategy, DATA["simulation"]["x0"], duration=20.0,
                   convergence_radius=0.01)
    ref = runs["alg3.1"][0]
    assert res.metrics["transmissions"] == ref.metrics["transmissions"]
    assert np.allclose(res.x, ref.x, atol=1e-9) and np.allclose(res.violation, ref.violation)


def test_contractive_set_refuses_soft_rows() -> None:
    data = copy.deepcopy(DATA)
    data["simulation"]["x0"] = [0.0, 0.5]
    data["controller"] = {"strategy": "contractive-set", "delta": 0.2, "M": 4, "lambda": 0.95}
    with pytest.raises(InputError) as err:
        scenario_from_dict(data)
    assert err.value.key == "[constraints] soft" and "stay hard" in str(err.value)


def test_cli_run_records_the_violation(tmp_path: Path) -> None:
    """`apmpc run example:cart-wall-soft --json` writes trajectory.violation and the metric."""
    out = tmp_path / "r.json"
    res = CliRunner().invoke(app, ["run", "example:cart-wall-soft", "--json", str(out)])
    assert res.exit_code == 0, res.output
    assert "soft_constraints" in res.output and "largest violation" in res.output
    doc = json.loads(out.read_text())
    assert len(doc["trajectory"]["violation"]) == len(doc["trajectory"]["t"])
    assert doc["metrics"]["soft_constraints"]["rows"] == ["x_max"]


HOVER = tomllib.loads((EXAMPLES_DIR / "hover-operating-point.toml").read_text())
HOVER_SCHEMES = {
    "alg4.2": HOVER["controller"],
    "periodic": {"strategy": "periodic", "horizon": 3.0, "delta": 0.05, "ocp": "continuous",
                 "apply": "trajectory"},
}


def _hover(name: str, x0: list[float], soft: bool):
    data = copy.deepcopy(HOVER)
    data["constraints"].update(x_min=[-1.0, -1.0], x_max=[10.0, 1.0])
    if soft:
        data["constraints"]["soft"] = ["x_max"]
    data["simulation"]["x0"] = x0
    data["controller"] = dict(HOVER_SCHEMES[name])
    return scenario_from_dict(data, base=EXAMPLES_DIR).run()


@pytest.fixture(scope="module")
def hover_runs() -> dict:
    """The hovering vehicle about its operating point under periodic nonlinear MPC (applying
    the optimal trajectory) and Algorithm 4.2, with a climb-rate limit of 1 m/s: soft and
    thrown upwards at 2 m/s, and hard from 0.5 m/s (feasible), for comparison."""
    return {(name, soft): _hover(name, [0.0, 2.0] if soft else [0.0, 0.5], soft)
            for name in HOVER_SCHEMES for soft in (True, False)}


def _after_return(res) -> tuple[float, float]:
    """(the first time the climb-rate limit holds, the largest violation from then on)."""
    v = np.maximum(0.0, res.x[:, 1] - 1.0)
    first = int(np.argmax(v <= 1e-9))
    return float(res.t[first]), float(v[first:].max())


@pytest.mark.parametrize("name", list(HOVER_SCHEMES))
def test_nonlinear_ocp_starts_outside_a_soft_row(hover_runs, name) -> None:
    """x0 violates the soft climb-rate limit by 1: the nonlinear OCP (multiple shooting with
    slacks) is feasible, the violation falls to zero within 0.2 s, the thrust bounds hold and
    the vehicle settles at its operating point.  The limit is imposed at the OCP's nodes, so
    between them, and where the plant departs from the RK4 prediction, it is kept only as well
    as the same scheme keeps it hard: the violation after the return is no larger than the
    hard run's (0.0008 for periodic MPC applying the optimal trajectory)."""
    res, hard = hover_runs[(name, True)], hover_runs[(name, False)]
    assert res.completed and not res.failures
    soft = res.metrics["soft_constraints"]
    assert soft["max_violation"] == pytest.approx(1.0) == res.violation[0]
    assert soft["final_violation"] == 0.0
    back, after = _after_return(res)
    assert back <= 0.2
    assert after <= _after_return(hard)[1] + 1e-3
    assert res.u.min() >= -1e-9 and res.u.max() <= 30.0 + 1e-9
    assert np.linalg.norm(res.x[-1] - [2.0, 0.0]) <= 0.01


def test_algorithm_4_2_with_soft_rows_needs_fewer_transmissions(hover_runs) -> None:
    assert hover_runs[("alg4.2", True)].metrics["transmissions"] < \
        hover_runs[("periodic", True)].metrics["transmissions"] / 5
