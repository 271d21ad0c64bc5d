"""lambda-contractive sets and Algorithm 3.2 (Section 3.2): the sets are lambda_bar-contractive
(an independent LP at every vertex), lie in X and are nested in lambda; Lemma 3.4 and
Theorem 3.2 along closed loops; the cache; bad input; the set's export."""

from __future__ import annotations

import itertools
import json
import textwrap
from pathlib import Path

import numpy as np
import pytest
from scipy.optimize import linprog
from typer.testing import CliRunner

from apmpc import (
    Constraints,
    ContractiveSetMPC,
    LinearModel,
    cart_pendulum,
    load_scenario,
    scenario_from_dict,
    spring_mass_damper,
    unicycle,
)
from apmpc.cli import app
from apmpc.errors import InputError
from apmpc.numerics.discretization import zoh
from apmpc.numerics.solvers import available_solvers
from apmpc.scenario.thesis_examples import example
from apmpc.sets import Polytope
from apmpc.sets.contractive import lambda_contractive_set

ROOT = Path(__file__).parent.parent


@pytest.fixture(autouse=True)
def _private_cache(tmp_path, monkeypatch):
    monkeypatch.setenv("APMPC_CACHE_DIR", str(tmp_path / "cache"))


def vertex_factor(S: Polytope, A, B, U: Polytope) -> float:
    """max over the vertices of min {mu : A v + B u in mu S, u in U}, by HiGHS (independent of
    the DAQP LPs the library uses)."""
    worst = 0.0
    m = B.shape[1]
    for v in S.vertices:
        A_ub = np.vstack([np.hstack([S.H @ B, -S.h[:, None]]),
                          np.hstack([U.H, np.zeros((U.h.size, 1))])])
        b_ub = np.concatenate([-S.H @ (A @ v), U.h])
        res = linprog(np.r_[np.zeros(m), 1.0], A_ub=A_ub, b_ub=b_ub,
                      bounds=[(None, None)] * m + [(0, None)], method="highs")
        assert res.status == 0
        worst = max(worst, res.fun)
    return worst


def example_3_3():
    plant = spring_mass_damper()
    A, B = zoh(plant.A, plant.B, 0.2)
    X = Polytope.from_bounds([-4.0, -4.0], [4.0, 4.0])
    U = Polytope.from_bounds([-2.0], [2.0])
    return A, B, X, U


def test_example_3_3_sets_are_contractive_nested_and_inside_x() -> None:
    """Fig. 3.11: for lambda = 1.0, 0.9, 0.8 each set is lambda_bar-contractive (checked
    independently at every vertex), lambda_bar is within the stopping tolerance of lambda, the
    sets lie in X and shrink as lambda decreases."""
    A, B, X, U = example_3_3()
    sets = {lam: lambda_contractive_set(A, B, X, U, lam, delta=0.2) for lam in (1.0, 0.9, 0.8)}
    for lam, cs in sets.items():
        factor = vertex_factor(cs.S, A, B, U)
        assert factor <= cs.lam_bar + 1e-7
        assert cs.lam_bar <= lam + 2e-3 + 1e-9
        assert X.contains_polytope(cs.S)
        assert cs.S.contains_origin_in_interior()
    assert sets[1.0].S.contains_polytope(sets[0.9].S, tol=1e-7)
    assert sets[0.9].S.contains_polytope(sets[0.8].S, tol=1e-7)
    assert sets[1.0].converged


def test_inside_out_iterates_are_exactly_lambda_contractive() -> None:
    """Every inside-out iterate is lambda-contractive (not merely lambda_bar), grows, and the
    set of the cart-pendulum contains x0 = (1, 0, 0, 0)."""
    plant = cart_pendulum(l=3.0)
    A, B = zoh(plant.A, plant.B, 0.1)
    X = Polytope.from_bounds([-2, -2, -0.5, -2], [2, 2, 0.5, 2])
    U = Polytope.from_bounds([-10.0], [10.0])
    seed = lambda_contractive_set(A, B, X, U, 0.98, method="inside-out", max_iterations=0)
    grown = lambda_contractive_set(A, B, X, U, 0.98, method="inside-out", max_iterations=1)
    for cs in (seed, grown):
        assert vertex_factor(cs.S, A, B, U) <= 0.98 + 1e-7
        assert X.contains_polytope(cs.S)
    assert grown.S.contains_polytope(seed.S, tol=1e-7)
    assert grown.S.gauge(np.array([1.0, 0, 0, 0])) < 1.0


def test_cache_returns_the_same_set() -> None:
    """A second computation with the same inputs is loaded from the on-disk cache."""
    A, B, X, U = example_3_3()
    first = lambda_contractive_set(A, B, X, U, 0.85, delta=0.2)
    again = lambda_contractive_set(A, B, X, U, 0.85, delta=0.2)
    assert not first.from_cache and again.from_cache
    assert np.allclose(first.S.H, again.S.H) and again.lam_bar == first.lam_bar


def check_theorem_3_2(res, strategy) -> None:
    """x_k in S, Problem 3.2 feasible for i = 1 (Lemma 3.4), and
    Psi_S(x_{k+1}) <= gamma2 Psi_S(x_k) (or lambda when gamma2 < lambda) at every decision."""
    rate = max(strategy.gamma2, strategy.lam_eff)
    g = [d["certificate"]["gauge"] for d in res.decisions]
    assert all(v <= 1 + 1e-9 for v in g)
    assert all("1" in d["certificate"]["epsilons"] for d in res.decisions if g[0] > 0)
    for a, b in itertools.pairwise(g):
        if a > 1e-9:
            assert b <= rate * a + 1e-9
    gauges = strategy.S.gauge(np.array([d["x"] for d in res.decisions]))
    assert np.allclose(gauges, g)


def test_algorithm_3_2_example_3_4() -> None:
    """Table 3.4's run: Theorem 3.2 at every decision, |u| <= 10, X respected, converges."""
    sc = scenario_from_dict(example("example-3.4"))
    res = sc.run()
    check_theorem_3_2(res, sc.strategy)
    assert res.metrics["max_constraint_violation"] <= 1e-7
    assert res.metrics["convergence_time"] is not None
    assert not res.failures


def test_problem_3_2_matches_an_independent_lp() -> None:
    """The DAQP LP of Problem 3.2 (in normalised variables) has the optimum of the LP written
    directly from (3.35)-(3.38) and solved by HiGHS."""
    sc = scenario_from_dict(example("example-3.4"))
    st = sc.strategy
    S, X = st.S, st.X
    rng = np.random.default_rng(2)
    V = S.vertices
    checked = 0
    for _ in range(30):
        w = rng.dirichlet(np.ones(V.shape[0]) * 0.2)
        x = (w @ V) * rng.uniform(0.05, 1.0)
        gx = float(S.gauge(x))
        inputs, eps = st.problem_3_2(x)
        for lp in st.lps[::7]:
            got = (inputs[lp.i], eps[lp.i]) if lp.i in eps else None
            Ai, Bi = zoh(st.model.A, st.model.B, lp.i * st.delta)
            rows = [np.hstack([S.H @ Bi, -gx * S.h[:, None]])]
            rhs = [-S.H @ Ai @ x]
            for j in range(1, lp.i + 1):
                Aj, Bj = zoh(st.model.A, st.model.B, j * st.delta)
                rows.append(np.hstack([X.H @ Bj, np.zeros((X.h.size, 1))]))
                rhs.append(X.h - X.H @ Aj @ x)
            res = linprog([0.0, 1.0], A_ub=np.vstack(rows), b_ub=np.concatenate(rhs),
                          bounds=[(-10, 10), (0, st.lam_eff)], method="highs",
                          options={"primal_feasibility_tolerance": 1e-10,
                                   "dual_feasibility_tolerance": 1e-10})
            assert (got is None) == (res.status != 0)
            if got is not None:
                assert got[1] == pytest.approx(res.fun, rel=1e-6, abs=1e-8)
                checked += 1
    assert checked > 30


def test_example_not_in_the_thesis() -> None:
    """src/apmpc/examples/unstable-contractive-set.toml (unstable 2-state plant): Theorem 3.2,
    bounds."""
    sc = load_scenario(ROOT / "src" / "apmpc" / "examples" / "unstable-contractive-set.toml")
    res = sc.run()
    check_theorem_3_2(res, sc.strategy)
    assert res.metrics["convergence_time"] is not None
    assert res.metrics["max_constraint_violation"] <= 1e-7
    assert not res.failures


BASE = """
[plant]
kind = "linear"
A = [[0.0, 1.0], [0.6, -0.3]]
B = [[0.0], [1.0]]

[constraints]
u_min = [-1.5]
u_max = [1.5]
x_min = [-3.0, -3.0]
x_max = [3.0, 3.0]

[cost]
Q = [[1, 0], [0, 1]]
R = [[0.1]]

[controller]
strategy = "contractive-set"
delta = 0.1
lambda = 0.95
M = 10

[simulation]
x0 = [1.0, -0.5]
duration = 2.0
"""


@pytest.mark.parametrize(("old", "new", "fragments"), [
    ("x_min = [-3.0, -3.0]\nx_max = [3.0, 3.0]\n", "x_max = [3.0, 3.0]\n",
     ["[constraints] X", "bounded"]),
    ("x_min = [-3.0, -3.0]", "x_min = [0.5, -3.0]", ["origin"]),
    ("x0 = [1.0, -0.5]", "x0 = [2.9, 2.9]", ["[simulation] x0", "outside", "Psi_S(x) ="]),
    ("lambda = 0.95", "lambda = 0.0", ["[controller] lambda", "empty", "lambda = 0"]),
    ("lambda = 0.95", "lambda = 0.05", ["[simulation] x0", "Psi_S(x) = 1151"]),
])
def test_bad_input(tmp_path: Path, old: str, new: str, fragments: list[str]) -> None:
    """Unbounded X, X without the origin inside, x0 outside S (with Psi_S(x0)), an empty set:
    exit 2 with one line naming the key."""
    path = tmp_path / "s.toml"
    text = textwrap.dedent(BASE)
    assert old in text
    path.write_text(text.replace(old, new, 1))
    res = CliRunner().invoke(app, ["run", str(path)])
    assert res.exit_code == 2, res.output
    assert "\n" not in res.output.strip()
    for frag in fragments:
        assert frag in res.output, (frag, res.output)


def test_contractive_set_command_exports_the_set(tmp_path: Path) -> None:
    """`apmpc contractive-set` writes H, h, vertices, lambda, lambda_bar, delta and a PNG; the
    exported vertices satisfy H v <= h."""
    path = tmp_path / "s.toml"
    path.write_text(textwrap.dedent(BASE))
    out = tmp_path / "S.json"
    res = CliRunner().invoke(app, ["contractive-set", str(path), "--lambda", "0.9", "--json",
                                   str(out), "--plot", str(tmp_path / "S.png")])
    assert res.exit_code == 0, res.output
    data = json.loads(out.read_text())
    assert {"H", "h", "vertices", "lambda", "lambda_bar", "delta"} <= set(data)
    H, h, V = (np.array(data[k]) for k in ("H", "h", "vertices"))
    assert data["lambda"] == 0.9 and data["delta"] == 0.1
    assert np.all(h + 1e-8 >= V @ H.T)
    assert (tmp_path / "S.png").stat().st_size > 5000
    with pytest.raises(InputError):
        lambda_contractive_set(np.eye(2), np.ones((2, 1)), Polytope.from_bounds([-1, -1], [1, 1]),
                               Polytope.from_bounds([-1], [1]), 1.5)


def _unstable_strategy(**kw):
    """Algorithm 3.2 on the unstable two-state plant of the examples (fast to build)."""
    model = LinearModel([[0.0, 1.0], [0.6, -0.3]], [[0.0], [1.0]])
    cons = Constraints(2, 1, u_min=-1.5, u_max=1.5, x_min=[-3.0, -3.0], x_max=[3.0, 3.0])
    args = {"delta": 0.1, "M": 10, "lam": 0.95, "constraints": cons}
    args.update(kw)
    return ContractiveSetMPC(model, np.eye(2), [[0.1]], **args)


@pytest.mark.parametrize(("change", "key"), [
    ({"lam": 1.5}, "lam"), ({"beta2": 0.5}, "beta2"), ({"gamma2": 1.0}, "gamma2"),
    ({"M": 0}, "M"), ({"delta": -0.1}, "delta"), ({"solver": "no-such-solver"}, "solver"),
])
def test_error_keys_name_the_python_parameter(change, key) -> None:
    """A bad argument of ContractiveSetMPC raises InputError whose key is the constructor's
    parameter name (the scenario layer maps it to its "[section] key")."""
    with pytest.raises(InputError) as err:
        _unstable_strategy(**change)
    assert err.value.key == key


def test_error_keys_of_model_weights_and_constraints() -> None:
    model = LinearModel([[0.0, 1.0], [0.6, -0.3]], [[0.0], [1.0]])
    box = Constraints(2, 1, u_min=-1.5, u_max=1.5, x_min=[-3.0, -3.0], x_max=[3.0, 3.0])
    cases = [((unicycle(), np.eye(3), np.eye(2)), {"constraints": Constraints(3, 2)}, "model"),
             ((model, -np.eye(2), [[0.1]]), {"constraints": box}, "Q"),
             ((model, np.eye(2), [[0.0]]), {"constraints": box}, "R"),
             ((model, np.eye(2), [[0.1]]), {"constraints": Constraints(2, 1, u_min=-1,
                                                                         u_max=1)},
              "constraints")]
    for args, kw, key in cases:
        with pytest.raises(InputError) as err:
            ContractiveSetMPC(*args, delta=0.1, M=5, lam=0.95, **kw)
        assert err.value.key == key


def test_last_input_is_the_transmitted_input() -> None:
    """The base class keeps the last input from the packet's schedule: after every decision
    it is the input the packet holds (u = 0 at the origin)."""
    st = _unstable_strategy()
    assert st.last_input is None
    for x in ([1.0, -0.5], [0.2, 0.1], [0.0, 0.0]):
        packet = st.decide(0.0, np.array(x))
        assert np.array_equal(st.last_input, packet.schedule.last_input())
    assert np.array_equal(st.last_input, np.zeros(1))


def problem_3_2_by_linprog(st, x) -> dict[int, float]:
    """{i: eps_i*} over the feasible i, from (3.35)-(3.38) written directly and solved by
    scipy's HiGHS (independent of the library's LPs and adapters)."""
    S, X, U = st.S, st.X, st.U
    gx = float(S.gauge(x))
    m = st.model.m
    out = {}
    for i in range(1, st.M + 1):
        Ai, Bi = zoh(st.model.A, st.model.B, i * st.delta)
        rows = [np.hstack([S.H @ Bi, -gx * S.h[:, None]])]
        rhs = [-S.H @ Ai @ x]
        for j in range(1, i + 1):
            Aj, Bj = zoh(st.model.A, st.model.B, j * st.delta)
            rows.append(np.hstack([X.H @ Bj, np.zeros((X.h.size, 1))]))
            rhs.append(X.h - X.H @ Aj @ x)
        rows.append(np.hstack([U.H, np.zeros((U.h.size, 1))]))
        rhs.append(U.h)
        res = linprog(np.r_[np.zeros(m), 1.0], A_ub=np.vstack(rows), b_ub=np.concatenate(rhs),
                      bounds=[(None, None)] * m + [(0, st.lam_eff)], method="highs",
                      options={"primal_feasibility_tolerance": 1e-10,
                               "dual_feasibility_tolerance": 1e-10})
        if res.status == 0:
            out[i] = res.fun
    return out


@pytest.mark.parametrize("multi_input", [False, True])
def test_problem_3_2_with_every_installed_lp_solver(multi_input) -> None:
    """Problem 3.2 solved through every installed adapter (``solver=``): the optimal eps_i of an
    independent LP, and, where the solver reports an optimum, an input that attains it and
    respects U; in the single-input (bounds) and the multi-input (rows) form.

    Two solvers may leave an interval out (no optimum reported), never report a wrong one:
    DAQP (the default) stops with "cycling detected" on some degenerate LPs of the multi-input
    form whose optimum is eps = 0, and OSQP's ADMM often reaches its iteration limit on these
    LPs at its 1e-9 tolerance."""
    if multi_input:
        model = LinearModel([[0.0, 1.0], [0.6, -0.3]], [[0.0, 0.3], [1.0, 0.0]])
        cons = Constraints(2, 2, u_min=[-1.5, -1.0], u_max=[1.5, 1.0], x_min=[-3.0, -3.0],
                           x_max=[3.0, 3.0])
        R = 0.1 * np.eye(2)
    else:
        model = LinearModel([[0.0, 1.0], [0.6, -0.3]], [[0.0], [1.0]])
        cons = Constraints(2, 1, u_min=-1.5, u_max=1.5, x_min=[-3.0, -3.0], x_max=[3.0, 3.0])
        R = [[0.1]]
    kw = {"delta": 0.1, "M": 12, "lam": 0.95, "constraints": cons}
    ref = ContractiveSetMPC(model, np.eye(2), R, **kw)
    assert ref.settings()["solver"] == "DAQP (LP, proximal point)"
    rng = np.random.default_rng(5)
    V = ref.S.vertices
    states = [(rng.dirichlet(np.ones(V.shape[0]) * 0.3) @ V) * rng.uniform(0.05, 1.0)
              for _ in range(8)]
    expected = [problem_3_2_by_linprog(ref, x) for x in states]
    for name in available_solvers():
        st = ContractiveSetMPC(model, np.eye(2), R, contractive=ref.cset, solver=name, **kw)
        reported = 0
        for x, eps_ref in zip(states, expected, strict=True):
            inputs, eps = st.problem_3_2(x)
            if name in ("daqp", "osqp"):
                assert set(eps) <= set(eps_ref), name
            else:
                assert set(eps) == set(eps_ref), name
            reported += len(eps)
            for i, e in eps.items():
                assert e == pytest.approx(eps_ref[i], abs=1e-6), (name, i)
                # the input attains the contraction eps_i (3.36) and respects U (3.38)
                Ai, Bi = zoh(model.A, model.B, i * 0.1)
                assert ref.S.gauge(Ai @ x + Bi @ inputs[i]) <= \
                    (e + 1e-6) * ref.S.gauge(x) + 1e-9, (name, i)
                assert cons.input_violation(inputs[i]) <= 1e-7
        assert reported > 0, name
