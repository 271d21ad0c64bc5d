"""Continuous-time terminal ingredients (Assumption 2.2 / 4.2, Lemma 5.1) on a nonlinear plant:
the certified region really satisfies its inequalities, and (5.7)'s w_hat_max keeps Phi
invariant under kappa."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from apmpc import (
    ConstantDisturbance,
    Constraints,
    InputError,
    LinearModel,
    NonlinearModel,
    cart_pendulum,
    continuous_terminal,
    w_hat_max,
)
from apmpc.loop.propagation import NonlinearPropagator, Recorder
from apmpc.loop.protocol import Feedback
from apmpc.models import worst_case_direction

Q, R = np.eye(2), np.array([[0.1]])


def pendulum() -> NonlinearModel:
    # upright pendulum, x = (angle, rate); a cubic spring term makes the remainder matter
    return NonlinearModel(lambda x, u: ca.vertcat(
        x[1], 9.8 * ca.sin(x[0]) - 0.1 * x[1] - 2.0 * x[0] ** 3 + u[0]), 2, 1, name="pendulum")


def points_in(P: np.ndarray, level: float, count: int, rng: np.random.Generator) -> np.ndarray:
    z = rng.standard_normal((count, P.shape[0]))
    z /= np.sqrt(np.einsum("ij,jk,ik->i", z, P, z))[:, None]
    r = np.sqrt(level) * np.concatenate([rng.uniform(size=count // 2) ** 0.5,
                                          np.ones(count - count // 2)])
    return z * r[:, None]


@pytest.mark.parametrize("decrease", [0.5, 1.0])
def test_certified_region_satisfies_the_decrease(decrease: float) -> None:
    """On thousands of points of Phi (interior and boundary): dV/dt <= -decrease x'(Q+K'RK)x
    for the nonlinear plant, and K x stays in U."""
    plant = pendulum()
    term = continuous_terminal(plant, Q, R, Constraints(2, 1, u_min=-20, u_max=20),
                               decrease=decrease)
    assert term.level > 0
    assert "interval arithmetic" in str(term.certificate["decrease_check"])
    X = points_in(term.P, term.level, 6000, np.random.default_rng(1))
    Qs = Q + term.K.T @ R @ term.K
    F = np.array([plant.rhs(x, term.K @ x) for x in X])
    dV = 2 * np.einsum("ij,jk,ik->i", X, term.P, F)
    assert np.all(dV <= -decrease * np.einsum("ij,jk,ik->i", X, Qs, X) + 1e-12)
    assert np.abs(X @ term.K.T).max() <= 20 + 1e-9


def test_lti_region_is_the_input_limited_ellipsoid() -> None:
    """For an LTI plant the region is limited by the input bound only: max |Kx| on Phi = u_max."""
    plant = cart_pendulum(l=2.0)
    term = continuous_terminal(plant, np.eye(4), R, Constraints(4, 1, u_min=-10, u_max=10))
    peak = np.sqrt(term.level * float((term.K @ np.linalg.solve(term.P, term.K.T))[0, 0]))
    assert peak == pytest.approx(10.0, rel=1e-9)
    assert term.convention == "x'Px <= epsilon^2"
    assert term.epsilon == pytest.approx(np.sqrt(term.level))


def test_epsilon_given_too_large_is_refused() -> None:
    """A given region in which K x leaves U is bad input."""
    with pytest.raises(InputError, match="too large"):
        continuous_terminal(cart_pendulum(), np.eye(4), R, Constraints(4, 1, u_min=-1, u_max=1),
                            level=1e6)


def test_w_hat_max_keeps_phi_invariant() -> None:
    """Lemma 5.1: with ||w||_P <= w_hat_max (5.7, proof's lambda_min), Phi is positively
    invariant under kappa; from the boundary, the worst constant w does not push x out."""
    plant = pendulum()
    term = continuous_terminal(plant, Q, R, Constraints(2, 1, u_min=-20, u_max=20),
                               decrease=0.5)
    w_max = w_hat_max(term, Q, R)
    Qs = Q + term.K.T @ R @ term.K
    lam, V = np.linalg.eigh(term.P)
    Pmh = (V / np.sqrt(lam)) @ V.T
    assert w_max == pytest.approx(term.epsilon * np.linalg.eigvalsh(Pmh @ Qs @ Pmh)[0] / 4)
    Af, Bf = plant.linearization()
    direction = worst_case_direction(Af + Bf @ term.K, "P", term.P)
    w = ConstantDisturbance(2, w_max, direction, "P", P=term.P).value(0.0)
    prop = NonlinearPropagator(plant, Q, R, output_step=0.05)
    for x_start in points_in(term.P, term.level, 40, np.random.default_rng(3))[20:]:
        rec = Recorder(2, 1)
        prop.advance(0.0, x_start, 5.0, Feedback(term.K), w, rec)
        assert np.all(term.value(rec.x) <= term.level * (1 + 1e-7))


def test_non_stabilisable_linearisation_is_named() -> None:
    """The unicycle-like plant whose linearisation cannot be stabilised needs given
    ingredients."""
    plant = NonlinearModel(lambda x, u: ca.vertcat(u[0] * ca.cos(x[1]), u[1], x[0] * x[1]),
                           3, 2)
    with pytest.raises(InputError, match="linearisation"):
        continuous_terminal(plant, np.eye(3), np.eye(2), None)
    assert isinstance(cart_pendulum(), LinearModel)
