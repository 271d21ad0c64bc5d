"""A forced Van der Pol oscillator: the plant of the example scenarios
``vanderpol-intermittent-event.toml`` and ``vanderpol-variable-horizon.toml`` (not in the
thesis).

    x1' = x2
    x2' = -x1 + mu (1 - x1^2) x2 + u

The origin is an unstable focus for mu > 0 (eigenvalues mu/2 +- i sqrt(1 - mu^2/4)), the
uncontrolled plant settles on the limit cycle.  The model is written as a general phi(x, u), as
Chapter 5 allows (it happens to be input-affine).
"""

import casadi as ca

MU = 0.5


def vanderpol(x: ca.SX, u: ca.SX) -> ca.SX:
    """phi(x, u) of the forced Van der Pol oscillator, written with CasADi operations."""
    return ca.vertcat(x[1], -x[0] + MU * (1 - x[0] ** 2) * x[1] + u[0])
