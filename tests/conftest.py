"""Shared fixtures: the thesis's example plants and independent reference discretisations."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import quad_vec
from scipy.linalg import expm
from scipy.signal import cont2discrete

from apmpc.models import cart_pendulum, spring_mass_damper
from apmpc.models.constraints import Constraints


def _reference_sampled(A, B, Q, R, tau):
    """(A_tau, B_tau, Gamma(tau)) computed without apmpc: scipy's ZOH and adaptive quadrature
    of the integrand of Section 3.1, [A_s B_s]' Q [A_s B_s] + blkdiag(0, R)."""
    A, B, Q, R = (np.atleast_2d(np.asarray(a, float)) for a in (A, B, Q, R))
    n, m = B.shape
    Ad, Bd, *_ = cont2discrete((A, B, np.eye(n), np.zeros((n, m))), tau, method="zoh")
    M = np.zeros((n + m, n + m))
    M[:n, :n], M[:n, n:] = A, B
    Rblk = np.zeros((n + m, n + m))
    Rblk[n:, n:] = R

    def integrand(s):
        E = expm(M * s)[:n, :]          # [A_s, B_s]
        return E.T @ Q @ E + Rblk

    G, _ = quad_vec(integrand, 0.0, tau, epsabs=0.0, epsrel=1e-13)
    return Ad, Bd, 0.5 * (G + G.T)


@pytest.fixture(scope="session")
def reference_sampled():
    """(A, B, Q, R, tau) -> (A_tau, B_tau, Gamma(tau)) by scipy.signal and quad_vec."""
    return _reference_sampled


@pytest.fixture(scope="session")
def smd():
    """Spring-mass-damper (3.19) of Examples 3.1 / 3.3 (m = 1, k = 1, c = 0.2)."""
    return spring_mass_damper()


@pytest.fixture(scope="session")
def cart():
    """Cart-pendulum (3.21) of Example 3.2 (m = 1, M = 5, l = 2, g = 9.8)."""
    return cart_pendulum(l=2.0)


@pytest.fixture(scope="session")
def cart_constraints():
    """|u| <= 10 of Example 3.2."""
    return Constraints(4, 1, u_min=-10.0, u_max=10.0)
