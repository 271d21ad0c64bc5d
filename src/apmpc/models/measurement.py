"""What the sensor node measures: y = C x + D u + v, sampled every ``period``.

Output feedback (the plant node estimates the state): the sensor samples the outputs at the
instants t_j = j h of its own period h, with additive noise v_j drawn independently at every
sample from a seeded generator (the same seed gives the same noise whatever else changes):

* ``"gaussian"``: v_j ~ N(0, diag(std^2)), ``std`` one number or one per output;
* ``"uniform"``: v_j uniform in the box |v_j,i| <= bound_i;
* ``"none"``: v_j = 0.

The noise of sample j depends on (seed, j) only (one ``numpy`` generator per block of samples,
as :mod:`apmpc.models.disturbance` does), so runs are reproducible.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike

from .._validation import Array, as_matrix, as_vector, choice, positive_scalar
from .._validation import seed as seed_value
from ..errors import InputError

NOISE_KINDS = ("none", "gaussian", "uniform")
_BLOCK = 512

__all__ = ["MeasurementNoise", "Sensor"]


@dataclass(frozen=True, eq=False)
class MeasurementNoise:
    """The additive noise v_j of one sensor sample (see the module docstring).

    Parameters
    ----------
    kind : {"none", "gaussian", "uniform"}
    p : int
        Number of outputs.
    level : float or array_like, optional
        The standard deviation per output (``"gaussian"``) or the bound per output
        (``"uniform"``); one number for every output.  Not used by ``"none"``.
    seed : int
        Seed of the noise sequence.
    """

    kind: str
    p: int
    level: Array = field(default_factory=lambda: np.zeros(0))
    seed: int = 0

    def __post_init__(self) -> None:
        choice(self.kind, "kind", NOISE_KINDS)
        key = "std" if self.kind == "gaussian" else "bound"
        if self.kind == "none":
            level = np.zeros(self.p)
        else:
            raw = np.asarray(self.level, float)
            level = (np.full(self.p, float(raw)) if raw.ndim == 0
                     else as_vector(raw, key, self.p))
            if not np.all(np.isfinite(level)) or np.any(level < 0):
                raise InputError(f"expected non-negative finite noise levels, got "
                                 f"{level.tolist()}", key=key)
        object.__setattr__(self, "level", level)
        object.__setattr__(self, "seed", seed_value(self.seed, "seed"))
        object.__setattr__(self, "_blocks", {})

    @property
    def is_zero(self) -> bool:
        """True when every sample is exactly zero."""
        return self.kind == "none" or not np.any(self.level)

    def sample(self, j: int) -> Array:
        """v_j, the noise of sample j (j >= 0)."""
        if self.is_zero:
            return np.zeros(self.p)
        block, row = divmod(j, _BLOCK)
        cache: dict[int, Array] = self._blocks  # type: ignore[attr-defined]
        values = cache.get(block)
        if values is None:
            rng = np.random.default_rng([self.seed, block])
            if self.kind == "gaussian":
                values = rng.standard_normal((_BLOCK, self.p)) * self.level
            else:
                values = rng.uniform(-1.0, 1.0, (_BLOCK, self.p)) * self.level
            if len(cache) > 8:
                cache.clear()
            cache[block] = values
        return values[row].copy()

    def covariance(self) -> Array:
        """The covariance of v_j: diag(std^2) (Gaussian), diag(bound^2 / 3) (uniform)."""
        if self.kind == "gaussian":
            return np.diag(self.level ** 2)
        return np.diag(self.level ** 2 / 3.0)

    def bound_2(self) -> float | None:
        """A bound on ||v_j||_2 that holds at every sample (None: Gaussian noise has none)."""
        if self.kind == "gaussian" and not self.is_zero:
            return None
        return float(np.linalg.norm(self.level))

    def describe(self) -> dict[str, object]:
        out: dict[str, object] = {"kind": self.kind, "seed": self.seed}
        if self.kind != "none":
            out["std" if self.kind == "gaussian" else "bound"] = self.level.tolist()
        return out


@dataclass(frozen=True, eq=False)
class Sensor:
    """The sensor of the plant node: y_j = C x(t_j) + D u(t_j) + v_j every ``period``.

    Parameters
    ----------
    C : array_like, shape (p, n)
        The output matrix (the plant's C).
    period : float
        The sample period h (> 0).
    noise : MeasurementNoise, optional
        The measurement noise (default none).
    D : array_like, shape (p, m), optional
        The feedthrough (default zero).
    """

    C: Array
    period: float
    noise: MeasurementNoise | None = None
    D: Array | None = None

    def __post_init__(self) -> None:
        C = as_matrix(self.C, "C")
        p = C.shape[0]
        object.__setattr__(self, "C", C)
        object.__setattr__(self, "period", positive_scalar(self.period, "period"))
        if not math.isfinite(self.period):
            raise InputError(f"expected a finite sample period, got {self.period}",
                             key="period")
        if self.D is not None:
            object.__setattr__(self, "D", as_matrix(self.D, "D", (p, None)))
        noise = self.noise or MeasurementNoise("none", p)
        if noise.p != p:
            raise InputError(f"the noise has {noise.p} outputs, C has {p} rows", key="noise")
        object.__setattr__(self, "noise", noise)

    @property
    def p(self) -> int:
        """Number of outputs."""
        return self.C.shape[0]

    def check(self, n: int, m: int) -> None:
        """C and D against a plant with n states and m inputs (InputError key C or D)."""
        if self.C.shape[1] != n:
            raise InputError(f"expected C with {n} columns (one per state), got shape "
                             f"{self.C.shape}", key="C")
        if self.D is not None and self.D.shape[1] != m:
            raise InputError(f"expected D with {m} columns (one per input), got shape "
                             f"{self.D.shape}", key="D")

    def output(self, x: ArrayLike, u: ArrayLike) -> Array:
        """C x + D u (noise-free)."""
        y = self.C @ np.asarray(x, float)
        return y if self.D is None else y + self.D @ np.asarray(u, float)

    def measure(self, j: int, x: ArrayLike, u: ArrayLike) -> Array:
        """Sample j: C x + D u + v_j."""
        assert self.noise is not None
        return self.output(x, u) + self.noise.sample(j)

    def describe(self) -> dict[str, object]:
        assert self.noise is not None
        return {"C": self.C.tolist(), "D": None if self.D is None else self.D.tolist(),
                "period": self.period, "noise": self.noise.describe()}
