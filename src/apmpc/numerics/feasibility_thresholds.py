"""The closed-form thresholds of Chapter 5 (Theorem 5.1, Algorithm 5.1).

- :func:`w_tilde_max`: the disturbance bound ``w~_max`` of (5.16) under which Problem 5.1 is
  recursively feasible, and
- :func:`delta_min`: the minimum inter-event time ``Delta_k^min`` of (5.22).

Both are built from ``L_phi`` of (5.8) in the ``P_f``-norm, a sound upper bound on which is
:func:`apmpc.numerics.lipschitz.lipschitz_phi` with ``norm="P"``.
"""

from __future__ import annotations

import math

from .._validation import in_interval, positive_scalar
from ..errors import InputError

__all__ = ["delta_min", "w_tilde_max"]


def w_tilde_max(lambda_min_QP: float, L_phi_P: float, T0_star: float, alpha: float,
                eps_f: float) -> float:
    """The disturbance bound (5.16) of Theorem 5.1 (recursive feasibility).

    ``w~_max = lambda_min(Q^_P) (1 - alpha) eps_f / (4 e^{L_phi T_0*})``.

    Parameters
    ----------
    lambda_min_QP : float
        ``lambda_min(Q^_P)``, ``Q^_P = P_f^{-1/2} (Q + K'RK) P_f^{-1/2}`` (Lemma 5.1), > 0.
    L_phi_P : float
        ``L_phi`` of (5.8) in the ``P_f``-norm (:func:`lipschitz_phi` with ``norm="P"``).
    T0_star : float
        ``T_0*``, the time the optimal predicted state of the first OCP reaches ``Phi_f``.
    alpha : float
        The horizon shrinking factor of Problem 5.1, ``0 < alpha < 1``.
    eps_f : float
        The radius of ``Phi_f = {x : x' P_f x <= eps_f^2}``.

    Returns
    -------
    float
        The bound on ``||w||_{P_f}``.
    """
    lam = positive_scalar(lambda_min_QP, "lambda_min_QP")
    L = positive_scalar(L_phi_P, "L_phi_P", allow_zero=True)
    T0 = positive_scalar(T0_star, "T0_star", allow_zero=True)
    a = in_interval(alpha, "alpha", 0.0, 1.0, closed="[)")
    ef = positive_scalar(eps_f, "eps_f")
    return lam * (1 - a) * ef / (4 * math.exp(L * T0))


def delta_min(L_phi_P: float, eps: float, eps_f: float, lambda_min_QP: float, alpha: float,
              T0_star: float, Tk_star: float, *, factor: float = 2.0) -> float:
    """The minimum inter-event time ``Delta_k^min`` of (5.22).

    ``Delta_k^min = (1/L_phi) ln(1 + factor L_phi (eps - eps_f) e^{L_phi (T_0* - T_k*)} /
    (lambda_min(Q^_P) (1 - alpha) eps_f))``: the time during which the error bound (5.21),
    ``w/L_phi (e^{L_phi (t - t_k)} - 1)``, stays below the feasibility threshold (5.19),
    ``(eps - eps_f) e^{-L_phi T_k*}``, when ``w = 4 w~_max / factor``.

    ``factor = 2`` is (5.22) as printed (its derivation uses ``2 w~_max``: sound, and
    conservative by a factor 2 in the disturbance).  ``factor = 4`` is the value that (5.16)
    and (5.21) give with ``w = w~_max`` exactly.  For ``L_phi -> 0`` the limit
    ``factor (eps - eps_f) / (lambda_min(Q^_P) (1 - alpha) eps_f)`` is returned.

    Parameters
    ----------
    L_phi_P : float
        ``L_phi`` of (5.8), >= 0.
    eps, eps_f : float
        Radii of ``Phi`` and ``Phi_f`` in the ``P_f``-norm, ``0 < eps_f < eps``.
    lambda_min_QP : float
        ``lambda_min(Q^_P)`` of Lemma 5.1, > 0.
    alpha : float
        ``0 < alpha < 1``.
    T0_star, Tk_star : float
        ``T_0*`` and ``T_k*`` (times to reach ``Phi_f`` of the first and the current OCP).
    factor : float
        2 (printed) or 4 (see above); any positive value is accepted.

    Returns
    -------
    float
    """
    L = positive_scalar(L_phi_P, "L_phi_P", allow_zero=True)
    e = positive_scalar(eps, "eps")
    ef = positive_scalar(eps_f, "eps_f")
    if not ef < e:
        raise InputError(f"must satisfy eps_f < eps, got eps_f = {eps_f!r}, eps = {eps!r}",
                         key="eps_f")
    lam = positive_scalar(lambda_min_QP, "lambda_min_QP")
    a = in_interval(alpha, "alpha", 0.0, 1.0, closed="[)")
    T0 = positive_scalar(T0_star, "T0_star", allow_zero=True)
    Tk = positive_scalar(Tk_star, "Tk_star", allow_zero=True)
    c = positive_scalar(factor, "factor") * (e - ef) / (lam * (1 - a) * ef)
    if L == 0:
        return c
    return math.log1p(L * c * math.exp(L * (T0 - Tk))) / L
