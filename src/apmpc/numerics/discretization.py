"""Exact zero-order-hold discretisation and sampled-data cost integrals (Section 3.1).

For a piecewise-constant input held for tau, eq. (3.5)-(3.6) use

    A_tau = e^{A tau},    B_tau = int_0^tau e^{A s} ds B,

and the stage cost of one hold (the integral in Section 3.1) is

    F(x, u, tau) = int_0^tau ( ||x(s)||_Q^2 + ||u||_R^2 ) ds = [x; u]' Gamma(tau) [x; u],

    Gamma(tau) = [[ int A_s' Q A_s,        int A_s' Q B_s          ],
                  [ int B_s' Q A_s,        int (B_s' Q B_s + R)    ]],

with A_s = e^{A s} and B_s = int_0^s e^{A r} dr B.  Both come from one matrix exponential each
(Van Loan, 1978): for an autonomous z' = F z and a weight W,

    expm([[-F', W], [0, F]] tau) = [[*, E12], [0, E22]],  E22 = e^{F tau},
    int_0^tau e^{F' s} W e^{F s} ds = E22' E12.

With z = [x; u] and F = [[A, B], [0, 0]] this gives A_tau, B_tau and Gamma(tau) at once.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike
from scipy.linalg import expm

from .._validation import Array


def van_loan(F: ArrayLike, W: ArrayLike, tau: float) -> tuple[Array, Array]:
    """e^{F tau} and the weighted Gramian int_0^tau e^{F' s} W e^{F s} ds.

    Parameters
    ----------
    F : array_like, shape (p, p)
        Generator of the autonomous linear system z' = F z.
    W : array_like, shape (p, p)
        Symmetric weight of the running cost z' W z.
    tau : float
        Length of the interval (>= 0).

    Returns
    -------
    Phi : ndarray, shape (p, p)
        e^{F tau}.
    G : ndarray, shape (p, p)
        int_0^tau e^{F' s} W e^{F s} ds (symmetrised).
    """
    F = np.asarray(F, float)
    W = np.asarray(W, float)
    p = F.shape[0]
    C = np.zeros((2 * p, 2 * p))
    C[:p, :p] = -F.T
    C[:p, p:] = W
    C[p:, p:] = F
    E = expm(C * tau)
    Phi = E[p:, p:]
    G = Phi.T @ E[:p, p:]
    return Phi, 0.5 * (G + G.T)


def zoh(A: ArrayLike, B: ArrayLike, tau: float) -> tuple[Array, Array]:
    """Exact zero-order-hold discretisation (A_tau, B_tau) for a hold of length tau, eq. (3.27).

    Examples
    --------
    >>> import numpy as np
    >>> Ad, Bd = zoh([[0.0, 1.0], [0.0, 0.0]], [[0.0], [1.0]], 0.5)
    >>> np.round(Bd.ravel(), 6).tolist()
    [0.125, 0.5]
    """
    A = np.asarray(A, float)
    B = np.asarray(B, float)
    n, m = B.shape
    M = np.zeros((n + m, n + m))
    M[:n, :n] = A
    M[:n, n:] = B
    E = expm(M * tau)
    return E[:n, :n], E[:n, n:]


def cost_matrix(A: ArrayLike, B: ArrayLike, Q: ArrayLike, R: ArrayLike, tau: float) -> Array:
    """Gamma(tau) of Section 3.1: F(x, u, tau) = [x; u]' Gamma(tau) [x; u]."""
    _, _, Gamma = zoh_with_cost(A, B, Q, R, tau)
    return Gamma


def zoh_with_cost(A: ArrayLike, B: ArrayLike, Q: ArrayLike, R: ArrayLike, tau: float
                  ) -> tuple[Array, Array, Array]:
    """(A_tau, B_tau, Gamma(tau)) from a single Van Loan exponential."""
    A = np.asarray(A, float)
    B = np.asarray(B, float)
    n, m = B.shape
    F = np.zeros((n + m, n + m))
    F[:n, :n] = A
    F[:n, n:] = B
    W = np.zeros((n + m, n + m))
    W[:n, :n] = np.asarray(Q, float)
    W[n:, n:] = np.asarray(R, float)
    Phi, Gamma = van_loan(F, W, tau)
    return Phi[:n, :n], Phi[:n, n:], Gamma


class SampledData:
    """Cache of (A_tau, B_tau, Gamma(tau)) for one plant and cost, keyed by the hold tau.

    Parameters
    ----------
    A, B : array_like
        Continuous plant.
    Q, R : array_like
        Stage-cost weights.
    """

    def __init__(self, A: ArrayLike, B: ArrayLike, Q: ArrayLike, R: ArrayLike):
        self.A = np.asarray(A, float)
        self.B = np.asarray(B, float)
        self.Q = np.asarray(Q, float)
        self.R = np.asarray(R, float)
        self._cache: dict[float, tuple[Array, Array, Array]] = {}

    def __call__(self, tau: float) -> tuple[Array, Array, Array]:
        """(A_tau, B_tau, Gamma(tau))."""
        key = round(float(tau), 12)
        if key not in self._cache:
            self._cache[key] = zoh_with_cost(self.A, self.B, self.Q, self.R, key)
        return self._cache[key]

    def stage_cost(self, x: ArrayLike, u: ArrayLike, tau: float) -> float:
        """F(x, u, tau) = [x; u]' Gamma(tau) [x; u]."""
        z = np.concatenate([np.asarray(x, float), np.asarray(u, float)])
        return float(z @ self(tau)[2] @ z)
