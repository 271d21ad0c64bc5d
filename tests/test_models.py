"""Models and disturbances: python-control interop, the thesis plants, seeded reproducible
disturbances inside their norm balls, and exact LTI propagation with a disturbance."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from apmpc import (
    ConstantDisturbance,
    Constraints,
    InputAffineModel,
    InputError,
    LinearModel,
    NonlinearModel,
    SinusoidDisturbance,
    UniformDisturbance,
    cart_pendulum,
    simulate,
    spring_mass_damper,
    unicycle,
)
from apmpc.loop.propagation import LinearPropagator, NonlinearPropagator, Recorder
from apmpc.loop.protocol import Hold, Ramp
from apmpc.models import weighted_norm, worst_case_direction


def test_statespace_is_accepted_without_depending_on_python_control() -> None:
    """A continuous python-control StateSpace becomes a LinearModel; a discrete one is refused."""
    control = pytest.importorskip("control")
    sys = control.ss([[0, 1], [-2, -0.5]], [[0], [1]], [[1, 0]], [[0]])
    model = LinearModel(sys)
    assert np.allclose(model.A, sys.A) and np.allclose(model.B, sys.B)
    with pytest.raises(InputError, match="discrete-time"):
        LinearModel(control.ss(sys.A, sys.B, sys.C, sys.D, 0.1))


def test_thesis_plants() -> None:
    """(3.19), (3.21) and (4.45) with their parameters.  The unstable eigenvalue of (3.21) is
    sqrt(g/l) = 2.214 for l = 2 (the thesis quotes 1.40 = sqrt(mg/M), which is not an
    eigenvalue of (3.21); see docs/reproduction.md); the unicycle's linearisation has no
    drift and only two input directions."""
    smd = spring_mass_damper(m=2.0, k=3.0, c=0.5)
    assert np.allclose(smd.A, [[0, 1], [-1.5, -0.25]]) and np.allclose(smd.B, [[0], [0.5]])
    cp = cart_pendulum(m=1, M=5, l=2, g=9.8)
    assert max(np.linalg.eigvals(cp.A).real) == pytest.approx(np.sqrt(4.9), abs=1e-12)
    uni = unicycle()
    A, B = uni.linearization()
    assert np.allclose(A, 0) and np.linalg.matrix_rank(B) == 2
    x = np.array([0.3, -0.2, 0.7])
    assert np.allclose(uni.rhs(x, [1.0, 0.5]), [np.cos(0.7), np.sin(0.7), 0.5])
    assert np.allclose(uni.input_matrix(x), [[np.cos(0.7), 0], [np.sin(0.7), 0], [0, 1]])


def test_nonlinear_model_checks() -> None:
    """A plant whose origin is not an equilibrium is a model, but the schemes need f(0, 0) = 0
    (Assumption 2.1): require_equilibrium refuses it; wrong output sizes are refused."""
    offset = NonlinearModel(lambda x, u: ca.vertcat(x[1] + 1, u[0]), 2, 1)
    with pytest.raises(InputError, match="equilibrium") as err:
        offset.require_equilibrium()
    assert err.value.key == "model" and "about" in err.value.message
    with pytest.raises(InputError, match="returned 1 value but state_dim = 2"):
        NonlinearModel(lambda x, u: x[0], 2, 1)
    m = InputAffineModel(lambda x: ca.vertcat(x[1], ca.sin(x[0])),
                         lambda x: ca.vertcat(0, 1 + x[0] ** 2), 2, 1)
    assert np.allclose(m.rhs([0.5, 0.1], [2.0]), [0.1, np.sin(0.5) + 2 * 1.25])


@pytest.mark.parametrize("norm", ["2", "inf", "P"])
def test_uniform_disturbance_in_ball_and_reproducible(norm: str) -> None:
    """Samples stay in the ball, fill it, and depend only on (seed, cell), not on the order of
    evaluation."""
    P = np.array([[4.0, 1.0], [1.0, 2.0]])
    d = UniformDisturbance(2, 0.3, norm, P=P if norm == "P" else None, seed=5, step=0.01)
    cells = np.array([d.cell(j) for j in range(3000)])
    sizes = np.array([weighted_norm(w, norm, P) for w in cells])
    assert sizes.max() <= 0.3 + 1e-12 and sizes.max() > 0.29
    d2 = UniformDisturbance(2, 0.3, norm, P=P if norm == "P" else None, seed=5, step=0.01)
    assert np.allclose(d2.cell(2999), cells[2999]) and np.allclose(d2.cell(7), cells[7])
    assert np.allclose(d.value(0.0745), cells[7])
    assert not np.allclose(UniformDisturbance(2, 0.3, norm, P=P, seed=6).cell(7), cells[7])


def test_constant_and_sinusoid() -> None:
    """The constant worst case has the bound's size and maximises the static deviation; the
    sinusoid is sampled at the grid points and held."""
    A_cl = np.array([[0, 1], [-1, -0.2]]) + np.array([[0], [1]]) @ np.array([[-1.0, -1.5]])
    d = worst_case_direction(A_cl, "2")
    c = ConstantDisturbance(2, 0.5, d, "2")
    assert np.linalg.norm(c.value(3.3)) == pytest.approx(0.5)
    G = np.linalg.inv(A_cl)
    rng = np.random.default_rng(0)
    others = rng.standard_normal((500, 2))
    others /= np.linalg.norm(others, axis=1, keepdims=True)
    assert np.linalg.norm(G @ d) >= np.max(np.linalg.norm(others @ G.T, axis=1)) - 1e-12
    s = SinusoidDisturbance(2, 0.2, [1.0, 0.0], frequency=1.0, step=0.05)
    assert np.allclose(s.value(0.26), 0.2 * np.sin(2 * np.pi * 0.25) * np.array([1, 0]))
    assert list(s.breakpoints(0.0, 0.16)) == pytest.approx([0.05, 0.1, 0.15])


def test_lti_propagation_is_exact_with_ramp_and_disturbance() -> None:
    """The matrix-exponential propagation of x' = Ax + Bu + w with a ramp input and the running
    cost agree with a tight ODE integration."""
    model = cart_pendulum(l=2.0)
    Q, R = np.eye(4), np.array([[0.1]])
    prop = LinearPropagator(model, Q, R, output_step=0.05)
    rec = Recorder(4, 1)
    x0 = np.array([0.2, -0.1, 0.05, 0.0])
    w = np.array([0.01, -0.02, 0.0, 0.03])
    law = Ramp(0.3, np.array([1.0]), np.array([-2.0]))
    x1 = prop.advance(0.3, x0, 0.77, law, w, rec)

    def f(t: float, z: np.ndarray) -> np.ndarray:
        u = law.value(t, z[:4])
        return np.concatenate([model.A @ z[:4] + model.B @ u + w, [z[:4] @ Q @ z[:4] + u @ R @ u]])

    sol = solve_ivp(f, (0.3, 0.77), np.concatenate([x0, [0.0]]), rtol=1e-12, atol=1e-14)
    assert np.allclose(x1, sol.y[:4, -1], atol=1e-11)
    assert rec.cost == pytest.approx(sol.y[4, -1], rel=1e-9)
    assert np.allclose(rec.t, [0.3, 0.35, 0.4, 0.45, 0.5, 0.55, 0.6, 0.65, 0.7, 0.75])


def test_nonlinear_propagation_matches_ode() -> None:
    """CVODES propagation of the unicycle under a held input and a disturbance."""
    model = unicycle()
    prop = NonlinearPropagator(model, np.eye(3), np.eye(2), output_step=0.1)
    rec = Recorder(3, 2)
    w = np.array([0.01, 0.0, -0.02])
    x1 = prop.advance(0.0, np.array([1.0, 2.0, 0.3]), 1.3, Hold(np.array([1.0, 0.4])), w, rec)
    sol = solve_ivp(lambda t, x: model.rhs(x, [1.0, 0.4]) + w, (0, 1.3), [1.0, 2.0, 0.3],
                    rtol=1e-11, atol=1e-12)
    assert np.allclose(x1, sol.y[:, -1], atol=1e-7)


def test_disturbed_loop_is_reproducible() -> None:
    """The same seed gives the same run; another seed another one."""
    from apmpc import PeriodicLinearMPC
    plant = cart_pendulum(l=2.0)
    mpc = PeriodicLinearMPC(plant, np.eye(4), [[0.1]], horizon=5.0, delta=0.1,
                            constraints=Constraints(4, 1, u_min=-10, u_max=10))
    runs = [simulate(plant, mpc, [0.5, 0, 0, 0], 3.0,
                     disturbance=UniformDisturbance(4, 0.05, "2", seed=s)) for s in (1, 1, 2)]
    assert np.array_equal(runs[0].x, runs[1].x)
    assert not np.allclose(runs[0].x, runs[2].x)
