"""LQR, Riccati and Lyapunov helpers in the thesis's sign convention.

apmpc writes every linear feedback as ``u = K x`` with ``A + B K`` stable (Assumption 2.2,
3.1); python-control and MATLAB return ``K`` for ``u = -K x``.  Lyapunov equations are written
as in the thesis: ``A' P + P A = -Q`` (continuous) and ``A' P A - P = -Q`` (discrete).
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike
from scipy import linalg

from .._validation import Array
from ..errors import InputError


def _arr(a: ArrayLike) -> Array:
    return np.atleast_2d(np.asarray(a, float))


def uncontrollable_modes(A: ArrayLike, B: ArrayLike, *, continuous: bool = True,
                         tol: float = 1e-9) -> list[tuple[complex, Array]]:
    """Unstable or marginally stable modes that B cannot reach (PBH test).

    Returns
    -------
    list of (eigenvalue, left eigenvector w)
        Each with w' A = lambda w', w' B = 0 and Re(lambda) >= 0 (continuous) or
        |lambda| >= 1 (discrete); empty when (A, B) is stabilisable.
    """
    A, B = _arr(A), _arr(B)
    n = A.shape[0]
    lam, W = linalg.eig(A.T)
    modes = []
    scale = max(1.0, float(np.linalg.norm(A)), float(np.linalg.norm(B)))
    for k, lk in enumerate(lam):
        unstable = lk.real >= -tol if continuous else abs(lk) >= 1 - tol
        if not unstable:
            continue
        M = np.hstack([lk * np.eye(n) - A, B])
        s = linalg.svdvals(M)
        if s[-1] <= 1e-8 * scale:
            w = W[:, k]
            modes.append((complex(lk), w / np.linalg.norm(w)))
    return modes


def require_stabilizable(A: ArrayLike, B: ArrayLike, *, continuous: bool = True,
                         key: str = "A, B", what: str = "(A, B)") -> None:
    """Raise :class:`InputError` (key ``key``) naming the first uncontrollable unstable mode."""
    modes = uncontrollable_modes(A, B, continuous=continuous)
    if modes:
        lam, w = modes[0]
        lam_s = f"{lam.real:.4g}" if abs(lam.imag) < 1e-12 else f"{lam:.4g}"
        w = w.real if np.max(np.abs(w.imag)) < 1e-12 else w
        w_s = np.array2string(np.round(w, 3), separator=", ")
        raise InputError(f"{what} is not stabilisable: the mode with eigenvalue {lam_s} "
                         f"(left eigenvector {w_s}) cannot be reached by the input", key=key)


def lqr(A: ArrayLike, B: ArrayLike, Q: ArrayLike, R: ArrayLike, N: ArrayLike | None = None
        ) -> tuple[Array, Array]:
    """Continuous-time LQR: ``u = K x`` minimising int x'Qx + 2x'Nu + u'Ru.

    Returns
    -------
    K : ndarray, shape (m, n)
        The gain (``A + B K`` Hurwitz).
    P : ndarray, shape (n, n)
        The stabilising solution of the continuous algebraic Riccati equation.
    """
    A, B, Q, R = _arr(A), _arr(B), _arr(Q), _arr(R)
    require_stabilizable(A, B, continuous=True)
    P = linalg.solve_continuous_are(A, B, Q, R, s=None if N is None else _arr(N))
    PBN = P @ B + (0 if N is None else _arr(N))
    K = -np.linalg.solve(R, PBN.T)
    return K, 0.5 * (P + P.T)


def dlqr(A: ArrayLike, B: ArrayLike, Q: ArrayLike, R: ArrayLike, N: ArrayLike | None = None
         ) -> tuple[Array, Array]:
    """Discrete-time LQR: ``u_k = K x_k`` minimising sum x'Qx + 2x'Nu + u'Ru.

    With (Q, R, N) the blocks of Gamma(delta) this is the sampled-data LQR of the continuous
    cost, and P satisfies Assumption 3.1's decrease (3.10) with equality.
    """
    A, B, Q, R = _arr(A), _arr(B), _arr(Q), _arr(R)
    require_stabilizable(A, B, continuous=False)
    P = linalg.solve_discrete_are(A, B, Q, R, s=None if N is None else _arr(N))
    P = 0.5 * (P + P.T)
    K = optimal_gain(P, A, B, R, N)
    return K, P


def optimal_gain(P: ArrayLike, A: ArrayLike, B: ArrayLike, R: ArrayLike,
                 N: ArrayLike | None = None) -> Array:
    """The gain minimising ``x'(A+BK)'P(A+BK)x + [x; Kx]' [[.., N], [N', R]] [x; Kx]``:
    ``K = -(R + B'PB)^{-1} (B'PA + N')``."""
    P, A, B, R = _arr(P), _arr(A), _arr(B), _arr(R)
    rhs = B.T @ P @ A + (0 if N is None else _arr(N).T)
    return np.asarray(-np.linalg.solve(R + B.T @ P @ B, rhs), dtype=np.float64)


def riccati_residual(P: ArrayLike, A: ArrayLike, B: ArrayLike, Q: ArrayLike, R: ArrayLike,
                     N: ArrayLike | None = None, K: ArrayLike | None = None) -> Array:
    """``(A+BK)' P (A+BK) - P + [I; K]' [[Q, N], [N', R]] [I; K]`` for the given (or optimal) K.

    Assumption 3.1 holds with this K on all of R^n iff the residual is negative semi-definite.
    """
    P, A, B, Q, R = _arr(P), _arr(A), _arr(B), _arr(Q), _arr(R)
    n, m = B.shape
    K = optimal_gain(P, A, B, R, N) if K is None else _arr(K)
    Acl = A + B @ K
    Nm = np.zeros((n, m)) if N is None else _arr(N)
    T = np.vstack([np.eye(n), K])
    W = np.block([[Q, Nm], [Nm.T, R]])
    res = Acl.T @ P @ Acl - P + T.T @ W @ T
    return 0.5 * (res + res.T)


def lyap(A: ArrayLike, Q: ArrayLike) -> Array:
    """P solving A' P + P A = -Q (A Hurwitz)."""
    A, Q = _arr(A), _arr(Q)
    if np.max(np.linalg.eigvals(A).real) >= 0:
        raise InputError("the closed loop A + BK is not Hurwitz, so the Lyapunov equation has no "
                         "positive definite solution", key="K")
    P = linalg.solve_continuous_lyapunov(A.T, -Q)
    return 0.5 * (P + P.T)


def dlyap(A: ArrayLike, Q: ArrayLike) -> Array:
    """P solving A' P A - P = -Q (A Schur stable)."""
    A, Q = _arr(A), _arr(Q)
    if np.max(np.abs(np.linalg.eigvals(A))) >= 1:
        raise InputError("the closed loop A + BK is not Schur stable, so the discrete Lyapunov "
                         "equation has no positive definite solution", key="K")
    P = linalg.solve_discrete_lyapunov(A.T, Q)
    return 0.5 * (P + P.T)
