"""The solver interface (apmpc.numerics.solvers): every installed adapter against an independent
CVXPY formulation solved by CLARABEL, infeasibility, data updates, the registry's errors, and
Problem 3.1 solved by another adapter than DAQP."""

from __future__ import annotations

import cvxpy as cp
import numpy as np
import pytest
import scipy.sparse as sp

from apmpc.errors import InputError
from apmpc.numerics.discretization import SampledData
from apmpc.numerics.solvers import (
    INF,
    LP,
    QP,
    QP_SOLVERS,
    DAQPSolver,
    QPBackend,
    available_solvers,
    make_solver,
)
from apmpc.numerics.terminal import discrete_terminal
from apmpc.ocp import SampledDataProblem

INSTALLED = available_solvers()
TIGHT = {"solver": "CLARABEL", "tol_gap_abs": 1e-11, "tol_gap_rel": 1e-11, "tol_feas": 1e-11}


def random_qp(seed: int, n: int = 8, m: int = 6):
    """A strictly convex QP whose optimum has active rows and bounds (the unconstrained
    minimiser lies far outside), and a known feasible point z = 0."""
    rng = np.random.default_rng(seed)
    M = rng.normal(size=(n, n))
    H = M @ M.T + 0.5 * np.eye(n)
    f = 5.0 * rng.normal(size=n)
    A = rng.normal(size=(m, n))
    lo = -rng.uniform(0.2, 1.0, m)
    hi = rng.uniform(0.2, 1.0, m)
    lo[0] = -np.inf                       # a one-sided row
    lb, ub = -rng.uniform(0.3, 1.0, n), rng.uniform(0.3, 1.0, n)
    ub[1] = INF                           # DAQP's infinity means no bound
    return H, f, A, lo, hi, lb, ub


def reference(H, f, A, lo, hi, lb=None, ub=None):
    """(z, objective, row duals) in the library's sign convention H z + f + A'y + y_b = 0."""
    n, m = f.size, A.shape[0]
    z = cp.Variable(n)
    up, dn = np.abs(hi) < INF, np.abs(lo) < INF           # the finite ends only
    upper = A[up] @ z <= hi[up]
    lower = A[dn] @ z >= lo[dn]
    cons = [upper, lower]
    if lb is not None:
        cons += [z[np.abs(ub) < INF] <= ub[np.abs(ub) < INF], z >= lb]
    cost = f @ z if H is None else 0.5 * cp.quad_form(z, cp.psd_wrap(H)) + f @ z
    prob = cp.Problem(cp.Minimize(cost), cons)
    prob.solve(**TIGHT)
    if prob.status != "optimal":
        return prob.status, None, None, None
    y = np.zeros(m)
    y[up] += upper.dual_value
    y[dn] -= lower.dual_value
    return prob.status, z.value, prob.value, y


@pytest.mark.parametrize("name", INSTALLED)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_qp_matches_cvxpy(name, seed):
    """Solution, objective and row multipliers of a random QP agree with CVXPY/CLARABEL."""
    H, f, A, lo, hi, lb, ub = random_qp(seed)
    status, z, obj, y = reference(H, f, A, lo, hi, lb, ub)
    assert status == "optimal"
    res = make_solver(QP(H, f, A, lo, hi, lb, ub), name).solve()
    assert res.status == "optimal", res
    assert np.max(np.abs(res.x - z)) <= 1e-6
    assert res.objective == pytest.approx(obj, rel=1e-7, abs=1e-7)
    assert np.max(np.abs(res.duals - y)) <= 1e-5
    assert res.bound_duals is not None and res.bound_duals.shape == (f.size,)
    # stationarity closes with the bound multipliers too
    grad = H @ res.x + f + A.T @ res.duals + res.bound_duals
    assert np.max(np.abs(grad)) <= 1e-5


@pytest.mark.parametrize("name", INSTALLED)
def test_qp_updates_match_a_fresh_problem(name):
    """f, the ends of the rows and bounds, and H changed by update() give the optimum of the
    changed problem (whatever the solver keeps from the previous solve)."""
    H, f, A, lo, hi, lb, ub = random_qp(3)
    solver = make_solver(QP(H, np.zeros_like(f), A, lo, hi, lb, ub), name)
    solver.solve()
    rng = np.random.default_rng(4)
    for k in range(3):
        f2 = f + rng.normal(size=f.size)
        hi2 = hi + 0.1 * k
        H2 = H + k * np.eye(f.size)
        ub2 = ub.copy()
        ub2[2] = 0.05 * k                  # finite in every step
        solver.update(H=H2, f=f2, hi=hi2, ub=ub2)
        res = solver.solve()
        status, z, _, _ = reference(H2, f2, A, lo, hi2, lb, ub2)
        assert res.status == "optimal" == status
        assert np.max(np.abs(res.x - z)) <= 1e-6


@pytest.mark.parametrize("name", INSTALLED)
def test_equality_rows_and_no_bounds(name):
    """Rows with lo = hi are equalities; a problem may come without bounds."""
    H, f, A, lo, hi, _, _ = random_qp(5)
    lo[2] = hi[2] = 0.1
    status, z, _, y = reference(H, f, A, lo, hi)
    res = make_solver(QP(H, f, A, lo, hi), name).solve()
    assert res.status == "optimal" == status
    assert res.bound_duals is None
    assert np.max(np.abs(res.x - z)) <= 1e-6
    assert A[2] @ res.x == pytest.approx(0.1, abs=1e-7)
    assert np.max(np.abs(res.duals - y)) <= 1e-5


@pytest.mark.parametrize("name", INSTALLED)
def test_sparse_matrices_are_accepted(name):
    """H and A may be scipy sparse matrices."""
    H, f, A, lo, hi, lb, ub = random_qp(6)
    _, z, _, _ = reference(H, f, A, lo, hi, lb, ub)
    res = make_solver(QP(sp.csc_matrix(H), f, sp.csc_matrix(A), lo, hi, lb, ub), name).solve()
    assert res.status == "optimal"
    assert np.max(np.abs(res.x - z)) <= 1e-6


@pytest.mark.parametrize("name", INSTALLED)
def test_unconstrained_qp(name):
    """No rows and no bounds: z = -H^-1 f."""
    H, f, *_ = random_qp(7)
    res = make_solver(QP(H, f, np.zeros((0, f.size)), np.zeros(0), np.zeros(0)), name).solve()
    assert res.status == "optimal"
    assert np.max(np.abs(res.x + np.linalg.solve(H, f))) <= 1e-6


def random_lp(seed: int, n: int = 6, m: int = 8):
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(m, n))
    lo, hi = np.full(m, -INF), rng.uniform(0.5, 1.5, m)     # z = 0 is feasible
    lo[:2] = -rng.uniform(0.5, 1.5, 2)
    return rng.normal(size=n), A, lo, hi, np.full(n, -2.0), np.full(n, 2.0)


@pytest.mark.parametrize("name", INSTALLED)
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_lp_matches_cvxpy(name, seed):
    """A random bounded LP (unique vertex optimum) and two updates of its data."""
    f, A, lo, hi, lb, ub = random_lp(seed)
    solver = make_solver(LP(f, A, lo, hi, lb, ub), name)
    rng = np.random.default_rng(10 + seed)
    for _ in range(3):
        status, z, obj, _ = reference(None, f, A, lo, hi, lb, ub)
        res = solver.solve()
        assert res.status == "optimal" == status
        assert np.max(np.abs(res.x - z)) <= 1e-6
        assert res.objective == pytest.approx(obj, rel=1e-7, abs=1e-7)
        f = rng.normal(size=f.size)
        hi = hi * rng.uniform(0.8, 1.2, hi.size)
        ub = np.full(f.size, rng.uniform(1.0, 3.0))
        solver.update(f=f, hi=hi, ub=ub)


@pytest.mark.parametrize("name", INSTALLED)
def test_infeasible_qp_and_lp(name):
    """Inconsistent constraints: status "infeasible" from every adapter (CVXPY agrees)."""
    H, f, A, lo, hi, lb, ub = random_qp(8)
    A[1] = A[0]
    lo[1], hi[1] = hi[0] + 1.0, hi[0] + 2.0            # A_0 z <= hi_0 < lo_1 <= A_0 z
    assert reference(H, f, A, lo, hi, lb, ub)[0] == "infeasible"
    assert make_solver(QP(H, f, A, lo, hi, lb, ub), name).solve().status == "infeasible"
    f, A, lo, hi, lb, ub = random_lp(8)
    A[1] = -A[0]
    hi[1] = -hi[0] - 1.0                                  # A_0 z <= hi_0 and A_0 z >= hi_0 + 1
    assert reference(None, f, A, lo, hi, lb, ub)[0] == "infeasible"
    assert make_solver(LP(f, A, lo, hi, lb, ub), name).solve().status == "infeasible"


@pytest.mark.parametrize("name", INSTALLED)
def test_crossed_ends_are_infeasible(name):
    """A row or a bound whose lower end lies above its upper end, at set-up or after an update,
    gives "infeasible" (some solvers refuse such data outright), and the problem is solved
    again once the ends are consistent."""
    H, f, A, lo, hi, lb, ub = random_qp(9)
    bad_lo = lo.copy()
    bad_lo[3] = hi[3] + 0.5
    assert make_solver(QP(H, f, A, bad_lo, hi, lb, ub), name).solve().status == "infeasible"
    bad_lb = lb.copy()
    bad_lb[0] = ub[0] + 0.5
    assert make_solver(LP(f, A, lo, hi, bad_lb, ub), name).solve().status == "infeasible"
    solver = make_solver(QP(H, f, A, lo, hi, lb, ub), name)
    assert solver.solve().status == "optimal"
    solver.update(lo=bad_lo)
    assert solver.solve().status == "infeasible"
    solver.update(lo=lo)
    res = solver.solve()
    _, z, _, _ = reference(H, f, A, lo, hi, lb, ub)
    assert res.status == "optimal" and np.max(np.abs(res.x - z)) <= 1e-6


def test_unknown_solver_names_the_registered_choices():
    with pytest.raises(InputError) as err:
        make_solver(LP(*random_lp(0)), "cplex")
    assert err.value.key == "solver"
    for name in QP_SOLVERS.names():
        assert name in err.value.message
    assert set(INSTALLED) <= set(QP_SOLVERS.names()) and "daqp" in INSTALLED


def test_a_backend_that_solves_no_lps_refuses_one():
    """The registry's description says what a backend solves; a QP-only one is refused an LP
    in one line naming the backends that solve LPs, and still solves a QP."""

    class QPOnlyDAQP(DAQPSolver):
        name, label = "daqp-qp-only", "DAQP (QPs only)"

    entry = QPBackend(QPOnlyDAQP, "DAQP for QPs only (a test)", lp=False)
    try:
        QP_SOLVERS.add(entry)
        with pytest.raises(InputError) as err:
            make_solver(LP(*random_lp(0)), "daqp-qp-only")
        assert err.value.key == "solver" and "solves no LPs" in err.value.message
        assert '"daqp"' in err.value.message and '"daqp-qp-only"' not in err.value.message
        H, f, A, lo, hi, lb, ub = random_qp(0)
        assert make_solver(QP(H, f, A, lo, hi, lb, ub), "daqp-qp-only").solve().status == \
            "optimal"
    finally:
        QP_SOLVERS._entries.pop("daqp-qp-only", None)


@pytest.mark.parametrize("name", INSTALLED)
def test_unknown_option_is_refused(name):
    with pytest.raises(InputError) as err:
        make_solver(LP(*random_lp(0)), name, {"no_such_setting": 1})
    assert err.value.key == "solver_options"


def test_daqp_reports_its_exit_flag():
    """The result carries DAQP's own exit flag and its meaning."""
    res = make_solver(LP(*random_lp(0)), "daqp").solve()
    assert (res.code, res.message, res.solver) == (1, "optimal", "DAQP")


# ---- Problem 3.1 with another solver ------------------------------------------------------
@pytest.fixture(scope="module")
def example_3_2(cart, cart_constraints):
    Q, R = np.eye(4), np.array([[0.1]])
    sd = SampledData(cart.A, cart.B, Q, R)
    return sd, discrete_terminal(cart, Q, R, 0.1, cart_constraints, epsilon=0.01), \
        cart_constraints


@pytest.mark.parametrize("name", [s for s in INSTALLED if s != "daqp"])
@pytest.mark.parametrize(("N_p", "pattern", "x0"), [
    (100, 1, [1.0, 0, 0, 0]),              # Example 3.2, nothing active
    (100, 1, [2.0, 0, 0.3, -0.5]),         # |u| <= 10 active
    (40, 2, [1.0, 0, 0, 0]),               # terminal constraint (3.9) active
])
def test_sampled_data_problem_with_other_solvers(example_3_2, name, N_p, pattern, x0):
    """SampledDataProblem(..., solver=name) gives DAQP's first input to 1e-5 and its cost."""
    sd, terminal, cons = example_3_2
    ref = SampledDataProblem(sd, terminal, 0.1, N_p, cons).qp(pattern).solve(x0)
    other = SampledDataProblem(sd, terminal, 0.1, N_p, cons, solver=name).qp(pattern)
    for _ in range(2):                     # the second solve starts from the first
        sol = other.solve(x0)
        assert np.max(np.abs(sol.u0 - ref.u0)) <= 1e-5
        assert sol.cost == pytest.approx(ref.cost, rel=1e-6)
        assert sol.terminal_active == ref.terminal_active
        assert np.max(np.abs(sol.value_gradient() - ref.value_gradient())) <= \
            1e-4 * np.max(np.abs(ref.value_gradient()))


def test_sampled_data_problem_refuses_an_unknown_solver(example_3_2):
    sd, terminal, cons = example_3_2
    with pytest.raises(InputError) as err:
        SampledDataProblem(sd, terminal, 0.1, 20, cons, solver="nope")
    assert err.value.key == "solver" and "valid: daqp" in err.value.message


def test_scenario_selects_the_qp_solver() -> None:
    """``[controller] solver`` picks the QP solver of a linear scheme (Algorithm 3.1 here):
    OSQP's closed loop equals DAQP's (the same transmissions, the cost to 1e-6), the choice is
    recorded in the settings, and an unknown name is bad input naming the installed ones."""
    from apmpc import scenario_from_dict
    from apmpc.errors import InputError

    def table(solver: str) -> dict:
        return {"name": "smd", "plant": {"model": "spring-mass-damper"},
                "cost": {"Q": [[1.0, 0.0], [0.0, 1.0]], "R": [[0.1]]},
                "constraints": {"u_min": -1.0, "u_max": 1.0},
                "controller": {"strategy": "alg3.1", "horizon": 5.0, "delta": 0.1, "M": 10,
                               "solver": solver},
                "simulation": {"x0": [2.0, 0.0], "duration": 10.0}}

    runs = {}
    for name in ("daqp", "osqp"):
        if name in available_solvers():
            runs[name] = scenario_from_dict(table(name)).run()
    assert runs["daqp"].settings["strategy"]["solver"].startswith("DAQP")
    if "osqp" in runs:
        assert runs["osqp"].settings["strategy"]["solver"].startswith("OSQP")
        assert runs["osqp"].metrics["transmissions"] == runs["daqp"].metrics["transmissions"]
        assert runs["osqp"].metrics["cost"] == pytest.approx(runs["daqp"].metrics["cost"],
                                                             rel=1e-6)
    with pytest.raises(InputError) as err:
        scenario_from_dict(table("nosuch"))
    assert err.value.key == "[controller] solver" and "daqp" in err.value.message


@pytest.mark.parametrize("name", INSTALLED)
def test_resolve_is_update_then_solve(name):
    """``resolve`` (the per-solve path of Problem 3.1: DAQP's update and solve called
    directly) gives what ``update`` then ``solve`` gives on a twin set up alike, for new f and
    ends, and with a new H, solve after solve."""
    H, f, A, lo, hi, _, _ = random_qp(11)
    n = f.size                      # a box as rows too (HiGHS needs no artificial bound then)
    A, lo, hi = np.vstack([A, np.eye(n)]), np.r_[lo, -np.ones(n)], np.r_[hi, np.ones(n)]
    fast, twin = (make_solver(QP(H, f, A, lo, hi), name) for _ in range(2))
    rng = np.random.default_rng(12)
    for k in range(4):
        shift = 0.2 * rng.normal(size=lo.size)
        f_k, lo_k, hi_k = f + rng.normal(size=f.size), lo - shift, hi - shift
        H_k = H + k * np.eye(f.size) if k >= 2 else None
        got = fast.resolve(f_k, lo_k, hi_k, H_k)
        twin.update(H=H_k, f=f_k, lo=lo_k, hi=hi_k)
        want = twin.solve()
        assert got.status == want.status == "optimal"
        assert np.max(np.abs(got.x - want.x)) <= 1e-8 * max(1.0, np.max(np.abs(want.x)))
        assert np.max(np.abs(got.duals - want.duals)) <= \
            1e-7 * max(1.0, np.max(np.abs(want.duals)))
        assert got.objective == pytest.approx(want.objective, rel=1e-8, abs=1e-10)
        assert got.bound_duals is None


def test_resolve_reports_infeasible_rows():
    """DAQP's direct path still says "infeasible" for rows that cannot all hold."""
    A = np.array([[1.0, 0.0], [1.0, 0.0]])
    qp = make_solver(QP(np.eye(2), np.zeros(2), A, np.array([-1.0, -1.0]),
                        np.array([1.0, 1.0])), "daqp")
    assert qp.resolve(np.zeros(2), np.array([-1.0, 2.0]), np.array([1.0, 3.0])).status == \
        "infeasible"
    assert qp.resolve(np.ones(2), np.array([-1.0, -1.0]), np.array([1.0, 1.0])).status == \
        "optimal"
