"""Setpoints: output matrices, steady-state targets (the target calculator of offset-free MPC),
models in error coordinates about a steady state, shifted and soft constraints."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
from scipy.linalg import null_space, solve

from apmpc.errors import InputError
from apmpc.loop.metrics import constraint_violation
from apmpc.models import InputAffineModel, LinearModel, NonlinearModel
from apmpc.models.constraints import Constraints
from apmpc.numerics.targets import SteadyState, steady_state

# Two tanks in series (not a plant of the thesis): pump flow u into tank 1, which drains into
# tank 2, which drains out; states are the levels, the output the level of tank 2.
A_TANKS = np.array([[-0.4, 0.0], [0.4, -0.25]])
B_TANKS = np.array([[0.8], [0.0]])
C_TANKS = np.array([[0.0, 1.0]])

# A pendulum with viscous friction and a torque u: theta'' = -(g/l) sin(theta) - b theta'
# + u / (m l^2).  At rest at theta the torque balances gravity: u = m g l sin(theta).
G, L, MASS, FRICTION = 9.81, 0.8, 0.5, 0.1


def tanks() -> LinearModel:
    return LinearModel(A_TANKS, B_TANKS, C=C_TANKS, name="two tanks")


def pendulum_dynamics(x: ca.SX, u: ca.SX) -> ca.SX:
    return ca.vertcat(x[1], -(G / L) * ca.sin(x[0]) - FRICTION * x[1] + u[0] / (MASS * L**2))


def pendulum(kind: str) -> NonlinearModel:
    if kind == "nonlinear":
        return NonlinearModel(pendulum_dynamics, 2, 1, C=[[1.0, 0.0]], name="pendulum",
                              state_names=["angle", "rate"], input_names=["torque"])
    return InputAffineModel(lambda x: ca.vertcat(x[1], -(G / L) * ca.sin(x[0]) - FRICTION * x[1]),
                            lambda x: ca.vertcat(0, 1 / (MASS * L**2)), 2, 1, C=[[1.0, 0.0]],
                            name="pendulum", state_names=["angle", "rate"],
                            input_names=["torque"])


def f_pendulum(x: np.ndarray, u: np.ndarray) -> np.ndarray:
    """The pendulum's vector field in numpy, independent of the models."""
    return np.array([x[1], -(G / L) * np.sin(x[0]) - FRICTION * x[1] + u[0] / (MASS * L**2)])


# ---------------------------------------------------------------- outputs


def test_output_matrix_defaults_to_identity_and_is_checked() -> None:
    """C defaults to I (p = n) on every model class; a C with the wrong number of columns is
    refused with its expected shape."""
    plain = LinearModel(A_TANKS, B_TANKS)
    assert np.array_equal(plain.C, np.eye(2)) and plain.p == 2
    assert tanks().p == 1 and np.array_equal(tanks().C, C_TANKS)
    assert pendulum("nonlinear").p == 1 and pendulum("affine").p == 1
    assert NonlinearModel(pendulum_dynamics, 2, 1).p == 2
    for build in (lambda C: LinearModel(A_TANKS, B_TANKS, C=C),
                  lambda C: NonlinearModel(pendulum_dynamics, 2, 1, C=C)):
        with pytest.raises(InputError, match=r"\(p, 2\)") as err:
            build([[1.0, 0.0, 0.0]])
        assert err.value.key == "C"
        with pytest.raises(InputError) as err:
            build([[np.nan, 1.0]])
        assert err.value.key == "C"


# ---------------------------------------------------------------- linear targets


def test_linear_target_solves_the_target_equations() -> None:
    """The two-tank target for a level of tank 2 satisfies A x_s + B u_s = 0 and C x_s = y
    to 1e-10, has u_s != 0 and equals scipy's solution of the square system
    [A B; C 0] [x_s; u_s] = [0; y]."""
    model, y_ref = tanks(), np.array([1.3])
    ss = steady_state(model, y=y_ref)
    assert isinstance(ss, SteadyState)
    assert np.linalg.norm(A_TANKS @ ss.x + B_TANKS @ ss.u) < 1e-10
    assert np.linalg.norm(C_TANKS @ ss.x - y_ref) < 1e-10 and np.allclose(ss.y, y_ref)
    assert abs(ss.u[0]) > 0.1
    square = np.block([[A_TANKS, B_TANKS], [C_TANKS, np.zeros((1, 1))]])
    reference = solve(square, np.array([0.0, 0.0, 1.3]))
    assert np.allclose(np.concatenate([ss.x, ss.u]), reference, rtol=0, atol=1e-12)
    assert ss.as_dict() == {"x": ss.x.tolist(), "u": ss.u.tolist(), "y": ss.y.tolist()}
    assert all(isinstance(v, list) for v in ss.as_dict().values())
    with pytest.raises(ValueError):
        ss.x[0] = 0.0                      # read-only


def test_linear_target_from_a_state_reference() -> None:
    """With x given, u_s solves A x + B u_s = 0; an x that no input holds is unreachable
    (key "x"); a pinned (x, u) must be an equilibrium."""
    model = tanks()
    ss = steady_state(model, x=[2.0, 3.2])
    assert np.allclose(ss.u, [1.0], atol=1e-12) and np.allclose(ss.y, [3.2])
    with pytest.raises(InputError, match="no exact solution") as err:
        steady_state(model, x=[2.0, 3.0])
    assert err.value.key == "x"
    assert np.allclose(steady_state(model, x=[2.0, 3.2], u=[1.0]).u, [1.0])
    with pytest.raises(InputError) as err:
        steady_state(model, x=[2.0, 3.2], u=[1.1])
    assert err.value.key == "x"
    with pytest.raises(InputError, match="exactly one") as err:
        steady_state(model)
    assert err.value.key == "y"
    with pytest.raises(InputError, match="exactly one"):
        steady_state(model, y=[1.0], x=[2.0, 3.2])
    with pytest.raises(InputError) as err:
        steady_state(model, y=[1.0, 2.0])
    assert err.value.key == "y"


def test_more_inputs_than_outputs_gives_the_minimum_norm_target() -> None:
    """Three inputs, one output: the solution set is an affine subspace and the target is
    its point of least norm, i.e. orthogonal to the null space of [A B; C 0]."""
    A = np.array([[-1.0, 0.2], [0.1, -2.0]])
    B = np.array([[1.0, 0.5, 0.0], [0.0, 1.0, 1.0]])
    C = np.array([[1.0, 1.0]])
    ss = steady_state(LinearModel(A, B, C=C), y=[3.0])
    z = np.concatenate([ss.x, ss.u])
    M = np.block([[A, B], [C, np.zeros((1, 3))]])
    assert np.linalg.norm(M @ z - [0.0, 0.0, 3.0]) < 1e-10
    N = null_space(M)
    assert N.shape[1] == 2 and np.linalg.norm(N.T @ z) < 1e-10
    # the minimum-norm target needs u_s[1] = 0.94; inside u_1 <= 0.7 another target exists
    assert ss.u[0] > 0.9
    bounded = steady_state(LinearModel(A, B, C=C), y=[3.0],
                           constraints=Constraints(2, 3, u_max=[0.7, 10.0, 10.0]))
    zb = np.concatenate([bounded.x, bounded.u])
    assert np.linalg.norm(M @ zb - [0.0, 0.0, 3.0]) < 1e-10 and bounded.u[0] < 0.7


def test_unreachable_reference_is_refused() -> None:
    """x1 = x2 = u at rest (rank-deficient target equations), so y = x1 - x2 can only be 0."""
    model = LinearModel(-np.eye(2), [[1.0], [1.0]], C=[[1.0, -1.0]])
    assert np.allclose(steady_state(model, y=[0.0]).x, 0.0)
    with pytest.raises(InputError, match="no exact solution") as err:
        steady_state(model, y=[1.0])
    assert err.value.key == "y"


def test_inadmissible_targets_name_the_constraint() -> None:
    """The two-tank target for y = 1.3 needs u_s = 0.40625 and x_s = (1.3, 1.3)... outside
    U, outside X, on a bound, or outside a polytope, it is refused naming the constraint."""
    model = tanks()
    ss = steady_state(model, y=[1.3], constraints=Constraints(2, 1, u_min=0, u_max=1))
    assert np.allclose(ss.u, [0.40625])
    with pytest.raises(InputError, match=r"u_s\[1\] = 0\.40625 > u_max\[1\] = 0\.3") as err:
        steady_state(model, y=[1.3], constraints=Constraints(2, 1, u_max=0.3))
    assert err.value.key == "y"
    with pytest.raises(InputError, match=r"x_s\[1\] = 0\.8125 > x_max\[1\] = 0\.5"):
        steady_state(model, y=[1.3], constraints=Constraints(2, 1, x_max=[0.5, 2.0]))
    with pytest.raises(InputError, match=r"u_s\[1\] = 0\.40625 < u_min\[1\] = 0\.5"):
        steady_state(model, y=[1.3], constraints=Constraints(2, 1, u_min=0.5, u_max=1.0))
    with pytest.raises(InputError, match="strictly inside"):
        steady_state(model, y=[1.3], constraints=Constraints(2, 1, u_max=0.40625))
    with pytest.raises(InputError, match=r"X\.h\[1\]"):
        steady_state(model, y=[1.3], constraints=Constraints(2, 1, X=([[1.0, 1.0]], [2.0])))
    with pytest.raises(InputError, match=r"u_max\[1\]") as err:   # a pinned u is at fault
        steady_state(model, x=[2.0, 3.2], u=[1.0], constraints=Constraints(2, 1, u_max=0.9))
    assert err.value.key == "u"
    with pytest.raises(InputError) as err:
        steady_state(model, y=[1.3], constraints=Constraints(3, 1))
    assert err.value.key == "constraints"


# ---------------------------------------------------------------- nonlinear targets


@pytest.mark.parametrize("kind", ["nonlinear", "affine"])
def test_pendulum_held_at_30_degrees(kind: str) -> None:
    """The torque that holds the pendulum at 30 degrees is m g l sin(30 deg)."""
    model = pendulum(kind)
    theta = np.deg2rad(30.0)
    exact = MASS * G * L * np.sin(theta)
    ss = steady_state(model, y=[theta])
    assert abs(ss.u[0] - exact) < 1e-8
    assert np.allclose(ss.x, [theta, 0.0], rtol=0, atol=1e-10)
    assert np.linalg.norm(f_pendulum(ss.x, ss.u)) < 1e-10
    by_state = steady_state(model, x=[theta, 0.0])
    assert abs(by_state.u[0] - exact) < 1e-8
    inside = steady_state(model, y=[theta], constraints=Constraints(2, 1, u_min=-3, u_max=3))
    assert abs(inside.u[0] - exact) < 1e-8
    with pytest.raises(InputError, match=r"u_s\[1\] = 1\.962 > u_max\[1\] = 1") as err:
        steady_state(model, y=[theta], constraints=Constraints(2, 1, u_max=1.0))
    assert err.value.key == "y"
    with pytest.raises(InputError, match="no steady state") as err:
        steady_state(model, x=[theta, 0.1])       # moving: no input holds it
    assert err.value.key == "x"


# ---------------------------------------------------------------- error coordinates


@pytest.mark.parametrize("kind", ["nonlinear", "affine"])
def test_nonlinear_model_about_a_steady_state(kind: str) -> None:
    """f_e(e, v) = f(x_s + e, u_s + v), f_e(0, 0) = 0, names and C kept; an input-affine
    plant stays input-affine with g_e(e) = g(x_s + e); the linearisation is the Jacobian at
    (x_s, u_s); a point that is not an equilibrium is refused (key "x_s")."""
    model = pendulum(kind)
    ss = steady_state(model, y=[np.deg2rad(30.0)])
    shifted = model.about(ss.x, ss.u)
    assert isinstance(shifted, type(model)) and shifted.is_input_affine == model.is_input_affine
    assert (shifted.n, shifted.m, shifted.p) == (2, 1, 1)
    assert shifted.state_names == ["angle", "rate"] and shifted.input_names == ["torque"]
    assert shifted.name == "pendulum about (x_s, u_s)" and np.array_equal(shifted.C, model.C)
    assert np.allclose(shifted.operating_point[0], ss.x) and model.operating_point is None
    assert np.linalg.norm(shifted.rhs([0.0, 0.0], [0.0])) < 1e-12
    rng = np.random.default_rng(3)
    for _ in range(20):
        e, v = rng.uniform(-1, 1, 2), rng.uniform(-2, 2, 1)
        assert np.allclose(shifted.rhs(e, v), f_pendulum(ss.x + e, ss.u + v), rtol=0,
                           atol=1e-12)
        fe = np.asarray(shifted.casadi_function(e, v)).ravel()
        assert np.allclose(fe, f_pendulum(ss.x + e, ss.u + v), rtol=0, atol=1e-12)
    A_e, B_e = shifted.linearization()
    assert np.allclose(A_e, [[0.0, 1.0], [-(G / L) * np.cos(ss.x[0]), -FRICTION]])
    assert np.allclose(B_e, [[0.0], [1 / (MASS * L**2)]])
    if kind == "affine":
        e = np.array([0.3, -0.2])
        assert np.allclose(shifted.input_matrix(e), [[0.0], [1 / (MASS * L**2)]])
        drift = np.asarray(shifted.drift_function(e)).ravel()
        assert np.allclose(drift, f_pendulum(ss.x + e, ss.u))
    with pytest.raises(InputError, match="not an equilibrium") as err:
        model.about([0.5, 0.0], [0.0])
    assert err.value.key == "x_s"
    with pytest.raises(InputError) as err:
        model.about([0.5, 0.0, 0.0], [0.0])
    assert err.value.key == "x_s"


def test_linear_model_about_a_steady_state() -> None:
    """The same A, B, C about an equilibrium; a non-equilibrium is refused (key "x_s")."""
    model = tanks()
    ss = steady_state(model, y=[1.3])
    shifted = model.about(ss.x, ss.u)
    assert isinstance(shifted, LinearModel)
    assert all(np.array_equal(a, b) for a, b in zip((shifted.A, shifted.B, shifted.C),
                                                    (model.A, model.B, model.C), strict=True))
    assert np.allclose(shifted.operating_point[1], ss.u)
    twice = shifted.about([0.0, 0.0], [0.0])
    assert np.allclose(twice.operating_point[0], ss.x)
    with pytest.raises(InputError, match="not an equilibrium") as err:
        model.about([1.0, 1.0], [0.0])
    assert err.value.key == "x_s"
    with pytest.raises(InputError) as err:
        model.about([1.0, 1.0], [0.0, 1.0])
    assert err.value.key == "u_s"


# ---------------------------------------------------------------- constraints


def _inside(c: Constraints, x: np.ndarray, u: np.ndarray) -> bool:
    return c.violation(x, u) == 0.0


def test_shifted_constraints_contain_the_shifted_points() -> None:
    """z is in (X, U) exactly when z - z_s is in the shifted sets, for boxes and polytopes;
    du_max, soft rows and the weight are kept."""
    H = np.array([[1.0, 2.0], [-1.0, 0.5], [0.3, -1.0]])
    c = Constraints(2, 2, x_min=[-1.0, -np.inf], x_max=[2.0, 1.5], u_min=-1.0, u_max=[1.0, 3.0],
                    X=(H, [2.0, 1.0, 1.2]), U=([[1.0, 1.0]], [2.5]), du_max=[0.5, 2.0],
                    soft=["x_max", "X"], soft_weight=50.0)
    x_s, u_s = np.array([0.4, -0.3]), np.array([0.2, 0.5])
    s = c.shifted(x_s, u_s)
    assert np.array_equal(s.x_max, c.x_max - x_s) and s.x_min[1] == -np.inf
    assert np.allclose(s.X[1], c.X[1] - H @ x_s) and np.array_equal(s.X[0], H)
    assert np.array_equal(s.du_bounds, c.du_bounds) and s.du_max == c.du_max
    assert s.soft_rows == ("x_max", "X") and s.soft_weight == 50.0
    rng = np.random.default_rng(11)
    both = [0, 0]
    for _ in range(2000):
        x, u = rng.uniform([-1.5, -2.0], [2.5, 2.0]), rng.uniform([-1.5, -1.5], [1.5, 3.5])
        inside = _inside(c, x, u)
        assert inside == _inside(s, x - x_s, u - u_s)
        both[inside] += 1
    assert min(both) > 100          # the sample has points inside and outside
    scalar = Constraints(2, 1, u_min=-1, u_max=1, du_max=0.7).shifted([0, 0], [0.5])
    assert scalar.du_max == 0.7 and scalar.du_bounds is None
    assert np.allclose((scalar.u_min, scalar.u_max), ([-1.5], [0.5]))


def test_violation_is_the_run_metric_on_boxes() -> None:
    """On box bounds, violation(x, u) over a trajectory is the max_constraint_violation
    metric; polytopic rows count H z - h; 0 inside."""
    c = Constraints(2, 1, x_min=[-1.0, -2.0], x_max=[1.0, 2.0], u_min=-0.5, u_max=0.5)
    rng = np.random.default_rng(5)
    x, u = rng.uniform(-1.5, 1.5, (50, 2)), rng.uniform(-0.7, 0.7, (50, 1))
    assert c.violation(x, u) == pytest.approx(constraint_violation(x, u, c.bounds()), abs=0)
    assert c.violation(x) == pytest.approx(constraint_violation(x, np.zeros((0, 1)),
                                                                c.bounds()), abs=0)
    assert c.violation([0.0, 0.0], [0.0]) == 0.0
    assert c.violation([1.25, 0.0]) == pytest.approx(0.25)
    poly = Constraints(2, 1, X=([[1.0, 1.0]], [1.0]))
    assert poly.violation([1.0, 0.5]) == pytest.approx(0.5)
    with pytest.raises(InputError) as err:
        c.violation([0.0, 0.0, 0.0])
    assert err.value.key == "x"


def test_soft_state_rows() -> None:
    """soft=True marks the state constraints given; input rows stay hard; names are checked;
    as_dict gains the soft keys only when soft is used."""
    base = dict(x_min=[-1.0, -1.0], x_max=[1.0, 1.0], u_min=-1.0, u_max=1.0)
    hard = Constraints(2, 1, **base)
    assert hard.soft_rows == () and hard.soft_weight == 1e4
    assert set(hard.as_dict()) == {"u_min", "u_max", "x_min", "x_max", "du_max"}
    soft = Constraints(2, 1, soft=True, **base)
    assert soft.soft_rows == ("x_min", "x_max")
    assert soft.as_dict()["soft"] == ["x_min", "x_max"] and soft.as_dict()["soft_weight"] == 1e4
    with_poly = Constraints(2, 1, X=([[1.0, 1.0]], [1.5]), soft=True, soft_weight=10, **base)
    assert with_poly.soft_rows == ("x_min", "x_max", "X") and with_poly.soft_weight == 10.0
    assert Constraints(2, 1, soft="x_max", **base).soft_rows == ("x_max",)
    assert Constraints(2, 1, u_max=1.0, soft=True).soft_rows == ()
    for bad, fragment in (("u_max", "always hard"), (["x_max", "U"], "always hard"),
                          (["y_max"], "unknown"), (["X"], "no X"), (3, "expected")):
        with pytest.raises(InputError, match=fragment) as err:
            Constraints(2, 1, soft=bad, **base)
        assert err.value.key == "soft"
        assert "'x_min', 'x_max', 'X'" in err.value.message or fragment == "no X"
    with pytest.raises(InputError) as err:
        Constraints(2, 1, soft=True, soft_weight=0.0, **base)
    assert err.value.key == "soft_weight"
