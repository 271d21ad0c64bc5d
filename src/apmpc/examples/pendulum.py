"""A pendulum held upright by a torque at its pivot: the plant of the example scenario
``pendulum-adaptive-samples.toml`` (not in the thesis).

    theta'' = g / l sin(theta) - b / (m l^2) theta' + u / (m l^2)

State x = (theta, theta') with theta = 0 upright, input u = torque.  The model is input-affine,
f(x) + g(x) u with g = (0, 1 / (m l^2)), as Algorithm 4.2 needs.
"""

import casadi as ca

M, L, G, B = 1.0, 1.0, 9.81, 0.1


def pendulum(x: ca.SX, u: ca.SX) -> ca.SX:
    """x' = f(x) + g u of the upright pendulum, written with CasADi operations."""
    return ca.vertcat(x[1], G / L * ca.sin(x[0]) - B / (M * L**2) * x[1] + u[0] / (M * L**2))
