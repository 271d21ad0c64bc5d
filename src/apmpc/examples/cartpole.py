"""A pole balanced upright on a cart pushed by a horizontal force: the plant of the example
scenario ``cartpole-adaptive-samples.toml`` (not in the thesis).

State x = (p, p', theta, theta'): cart position, cart velocity, pole angle from the upright
(theta = 0 up) and its rate; input u = force on the cart.  Frictionless, a point mass m at the
end of a massless rod of length l on a cart of mass M:

    p''     = (u + m sin(theta) (l theta'^2 - g cos(theta))) / (M + m sin^2 theta)
    theta'' = (-u cos(theta) - m l theta'^2 sin(theta) cos(theta) + (M + m) g sin(theta))
              / (l (M + m sin^2 theta))

Both accelerations are affine in u, so the model is input-affine, f(x) + g(x) u, as
Algorithm 4.2 needs.
"""

import casadi as ca

M, m, L, G = 1.0, 0.2, 0.5, 9.81


def cartpole(x: ca.SX, u: ca.SX) -> ca.SX:
    """x' = f(x) + g(x) u of the cart-pole, written with CasADi operations."""
    s, c = ca.sin(x[2]), ca.cos(x[2])
    d = M + m * s**2
    p_acc = (u[0] + m * s * (L * x[3] ** 2 - G * c)) / d
    th_acc = (-u[0] * c - m * L * x[3] ** 2 * s * c + (M + m) * G * s) / (L * d)
    return ca.vertcat(x[1], p_acc, x[3], th_acc)
