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

from apmpc import cart_pendulum, load_scenario, scenario_from_dict, spring_mass_damper
from apmpc.cli import app
from apmpc.errors import InputError
from apmpc.numerics.discretization import zoh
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
