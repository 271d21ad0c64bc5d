"""Terminal ingredients of Assumption 3.1 (discrete_terminal) for Examples 3.1 and 3.2.

(3.10) is checked pointwise on thousands of points of Phi with (A_delta, B_delta) from
scipy.signal.cont2discrete and Gamma(delta) from quadrature (conftest.reference_sampled), not
with apmpc's own discretisation.
"""

from __future__ import annotations

import numpy as np
import pytest

from apmpc.errors import InputError
from apmpc.models import LinearModel
from apmpc.numerics.terminal import discrete_terminal

Q2, Q4, R = np.eye(2), np.eye(4), np.array([[0.1]])
# printed in the thesis
P_F_320 = np.array([[6.82, 1.23], [1.23, 2.43]])                       # Example 3.1, (3.20)
P_F_322 = np.array([[29.9, 38.3, 139, 89.6], [38.3, 85.0, 320, 207],
                    [139, 320, 1600, 959], [89.6, 207, 959, 592]])       # Example 3.2, (3.22)


def _points_of_phi(P, level, count, seed):
    """Random points of Phi = {x'Px <= level}: half uniform in the ellipsoid, half on its
    boundary."""
    rng = np.random.default_rng(seed)
    n = P.shape[0]
    L = np.linalg.cholesky(P)                 # P = L L'
    z = rng.normal(size=(count, n))
    z /= np.linalg.norm(z, axis=1, keepdims=True)
    r = np.ones(count)
    half = count // 2
    r[:half] = rng.uniform(size=half) ** (1.0 / n)
    y = z * (np.sqrt(level) * r)[:, None]     # y'y <= level
    x = np.linalg.solve(L.T, y.T).T           # x'Px = y'y
    return x


def _check_assumption_31(model, Q, terminal, delta, reference_sampled, u_max=None,
                         count=4000, seed=0):
    Ad, Bd, G = reference_sampled(model.A, model.B, Q, R, delta)
    P, K, level = terminal.P, terminal.K, terminal.level
    x = _points_of_phi(P, level, count, seed)
    assert np.all(terminal.contains(x))
    u = x @ K.T
    xp = x @ (Ad + Bd @ K).T
    Vx = np.einsum("ij,jk,ik->i", x, P, x)
    Vp = np.einsum("ij,jk,ik->i", xp, P, xp)
    z = np.hstack([x, u])
    F = np.einsum("ij,jk,ik->i", z, G, z)
    # (3.10): V(x+) - V(x) <= -F(x, Kx, delta)
    assert np.max((Vp - Vx + F) / Vx) <= 1e-9
    if u_max is not None:
        assert np.max(np.abs(u)) <= u_max * (1 + 1e-9)
    return x


@pytest.mark.parametrize("delta", [0.2, 0.1])
def test_example_31_needs_explicit_epsilon_without_input_bound(smd, delta):
    """Example 3.1 states no input bound: Phi would be unbounded, so epsilon must be given."""
    with pytest.raises(InputError, match="epsilon"):
        discrete_terminal(smd, Q2, R, delta)


@pytest.mark.parametrize("delta", [0.2, 0.1])
def test_example_31_default_terminal_satisfies_assumption_31(smd, delta, reference_sampled):
    """The sampled-data LQR P, K of Example 3.1 satisfy (3.10) on Phi (epsilon = 1 as printed)."""
    term = discrete_terminal(smd, Q2, R, delta, epsilon=1.0)
    assert term.level == term.epsilon == 1.0
    assert np.all(np.linalg.eigvalsh(term.P) > 0)
    assert term.K.shape == (1, 2)
    _check_assumption_31(smd, Q2, term, delta, reference_sampled)


def test_example_31_thesis_pf_is_accepted_and_satisfies_assumption_31(smd, reference_sampled):
    """The thesis's P_f (3.20) with delta = 0.2, epsilon = 1 is accepted, and with the returned K
    (3.10) holds on Phi."""
    term = discrete_terminal(smd, Q2, R, 0.2, P=P_F_320, epsilon=1.0)
    assert np.allclose(term.P, P_F_320)
    assert term.certificate["decrease_residual_max_eig"] < 0
    _check_assumption_31(smd, Q2, term, 0.2, reference_sampled)


def test_example_32_default_terminal_satisfies_assumption_31_and_input_bound(
        cart, cart_constraints, reference_sampled):
    """Example 3.2 (|u| <= 10, delta = 0.1): (3.10) and |Kx| <= 10 hold on thousands of points of
    Phi, interior and boundary."""
    term = discrete_terminal(cart, Q4, R, 0.1, cart_constraints)
    assert np.isfinite(term.level) and term.level > 0
    _check_assumption_31(cart, Q4, term, 0.1, reference_sampled, u_max=10.0, count=6000)


def test_example_32_epsilon_is_the_largest_admissible(cart, cart_constraints):
    """The default epsilon is the largest with |Kx| <= 10 on Phi: the worst point of the boundary
    has |Kx| = 10 and a point slightly outside along that direction violates the bound."""
    term = discrete_terminal(cart, Q4, R, 0.1, cart_constraints)
    P, K, level = term.P, term.K, term.level
    d = np.linalg.solve(P, K.ravel())                 # maximiser direction of Kx on x'Px = c
    x_star = d * np.sqrt(level / (K.ravel() @ d))
    assert x_star @ P @ x_star == pytest.approx(level, rel=1e-12)
    assert abs(K @ x_star)[0] == pytest.approx(10.0, rel=1e-9)
    # no point of Phi does better than x_star (sampled check of the closed form)
    x = _points_of_phi(P, level, 4000, seed=5)
    assert np.max(np.abs(x @ K.T)) <= abs(K @ x_star)[0] * (1 + 1e-12)
    outside = (1 + 1e-6) * x_star
    assert not term.contains(outside)
    assert abs(K @ outside)[0] > 10.0
    # a larger epsilon is refused, a smaller one accepted
    with pytest.raises(InputError, match="epsilon"):
        discrete_terminal(cart, Q4, R, 0.1, cart_constraints, epsilon=1.01 * level)
    small = discrete_terminal(cart, Q4, R, 0.1, cart_constraints, epsilon=0.01)
    assert small.level == 0.01
    assert np.allclose(small.P, P) and np.allclose(small.K, K)


def test_example_32_thesis_pf_violates_assumption_31(cart, cart_constraints, reference_sampled):
    """The printed P_f (3.22) does not satisfy (3.10) for any K (the residual with the best K has
    a positive eigenvalue, about 16.5): InputError naming Assumption 3.1."""
    Ad, Bd, G = reference_sampled(cart.A, cart.B, Q4, R, 0.1)
    n = 4
    Qd, Nd, Rd = G[:n, :n], G[:n, n:], G[n:, n:]
    P = P_F_322
    # completing the square: this K minimises x'(residual)x for every x at once
    K = -np.linalg.solve(Rd + Bd.T @ P @ Bd, Bd.T @ P @ Ad + Nd.T)
    Acl = Ad + Bd @ K
    res = Acl.T @ P @ Acl - P + Qd + Nd @ K + K.T @ Nd.T + K.T @ Rd @ K
    worst = np.linalg.eigvalsh(0.5 * (res + res.T))[-1]
    assert worst == pytest.approx(16.5, abs=0.1)
    with pytest.raises(InputError, match=r"Assumption 3\.1") as info:
        discrete_terminal(cart, Q4, R, 0.1, cart_constraints, P=P_F_322, epsilon=0.01)
    assert f"{worst:.3g}" in str(info.value)


def test_non_stabilisable_plant_names_the_mode():
    """A = diag(1, -1), B = e_2: the unstable mode e_1 cannot be reached; InputError names it."""
    model = LinearModel(np.diag([1.0, -1.0]), [[0.0], [1.0]])
    delta = 0.1
    with pytest.raises(InputError, match="not stabilisable") as info:
        discrete_terminal(model, Q2, R, delta, epsilon=1.0)
    msg = str(info.value)
    assert "[1., 0.]" in msg                    # the left eigenvector of the mode
    # the eigenvalue, continuous (1) or sampled (e^delta)
    assert f"{np.exp(delta):.4g}" in msg or "eigenvalue 1 " in msg


def test_given_p_that_fails_decrease_is_rejected_even_without_constraints(smd):
    """A P that is too small (0.01 I) cannot dominate the stage cost: (3.10) fails, InputError."""
    with pytest.raises(InputError, match=r"Assumption 3\.1"):
        discrete_terminal(smd, Q2, R, 0.2, P=0.01 * np.eye(2), epsilon=1.0)
