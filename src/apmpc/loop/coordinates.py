"""The error coordinates of a strategy steered to a steady state: e = x - x_s, v = u - u_s.

Every scheme of the thesis regulates to the origin of its model.  A strategy built for the
problem shifted to a steady state (x_s, u_s) (``model.about(x_s, u_s)``,
:meth:`apmpc.models.constraints.Constraints.shifted`) decides in these coordinates and answers
in the plant's: :class:`ErrorCoordinates` is the one place where the two meet
(:attr:`apmpc.loop.strategy.Strategy.coords`; x_s = 0 and u_s = 0 about the origin, so a
decision with a setpoint does exactly the work of one without).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from .._validation import Array
from ..numerics.targets import SteadyState
from .protocol import LocalFeedback

__all__ = ["ErrorCoordinates"]


@dataclass(frozen=True)
class ErrorCoordinates:
    """The change of coordinates between a shifted problem and the plant.

    Attributes
    ----------
    target : SteadyState or None
        (x_s, u_s); None: the origin (the regulation problem of the thesis).
    """

    target: SteadyState | None = None

    @property
    def x_s(self) -> Array | float:
        """x_s (0.0 about the origin)."""
        return 0.0 if self.target is None else self.target.x

    @property
    def u_s(self) -> Array | float:
        """u_s (0.0 about the origin)."""
        return 0.0 if self.target is None else self.target.u

    def plant_input(self, v: ArrayLike) -> Array:
        """u = u_s + v: an input (or rows of inputs) of the shifted problem in plant
        coordinates."""
        return np.asarray(v, float) + self.u_s

    def error_input(self, u: ArrayLike) -> Array:
        """v = u - u_s: a plant input in the error coordinates of the shifted problem."""
        return np.asarray(u, float) - self.u_s

    def plant_state(self, e: ArrayLike) -> Array:
        """x = x_s + e: a state (or rows of states) of the shifted problem in plant
        coordinates."""
        return np.asarray(e, float) + self.x_s

    def error_state(self, x: Array) -> Array:
        """e = x - x_s: a plant state in the error coordinates."""
        return x - self.x_s

    def local_feedback(self, K: Array | None, period: float | None = None,
                       duration: float = math.inf, law: str | None = None) -> LocalFeedback:
        """The local controller v = K e (or kappa(e)) at the plant, in plant coordinates:
        u = u_s + K (x - x_s) (:class:`~apmpc.loop.protocol.LocalFeedback` with the offsets
        x_ref = x_s, u_ref = u_s; none about the origin)."""
        if self.target is None:
            return LocalFeedback(K, period, duration, law=law)
        return LocalFeedback(K, period, duration, law=law, x_ref=self.target.x,
                             u_ref=self.target.u)
