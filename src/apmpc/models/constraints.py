"""State and input constraints x in X, u in U (eqs. (2.6), (3.25)-(3.26)) and the input-slope
bound ||du/dt|| <= K_u of eq. (4.7); their shift to error coordinates about a steady state and
the marking of state rows as soft."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from .._validation import Array, as_bound_vector, as_matrix, as_vector, positive_scalar
from ..errors import InputError

#: The state constraints that may be soft (inputs are always hard).
SOFT_ROW_NAMES = ("x_min", "x_max", "X")


def _polytope(value: Any, dim: int, key: str) -> tuple[Array, Array] | None:
    if value is None:
        return None
    shape = "an H-polytope is given as {H = [[...]], h = [...]} (H x <= h)"
    if isinstance(value, dict):
        unknown = sorted(set(value) - {"H", "h"})
        if unknown:
            raise InputError(f"unknown key {unknown[0]!r}; {shape}", key=f"{key}.{unknown[0]}")
        H, h = value.get("H"), value.get("h")
    elif isinstance(value, list | tuple) and len(value) == 2:
        H, h = value
    else:
        raise InputError(f"{shape}, got {type(value).__name__}", key=key)
    if H is None or h is None:
        raise InputError(shape, key=key)
    if not isinstance(H, list | tuple | np.ndarray):
        raise InputError(f"expected a matrix (list of rows) with {dim} columns; {shape}",
                         key=f"{key}.H")
    H = as_matrix(H, f"{key}.H", (None, dim))
    if H.shape[0] == 0:
        raise InputError("expected at least one row", key=f"{key}.H")
    h = as_vector(h, f"{key}.h", H.shape[0])
    return H, h


class Constraints:
    """Box and polytopic constraints on states and inputs.

    Parameters
    ----------
    n, m : int
        Numbers of states and inputs.
    u_min, u_max : array_like, optional
        Input bounds (scalars are broadcast; +-inf means unbounded).
    x_min, x_max : array_like, optional
        State bounds.
    X, U : (H, h) or {"H": ..., "h": ...}, optional
        Extra polytopic constraints H x <= h (resp. H u <= h).
    du_max : float or array_like, optional
        Slope bound of Problem 4.1 (4.7): one number K_u bounds the 2-norm, ||du/dt|| <= K_u;
        one number per input bounds each, |du_i/dt| <= K_i, and then K_u = ||(K_1..K_m)||_2
        bounds the 2-norm (attribute ``du_max``; the per-input bounds are ``du_bounds``).
    soft : bool or sequence of str, optional
        Which state constraints are soft, i.e. may be violated at a price: True for every
        state constraint given, or a subset of ``"x_min"``, ``"x_max"``, ``"X"`` (each must be
        given).  Input constraints are always hard.  Default False (all hard).  The names are
        the attribute ``soft_rows``; the optimal control problems decide how they relax them.
    soft_weight : float, optional
        The penalty weight (> 0) on the violation of a soft row (default 1e4).
    """

    def __init__(self, n: int, m: int, *, u_min: ArrayLike | None = None,
                 u_max: ArrayLike | None = None, x_min: ArrayLike | None = None,
                 x_max: ArrayLike | None = None, X: Any = None, U: Any = None,
                 du_max: float | ArrayLike | None = None, soft: bool | Sequence[str] = False,
                 soft_weight: float = 1e4):
        from .._validation import positive_int
        self.n = positive_int(n, "n")
        self.m = positive_int(m, "m")
        self.u_min = as_bound_vector(-np.inf if u_min is None else u_min, "u_min", m)
        self.u_max = as_bound_vector(np.inf if u_max is None else u_max, "u_max", m)
        self.x_min = as_bound_vector(-np.inf if x_min is None else x_min, "x_min", n)
        self.x_max = as_bound_vector(np.inf if x_max is None else x_max, "x_max", n)
        for lo, hi, name in ((self.u_min, self.u_max, "u"), (self.x_min, self.x_max, "x")):
            bad = np.nonzero(lo >= hi)[0]
            if bad.size:
                j = int(bad[0])
                raise InputError(f"{name}_min[{j + 1}] = {lo[j]:g} must be below "
                                 f"{name}_max[{j + 1}] = {hi[j]:g}", key=f"{name}_min")
        self.X = _polytope(X, n, "X")
        self.U = _polytope(U, m, "U")
        self.du_bounds: Array | None = None
        if du_max is None:
            self.du_max = None
        elif np.ndim(du_max) == 0:
            self.du_max = positive_scalar(du_max, "du_max")
        else:
            self.du_bounds = as_vector(du_max, "du_max", m)
            if not np.all(np.isfinite(self.du_bounds) & (self.du_bounds > 0)):
                raise InputError(f"expected one positive finite number, or one per input, got "
                                 f"{self.du_bounds.tolist()}", key="du_max")
            self.du_max = float(np.linalg.norm(self.du_bounds))
        self.soft_weight = positive_scalar(soft_weight, "soft_weight")
        self.soft_rows = self._soft_rows(soft)

    def _present(self) -> tuple[str, ...]:
        """The state constraints given, among :data:`SOFT_ROW_NAMES`."""
        given = {"x_min": bool(np.isfinite(self.x_min).any()),
                 "x_max": bool(np.isfinite(self.x_max).any()), "X": self.X is not None}
        return tuple(name for name in SOFT_ROW_NAMES if given[name])

    def _soft_rows(self, soft: object) -> tuple[str, ...]:
        valid = ", ".join(repr(v) for v in SOFT_ROW_NAMES)
        if isinstance(soft, bool | np.bool_):
            return self._present() if soft else ()
        if isinstance(soft, str):
            soft = [soft]
        if not isinstance(soft, Sequence) or not all(isinstance(v, str) for v in soft):
            raise InputError(f"expected true, false or a list of names among {valid}, got "
                             f"{soft!r}", key="soft")
        for name in soft:
            if name in ("u_min", "u_max", "U"):
                raise InputError(f"{name!r} is an input constraint, and input constraints are "
                                 f"always hard; soft names state constraints among {valid}",
                                 key="soft")
            if name not in SOFT_ROW_NAMES:
                raise InputError(f"unknown constraint {name!r}; soft names state constraints "
                                 f"among {valid}", key="soft")
            if name not in self._present():
                raise InputError(f"names {name!r}, but no {name} is given", key="soft")
        return tuple(name for name in SOFT_ROW_NAMES if name in soft)

    def check_dimensions(self, n: int, m: int, key: str = "constraints") -> None:
        """Raise InputError unless these constraints are for n states and m inputs."""
        if (self.n, self.m) != (n, m):
            raise InputError(f"are for n = {self.n} states and m = {self.m} inputs, but the "
                             f"model has n = {n}, m = {m}", key=key)

    @property
    def has_input_constraints(self) -> bool:
        return bool(np.isfinite(self.u_min).any() or np.isfinite(self.u_max).any()
                    or self.U is not None)

    @property
    def has_state_constraints(self) -> bool:
        return bool(np.isfinite(self.x_min).any() or np.isfinite(self.x_max).any()
                    or self.X is not None)

    @staticmethod
    def _rows(lo: Array, hi: Array, poly: tuple[Array, Array] | None, dim: int
              ) -> tuple[Array, Array, Array]:
        keep = np.isfinite(lo) | np.isfinite(hi)
        C = np.eye(dim)[keep]
        low, high = lo[keep], hi[keep]
        if poly is not None:
            H, h = poly
            C = np.vstack([C, H])
            low = np.concatenate([low, np.full(h.size, -np.inf)])
            high = np.concatenate([high, h])
        return C, low, high

    def input_rows(self) -> tuple[Array, Array, Array]:
        """(C, lo, hi) with U = {u : lo <= C u <= hi} (two-sided rows, infinite ends allowed)."""
        return self._rows(self.u_min, self.u_max, self.U, self.m)

    def state_rows(self) -> tuple[Array, Array, Array]:
        """(C, lo, hi) with X = {x : lo <= C x <= hi}."""
        return self._rows(self.x_min, self.x_max, self.X, self.n)

    @staticmethod
    def _one_sided(C: Array, lo: Array, hi: Array) -> tuple[Array, Array]:
        H = np.vstack([C[np.isfinite(hi)], -C[np.isfinite(lo)]])
        h = np.concatenate([hi[np.isfinite(hi)], -lo[np.isfinite(lo)]])
        return H, h

    def hard_state_rows(self) -> tuple[Array, Array, Array]:
        """(C, lo, hi) of the state rows that stay hard: :meth:`state_rows` without the sides
        named in ``soft_rows`` (a component whose only soft side is x_min keeps its x_max)."""
        soft = self.soft_rows
        lo = np.full(self.n, -np.inf) if "x_min" in soft else self.x_min
        hi = np.full(self.n, np.inf) if "x_max" in soft else self.x_max
        return self._rows(lo, hi, None if "X" in soft else self.X, self.n)

    def hard_state_box(self) -> tuple[Array, Array]:
        """(x_min, x_max) of the hard state bounds (soft sides are -inf, +inf)."""
        soft = self.soft_rows
        return (np.full(self.n, -np.inf) if "x_min" in soft else self.x_min,
                np.full(self.n, np.inf) if "x_max" in soft else self.x_max)

    def soft_state_polytope(self) -> tuple[Array, Array]:
        """(H_s, h_s): the soft state rows as one-sided rows H_s x <= h_s (x_max's finite
        entries, then x_min's as -x <= -x_min, then X's rows; none when nothing is soft).

        An optimal control problem relaxes each to H_s x_j <= h_s + s_j with a slack s_j >= 0
        at every predicted state x_j (j >= 1) and adds :meth:`soft_penalty` of the slacks."""
        rows, rhs = [np.zeros((0, self.n))], [np.zeros(0)]
        eye = np.eye(self.n)
        if "x_max" in self.soft_rows:
            keep = np.isfinite(self.x_max)
            rows.append(eye[keep])
            rhs.append(self.x_max[keep])
        if "x_min" in self.soft_rows:
            keep = np.isfinite(self.x_min)
            rows.append(-eye[keep])
            rhs.append(-self.x_min[keep])
        if "X" in self.soft_rows and self.X is not None:     # (a soft X is a given X)
            rows.append(self.X[0])
            rhs.append(self.X[1])
        return np.vstack(rows), np.concatenate(rhs)

    @property
    def soft_penalty_coefficients(self) -> tuple[float, float]:
        """(c1, c2) of the penalty on the slacks s >= 0 of the soft rows,

            ell(s) = sum_r  c1 s_r + (c2 / 2) s_r^2,   c1 = c2 = soft_weight.

        The linear term makes the penalty exact: when the hard problem is feasible and
        soft_weight exceeds the largest multiplier of a soft row in it, the relaxed problem's
        optimum has s = 0 and equals the hard one (the quadratic term has zero slope at
        s = 0, so it does not change that).  The quadratic term keeps the QP's Hessian
        positive definite and scales a violation that cannot be avoided."""
        return self.soft_weight, self.soft_weight

    def soft_penalty(self, s: ArrayLike) -> float:
        """ell(s) of :attr:`soft_penalty_coefficients` for slacks ``s`` (any shape)."""
        c1, c2 = self.soft_penalty_coefficients
        arr = np.asarray(s, float)
        return float(c1 * arr.sum() + 0.5 * c2 * (arr * arr).sum())

    def input_polytope(self) -> tuple[Array, Array]:
        """(H, h) with U = {u : H u <= h}."""
        return self._one_sided(*self.input_rows())

    def state_polytope(self) -> tuple[Array, Array]:
        """(H, h) with X = {x : H x <= h}."""
        return self._one_sided(*self.state_rows())

    def hard_state_polytope(self) -> tuple[Array, Array]:
        """(H, h) of the hard state rows alone (:meth:`hard_state_rows`), one-sided."""
        return self._one_sided(*self.hard_state_rows())

    def shifted(self, x_s: ArrayLike, u_s: ArrayLike) -> Constraints:
        """The constraints in error coordinates e = x - x_s, v = u - u_s: X - x_s and U - u_s.

        Box bounds become ``x_min - x_s``, ``x_max - x_s`` (and likewise for u); a polytopic
        row H z <= h becomes H e <= h - H z_s.  ``du_max`` (a bound on du/dt = dv/dt), the soft
        rows and ``soft_weight`` are kept.  So e is in the new X exactly when x_s + e is in X.
        """
        xs = as_vector(x_s, "x_s", self.n)
        us = as_vector(u_s, "u_s", self.m)

        def move(poly: tuple[Array, Array] | None, z: Array) -> tuple[Array, Array] | None:
            return None if poly is None else (poly[0], poly[1] - poly[0] @ z)

        return Constraints(self.n, self.m, u_min=self.u_min - us, u_max=self.u_max - us,
                           x_min=self.x_min - xs, x_max=self.x_max - xs, X=move(self.X, xs),
                           U=move(self.U, us),
                           du_max=self.du_max if self.du_bounds is None else self.du_bounds,
                           soft=self.soft_rows, soft_weight=self.soft_weight)

    def tightened(self, radius: float) -> Constraints:
        """X shrunk by the 2-norm ball E of ``radius`` (the Pontryagin difference X - E): a
        state x with x + e in X for every ||e||_2 <= radius.  A box bound moves inwards by
        ``radius``, a row H_r x <= h_r by ``radius`` ||H_r||_2; U, ``du_max``, the soft rows and
        ``soft_weight`` are kept.

        Raises
        ------
        InputError
            When X - E is empty (key ``x_min``, or ``X`` for a polytope), naming the radius.
        """
        r = positive_scalar(radius, "radius", allow_zero=True)
        x_min, x_max = self.x_min + r, self.x_max - r
        empty = np.nonzero(x_min >= x_max)[0]
        if empty.size:
            j = int(empty[0])
            raise InputError(f"x_min[{j + 1}] = {self.x_min[j]:g} and x_max[{j + 1}] = "
                             f"{self.x_max[j]:g} leave nothing once each moves inwards by the "
                             f"error bound {r:.4g}", key="x_min")
        X = None
        if self.X is not None:
            H, h = self.X
            X = (H, h - r * np.linalg.norm(H, axis=1))
            from scipy.optimize import linprog
            box = [(None if not np.isfinite(a) else a, None if not np.isfinite(b) else b)
                   for a, b in zip(x_min, x_max, strict=True)]
            lp = linprog(np.zeros(self.n), A_ub=X[0], b_ub=X[1], bounds=box, method="highs")
            if lp.status == 2:
                raise InputError(f"H x <= h within the state bounds is empty once every row "
                                 f"moves inwards by the error bound {r:.4g} times its norm",
                                 key="X")
        return Constraints(self.n, self.m, u_min=self.u_min, u_max=self.u_max, x_min=x_min,
                           x_max=x_max, X=X, U=self.U,
                           du_max=self.du_max if self.du_bounds is None else self.du_bounds,
                           soft=self.soft_rows, soft_weight=self.soft_weight)

    def violation(self, x: ArrayLike, u: ArrayLike | None = None) -> float:
        """The largest amount by which states leave X (and inputs leave U, when ``u`` is
        given); 0 inside.

        ``x`` is one state (n entries) or a trajectory (one state per row), ``u`` likewise.
        On box bounds this is the ``max_constraint_violation`` metric of a run,
        max(x_min - x, x - x_max, u_min - u, u - u_max, 0) over every entry and sample; a
        polytopic row H z <= h adds H z - h.  Soft and hard rows count alike.
        """
        worst = self._worst(x, self.state_polytope(), self.n, "x")
        if u is not None:
            worst = max(worst, self._worst(u, self.input_polytope(), self.m, "u"))
        return worst

    @staticmethod
    def _worst(z: ArrayLike, poly: tuple[Array, Array], dim: int, key: str) -> float:
        arr = np.asarray(z, float)
        arr = arr.reshape(1, -1) if arr.ndim == 1 else arr
        if arr.ndim != 2 or arr.shape[1] != dim:
            raise InputError(f"expected {dim} entries, or rows of {dim} entries, got an array "
                             f"of shape {arr.shape}", key=key)
        H, h = poly
        if h.size == 0 or arr.shape[0] == 0:
            return 0.0
        return float(max(0.0, np.max(arr @ H.T - h)))

    def state_violation(self, x: ArrayLike) -> float:
        """How far x lies outside X (0 inside)."""
        H, h = self.state_polytope()
        return float(max(0.0, np.max(H @ np.asarray(x, float) - h))) if h.size else 0.0

    def hard_state_violation(self, x: ArrayLike) -> float:
        """How far x lies outside the hard state rows (0 inside; soft rows are ignored)."""
        H, h = self._one_sided(*self.hard_state_rows())
        return float(max(0.0, np.max(H @ np.asarray(x, float) - h))) if h.size else 0.0

    def input_violation(self, u: ArrayLike) -> float:
        """How far u lies outside U (0 inside)."""
        H, h = self.input_polytope()
        return float(max(0.0, np.max(H @ np.asarray(u, float) - h))) if h.size else 0.0

    def input_box(self) -> tuple[Array, Array] | None:
        """(u_min, u_max) when some input bound is finite (the actuator's limits at the plant
        node; None: no input bound)."""
        if not (np.isfinite(self.u_min).any() or np.isfinite(self.u_max).any()):
            return None
        return self.u_min, self.u_max

    def bounds(self) -> dict[str, Array | None]:
        """Finite box bounds for the violation metric (None where absent)."""
        def fin(v: Array) -> Array | None:
            return v if np.isfinite(v).any() else None
        return {"u_min": fin(self.u_min), "u_max": fin(self.u_max),
                "x_min": fin(self.x_min), "x_max": fin(self.x_max)}

    def as_dict(self) -> dict[str, Any]:
        def lst(v: Array) -> list[float | None]:
            return [float(a) if np.isfinite(a) else None for a in v]
        out: dict[str, Any] = {"u_min": lst(self.u_min), "u_max": lst(self.u_max),
                               "x_min": lst(self.x_min), "x_max": lst(self.x_max),
                               "du_max": (self.du_max if self.du_bounds is None
                                          else self.du_bounds.tolist())}
        if self.X is not None:
            out["X"] = {"H": self.X[0].tolist(), "h": self.X[1].tolist()}
        if self.U is not None:
            out["U"] = {"H": self.U[0].tolist(), "h": self.U[1].tolist()}
        if self.soft_rows:
            out["soft"] = list(self.soft_rows)
            out["soft_weight"] = self.soft_weight
        return out
