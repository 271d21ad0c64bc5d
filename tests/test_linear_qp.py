"""Problem 3.1 (SampledDataQP) against an independent sparse CVXPY formulation.

The reference keeps states and inputs as variables, writes the dynamics (3.5)-(3.6) as equality
constraints with (A_tau, B_tau) from scipy.signal.cont2discrete, the stage cost with Gamma(tau)
from quadrature (conftest.reference_sampled), |u| <= 10 (3.8) and the terminal constraint
(3.9) x'P_f x <= epsilon as a quadratic constraint, and is solved by CLARABEL.
"""

from __future__ import annotations

import cvxpy as cp
import numpy as np
import pytest

from apmpc.errors import InfeasibleProblem, SolverFailure
from apmpc.numerics.discretization import SampledData, zoh
from apmpc.numerics.solvers import available_solvers
from apmpc.numerics.terminal import discrete_terminal
from apmpc.ocp import SampledDataProblem, SampledDataQP

Q4, R = np.eye(4), np.array([[0.1]])
DELTA = 0.1
U_MAX = 10.0
X0 = np.array([1.0, 0.0, 0.0, 0.0])           # Example 3.2
X0_SATURATING = np.array([2.0, 0.0, 0.3, -0.5])  # the input bound is active at the optimum


@pytest.fixture(scope="module")
def setup(cart, cart_constraints):
    """Example 3.2 with the default (sampled-data LQR) terminal weight, epsilon = 0.01 as
    printed, and the largest admissible epsilon."""
    sd = SampledData(cart.A, cart.B, Q4, R)
    thesis_eps = discrete_terminal(cart, Q4, R, DELTA, cart_constraints, epsilon=0.01)
    largest_eps = discrete_terminal(cart, Q4, R, DELTA, cart_constraints)
    return {"sd": sd, "cart": cart, "constraints": cart_constraints,
            "terminal": {"0.01": thesis_eps, "largest": largest_eps}}


_REF_CACHE: dict = {}


def _reference(setup, reference_sampled, terminal, x0, N_p, pattern):
    """Sparse CVXPY solution: (status, cost, u, x, terminal multiplier)."""
    A, B = setup["cart"].A, setup["cart"].B
    n, m = B.shape
    N = N_p - pattern + 1
    taus = [pattern * DELTA] + [DELTA] * (N - 1)
    X = cp.Variable((N + 1, n))
    U = cp.Variable((N, m))
    cons = [X[0] == x0]
    cost = 0
    for j, tau in enumerate(taus):
        key = round(tau, 12)
        if key not in _REF_CACHE:
            _REF_CACHE[key] = reference_sampled(A, B, Q4, R, tau)
        Ad, Bd, G = _REF_CACHE[key]
        lam, V = np.linalg.eigh(G)
        Lg = V * np.sqrt(np.clip(lam, 0.0, None))           # G = Lg Lg'
        cost += cp.sum_squares(Lg.T @ cp.hstack([X[j], U[j]]))
        cons += [X[j + 1] == Ad @ X[j] + Bd @ U[j], cp.abs(U[j]) <= U_MAX]
    Lp = np.linalg.cholesky(terminal.P)
    cost += cp.sum_squares(Lp.T @ X[N])
    term = cp.sum_squares(Lp.T @ X[N]) <= terminal.level
    prob = cp.Problem(cp.Minimize(cost), [*cons, term])
    prob.solve(solver="CLARABEL", tol_gap_abs=1e-10, tol_gap_rel=1e-10, tol_feas=1e-10)
    if prob.status not in ("optimal", "optimal_inaccurate"):
        return prob.status, None, None, None, None
    return prob.status, prob.value, U.value, X.value, float(np.ravel(term.dual_value)[0])


CASES = [
    # (terminal, x0, N_p, pattern, terminal constraint active?)
    ("0.01", X0, 100, 1, False),
    ("0.01", X0, 40, 1, True),
    ("0.01", X0, 30, 1, True),
    ("0.01", X0, 40, 2, True),
    ("0.01", X0, 30, 5, True),
    ("0.01", X0, 100, 10, False),
    ("0.01", X0_SATURATING, 100, 1, False),
    ("0.01", X0_SATURATING, 40, 1, True),
    ("largest", X0_SATURATING, 30, 5, True),
    ("largest", X0, 100, 1, False),
]


@pytest.mark.parametrize("tname, x0, N_p, pattern, active", CASES)
def test_optimum_matches_sparse_cvxpy_formulation(setup, reference_sampled, tname, x0, N_p,
                                                  pattern, active):
    """J_i*(x0), u_i* and the activity of (3.9) agree with the sparse QCQP solved by CLARABEL."""
    terminal = setup["terminal"][tname]
    qp = SampledDataQP(setup["sd"], terminal.P, terminal.K, DELTA, N_p, pattern,
                       setup["constraints"], terminal.level)
    sol = qp.solve(x0)
    status, cost, u, x, dual = _reference(setup, reference_sampled, terminal, x0, N_p, pattern)
    assert status == "optimal"
    assert sol.cost == pytest.approx(cost, rel=1e-6)
    assert np.max(np.abs(sol.u - u)) <= 1e-4 * U_MAX
    assert np.max(np.abs(sol.x - x)) <= 1e-5 * max(1.0, np.abs(x).max())
    assert bool(sol.terminal_active) == active
    ref_active = x[-1] @ terminal.P @ x[-1] >= terminal.level * (1 - 1e-6)
    assert bool(ref_active) == active
    assert sol.terminal_value <= terminal.level * (1 + 1e-7)
    if active:
        assert sol.terminal_value == pytest.approx(terminal.level, rel=1e-7)
        assert sol.multiplier > 0
        assert sol.multiplier == pytest.approx(dual, rel=1e-3)
    else:
        assert sol.multiplier == 0.0
    assert np.max(np.abs(sol.u)) <= U_MAX * (1 + 1e-9)


@pytest.mark.parametrize("pattern", [1, 2, 5, 10])
def test_predictions_have_documented_shapes_and_satisfy_dynamics(setup, pattern):
    """u has shape (N_i, m), x (N_i + 1, n), N_i = N_p - i + 1; x_0 = x(t_k), the first step uses
    (A_{i delta}, B_{i delta}) and the others (A_delta, B_delta) (3.5)-(3.6); the cost is the sum
    of the stage costs F (with Gamma(i delta) first) plus x_N'P_f x_N."""
    terminal = setup["terminal"]["0.01"]
    A, B = setup["cart"].A, setup["cart"].B
    N_p = 40
    qp = SampledDataProblem(setup["sd"], terminal, DELTA, N_p, setup["constraints"]).qp(pattern)
    sol = qp.solve(X0)
    N = N_p - pattern + 1
    assert qp.N == N
    assert sol.u.shape == (N, 1)
    assert sol.x.shape == (N + 1, 4)
    assert np.array_equal(sol.x[0], X0)
    taus = [pattern * DELTA] + [DELTA] * (N - 1)
    total = 0.0
    for j, tau in enumerate(taus):
        Ad, Bd = zoh(A, B, tau)
        assert np.allclose(sol.x[j + 1], Ad @ sol.x[j] + Bd @ sol.u[j], rtol=0, atol=1e-10)
        total += setup["sd"].stage_cost(sol.x[j], sol.u[j], tau)
    total += sol.x[-1] @ terminal.P @ sol.x[-1]
    assert sol.cost == pytest.approx(total, rel=1e-9)
    assert sol.terminal_value == pytest.approx(sol.x[-1] @ terminal.P @ sol.x[-1], rel=1e-9)


def test_lemma_31_costs_are_monotone_in_the_pattern(setup):
    """Lemma 3.1: J_1* <= J_2* <= ... <= J_10* at states of a closed-loop (pattern-1) run."""
    terminal = setup["terminal"]["0.01"]
    problem = SampledDataProblem(setup["sd"], terminal, DELTA, 100, setup["constraints"])
    Ad, Bd = zoh(setup["cart"].A, setup["cart"].B, DELTA)
    x = X0_SATURATING.copy()
    checked = 0
    for k in range(41):
        if k in (0, 3, 10, 20, 40):
            costs = np.array([problem.qp(i).solve(x).cost for i in range(1, 11)])
            assert np.all(np.diff(costs) >= -1e-9 * costs[:-1]), costs
            checked += 1
        x = Ad @ x + Bd @ problem.qp(1).solve(x).u[0]
    assert checked == 5


def test_unreachable_terminal_set_raises_infeasible(setup, reference_sampled):
    """With epsilon = 0.01 the terminal set cannot be reached in T_p = 2 (N_p = 20) from
    x0 = [1, 0, 0, 0] under |u| <= 10: InfeasibleProblem (CLARABEL agrees)."""
    terminal = setup["terminal"]["0.01"]
    qp = SampledDataQP(setup["sd"], terminal.P, terminal.K, DELTA, 20, 1, setup["constraints"],
                       terminal.level)
    with pytest.raises(InfeasibleProblem):
        qp.solve(X0)
    status, *_ = _reference(setup, reference_sampled, terminal, X0, 20, 1)
    assert status.startswith("infeasible")


def test_infeasible_input_bound_raises_infeasible(setup, reference_sampled):
    """From an angle of 0.4 rad the bound |u| <= 10 cannot stop the pendulum (g/l * 0.4 = 1.96 >
    10 / (M l) = 1): InfeasibleProblem, and CLARABEL finds the problem infeasible too."""
    terminal = setup["terminal"]["largest"]
    x0 = np.array([0.0, 0.0, 0.4, 0.0])
    qp = SampledDataQP(setup["sd"], terminal.P, terminal.K, DELTA, 100, 1, setup["constraints"],
                       terminal.level)
    with pytest.raises(InfeasibleProblem):
        qp.solve(x0)
    status, *_ = _reference(setup, reference_sampled, terminal, x0, 100, 1)
    assert status.startswith("infeasible")


def test_unconstrained_optimum_is_sampled_data_lqr(setup):
    """With P_f the DARE solution and no active constraint, J_1*(x) = x'P_f x and u_0* = K x."""
    terminal = setup["terminal"]["largest"]
    qp = SampledDataQP(setup["sd"], terminal.P, terminal.K, DELTA, 100, 1, setup["constraints"],
                       terminal.level)
    sol = qp.solve(X0)
    assert not sol.terminal_active and np.max(np.abs(sol.u)) < U_MAX
    assert sol.cost == pytest.approx(X0 @ terminal.P @ X0, rel=1e-9)
    assert sol.u[0] == pytest.approx(terminal.K @ X0, rel=1e-8)


@pytest.mark.parametrize("tname", ["0.01", "largest"])
def test_solution_flags_are_python_types(setup, tname):
    """QPSolution documents terminal_active as bool and cost, terminal_value, multiplier as
    float, whatever the type of the epsilon it was given (discrete_terminal's default epsilon
    is a numpy float)."""
    terminal = setup["terminal"][tname]
    for x0, N_p in ((X0, 100), (X0, 40)):
        qp = SampledDataQP(setup["sd"], terminal.P, terminal.K, DELTA, N_p, 2,
                           setup["constraints"], terminal.level)
        sol = qp.solve(x0)
        assert type(sol.terminal_active) is bool
        assert all(type(v) is float for v in (sol.cost, sol.terminal_value, sol.multiplier))


def test_pattern_outside_range_is_refused(setup):
    """Pattern i must lie in 1..N_p (3.3)."""
    terminal = setup["terminal"]["0.01"]
    for bad in (0, 41):
        with pytest.raises(ValueError):
            SampledDataQP(setup["sd"], terminal.P, terminal.K, DELTA, 40, bad,
                          setup["constraints"], terminal.level)


@pytest.mark.parametrize("solver", available_solvers())
def test_every_solver_matches_the_sparse_formulation(setup, reference_sampled, solver):
    """SampledDataQP(..., solver=name): Problem 3.1 with (3.9) active and |u| <= 10 active
    agrees with the sparse QCQP solved by CLARABEL whatever the QP solver."""
    terminal = setup["terminal"]["0.01"]
    x0, N_p, pattern = X0_SATURATING, 40, 1
    qp = SampledDataQP(setup["sd"], terminal.P, terminal.K, DELTA, N_p, pattern,
                       setup["constraints"], terminal.level, solver=solver)
    sol = qp.solve(x0)
    status, cost, u, _, dual = _reference(setup, reference_sampled, terminal, x0, N_p, pattern)
    assert status == "optimal"
    assert sol.terminal_active and np.max(np.abs(u)) >= U_MAX * (1 - 1e-6)
    assert sol.cost == pytest.approx(cost, rel=1e-6)
    assert np.max(np.abs(sol.u - u)) <= 1e-4 * U_MAX
    assert sol.multiplier == pytest.approx(dual, rel=1e-3)


def test_solver_options_reach_the_solver(setup):
    """solver_options are the solver's own settings: DAQP with an iteration limit of 1 cannot
    solve a problem with active bounds (SolverFailure naming DAQP's exit code)."""
    terminal = setup["terminal"]["largest"]
    qp = SampledDataQP(setup["sd"], terminal.P, terminal.K, DELTA, 100, 1, setup["constraints"],
                       terminal.level, solver_options={"iter_limit": 1})
    with pytest.raises(SolverFailure, match="DAQP failed with exit code -4"):
        qp.solve(X0_SATURATING)


@pytest.mark.parametrize("x0", [X0, np.array([0.2, -0.1, 0.05, 0.02])])
@pytest.mark.parametrize("pattern", [1, 15, 29])
def test_cost_is_the_sampled_data_cost_of_its_own_prediction(setup, x0, pattern):
    """J_i*(x0) (Section 3.1) equals sum_j [x_j; u_j]' Gamma(tau_j) [x_j; u_j] + x_N'P_f x_N
    along the QP's own predicted states and inputs, to 1e-9 relative, for long first holds
    too: there the condensed constant x0'C x0 is up to 1e5 times J_i*, so the objective is
    evaluated from the solution, not taken from the solver (DAQP's is 2e-8 off for pattern 29
    at the second state)."""
    terminal = setup["terminal"]["0.01"]
    qp = SampledDataQP(setup["sd"], terminal.P, terminal.K, DELTA, 100, pattern,
                       setup["constraints"], terminal.level)
    sol = qp.solve(x0)
    stages = sum(setup["sd"].stage_cost(sol.x[j], sol.u[j], tau)
                 for j, tau in enumerate(qp.taus))
    assert sol.cost == pytest.approx(stages + sol.x[-1] @ terminal.P @ sol.x[-1], rel=1e-9)
    assert sol.terminal_value == pytest.approx(sol.x[-1] @ terminal.P @ sol.x[-1], rel=1e-12)
    assert np.array_equal(sol.u0, sol.u[0])


def test_a_solve_keeps_no_reference_to_the_buffers(setup):
    """The QP forms its per-solve data in buffers of its own; a solution stays what it was
    when the QP is solved again at another state."""
    terminal = setup["terminal"]["0.01"]
    qp = SampledDataQP(setup["sd"], terminal.P, terminal.K, DELTA, 100, 3,
                       setup["constraints"], terminal.level)
    first = qp.solve(X0)
    u0, v, cost = first.u0.copy(), first.v.copy(), first.cost
    qp.solve(X0_SATURATING)
    again = qp.solve(X0)
    assert np.array_equal(first.u0, u0) and np.array_equal(first.v, v) and first.cost == cost
    assert again.cost == pytest.approx(cost, rel=1e-12)
    assert np.max(np.abs(again.u0 - u0)) <= 1e-12 * max(1.0, np.max(np.abs(u0)))
