"""The altitude of a hovering vehicle (not in the thesis): thrust against gravity and
quadratic drag, the plant of ``hover-operating-point.toml``.

    h'' = u / m - g - c h' |h'|

State x = (h, h'), input u = thrust.  The origin is not an equilibrium (f(0, 0) = (0, -g)): the
plant runs about the operating point x_op = (h_op, 0), u_op = m g, which the target calculator
finds from ``[plant] x_op``.  Input-affine, as Algorithm 4.2 needs.
"""

import casadi as ca

M, G, C = 1.5, 9.81, 0.4


def hover(x: ca.SX, u: ca.SX) -> ca.SX:
    """x' = f(x) + g u of the vertical dynamics, written with CasADi operations."""
    return ca.vertcat(x[1], u[0] / M - G - C * x[1] * ca.fabs(x[1]))
