"""Dense output of an optimal prediction x*(t): the state between the OCP's integration steps,
and the first time it enters an ellipsoid (T_k* of Chapter 5).

The OCP integrates x* with RK4 sub-steps; between two sub-steps t_a < t_b the state is
interpolated by the cubic Hermite polynomial through x(t_a), x(t_b) and the derivatives
f(x(t_a), u*(t_a)), f(x(t_b), u*(t_b)), which is accurate to O(h^4) like the RK4 steps
themselves (linear interpolation would be O(h^2)).  T_k* = min{t : x*(t)' W x*(t) <= level}
is bracketed on the sub-steps and refined on the polynomial by Brent's method, so it is
resolved far below the OCP's grid.
"""

from __future__ import annotations

from typing import Any

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike, NDArray

from .._validation import Array
from ._lazy import lazy

brentq = lazy("scipy.optimize", "brentq")


class DensePrediction:
    """x*(t) on [0, T] from an OCP solution (times relative to its start).

    Parameters
    ----------
    solution : OCPSolution
        ``t_fine``, ``x_fine`` (every RK sub-step) and ``input_at``.
    f : casadi.Function
        The model's vector field (x, u) -> x'.
    """

    def __init__(self, solution: Any, f: ca.Function):
        self.t = np.asarray(solution.t_fine, float)
        self.x = np.asarray(solution.x_fine, float)
        self.horizon = float(solution.horizon)
        u = np.atleast_2d(solution.input_at(self.t))
        fm = f.map(self.t.size)
        self.dx = np.asarray(fm(self.x.T, u.T), float).T

    def _hermite(self, j: int | NDArray[np.integer[Any]], fraction: float | Array) -> Array:
        """The cubic on [t_j, t_{j+1}] at the fractions s in [0, 1] (j and s broadcast)."""
        h = np.asarray(self.t[np.add(j, 1)] - self.t[j], float)[..., None]
        s = np.asarray(fraction, float)[..., None]
        h00 = (1 + 2 * s) * (1 - s) ** 2
        h10 = s * (1 - s) ** 2
        h01 = s * s * (3 - 2 * s)
        h11 = s * s * (s - 1)
        return (h00 * self.x[j] + h10 * h * self.dx[j] + h01 * self.x[np.add(j, 1)]
                + h11 * h * self.dx[np.add(j, 1)])

    def at(self, times: float | ArrayLike) -> Array:
        """x*(t) for t in [0, T] (clipped), shape (len(times), n) or (n,)."""
        tt = np.clip(np.asarray(times, float), 0.0, self.horizon)
        flat = np.atleast_1d(tt)
        j = np.clip(np.searchsorted(self.t, flat, side="right") - 1, 0, self.t.size - 2)
        h = self.t[j + 1] - self.t[j]
        s = np.where(h > 0, (flat - self.t[j]) / np.where(h > 0, h, 1.0), 0.0)
        out = self._hermite(j, s)
        return out if np.ndim(tt) else out[0]

    def first_entry(self, W: ArrayLike, level: float) -> float:
        """The first t with x*(t)' W x*(t) <= level; the horizon T if x* only reaches the level
        set within the solver's tolerance at T (or not at all)."""
        W = np.asarray(W, float)
        v = np.einsum("ij,jk,ik->i", self.x, W, self.x) - level
        inside = np.nonzero(v <= 0.0)[0]
        if inside.size == 0:
            return self.horizon
        j = int(inside[0])
        if j == 0:
            return 0.0

        def g(s: float) -> float:
            y = self._hermite(j - 1, s)
            return float(y @ W @ y) - level

        if g(0.0) <= 0.0:       # the polynomial dips in earlier than the bracketing step
            return float(self.t[j - 1])
        s = brentq(g, 0.0, 1.0, xtol=1e-12, rtol=8 * np.finfo(float).eps)
        return float(self.t[j - 1] + s * (self.t[j] - self.t[j - 1]))
