"""Algorithm 4.1: choosing the N hold intervals delta_1*, ..., delta_N* of the self-triggered
condition (4.26) (Section 4.3).

Given the optimal trajectory of Problem 4.1 at t_k, the right-hand side of (4.26) is

    R(t) = sigma / L_J * int_{t_k}^{t_k + t} F(x*(s), u*(s)) ds,

and the left-hand side is the bound E_x on ||x*(t) - x(t)|| when the samples u*(t_k),
u*(t_k + delta_1), ... are held (Lemmas 4.3-4.4):

    h_x(t) = 2 K_u L_G / L_phi^2 (e^{L_phi t} - 1) - 2 K_u L_G / L_phi t              (4.24)
    E_x(delta_1) = h_x(delta_1)
    E_x(delta_1..delta_n) = E_x(delta_1..delta_{n-1}) e^{L_phi delta_n} + h_x(delta_n)  (4.23)

plus, with a disturbance ||w|| <= w_max (Remark 4.5), w_max / L_phi (e^{L_phi Delta_n} - 1).
Algorithm 4.1: tau_n is the time after t_k + Delta_{n-1} at which (4.26) would fail if the next
sample were held to the end; for n < N the n-th interval is the maximiser of (4.33), the root
delta_n* in (0, tau_n) of e^{L_phi (tau_n - delta)} = 1 / (1 - L_phi delta) (4.31, Lemma 4.5);
the last interval is tau_N.  The next transmission is t_{k+1} = t_k + sum_n delta_n* (4.27).

**The factor 2 of (4.24).**  (4.21) bounds e(t) = ||x(t) - x*(t)|| by
int_0^t L_phi e + L_G K_u t^2 / 2, whose comparison equation e' = L_phi e + L_G K_u t, e(0) = 0,
has the exact solution K_u L_G / L_phi^2 (e^{L_phi t} - 1) - K_u L_G / L_phi t: half of (4.24).
``factor`` is the coefficient in front of K_u L_G: 2 reproduces (4.24) as printed
(``"printed"``), 1 is the sharp bound of the same lemma (``"sharp"``, :data:`ERROR_BOUNDS`).

**L_J that depends on the state.**  The right-hand side R is called as R(s, E) with E the
left-hand side at s, so that a Lipschitz constant of J* taken locally around x*(t_k + s) and
over the ball of radius E_x (:mod:`apmpc.numerics.value_bounds`) enters (4.26) exactly; a global
constant simply ignores E.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from ..errors import InputError
from ._lazy import lazy

brentq = lazy("scipy.optimize", "brentq")

ERROR_BOUNDS = {"printed": 2.0, "sharp": 1.0}
"""The coefficient of h_x (4.24) by name: as printed, or the sharp solution of (4.21)."""

RHS = Callable[[np.ndarray, np.ndarray], np.ndarray]
"""R(s, E): the right-hand side of (4.26) at t_k + s when the left-hand side there is E."""


def h_x(t: float | np.ndarray, K_u: float, L_G: float, L_phi: float,
        factor: float = 2.0) -> float | np.ndarray:
    """(4.24): the error bound of one sample held for t (Lemma 4.3), with ``factor`` in place
    of the printed 2 (1 is the sharp bound, see the module docstring).  For L_phi -> 0 it tends
    to factor K_u L_G t^2 / 2 (the bound of a drift-free plant)."""
    t = np.asarray(t, float)
    c = factor * K_u * L_G
    if L_phi * float(np.max(t, initial=0.0)) < 1e-6:
        return c * (t * t / 2.0 + L_phi * t ** 3 / 6.0)
    return c / L_phi ** 2 * np.expm1(L_phi * t) - c / L_phi * t


def error_bound(deltas: list[float] | np.ndarray, K_u: float, L_G: float, L_phi: float,
                w_max: float = 0.0, factor: float = 2.0) -> float:
    """E_x(delta_1, ..., delta_n) of (4.23), plus Remark 4.5's disturbance term."""
    E = 0.0
    for d in deltas:
        E = E * math.exp(L_phi * d) + float(h_x(d, K_u, L_G, L_phi, factor))
    total = float(np.sum(deltas))
    return E + disturbance_term(total, w_max, L_phi)


def error_bound_at(s: float | ArrayLike, deltas: list[float] | np.ndarray, K_u: float,
                   L_G: float, L_phi: float, w_max: float = 0.0,
                   factor: float = 2.0) -> np.ndarray:
    """The bound on ||x(t_k + s) - x*(t_k + s)|| at any s in [0, Delta_N] while the samples
    are held for deltas: (4.23) up to the sample that is active at s, then (4.24) for the part
    of its interval that has elapsed (Lemma 4.4), plus Remark 4.5's disturbance term."""
    s = np.atleast_1d(np.asarray(s, float))
    ends = np.cumsum(deltas)
    starts = ends - np.asarray(deltas, float)
    E_start = np.zeros(len(ends))           # E_x at the start of each interval
    for n in range(1, len(ends)):
        E_start[n] = error_bound(deltas[:n], K_u, L_G, L_phi, factor=factor)
    idx = np.clip(np.searchsorted(ends, s, side="left"), 0, len(ends) - 1)
    r = s - starts[idx]
    out = E_start[idx] * np.exp(L_phi * r) + h_x(r, K_u, L_G, L_phi, factor)
    return out + np.array([disturbance_term(float(v), w_max, L_phi) for v in s])


def disturbance_term(total: float, w_max: float, L_phi: float) -> float:
    """w_max / L_phi (e^{L_phi Delta} - 1) of Remark 4.5 (w_max Delta for L_phi -> 0)."""
    if w_max <= 0.0:
        return 0.0
    return w_max * total if L_phi * total < 1e-9 else w_max / L_phi * math.expm1(L_phi * total)


def optimal_split(tau: float, L_phi: float) -> float:
    """delta* in (0, tau) maximising (4.33), (2 K_u L_G / L_phi) delta (e^{L_phi (tau - delta)}
    - 1): the root of (4.31), found by a bracketing root finder (Lemma 4.5).  For
    L_phi -> 0 the maximiser is tau / 2."""
    if tau <= 0.0:
        raise InputError(f"expected a positive interval, got {tau}", key="tau", source="argument")
    if L_phi * tau < 1e-8:
        return 0.5 * tau

    # with y = -log(1 - L_phi delta), (4.31) reads k(y) = L_phi tau - 1 + e^{-y} - y = 0; k
    # decreases from L_phi tau > 0 at y = 0 to e^{-L_phi tau} - 1 < 0 at y = L_phi tau, and
    # delta = (1 - e^{-y}) / L_phi stays accurate when delta is within rounding of 1 / L_phi
    a = L_phi * tau

    def k(y: float) -> float:
        return a - 1.0 + math.exp(-y) - y

    y = brentq(k, 0.0, a, xtol=1e-15 * a, rtol=8 * np.finfo(float).eps)
    return -math.expm1(-y) / L_phi


@dataclass
class Intervals:
    """The result of Algorithm 4.1 at t_k.

    Attributes
    ----------
    deltas : list of float
        delta_1*, ..., delta_N* (fewer when the horizon ends first).
    taus : list of float
        tau_1, ..., tau_N.
    error_bound : float
        E_x (or E_x-hat with a disturbance) at t_{k+1} = t_k + sum(deltas).
    rhs : float
        R(sum(deltas)), the right-hand side of (4.26) there.
    capped : bool
        Whether the horizon limit (T_p, or T_p - tau_d by Remark 4.4) shortened the last
        interval.
    requested : float
        sum(deltas) as (4.26) gives it; it differs from :attr:`total` when a floor lengthened
        the last interval (:meth:`with_floor`).
    """

    deltas: list[float]
    taus: list[float]
    error_bound: float
    rhs: float
    capped: bool
    requested: float = math.nan

    def __post_init__(self) -> None:
        if math.isnan(self.requested):
            self.requested = self.total

    @property
    def floored(self) -> bool:
        """Whether a floor lengthened the intervals beyond what (4.26) admits."""
        return self.total > self.requested

    @property
    def total(self) -> float:
        return float(np.sum(self.deltas))

    def with_floor(self, floor: float) -> Intervals:
        """These intervals, the last one lengthened so that the total is at least ``floor``
        (a self-triggered interval never shorter than, for example, the OCP grid).  The
        guarantee of (4.26) then no longer covers [t_k + requested, t_k + floor]: the decrease
        is checked after the fact instead."""
        if self.total >= floor:
            return self
        deltas = list(self.deltas) or [0.0]
        deltas[-1] += floor - float(np.sum(deltas))
        return Intervals(deltas, self.taus, self.error_bound, self.rhs, self.capped,
                         requested=self.total)


def first_violation(E_prev: float, start: float, R: RHS, K_u: float, L_G: float, L_phi: float,
                    t_max: float, *, w_max: float = 0.0, grid: float = 1e-3,
                    factor: float = 2.0) -> tuple[float, bool]:
    """tau: the smallest s > 0 with E(s) = E_prev e^{L_phi s} + h_x(s) (+ Remark 4.5) >=
    R(start + s, E(s)), i.e. where (4.26) fails when one sample is held from t_k + start;
    capped at t_max - start.

    The crossing is located on a grid of step ``grid`` and refined by bisection.

    Returns
    -------
    tau : float
    capped : bool
        True when no violation occurs before t_max.
    """
    span = t_max - start
    if span <= 0:
        return 0.0, True
    s = np.linspace(0.0, span, max(math.ceil(span / grid), 2) + 1)

    def lhs(v: np.ndarray) -> np.ndarray:
        val = E_prev * np.exp(L_phi * v) + h_x(v, K_u, L_G, L_phi, factor)
        if w_max > 0:
            tot = start + v
            val = val + (w_max * tot if L_phi * t_max < 1e-9
                         else w_max / L_phi * np.expm1(L_phi * tot))
        return val

    def gap(v: float) -> float:
        E = lhs(np.array(v))
        return float(E - R(np.array(start + v), E))

    E_grid = lhs(s)
    gaps = E_grid - R(start + s, E_grid)
    bad = np.nonzero(gaps[1:] >= 0.0)[0]
    if bad.size == 0:
        return span, True
    j = int(bad[0]) + 1
    lo, hi = float(s[j - 1]), float(s[j])
    if j == 1:
        # the crossing lies in the first cell; with very conservative constants it can be many
        # orders of magnitude below the grid, so bracket it geometrically first
        lo = hi
        while gap(lo) >= 0.0:
            hi, lo = lo, 0.5 * lo
            if lo < 1e-300:
                return 0.0, False
    if gap(lo) >= 0.0:
        return lo, False
    root = brentq(gap, lo, hi, xtol=1e-14 * hi, rtol=8 * np.finfo(float).eps)
    # an s just below the root where (4.26) still holds strictly (lo always does)
    for cand in (root, root * (1.0 - 1e-12)):
        if gap(cand) < 0.0:
            return cand, False
    return lo, False


def choose_intervals(N: int, R: RHS, K_u: float, L_G: float, L_phi: float, t_max: float, *,
                     w_max: float = 0.0, grid: float = 1e-3, factor: float = 2.0) -> Intervals:
    """Algorithm 4.1 for N samples (see the module docstring).

    Parameters
    ----------
    N : int
        Number of samples to transmit.
    R : callable
        (s, E) -> R(s, E), the right-hand side of (4.26) at t_k + s when the left-hand side
        there is E (vectorised; a global L_J ignores E).
    K_u, L_G, L_phi : float
        The slope bound and the constants of Assumption 4.1.
    t_max : float
        Latest allowed t_{k+1} - t_k (T_p, or T_p - tau_d for Remark 4.4's (4.35)).
    w_max : float
        Disturbance bound of Remark 4.5 (2-norm).
    grid : float
        Resolution of the search for each tau_n.
    factor : float
        The coefficient of h_x (2 as printed in (4.24), 1 sharp; :data:`ERROR_BOUNDS`).
    """
    deltas: list[float] = []
    taus: list[float] = []
    E_prev, start, capped = 0.0, 0.0, False
    for n in range(1, N + 1):
        tau, capped = first_violation(E_prev, start, R, K_u, L_G, L_phi, t_max,
                                      w_max=w_max, grid=grid, factor=factor)
        taus.append(tau)
        if tau <= 0.0:
            break
        d = tau if (n == N or capped) else optimal_split(tau, L_phi)
        deltas.append(d)
        E_prev = E_prev * math.exp(L_phi * d) + float(h_x(d, K_u, L_G, L_phi, factor))
        start += d
        if capped:
            break
    total = float(np.sum(deltas))
    E = E_prev + disturbance_term(total, w_max, L_phi)
    return Intervals(deltas, taus, E, float(R(np.array(total), np.array(E))), capped)


def scaled_intervals(iv: Intervals, total: float, R: RHS, K_u: float, L_G: float, L_phi: float,
                     t_max: float, *, w_max: float = 0.0, factor: float = 2.0) -> Intervals:
    """The intervals of ``iv`` scaled proportionally to the sum ``total`` (a candidate of
    Algorithm 4.2's check before sending, :func:`longest_verified`), with E_x (4.23) and
    R(total, E_x) recomputed for them (for a longer candidate E_x >= R: (4.26) no longer holds,
    the direct check covers it).  Empty intervals become one of length ``total``.  ``taus``
    stay those of Algorithm 4.1."""
    shape = iv.deltas if iv.deltas and iv.total > 0.0 else [1.0]
    deltas = [float(d) * total / float(np.sum(shape)) for d in shape]
    E = error_bound(deltas, K_u, L_G, L_phi, w_max, factor)
    return Intervals(deltas, list(iv.taus), E, float(R(np.array(total), np.array(E))),
                     total >= t_max * (1.0 - 1e-12))


@dataclass
class Verified:
    """The result of :func:`longest_verified`.

    Attributes
    ----------
    total : float or None
        The longest candidate t_{k+1} - t_k that passed (None: none did).
    found_by : {"condition", "longer", "shorter"} or None
        The first candidate itself, the bisection towards longer intervals, or towards shorter
        ones (down to the lower end).
    tried : list of (float, bool)
        Every candidate checked, in order, and whether it passed.
    """

    total: float | None
    found_by: str | None
    tried: list[tuple[float, bool]]


def longest_verified(first: float, lower: float, upper: float, passes: Callable[[float], bool],
                     steps: int = 4) -> Verified:
    """The interval search of Algorithm 4.2's check before sending.

    ``first`` (the interval of (4.26)) is checked first.  If it passes, ``upper`` is checked,
    and when that fails ``steps`` bisections between the two look for the longest one that
    passes (``lower`` is tried last when they leave the result below it).  If ``first`` fails,
    ``steps`` bisections between ``lower`` (the OCP grid delta) and ``first`` look for a
    shorter one, and ``lower`` itself is tried when none of them passed.  Every returned
    interval has passed ``passes``, whether or not passing is monotone in the interval.

    Parameters
    ----------
    first, lower, upper : float
        The interval of (4.26), the shortest and the longest candidate (0 < lower <= upper).
    passes : callable
        total -> whether the candidate with that sum passes the direct check.
    steps : int
        Bisection steps in either direction.
    """
    tried: list[tuple[float, bool]] = []

    def check(total: float) -> bool:
        ok = bool(passes(total))
        tried.append((total, ok))
        return ok

    if first > 0.0 and check(first):
        if upper <= first:
            return Verified(first, "condition", tried)
        if check(upper):
            return Verified(upper, "longer", tried)
        lo, hi, found = first, upper, "condition"
        for _ in range(steps):
            mid = 0.5 * (lo + hi)
            if check(mid):
                lo, found = mid, "longer"
            else:
                hi = mid
        if lo < lower < hi and check(lower):
            lo, found = lower, "longer"
        return Verified(lo, found, tried)
    if first > lower:
        lo, hi, best = lower, first, None
        for _ in range(steps):
            mid = 0.5 * (lo + hi)
            if check(mid):
                lo = best = mid
            else:
                hi = mid
        if best is None and lower > 0.0 and check(lower):
            best = lower
        if best is not None:
            return Verified(best, "shorter", tried)
    return Verified(None, None, tried)
