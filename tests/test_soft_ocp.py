"""Soft state constraints in the multiple-shooting OCP of Problem 4.1: the soft rows are relaxed
by slacks s_j >= 0 at the nodes 1..N and the exact penalty sum c1 s + (c2 / 2) s^2 is added to
the cost.  Checked on an inverted pendulum: the layout of the slack block, the structured
derivatives against CasADi's AD, the exactness of the penalty (with a large weight the relaxed
optimum is the hard one), feasibility from a state outside a soft bound, compiled code, and the
primal-dual warm start with slacks."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
from _derivatives import assert_structured_equals_ad
from scipy.integrate import solve_ivp

from apmpc import Constraints, NonlinearModel, unicycle
from apmpc.errors import InfeasibleProblem, SolverFailure
from apmpc.ocp.layout import ShootingLayout
from apmpc.ocp.nonlinear import ContinuousOCP

N, T, SUBSTEPS = 20, 2.0, 4
Q, R = np.eye(2), np.array([[0.1]])
P = np.array([[20.0, 5.0], [5.0, 3.0]])
# The relaxed optimum equals the hard one only up to the solver's accuracy.  These tests
# compare optima to 1e-6 also where state rows are active (where the default ipopt.tol gives
# the inputs to ~1e-5, hard or soft), so they solve to 1e-13, and without IPOPT's bound
# relaxation in the hard problem too (the soft problem disables it) so that both solve the
# stated NLPs; test_soft_equals_hard_at_the_default_options checks the defaults.
TIGHT = {"ipopt.tol": 1e-13, "ipopt.bound_relax_factor": 0.0}
OUTSIDE = np.array([0.2, 2.5])      # the angular velocity is above its bound 0.8
FAR = np.array([0.2, 3.5])          # ... so far that it stays above for two intervals


def pendulum() -> NonlinearModel:
    return NonlinearModel(lambda x, u: ca.vertcat(x[1], 9.8 * ca.sin(x[0]) - 0.1 * x[1] + u[0]),
                          2, 1, name="pendulum")


def pendulum_rhs(x: np.ndarray, u: float) -> np.ndarray:
    return np.array([x[1], 9.8 * np.sin(x[0]) - 0.1 * x[1] + u])


def constraints(soft: bool | list[str], weight: float = 1e4) -> Constraints:
    """|angle| <= 1.5, |velocity| <= 0.8 and angle + velocity >= -0.05 (the polytope X: a
    bound on the overshoot), |u| <= 12."""
    return Constraints(2, 1, u_min=-12, u_max=12, x_min=[-1.5, -0.8], x_max=[1.5, 0.8],
                       X=([[-1.0, -1.0]], [0.05]), soft=soft, soft_weight=weight)


def pendulum_ocp(soft: bool | list[str], parametrization: str = "hold", weight: float = 1e4,
                 **options) -> ContinuousOCP:
    options.setdefault("jit", False)
    return ContinuousOCP(pendulum(), Q, R, P, horizon=T, intervals=N,
                         constraints=constraints(soft, weight), substeps=SUBSTEPS,
                         parametrization=parametrization, **options)


def soft_violation(cons: Constraints, x: np.ndarray) -> np.ndarray:
    """max(0, H_s x_j - h_s) at the nodes 1..N of the node states x (N + 1, n)."""
    H, h = cons.soft_state_polytope()
    return np.maximum(0.0, x[1:] @ H.T - h)


def test_layout_of_the_slack_block() -> None:
    """Soft sides leave the bounds of w for the "soft" rows H_s x_j - s_j <= h_s; the slacks
    follow the inputs node-major with bounds [0, inf); nothing soft: no slack, no row."""
    c = constraints(["x_max", "X"])
    H, h = c.soft_state_polytope()
    assert H.shape == (3, 2)                         # x_max's two rows, then X's row
    lay = ShootingLayout.build(2, 1, N, False, c, 0.5)
    k = 3
    assert lay.ns == k * N and lay.isl.shape == (N, k)
    assert lay.num_variables == lay.nx + lay.nu + k * N
    assert np.array_equal(lay.isl.ravel(), lay.nx + lay.nu + np.arange(k * N))
    assert "X" not in lay.rows and lay.rows["soft"].stop - lay.rows["soft"].start == k * N
    assert list(lay.rows) == ["x0", "gap", "soft", "terminal"]
    assert np.all(lay.lbg[lay.rows["soft"]] == -np.inf)
    assert np.array_equal(lay.ubg[lay.rows["soft"]], np.tile(h, N))
    assert np.all(lay.lbx[lay.isl] == 0.0) and np.all(lay.ubx[lay.isl] == np.inf)
    states = lay.ix[1:]
    assert np.all(lay.ubx[states] == np.inf)                          # x_max is soft
    assert np.array_equal(lay.lbx[states], np.tile([-1.5, -0.8], (N, 1)))   # x_min is hard
    hard = ShootingLayout.build(2, 1, N, False, constraints(False), 0.5)
    assert hard.ns == 0 and hard.isl.shape == (N, 0) and "soft" not in hard.rows
    assert hard.num_variables == hard.nx + hard.nu and "X" in hard.rows
    assert np.array_equal(hard.ubx[hard.ix[1:]], np.tile([1.5, 0.8], (N, 1)))


@pytest.mark.parametrize("parametrization", ["hold", "linear"])
def test_structured_derivatives_are_casadis_ad_with_soft_rows(parametrization: str) -> None:
    """With soft rows (x_max and the polytope X) next to hard ones (x_min, U, slope,
    terminal), the scattered gradient, Jacobian and Lagrangian Hessian equal CasADi's AD of
    the inlined NLP, and its cost carries the penalty of the slacks."""
    cons = Constraints(3, 2, u_min=[-2, -1], u_max=[2, 1], x_min=[-20, -20, -10],
                       x_max=[20, np.inf, 10], U=([[1.0, 1.0], [1.0, -0.5]], [2.5, 2.0]),
                       X=([[1.0, 0.0, 0.3], [0.0, 1.0, -1.0]], [15.0, 4.0]),
                       du_max=1.5 if parametrization == "linear" else None,
                       soft=["x_max", "X"], soft_weight=30.0)
    Pt = np.array([[2.0, 0.3, 0.0], [0.3, 1.0, 0.1], [0.0, 0.1, 1.5]])
    ocp = ContinuousOCP(unicycle(), np.diag([1.0, 2.0, 0.5]), np.diag([0.5, 1.0]), Pt,
                        horizon=3.0, intervals=7, constraints=cons, terminal_level=0.4,
                        terminal_weight=np.eye(3), parametrization=parametrization,
                        substeps=3, jit=False)
    lay = ocp._layout
    assert lay.ns == 4 * 7 and "X" not in lay.rows
    fns = ocp._functions(ca.SX)
    w = fns["_sx"][0]
    rng = np.random.default_rng(5)
    for _ in range(3):
        wv = rng.normal(size=w.numel())
        wv[lay.isl] = np.abs(wv[lay.isl])
        pv = np.r_[rng.normal(size=3), 3.0]
        assert_structured_equals_ad(fns, wv, pv, rng)
        # f of w minus f of w without slacks is the penalty; the soft rows are H_s x_j - s_j
        w0 = wv.copy()
        w0[lay.isl] = 0.0
        f1, f0 = (float(fns["nlp"](v, pv)[0]) for v in (wv, w0))
        assert f1 - f0 == pytest.approx(cons.soft_penalty(wv[lay.isl]), rel=1e-12)
        X = wv[:lay.nx].reshape(8, 3)
        H = cons.soft_state_polytope()[0]
        gv = np.asarray(fns["nlp"](wv, pv)[1]).ravel()
        assert np.allclose(gv[lay.rows["soft"]], (X[1:] @ H.T - wv[lay.isl]).ravel(),
                           rtol=1e-13, atol=1e-13)


@pytest.mark.parametrize("derivatives", ["structured", "ad"])
@pytest.mark.parametrize("parametrization", ["hold", "linear"])
def test_large_weight_gives_the_hard_optimum(parametrization: str, derivatives: str) -> None:
    """The penalty is exact: where the hard problem is feasible (and some of its state bounds
    and its polytope active), the relaxed problem with soft_weight 1e4 has its optimum,
    s = 0."""
    hard = pendulum_ocp(False, parametrization, derivatives=derivatives, solver_options=TIGHT)
    soft = pendulum_ocp(True, parametrization, derivatives=derivatives, solver_options=TIGHT)
    rng = np.random.default_rng(7)
    bounds = polytope = 0.0            # the largest multipliers of the hard state rows
    for _ in range(4):
        x0 = np.array([rng.uniform(-0.9, 0.9), rng.uniform(-0.7, 0.7)])
        a, b = hard.solve(x0), soft.solve(x0)
        lay = hard._layout
        bounds = max(bounds, np.abs(a.raw["lam_x"][lay.ix[1:]]).max())
        polytope = max(polytope, np.abs(a.raw["lam_g"][lay.rows["X"]]).max())
        assert b.slacks.shape == (N, 5) and np.all(b.slacks <= 1e-9)
        assert np.max(np.abs(b.u - a.u)) < 1e-6
        assert np.max(np.abs(b.x - a.x)) < 1e-6
        assert b.cost == pytest.approx(a.cost, rel=1e-6)
    assert 0.05 < bounds < 1e4 and 0.05 < polytope < 1e4    # active, and below the weight


@pytest.mark.parametrize("parametrization", ["hold", "linear"])
def test_soft_equals_hard_at_the_default_options(parametrization: str) -> None:
    """At the OCP's default IPOPT options (ipopt.tol 1e-8), from states where the hard problem
    is feasible, the soft problem's optimum is the hard one: inputs to 2e-6 (1e-9 at most of
    these states), costs to 1e-8.  The penalty's slopes (c1 = 1e4) no longer loosen the solve:
    with IPOPT's own scaling defaults the inputs differed by 2e-7 to 8e-4 and the costs by
    1e-7."""
    hard, soft = pendulum_ocp(False, parametrization), pendulum_ocp(True, parametrization)
    for x0 in ([0.05, 0.02], [-0.6, 0.2], [0.008, 0.075]):
        a, b = hard.solve(np.array(x0)), soft.solve(np.array(x0))
        assert np.max(np.abs(b.u - a.u)) < 2e-6, x0
        assert np.all(b.slacks <= 1e-9) and abs(b.cost - a.cost) < 1e-8, x0


def test_small_weight_trades_violation_for_cost() -> None:
    """The negative control of the exactness: below the multipliers of the active rows, the
    relaxed optimum violates them (s > 0) and costs less than the hard one."""
    x0 = np.array([0.81, -0.22])
    hard = pendulum_ocp(False, solver_options=TIGHT).solve(x0)
    cheap = pendulum_ocp(True, weight=0.01, solver_options=TIGHT).solve(x0)
    assert cheap.slacks.max() > 1e-3
    assert cheap.cost < hard.cost * (1 - 1e-4)
    assert np.allclose(cheap.slacks, soft_violation(constraints(True), cheap.x), atol=1e-8)


def _independent_cost(sol, x0: np.ndarray) -> float:
    """int_0^T x'Qx + u'Ru + x(T)'P x(T) along the solution's input, by scipy's adaptive
    integration of the pendulum from x0 interval by interval."""
    y = np.r_[x0, 0.0]
    for j in range(N):
        t0, t1 = sol.nodes[j], sol.nodes[j + 1]

        def rhs(t, z):
            u = float(sol.input_at(t)[0])
            return np.r_[pendulum_rhs(z[:2], u), z[:2] @ Q @ z[:2] + R[0, 0] * u * u]

        y = solve_ivp(rhs, (t0, t1), y, rtol=1e-11, atol=1e-12, method="DOP853").y[:, -1]
    return float(y[2] + y[:2] @ P @ y[:2])


@pytest.mark.parametrize("parametrization", ["hold", "linear"])
def test_start_outside_a_soft_bound_is_feasible(parametrization: str) -> None:
    """From a velocity no input can bring below its bound within one interval the hard OCP is
    infeasible; with soft bounds it solves, violates them at the first nodes by exactly the
    slacks, and its cost is the running and terminal cost plus the slacks' penalty."""
    hard = pendulum_ocp(False, parametrization)
    with pytest.raises((InfeasibleProblem, SolverFailure)):
        hard.solve(OUTSIDE)
    ocp = pendulum_ocp(["x_max", "X"], parametrization)
    sol = ocp.solve(OUTSIDE)
    c = ocp.constraints
    assert sol.status == "Solve_Succeeded"
    assert np.array_equal(sol.x[0], OUTSIDE)               # x_0 is never constrained
    assert sol.slacks.shape == (N, 3)
    assert sol.slacks[0, 1] > 0.1                          # the velocity row at node 1
    assert np.all(sol.slacks >= 0.0)
    assert np.allclose(sol.slacks, soft_violation(c, sol.x), atol=1e-7)
    assert np.all(sol.slacks[5:] <= 1e-9)                  # back inside later on
    x_min, _ = c.hard_state_box()
    assert np.all(sol.x[1:] >= x_min - 1e-9)               # the hard side held
    assert np.all(np.abs(sol.u) <= 12 + 1e-9)
    penalty = c.soft_penalty(sol.slacks)
    assert penalty > 1e3
    stage = sol.cost_fine[-1] + sol.x[-1] @ P @ sol.x[-1]
    assert sol.cost == pytest.approx(stage + penalty, rel=1e-10)
    # the RK4 part of the cost, against an independent adaptive integration along u*(t)
    assert stage == pytest.approx(_independent_cost(sol, OUTSIDE), rel=1e-5)


def test_structured_and_ad_reach_the_same_soft_optimum() -> None:
    """With slacks active, the structured derivatives (uncompiled and, if a compiler works,
    compiled) and CasADi's AD give the same primal-dual solution."""
    sols = {d: pendulum_ocp(["x_max", "X"], "linear", derivatives=d).solve(OUTSIDE)
            for d in ("structured", "ad")}
    compiled = pendulum_ocp(["x_max", "X"], "linear", jit=True)
    if compiled.jit_active:
        sols["compiled"] = compiled.solve(OUTSIDE)
    ref = sols["ad"]
    assert ref.slacks.max() > 0.1
    for sol in sols.values():
        assert sol.cost == pytest.approx(ref.cost, rel=1e-9)
        assert np.max(np.abs(sol.raw["w"] - ref.raw["w"])) < 1e-6
        assert np.max(np.abs(sol.slacks - ref.slacks)) < 1e-6
        assert np.max(np.abs(sol.raw["lam_g"] - ref.raw["lam_g"])) < 1e-4 * 1e4


@pytest.mark.parametrize("elapsed", [0.1, 0.05])
def test_warm_start_with_slacks(elapsed: float) -> None:
    """The warm-start guess carries slacks max(0, H_s x_j - h_s) of the shifted states and
    the shifted multipliers of the soft rows and of the slacks' bounds; the warm solve uses
    them and reaches the cold optimum in fewer iterations."""
    ocp = pendulum_ocp(["x_max", "X"], solver_options={"ipopt.tol": 1e-10})
    first = ocp.solve(FAR)
    lay = ocp._layout
    guess = ocp.warm_start_policy.guess(first, elapsed)
    assert guess["S"].shape == (N, 3)
    assert np.array_equal(guess["S"], soft_violation(ocp.constraints, guess["X"]))
    if elapsed == 0.1:                      # one whole interval: a plain shift
        soft = lambda lam: lam[lay.rows["soft"]].reshape(N, 3)  # noqa: E731
        assert np.array_equal(soft(guess["lam_g"])[:N - 1], soft(first.raw["lam_g"])[1:])
        assert np.array_equal(guess["lam_x"][lay.isl][:N - 1], first.raw["lam_x"][lay.isl][1:])
        assert np.abs(soft(first.raw["lam_g"])[1:]).max() > 1e3    # an active row moved
    x1 = first.state_at(elapsed) + np.array([0.01, -0.02])
    cold = ocp.solve(x1)
    assert cold.slacks.max() > 0.01          # the new problem still needs its slacks
    ocp.warm_start(first, elapsed)
    warm = ocp.solve(x1)
    assert warm.raw["attempts"] == ["warm"] and warm.raw["warm_duals"]
    assert warm.iterations < cold.iterations and warm.iterations <= 12
    assert warm.cost == pytest.approx(cold.cost, rel=1e-6)
    assert np.max(np.abs(warm.u - cold.u)) < 1e-6
    assert np.max(np.abs(warm.slacks - cold.slacks)) < 1e-6
