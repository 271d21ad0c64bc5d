"""Additive bounded disturbances w(t) of eq. (5.1), held piecewise constant on a fine grid.

Every disturbance here is a function of time that is constant on the cells
``[j h, (j + 1) h)`` of a grid of step ``h`` (``step``): the simulator integrates the plant
exactly (LTI) or accurately (nonlinear) between grid points, and the same seed gives the same
w(t) whatever the order in which it is evaluated, so every run is reproducible.

The size of w is measured in one of three norms: ``"2"`` (Euclidean), ``"inf"`` (max) or
``"P"`` (``||w||_P = sqrt(w' P w)``, the weighted norm of Chapter 5).
"""

from __future__ import annotations

import itertools
import math
from abc import ABC, abstractmethod
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from .._validation import (
    Array,
    as_matrix,
    as_vector,
    choice,
    finite_number,
    positive_int,
    positive_scalar,
)
from .._validation import seed as seed_value
from ..errors import InputError

NORMS = ("2", "inf", "P")
_BLOCK = 512


def weighted_norm(w: ArrayLike, norm: str, P: Array | None = None) -> float:
    """||w|| in the named norm ("2", "inf" or "P")."""
    w = np.asarray(w, float)
    if norm == "2":
        return float(np.linalg.norm(w))
    if norm == "inf":
        return float(np.max(np.abs(w))) if w.size else 0.0
    if P is None:
        raise InputError("the P-norm needs the weight matrix P", key="norm")
    return float(math.sqrt(max(w @ P @ w, 0.0)))


def _sqrt_inv(P: Array) -> Array:
    lam, V = np.linalg.eigh(P)
    return (V / np.sqrt(lam)) @ V.T


class Disturbance(ABC):
    """w(t) held constant on the cells of a grid of step ``step`` (``inf``: constant)."""

    n: int
    step: float
    bound: float
    norm: str
    P: Array | None

    def value(self, t: float) -> Array:
        """w(t) (right-continuous: the value of the cell that starts at or before t)."""
        if not math.isfinite(self.step):
            return self.cell(0)
        return self.cell(math.floor(t / self.step + 1e-9))

    @abstractmethod
    def cell(self, j: int) -> Array:
        """The value on cell j, i.e. on [j h, (j + 1) h)."""

    def breakpoints(self, a: float, b: float) -> Array:
        """Grid points strictly inside (a, b), where w may jump."""
        if not math.isfinite(self.step) or b <= a:
            return np.empty(0)
        j0 = math.floor(a / self.step + 1e-9) + 1
        j1 = math.ceil(b / self.step - 1e-9) - 1
        pts = np.arange(j0, j1 + 1, dtype=np.float64) * self.step
        return pts[(pts > a + 1e-12) & (pts < b - 1e-12)]

    def size(self, w: ArrayLike) -> float:
        """||w|| in this disturbance's norm."""
        return weighted_norm(w, self.norm, self.P)

    @property
    def is_zero(self) -> bool:
        return False

    def two_norm_bound(self) -> float:
        """A bound on ||w(t)||_2 from this disturbance's bound in its own norm."""
        if self.is_zero:
            return 0.0
        if self.norm == "2":
            return float(self.bound)
        if self.norm == "inf":
            return float(self.bound) * math.sqrt(self.n)
        assert self.P is not None                   # ||w||_2 <= ||w||_P / sqrt(lambda_min(P))
        return float(self.bound) / math.sqrt(float(np.linalg.eigvalsh(self.P)[0]))

    def describe(self) -> dict[str, Any]:
        """The settings that define w(t), for results."""
        return {"kind": self.kind, "bound": self.bound, "norm": self.norm, "step": self.step}

    kind = "abstract"


class NoDisturbance(Disturbance):
    """w(t) = 0."""

    kind = "none"

    def __init__(self, n: int):
        self.n = n
        self.step = math.inf
        self.bound = 0.0
        self.norm = "2"
        self.P = None
        self._zero = np.zeros(n)

    def cell(self, j: int) -> Array:
        return self._zero

    @property
    def is_zero(self) -> bool:
        return True


def _check_norm(n: int, norm: str, P: ArrayLike | None) -> Array | None:
    choice(norm, "norm", NORMS)
    if norm != "P":
        return None
    if P is None:
        raise InputError('norm = "P" needs a weight matrix (the terminal P_f by default)',
                         key="norm")
    P = as_matrix(P, "P")
    if P.shape != (n, n) or np.linalg.eigvalsh(0.5 * (P + P.T))[0] <= 0:
        raise InputError(f"the P-norm weight must be a positive definite {n}x{n} matrix",
                         key="P")
    return 0.5 * (P + P.T)


class UniformDisturbance(Disturbance):
    """w_j drawn independently and uniformly from the ball {w : ||w|| <= bound}.

    Parameters
    ----------
    n : int
        Dimension of w (the number of states).
    bound : float
        Radius of the ball.
    norm : {"2", "inf", "P"}
        Norm of the ball.
    P : array_like, optional
        Weight of the P-norm.
    seed : int
        Seed; cell j uses the generator seeded with (seed, j // 512).
    step : float
        Grid step h over which each sample is held.
    """

    kind = "uniform"

    def __init__(self, n: int, bound: float, norm: str = "2", *, P: ArrayLike | None = None,
                 seed: int = 0, step: float = 0.01):
        self.n = n = positive_int(n, "n")
        self.bound = positive_scalar(bound, "bound", allow_zero=True)
        self.norm = norm
        self.P = _check_norm(n, norm, P)
        self.seed = seed_value(seed, "seed")
        self.step = positive_scalar(step, "step")
        self._map = _sqrt_inv(self.P) if self.P is not None else None
        self._blocks: dict[int, Array] = {}

    def _block(self, b: int) -> Array:
        if b not in self._blocks:
            rng = np.random.default_rng([self.seed, b])
            if self.norm == "inf":
                w = rng.uniform(-self.bound, self.bound, size=(_BLOCK, self.n))
            else:
                z = rng.standard_normal((_BLOCK, self.n))
                z /= np.linalg.norm(z, axis=1, keepdims=True)
                r = self.bound * rng.uniform(size=(_BLOCK, 1)) ** (1.0 / self.n)
                w = r * z
                if self._map is not None:
                    w = w @ self._map.T
            self._blocks[b] = w
        return self._blocks[b]

    def cell(self, j: int) -> Array:
        b, r = divmod(j, _BLOCK)
        return self._block(b)[r]

    def describe(self) -> dict[str, Any]:
        return {**super().describe(), "seed": self.seed}


def _unit(direction: ArrayLike, n: int, norm: str, P: Array | None) -> Array:
    """``direction`` scaled to size 1 in the given norm."""
    d = as_vector(direction, "direction", n)
    size = weighted_norm(d, norm, P)
    if size == 0:
        raise InputError("must not be the zero vector", key="direction")
    return d / size


class ConstantDisturbance(Disturbance):
    """A constant w(t) = w_c of size ``bound`` along ``direction`` (the worst case when the
    direction is chosen by :func:`worst_case_direction`)."""

    kind = "constant"

    def __init__(self, n: int, bound: float, direction: ArrayLike, norm: str = "2", *,
                 P: ArrayLike | None = None):
        self.n = n = positive_int(n, "n")
        self.bound = positive_scalar(bound, "bound", allow_zero=True)
        self.norm = norm
        self.P = _check_norm(n, norm, P)
        self.vector = self.bound * _unit(direction, n, norm, self.P)
        self.step = math.inf

    def cell(self, j: int) -> Array:
        return self.vector

    def describe(self) -> dict[str, Any]:
        return {**super().describe(), "vector": self.vector.tolist()}


class SinusoidDisturbance(Disturbance):
    """w(t_j) = bound * d * sin(2 pi f t_j + phase), sampled at the grid points t_j and held."""

    kind = "sinusoid"

    def __init__(self, n: int, bound: float, direction: ArrayLike, norm: str = "2", *,
                 P: ArrayLike | None = None, frequency: float = 0.5, phase: float = 0.0,
                 step: float = 0.01):
        self.n = n = positive_int(n, "n")
        self.bound = positive_scalar(bound, "bound", allow_zero=True)
        self.norm = norm
        self.P = _check_norm(n, norm, P)
        self.direction = _unit(direction, n, norm, self.P)
        self.frequency = positive_scalar(frequency, "frequency")
        self.phase = finite_number(phase, "phase")
        self.step = positive_scalar(step, "step")

    def cell(self, j: int) -> Array:
        t = j * self.step
        return self.bound * math.sin(2 * math.pi * self.frequency * t + self.phase) * self.direction

    def describe(self) -> dict[str, Any]:
        return {**super().describe(), "frequency": self.frequency, "phase": self.phase,
                "direction": self.direction.tolist()}


def worst_case_direction(A_cl: ArrayLike, norm: str = "2", P: ArrayLike | None = None) -> Array:
    """The unit direction d (in the given norm) that maximises the steady-state deviation
    ||A_cl^{-1} d|| of the closed loop x' = A_cl x + d, measured in the same norm.

    This is what a constant disturbance does worst to a plant held by a linear local controller
    (A_cl = A_f + B_f K Hurwitz).  For the inf-norm the maximum of a convex function over the
    unit box is attained at a vertex, so every vertex is tried (n <= 12).
    """
    A_cl = np.asarray(A_cl, float)
    n = A_cl.shape[0]
    G = np.linalg.inv(A_cl)
    if norm == "inf":
        if n > 12:
            raise InputError("the worst-case direction in the inf-norm is searched over the "
                             "2^n vertices; give a direction for n > 12", key="direction")
        # the first vertex v of the largest ||G v||_inf
        return max((np.array(signs) for signs in itertools.product((-1.0, 1.0), repeat=n)),
                   key=lambda v: float(np.max(np.abs(G @ v))))
    if norm == "2":
        _, _, Vt = np.linalg.svd(G)
        return Vt[0]
    Pm = _check_norm(n, "P", P)
    assert Pm is not None                            # the weight of norm "P"
    lam, V = np.linalg.eigh(Pm)
    Ph = (V * np.sqrt(lam)) @ V.T
    Phi = (V / np.sqrt(lam)) @ V.T
    _, _, Vt = np.linalg.svd(Ph @ G @ Phi)
    return Phi @ Vt[0]
