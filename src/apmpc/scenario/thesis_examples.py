"""The thesis's examples as scenario tables (the same schema as the TOML files).

``example(name, **overrides)`` returns a fresh, deep-copied table; ``overrides`` maps
"section.key" to a value, e.g. ``{"controller.strategy": "periodic", "controller.delta": 0.2}``.
Where the thesis is ambiguous the choice is made here and written into the table's
``description`` (and into docs/reproduction.md).
"""

from __future__ import annotations

import copy
import math
from typing import Any

# Example 3.1: spring-mass-damper (3.19), P_f (3.20), epsilon = 1, no input bound stated.
EXAMPLE_3_1: dict[str, Any] = {
    "name": "example-3.1",
    "description": "Spring-mass-damper (3.19), m = 1, k = 1, c = 0.2; Q = I2, R = 0.1, T_p = 10; "
                   "P_f (3.20) and epsilon = 1 as printed (they satisfy Assumption 3.1); no "
                   "input constraint is stated. delta is 0.2 as printed, 0.1 in the second "
                   "reading (docs/thesis-notes.md).",
    "plant": {"model": "spring-mass-damper", "parameters": {"m": 1.0, "k": 1.0, "c": 0.2}},
    "cost": {"Q": [[1.0, 0.0], [0.0, 1.0]], "R": [[0.1]]},
    "terminal": {"P": [[6.82, 1.23], [1.23, 2.43]], "epsilon": 1.0},
    "controller": {"strategy": "periodic", "horizon": 10.0, "delta": 0.2},
    "simulation": {"x0": [2.5, 2.0], "duration": 50.0},
}

# Example 3.2: cart-pendulum (3.21), l = 2, |u| <= 10, epsilon = 0.01.
EXAMPLE_3_2: dict[str, Any] = {
    "name": "example-3.2",
    "description": "Inverted pendulum on a cart (3.21), m = 1, M = 5, l = 2, g = 9.8; |u| <= 10; "
                   "Q = I4 (printed I2), R = 0.1, T_p = 10, delta = 0.1, epsilon = 0.01. The "
                   "printed P_f (3.22) violates Assumption 3.1 (its decrease residual has an "
                   "eigenvalue of +16.5), so P_f is the sampled-data LQR solution.",
    "plant": {"model": "cart-pendulum", "parameters": {"m": 1.0, "M": 5.0, "l": 2.0, "g": 9.8}},
    "constraints": {"u_min": [-10.0], "u_max": [10.0]},
    "cost": {"Q": [[1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, 1.0, 0], [0, 0, 0, 1.0]], "R": [[0.1]]},
    "terminal": {"epsilon": 0.01},
    "controller": {"strategy": "periodic", "horizon": 10.0, "delta": 0.1},
    "simulation": {"x0": [1.0, 0.0, 0.0, 0.0], "duration": 30.0},
}

P_F_PRINTED = [[29.9, 38.3, 139.0, 89.6], [38.3, 85.0, 320.0, 207.0],
               [139.0, 320.0, 1600.0, 959.0], [89.6, 207.0, 959.0, 592.0]]

# Example 4.1: the cart-pendulum with l = 3 under the continuous-time OCP of Problem 4.1.
EXAMPLE_4_1: dict[str, Any] = {
    "name": "example-4.1",
    "description": "Cart-pendulum (4.43), l = 3, |u| <= 10, Q = I4, R = 0.1, T_p = 10, "
                   "K_u = 1.0, sigma = 0.9, N = 1; the continuous-time OCP of Problem 4.1 on a "
                   "grid of 0.1 with a piecewise-linear input.  The printed P_f (4.44) violates "
                   "Assumption 4.2 for this plant (residual eigenvalue +7028), so K is the LQR "
                   "gain and P solves A_K'P + P A_K = -2 (Q + K'RK); epsilon = 4.0 (<= 4.18, the "
                   "largest with K x in U) and epsilon_f = 1.86 keep the printed ratio 0.2/0.43.",
    "plant": {"model": "cart-pendulum", "parameters": {"m": 1.0, "M": 5.0, "l": 3.0, "g": 9.8}},
    "constraints": {"u_min": [-10.0], "u_max": [10.0], "du_max": 1.0},
    "cost": {"Q": [[1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, 1.0, 0], [0, 0, 0, 1.0]], "R": [[0.1]]},
    "terminal": {"epsilon": 4.0, "epsilon_f": 1.86},
    "controller": {"strategy": "periodic", "ocp": "continuous", "horizon": 10.0, "delta": 0.1},
    "simulation": {"x0": [1.0, 0.0, 0.0, 0.0], "duration": 30.0},
}

ALG_4_2_EX_4_1 = {"controller.strategy": "adaptive-samples", "controller.ocp": None,
                  "controller.N": 1, "controller.sigma": 0.9,
                  "controller.region": {"x_min": [-1.5, -1.0, -0.3, -0.6],
                                        "x_max": [1.5, 1.0, 0.3, 0.6]}}

# Example 4.2: the unicycle (4.45).
EXAMPLE_4_2: dict[str, Any] = {
    "name": "example-4.2",
    "description": "Unicycle (4.45), |v| <= 2, |omega| <= 1, Q = I3, R = I2, T_p = 6, "
                   "V_f = chi'chi, epsilon = 0.8, epsilon_f = 0.4, K_u = 1.5, x0 = "
                   "(-10, -5, pi/2); OCP grid 0.1 with a piecewise-linear input.",
    "plant": {"model": "unicycle"},
    "constraints": {"u_min": [-2.0, -1.0], "u_max": [2.0, 1.0], "du_max": 1.5},
    "cost": {"Q": [[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]], "R": [[1.0, 0], [0, 1.0]]},
    "terminal": {"P": [[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]], "epsilon": 0.8,
                 "epsilon_f": 0.4},
    "controller": {"strategy": "periodic", "horizon": 6.0, "delta": 0.1},
    "simulation": {"x0": [-10.0, -5.0, math.pi / 2], "duration": 20.0},
}

ALG_4_2_EX_4_2 = {"controller.strategy": "adaptive-samples", "controller.N": 1,
                  "controller.sigma": 0.99, "controller.local_law": "unicycle",
                  "controller.region": {"x_min": [-11.0, -6.0, -3.2],
                                        "x_max": [1.0, 1.0, 3.2]}}

# Example 3.3: the contractive sets of the spring-mass-damper (Fig. 3.11).
EXAMPLE_3_3: dict[str, Any] = {
    "name": "example-3.3",
    "description": "Spring-mass-damper (3.33) sampled with delta = 0.2; X = {||x||_inf <= 4}, "
                   "U = {|u| <= 2}; lambda-contractive sets for lambda = 1.0, 0.9, 0.8.",
    "plant": {"model": "spring-mass-damper", "parameters": {"m": 1.0, "k": 1.0, "c": 0.2}},
    "constraints": {"u_min": [-2.0], "u_max": [2.0], "x_min": [-4.0, -4.0],
                    "x_max": [4.0, 4.0]},
    "cost": {"Q": [[1.0, 0.0], [0.0, 1.0]], "R": [[0.1]]},
    "controller": {"strategy": "contractive-set", "delta": 0.2, "lambda": 0.9, "M": 10,
                   "beta2": 1.0, "gamma2": 0.95},
    "simulation": {"x0": [2.0, 1.0], "duration": 30.0},
}

# Example 3.4: the cart-pendulum with l = 3 under Algorithm 3.2 (and 3.1 for comparison).
X_3_4 = [2.0, 2.0, 0.5, 2.0]
EXAMPLE_3_4: dict[str, Any] = {
    "name": "example-3.4",
    "description": "Cart-pendulum (3.46), l = 3, |u| <= 10, delta = 0.1; lambda = 0.98, "
                   "beta2 = 1, gamma2 = 0.9.  X is not given in the thesis: the box "
                   "|x1| <= 2, |x2| <= 2, |x3| <= 0.5, |x4| <= 2 is chosen; x0 = (1, 0, 0, 0) "
                   "as in Example 3.2; M = 30 for Table 3.4.",
    "plant": {"model": "cart-pendulum", "parameters": {"m": 1.0, "M": 5.0, "l": 3.0, "g": 9.8}},
    "constraints": {"u_min": [-10.0], "u_max": [10.0], "x_min": [-v for v in X_3_4],
                    "x_max": list(X_3_4)},
    "cost": {"Q": [[1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, 1.0, 0], [0, 0, 0, 1.0]], "R": [[1.0]]},
    "controller": {"strategy": "contractive-set", "delta": 0.1, "lambda": 0.98, "M": 30,
                   "beta2": 1.0, "gamma2": 0.9, "set_method": "inside-out",
                   "max_iterations": 2},
    "simulation": {"x0": [1.0, 0.0, 0.0, 0.0], "duration": 30.0},
}

# Example 5.1: the linearised cart-pendulum (5.28), l = 2, under Algorithm 5.1.  Q and R are not
# printed for this example; those of Examples 3.2 and 4.1 are used.
EXAMPLE_5_1: dict[str, Any] = {
    "name": "example-5.1",
    "description": "Linearised cart-pendulum (5.28), l = 2, |u| <= 10, Q = I4, R = 0.1 (not "
                   "printed; as in Examples 3.2 and 4.1), epsilon = 0.08, epsilon_f = 0.05 "
                   "(Phi = {x'P_f x <= epsilon^2}), alpha = 0.8, gamma = 0.5, T_0 = 10 on a 0.1 "
                   "grid (piecewise-linear u*), x0 = (1, 0, 0, 0), w uniform in "
                   "||w||_{P_f} <= 8.3e-4.",
    "plant": {"model": "cart-pendulum", "parameters": {"m": 1.0, "M": 5.0, "l": 2.0, "g": 9.8}},
    "constraints": {"u_min": [-10.0], "u_max": [10.0]},
    "cost": {"Q": [[1.0, 0, 0, 0], [0, 1.0, 0, 0], [0, 0, 1.0, 0], [0, 0, 0, 1.0]], "R": [[0.1]]},
    "terminal": {"epsilon": 0.08, "epsilon_f": 0.05},
    "controller": {"strategy": "intermittent-event", "T0": 10.0, "delta": 0.1, "alpha": 0.8,
                   "gamma": 0.5},
    "disturbance": {"kind": "uniform", "bound": 8.3e-4, "norm": "P", "seed": 0},
    "simulation": {"x0": [1.0, 0.0, 0.0, 0.0], "duration": 30.0},
}

# Example 5.2: the unicycle (5.29) under Algorithm 5.1, with the local controller of Example 4.2.
EXAMPLE_5_2: dict[str, Any] = {
    "name": "example-5.2",
    "description": "Unicycle (5.29), |v| <= 2, |omega| <= 1, Q = I3, R = I2, V_f = chi'chi, "
                   "epsilon = 0.8, epsilon_f = 0.4 (Phi = {chi'chi <= epsilon^2}), alpha = 0.8, "
                   "gamma = 0.5, T_0 = 10 on a 0.1 grid, x0 = (-10, -5, pi/2), w uniform in "
                   "||w||_{P_f} <= 1.5e-3.",
    "plant": {"model": "unicycle"},
    "constraints": {"u_min": [-2.0, -1.0], "u_max": [2.0, 1.0]},
    "cost": {"Q": [[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]], "R": [[1.0, 0], [0, 1.0]]},
    "terminal": {"P": [[1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0]], "epsilon": 0.8,
                 "epsilon_f": 0.4},
    "controller": {"strategy": "intermittent-event", "T0": 10.0, "delta": 0.1, "alpha": 0.8,
                   "gamma": 0.5, "local_law": "unicycle",
                   "region": {"x_min": [-11.0, -6.0, -3.2], "x_max": [1.0, 1.0, 3.2]}},
    "disturbance": {"kind": "uniform", "bound": 1.5e-3, "norm": "P", "seed": 0},
    "simulation": {"x0": [-10.0, -5.0, math.pi / 2], "duration": 20.0},
}

EXAMPLES: dict[str, dict[str, Any]] = {
    "example-3.1": EXAMPLE_3_1,
    "example-3.2": EXAMPLE_3_2,
    "example-3.3": EXAMPLE_3_3,
    "example-3.4": EXAMPLE_3_4,
    "example-4.1": EXAMPLE_4_1,
    "example-4.2": EXAMPLE_4_2,
    "example-5.1": EXAMPLE_5_1,
    "example-5.2": EXAMPLE_5_2,
}


def example(name: str, overrides: dict[str, Any] | None = None) -> dict[str, Any]:
    """A copy of a thesis example's scenario table with ``{"section.key": value}`` changes
    (a value of None removes the key)."""
    table = copy.deepcopy(EXAMPLES[name])
    for path, value in (overrides or {}).items():
        sec, key = path.split(".", 1)
        target = table.setdefault(sec, {})
        if value is None:
            target.pop(key, None)
        else:
            target[key] = value
    return table
