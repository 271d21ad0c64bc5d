"""Problem 4.1 by multiple shooting: checked against the exact sampled-data QP on a linear
plant, its constraints on the unicycle, warm starts, and Theorem 2.2 along a closed loop."""

from __future__ import annotations

from pathlib import Path

import casadi as ca
import numpy as np
import pytest
from _derivatives import assert_structured_equals_ad

from apmpc import Constraints, NonlinearModel, cart_pendulum, simulate, unicycle
from apmpc.numerics.discretization import SampledData
from apmpc.numerics.terminal import TerminalIngredients, continuous_terminal, discrete_terminal
from apmpc.ocp import SampledDataQP
from apmpc.ocp.nonlinear import ContinuousOCP
from apmpc.strategies import PeriodicNonlinearMPC


def test_matches_exact_qp_on_linear_plant() -> None:
    """With a held input, the RK4 multiple-shooting OCP of a linear plant is Problem 3.1 up to
    the integration error: same optimal cost (1e-7 relative) and inputs."""
    plant = cart_pendulum(l=2.0)
    Q, R = np.eye(4), np.array([[0.1]])
    cons = Constraints(4, 1, u_min=-10, u_max=10)
    term = discrete_terminal(plant, Q, R, 0.1, cons, epsilon=0.01)
    for N in (40, 100):    # terminal constraint active (40) and inactive (100)
        qp = SampledDataQP(SampledData(plant.A, plant.B, Q, R), term.P, term.K, 0.1, N, 1,
                           cons, term.level).solve([1, 0, 0, 0])
        ocp = ContinuousOCP(plant, Q, R, term.P, horizon=0.1 * N, intervals=N,
                            constraints=cons, terminal_level=term.level, substeps=8)
        sol = ocp.solve([1, 0, 0, 0])
        assert sol.cost == pytest.approx(qp.cost, rel=1e-7)
        assert np.max(np.abs(sol.u - qp.u)) < 1e-4
        assert np.max(np.abs(sol.x - qp.x)) < 1e-6


@pytest.fixture(scope="module")
def unicycle_ocp() -> ContinuousOCP:
    cons = Constraints(3, 2, u_min=[-2, -1], u_max=[2, 1], du_max=1.5)
    return ContinuousOCP(unicycle(), np.eye(3), np.eye(2), np.eye(3), horizon=6.0,
                         intervals=60, constraints=cons, terminal_level=0.4,
                         parametrization="linear")


def test_unicycle_constraints_hold(unicycle_ocp: ContinuousOCP) -> None:
    """Example 4.2's OCP: input bounds, the slope bound K_u (4.7) on the piecewise-linear input,
    the terminal constraint V_f <= epsilon_f (4.6), and a consistent fine grid."""
    sol = unicycle_ocp.solve([-10.0, -5.0, np.pi / 2])
    assert sol.status in ("Solve_Succeeded", "Solved_To_Acceptable_Level")
    assert np.all(np.abs(sol.u[:, 0]) <= 2 + 1e-7) and np.all(np.abs(sol.u[:, 1]) <= 1 + 1e-7)
    slopes = np.linalg.norm(np.diff(sol.u, axis=0), axis=1) / 0.1
    assert slopes.max() <= 1.5 * (1 + 1e-6)
    assert sol.x[-1] @ sol.x[-1] <= 0.4 * (1 + 1e-6)
    assert sol.cost_fine[-1] + sol.x[-1] @ sol.x[-1] == pytest.approx(sol.cost, rel=1e-9)
    # the fine grid goes through the nodes, and x* follows the dynamics between them
    assert np.allclose(sol.state_at(sol.nodes), sol.x, atol=1e-6)


def test_warm_start_finds_the_same_optimum(unicycle_ocp: ContinuousOCP) -> None:
    """A solve warm-started from the shifted previous solution reaches the cold optimum."""
    x0 = np.array([-10.0, -5.0, np.pi / 2])
    unicycle_ocp.reset()
    first = unicycle_ocp.solve(x0)
    x1 = first.state_at(0.5)
    unicycle_ocp.reset()
    cold = unicycle_ocp.solve(x1)
    unicycle_ocp.warm_start(first, 0.5)
    warm = unicycle_ocp.solve(x1)
    assert warm.cost == pytest.approx(cold.cost, rel=1e-6)
    assert warm.iterations <= cold.iterations


def pendulum() -> NonlinearModel:
    return NonlinearModel(lambda x, u: ca.vertcat(x[1], 9.8 * ca.sin(x[0]) - 0.1 * x[1] + u[0]),
                          2, 1, name="pendulum")


def test_theorem_2_2_cost_decreases_along_periodic_nmpc() -> None:
    """Theorem 2.2: when the optimal trajectory is applied, J*(x(t_{k+1})) <= J*(x(t_k)) -
    int_{t_k}^{t_{k+1}} F, so J* decreases at every update; the loop converges."""
    plant = pendulum()
    Q, R = np.eye(2), np.array([[0.1]])
    cons = Constraints(2, 1, u_min=-5, u_max=5)
    term = continuous_terminal(plant, Q, R, cons, decrease=1.0, convention="x'Px <= epsilon")
    term.level_f = 0.5 * term.level
    mpc = PeriodicNonlinearMPC(plant, Q, R, horizon=3.0, delta=0.1, constraints=cons,
                               terminal=term, apply="trajectory", substeps=6)
    res = simulate(plant, mpc, [0.3, 0.0], 6.0)     # 9.8 sin(0.3) < 5: recoverable
    costs = np.array([d["certificate"]["cost"] for d in res.decisions])
    assert np.all(np.diff(costs) <= 1e-6 * costs[0])
    assert np.all(np.diff(costs) < 0)
    assert np.linalg.norm(res.x[-1]) < 1e-2
    assert res.metrics["max_constraint_violation"] <= 1e-7


def test_given_terminal_region_without_gain_is_taken_as_given() -> None:
    """A terminal region with P and epsilon but no linear K (the unicycle) is used as given."""
    term = TerminalIngredients(P=np.eye(3), K=None, level=0.8, level_f=0.4)
    mpc = PeriodicNonlinearMPC(unicycle(), np.eye(3), np.eye(2), horizon=6.0, delta=0.5,
                               constraints=Constraints(3, 2, u_min=[-2, -1], u_max=[2, 1]),
                               terminal=term)
    res = simulate(unicycle(), mpc, [-10.0, -5.0, np.pi / 2], 8.0)
    assert res.completed and not res.failures
    assert res.metrics["terminal_entry_time"] is not None


# ---- the fast formulation: structured derivatives, compiled code, primal-dual warm start -------
UNICYCLE_CONS = Constraints(3, 2, u_min=[-2, -1], u_max=[2, 1], du_max=1.5)


def unicycle_problem(**options) -> ContinuousOCP:
    return ContinuousOCP(unicycle(), np.eye(3), np.eye(2), np.eye(3), horizon=6.0,
                         intervals=60, constraints=UNICYCLE_CONS, terminal_level=0.4,
                         parametrization="linear", **options)


@pytest.mark.parametrize("parametrization", ["hold", "linear"])
def test_structured_derivatives_are_casadis_ad(parametrization: str) -> None:
    """The interval-wise gradient, constraint Jacobian and Lagrangian Hessian, scattered into
    the NLP's sparse matrices, equal CasADi's AD of the inlined NLP -- with every kind of
    constraint row (x0, continuity, slope, polytopic U and X, terminal)."""
    cons = Constraints(3, 2, u_min=[-2, -1], u_max=[2, 1], x_min=[-20, -20, -10],
                       x_max=[20, 20, 10], U=([[1.0, 1.0], [1.0, -0.5]], [2.5, 2.0]),
                       X=([[1.0, 0.0, 0.3]], [15.0]),
                       du_max=1.5 if parametrization == "linear" else None)
    P = np.array([[2.0, 0.3, 0.0], [0.3, 1.0, 0.1], [0.0, 0.1, 1.5]])
    ocp = ContinuousOCP(unicycle(), np.diag([1.0, 2.0, 0.5]), np.diag([0.5, 1.0]), P,
                        horizon=3.0, intervals=7, constraints=cons, terminal_level=0.4,
                        terminal_weight=np.eye(3), parametrization=parametrization,
                        substeps=3, jit=False)
    fns = ocp._functions(ca.SX)
    w = fns["_sx"][0]
    rng = np.random.default_rng(3)
    for _ in range(3):
        wv = rng.normal(size=w.numel())
        pv = np.r_[rng.normal(size=3), 3.0]
        assert_structured_equals_ad(fns, wv, pv, rng)


def test_jit_vm_and_ad_give_the_same_optimum() -> None:
    """Compiled code, CasADi's virtual machine and CasADi's AD of the inlined NLP solve the
    same NLP: the same optimum to 1e-8."""
    x0 = np.array([-10.0, -5.0, np.pi / 2])
    compiled = unicycle_problem()
    if not compiled.jit_active:
        pytest.skip(f"no compiled code: {compiled.jit_info.get('error')}")
    sols = [ocp.solve(x0) for ocp in (compiled, unicycle_problem(jit=False),
                                       unicycle_problem(derivatives="ad"))]
    for sol in sols[1:]:
        assert sol.cost == pytest.approx(sols[0].cost, rel=1e-8)
        assert np.max(np.abs(sol.raw["w"] - sols[0].raw["w"])) < 1e-6
        assert np.max(np.abs(sol.value_gradient - sols[0].value_gradient)) < 1e-5


def test_jit_cache_reuses_the_compiled_library(tmp_path) -> None:
    """The generated code is compiled once per problem; a second construction loads it."""
    first = unicycle_problem(jit_cache=tmp_path)
    if not first.jit_active:
        pytest.skip(f"no compiled code: {first.jit_info.get('error')}")
    second = unicycle_problem(jit_cache=tmp_path)
    assert not first.jit_info["cached"] and first.jit_info["compile_time"] > 0
    assert second.jit_info["cached"] and second.jit_info["library"] == first.jit_info["library"]
    assert list(tmp_path.glob("*.so")) == [Path(first.jit_info["library"])]


def test_without_a_compiler_the_ocp_runs_uncompiled(monkeypatch) -> None:
    from apmpc.ocp import codegen
    monkeypatch.setattr(codegen, "_find_compiler", lambda: None)
    ocp = unicycle_problem()
    assert not ocp.jit_active and "compiler" in ocp.jit_info["error"]
    assert ocp.solve([-10.0, -5.0, np.pi / 2]).status in ("Solve_Succeeded",
                                                          "Solved_To_Acceptable_Level")


@pytest.mark.parametrize("elapsed", [0.5, 0.37])
def test_warm_start_with_duals_reaches_the_cold_optimum(unicycle_ocp: ContinuousOCP,
                                                        elapsed: float) -> None:
    """The shifted primal-dual guess (a whole and a fractional number of intervals) is used by
    the warm solve, which reaches the cold optimum in fewer iterations."""
    x0 = np.array([-10.0, -5.0, np.pi / 2])
    unicycle_ocp.reset()
    first = unicycle_ocp.solve(x0)
    x1 = first.state_at(elapsed) + np.array([0.02, -0.01, 0.005])
    unicycle_ocp.reset()
    cold = unicycle_ocp.solve(x1)
    unicycle_ocp.warm_start(first, elapsed)
    warm = unicycle_ocp.solve(x1)
    assert warm.raw["attempts"] == ["warm"] and warm.raw["warm_duals"]
    assert warm.cost == pytest.approx(cold.cost, rel=1e-8)
    assert np.max(np.abs(warm.u - cold.u)) < 1e-5
    assert np.max(np.abs(warm.value_gradient - cold.value_gradient)) < 1e-4
    assert warm.iterations < cold.iterations


def test_a_failed_warm_solve_is_repeated_cold() -> None:
    ocp = unicycle_problem(warm_start_options={"ipopt.max_iter": 1})
    x0 = np.array([-10.0, -5.0, np.pi / 2])
    first = ocp.solve(x0)
    x1 = first.state_at(0.5) + np.array([0.3, -0.2, 0.1])
    ocp.warm_start(first, 0.5)
    sol = ocp.solve(x1)
    assert sol.raw["attempts"] == ["warm", "primal-warm"]
    assert ocp.counters["fallbacks"] == 1
    ocp.reset()
    assert sol.cost == pytest.approx(ocp.solve(x1).cost, rel=1e-8)


def test_horizon_passed_to_solve_is_a_parameter(unicycle_ocp: ContinuousOCP) -> None:
    """Problem 5.1's shrinking horizon: T given to solve equals an OCP built with that T (the
    slope bound K_u h scales with T / N)."""
    x0 = np.array([-3.0, 2.0, 0.3])
    unicycle_ocp.reset()
    sol = unicycle_ocp.solve(x0, horizon=5.0)
    other = ContinuousOCP(unicycle(), np.eye(3), np.eye(2), np.eye(3), horizon=5.0,
                          intervals=60, constraints=UNICYCLE_CONS, terminal_level=0.4,
                          parametrization="linear")
    ref = other.solve(x0)
    assert sol.cost == pytest.approx(ref.cost, rel=1e-8)
    assert np.max(np.linalg.norm(np.diff(sol.u, axis=0), axis=1)) <= 1.5 * 5.0 / 60 * (1 + 1e-6)


def test_slope_bound_per_input() -> None:
    """du_max = [K_1, K_2] bounds each input's slope (|du_i/dt| <= K_i, active for omega),
    the structured derivatives agree with CasADi's AD, a warm start keeps the bound, and
    K_u = ||(K_1, K_2)||_2 bounds the 2-norm used by (4.22)."""
    c = Constraints(3, 2, u_min=[-2, -1], u_max=[2, 1], du_max=[1.5, 0.3])
    assert c.du_max == pytest.approx(np.hypot(1.5, 0.3))
    assert c.as_dict()["du_max"] == [1.5, 0.3]
    kw = dict(horizon=6.0, intervals=60, constraints=c, terminal_level=0.4,
              parametrization="linear")
    ocp = ContinuousOCP(unicycle(), np.eye(3), np.eye(2), np.eye(3), **kw)
    x0 = np.array([-3.0, -1.5, 1.0])
    sol = ocp.solve(x0)
    slopes = np.abs(np.diff(sol.u, axis=0)) / 0.1
    assert np.all(slopes <= np.array([1.5, 0.3]) * (1 + 1e-5))
    assert slopes[:, 1].max() == pytest.approx(0.3, rel=1e-4)       # the bound is active
    ad = ContinuousOCP(unicycle(), np.eye(3), np.eye(2), np.eye(3), derivatives="ad", **kw)
    assert ad.solve(x0).cost == pytest.approx(sol.cost, rel=1e-7)
    ocp.warm_start(sol, 0.25)
    again = ocp.solve(sol.state_at(0.25))
    assert np.all(np.abs(np.diff(again.u, axis=0)) / 0.1 <= np.array([1.5, 0.3]) * (1 + 1e-5))


def test_slope_bound_per_input_is_validated() -> None:
    from apmpc.errors import InputError
    for bad in ([1.0, 2.0, 3.0], [1.0, 0.0], [1.0, float("inf")]):
        with pytest.raises(InputError, match="du_max"):
            Constraints(3, 2, du_max=bad)
