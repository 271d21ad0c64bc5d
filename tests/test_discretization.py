"""Exact ZOH discretisation and the sampled-data cost Gamma(tau) of Section 3.1.

Every reference value is computed independently of apmpc: scipy.signal.cont2discrete for
(A_tau, B_tau), adaptive quadrature (scipy.integrate.quad_vec) of the integrand of Section 3.1
for Gamma(tau), and a high-order ODE integration (DOP853) of the plant with the running cost as
an extra state for F(x, u, tau).
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import solve_ivp
from scipy.linalg import expm
from scipy.signal import cont2discrete

from apmpc.models import cart_pendulum, spring_mass_damper
from apmpc.numerics.discretization import SampledData, cost_matrix, van_loan, zoh, zoh_with_cost

TAUS = [0.05, 0.1, 0.2, 1.0, 3.0]


def _random_plant():
    rng = np.random.default_rng(20240611)
    A = rng.normal(size=(3, 3))            # generic, has unstable eigenvalues for this seed
    B = rng.normal(size=(3, 2))
    L = rng.normal(size=(3, 3))
    Q = L @ L.T + 0.1 * np.eye(3)
    R = np.array([[0.5, 0.1], [0.1, 0.3]])
    return A, B, Q, R


def _plants():
    smd = spring_mass_damper()
    cp = cart_pendulum(l=2.0)
    A, B, Q, R = _random_plant()
    return {
        "spring-mass-damper (3.19)": (smd.A, smd.B, np.eye(2), np.array([[0.1]])),
        "cart-pendulum (3.21), l=2": (cp.A, cp.B, np.eye(4), np.array([[0.1]])),
        "random 3x2": (A, B, Q, R),
    }


PLANTS = _plants()


def _rel(a, b):
    return np.linalg.norm(a - b) / max(np.linalg.norm(b), 1e-300)


@pytest.mark.parametrize("tau", TAUS)
@pytest.mark.parametrize("name", list(PLANTS))
def test_zoh_matches_scipy_cont2discrete(name, tau):
    """A_tau = e^{A tau}, B_tau = int_0^tau e^{As} ds B (3.5)-(3.6) agree with scipy's ZOH."""
    A, B, _, _ = PLANTS[name]
    n, m = B.shape
    Ad_ref, Bd_ref, *_ = cont2discrete((A, B, np.eye(n), np.zeros((n, m))), tau, method="zoh")
    Ad, Bd = zoh(A, B, tau)
    assert Ad.shape == (n, n) and Bd.shape == (n, m)
    assert _rel(Ad, Ad_ref) < 1e-12
    assert _rel(Bd, Bd_ref) < 1e-12


@pytest.mark.parametrize("tau", TAUS)
@pytest.mark.parametrize("name", list(PLANTS))
def test_cost_matrix_matches_quadrature(name, tau, reference_sampled):
    """Gamma(tau) equals the integral of Section 3.1 computed by adaptive quadrature."""
    A, B, Q, R = PLANTS[name]
    _, _, G_ref = reference_sampled(A, B, Q, R, tau)
    G = cost_matrix(A, B, Q, R, tau)
    n, m = B.shape
    assert G.shape == (n + m, n + m)
    assert np.allclose(G, G.T, rtol=0, atol=1e-14 * np.abs(G).max())
    assert _rel(G, G_ref) < 1e-9
    # the R block is tau R plus int B_s'QB_s, so it dominates tau R
    assert np.linalg.eigvalsh(G[n:, n:] - tau * R)[0] >= -1e-12 * np.abs(G).max()
    # Gamma is an integral of positive semi-definite matrices
    assert np.linalg.eigvalsh(G)[0] >= -1e-10 * np.abs(G).max()


@pytest.mark.parametrize("tau", [0.1, 0.7, 2.0])
@pytest.mark.parametrize("name", list(PLANTS))
def test_stage_cost_equals_integral_along_exact_trajectory(name, tau):
    """F(x, u, tau) = [x;u]'Gamma[x;u] is int_0^tau x(s)'Qx(s) + u'Ru ds along x' = Ax + Bu."""
    A, B, Q, R = PLANTS[name]
    n, m = B.shape
    rng = np.random.default_rng(7)
    sd = SampledData(A, B, Q, R)
    for _ in range(3):
        x0 = rng.normal(size=n)
        u = rng.normal(size=m)

        def rhs(_s, z, u=u):
            x = z[:n]
            return np.concatenate([A @ x + B @ u, [x @ Q @ x + u @ R @ u]])

        sol = solve_ivp(rhs, (0.0, tau), np.concatenate([x0, [0.0]]), method="DOP853",
                        rtol=1e-13, atol=1e-14)
        assert sol.success
        F_ref = sol.y[n, -1]
        z = np.concatenate([x0, u])
        assert abs(z @ cost_matrix(A, B, Q, R, tau) @ z - F_ref) <= 1e-9 * F_ref
        assert abs(sd.stage_cost(x0, u, tau) - F_ref) <= 1e-9 * F_ref
        # and the discretised state is the end point of the same trajectory
        Ad, Bd = zoh(A, B, tau)
        assert np.allclose(Ad @ x0 + Bd @ u, sol.y[:n, -1], rtol=1e-9, atol=1e-11)


@pytest.mark.parametrize("tau", [0.1, 1.3])
def test_van_loan_gramian_identities(tau):
    """van_loan returns e^{F tau} and G = int e^{F's} W e^{Fs} ds: G is symmetric and solves
    F'G + GF = e^{F'tau} W e^{F tau} - W (integral of the derivative of the integrand)."""
    rng = np.random.default_rng(3)
    F = rng.normal(size=(4, 4))
    L = rng.normal(size=(4, 4))
    W = L @ L.T
    Phi, G = van_loan(F, W, tau)
    assert _rel(Phi, expm(F * tau)) < 1e-12
    assert np.array_equal(G, G.T)
    lhs = F.T @ G + G @ F
    rhs = Phi.T @ W @ Phi - W
    assert _rel(lhs, rhs) < 1e-10
    # at tau = 0 the exponential is I and the Gramian vanishes
    Phi0, G0 = van_loan(F, W, 0.0)
    assert np.array_equal(Phi0, np.eye(4))
    assert np.abs(G0).max() == 0.0


@pytest.mark.parametrize("name", list(PLANTS))
def test_zoh_with_cost_is_consistent_with_zoh_and_cost_matrix(name):
    """The single Van Loan exponential of zoh_with_cost gives the same (A_tau, B_tau) as zoh and
    the same Gamma(tau) as cost_matrix; SampledData caches exactly these."""
    A, B, Q, R = PLANTS[name]
    sd = SampledData(A, B, Q, R)
    for tau in (0.1, 0.5):
        Ad, Bd, G = zoh_with_cost(A, B, Q, R, tau)
        Ad2, Bd2 = zoh(A, B, tau)
        assert _rel(Ad, Ad2) < 1e-12 and _rel(Bd, Bd2) < 1e-12
        assert _rel(G, cost_matrix(A, B, Q, R, tau)) == 0.0
        Ad3, Bd3, G3 = sd(tau)
        assert _rel(Ad3, Ad) == 0.0 and _rel(Bd3, Bd) == 0.0 and _rel(G3, G) == 0.0
        assert sd(tau) is sd(tau)


@pytest.mark.parametrize("t1, t2", [(0.1, 0.1), (0.2, 0.7), (1.0, 2.0)])
@pytest.mark.parametrize("name", list(PLANTS))
def test_stage_cost_is_additive_over_split_holds(name, t1, t2):
    """Holding u for t1 + t2 costs F(x, u, t1) + F(x(t1), u, t2), x(t1) = A_t1 x + B_t1 u."""
    A, B, Q, R = PLANTS[name]
    n, m = B.shape
    rng = np.random.default_rng(11)
    sd = SampledData(A, B, Q, R)
    for _ in range(5):
        x = rng.normal(size=n)
        u = rng.normal(size=m)
        A1, B1 = zoh(A, B, t1)
        x1 = A1 @ x + B1 @ u
        whole = sd.stage_cost(x, u, t1 + t2)
        parts = sd.stage_cost(x, u, t1) + sd.stage_cost(x1, u, t2)
        assert abs(whole - parts) <= 1e-10 * whole


@pytest.mark.parametrize("name", list(PLANTS))
def test_zoh_semigroup_property(name):
    """A_{t1+t2} = A_t2 A_t1 and B_{t1+t2} = A_t2 B_t1 + B_t2 (holding u over two intervals)."""
    A, B, _, _ = PLANTS[name]
    t1, t2 = 0.3, 0.9
    A1, B1 = zoh(A, B, t1)
    A2, B2 = zoh(A, B, t2)
    A12, B12 = zoh(A, B, t1 + t2)
    assert _rel(A12, A2 @ A1) < 1e-11
    assert _rel(B12, A2 @ B1 + B2) < 1e-11
