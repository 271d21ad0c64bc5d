"""The primal-dual warm start of the next solve from the previous solution.

:class:`WarmStart` shifts the previous solution's states, inputs *and* multipliers (continuity
constraints, bounds, slope, polytope, soft-row and terminal constraints) by the elapsed time,
and on a different horizon (the shrinking horizon of Problem 5.1) resamples them onto the new
grid; the slacks of the soft state rows are guessed from the shifted states.  The
solve that starts from that primal-dual point gets the NLP backend's warm-start options
(IPOPT's :data:`~apmpc.numerics.nlp_solvers.IPOPT_WARM`: ``warm_start_init_point``,
mu_init = 1e-6 with the adaptive barrier update, bound pushes 1e-9) and typically needs 2-5
iterations instead of 14.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

import numpy as np

from .._validation import Array
from ..numerics.nlp_solvers import IPOPT_WARM
from .layout import ShootingLayout

if TYPE_CHECKING:
    from .nonlinear import OCPSolution

#: IPOPT_WARM is also read from here (benchmarks/ocp_unicycle.py).
__all__ = ["IPOPT_WARM", "WarmStart"]


def _shift(values: Array, shift: float, tail: float | None = None, scale: float = 1.0) -> Array:
    """values[scale i + shift] along axis 0 (linear interpolation; beyond the end: the last
    value, or ``tail``).  ``scale`` != 1 resamples onto a grid of another spacing."""
    k = values.shape[0]
    whole = round(shift)
    if abs(shift - whole) < 1e-9 and whole >= 0 and scale == 1.0:   # delta = j h
        s = min(int(whole), k)
        out = np.empty_like(values)
        out[:k - s] = values[s:]
        out[k - s:] = values[-1] if tail is None else tail
        return out
    pos = np.arange(k) * scale + shift
    i0 = np.clip(np.floor(pos).astype(int), 0, k - 1)
    i1 = np.minimum(i0 + 1, k - 1)
    a = np.clip(pos - i0, 0.0, 1.0)
    if values.ndim > 1:
        a = a[:, None]
    out = (1 - a) * values[i0] + a * values[i1]
    if tail is not None:
        out[pos > k - 1] = tail
    return out


class WarmStart:
    """The initial guess of the next solve: a solution shifted by the elapsed time.

    Parameters
    ----------
    layout : ShootingLayout
        The NLP's variables and constraint rows.
    duals : bool
        Shift the multipliers too (the ``warm_start_duals`` keyword of
        :class:`~apmpc.ocp.nonlinear.ContinuousOCP`); False: only the primal guess is shifted
        and IPOPT initialises as for a cold start.
    base : mapping, optional
        The NLP backend's options of warm-started solves
        (:attr:`apmpc.numerics.nlp_solvers.NLPBackend.warm`).
    options : mapping, optional
        Options of warm-started solves over ``base`` (the ``warm_start_options`` setting).

    Attributes
    ----------
    duals : bool
    options : dict
        ``base`` updated with ``options``.
    """

    def __init__(self, layout: ShootingLayout, *, duals: bool,
                 base: Mapping[str, Any] | None = None,
                 options: Mapping[str, Any] | None = None):
        self.layout = layout
        self.duals = duals
        self.options: dict[str, Any] = {**(base or {}), **(options or {})}

    def guess(self, solution: OCPSolution, elapsed: float,
              horizon: float | None = None) -> dict[str, Array]:
        """``solution`` shifted by ``elapsed`` (the tail is held at its last value), resampled
        onto the grid of ``horizon`` when that differs from the solution's.

        Returns
        -------
        dict
            ``X`` and ``U`` (the node states and inputs), ``S`` (the slacks of the soft state
            rows at the nodes 1..N, max(0, H_s x_j - h_s) of the shifted states x_j: the least
            that makes them satisfy the relaxed rows; shape (N, 0) when nothing is soft), and
            with :attr:`duals` ``lam_g`` and ``lam_x`` (when the solution carries multipliers
            of this NLP).
        """
        N = self.layout.N
        T = solution.horizon
        h = T / N
        h_new = (T if horizon is None else float(horizon)) / N
        tn = np.minimum(np.arange(N + 1) * h_new + elapsed, T)
        X = solution.state_at(tn)
        if self.layout.linear:
            U = solution.input_at(tn)
        else:
            U = solution.input_at(np.minimum(np.arange(N) * h_new + elapsed, T))
        lay = self.layout
        S = np.maximum(0.0, X[1:] @ lay.soft_H.T - lay.soft_h)
        guess = {"X": X, "U": U, "S": S}
        if self.duals:
            duals = self._shift_duals(solution, elapsed / h, scale=h_new / h)
            if duals is not None:
                guess.update(duals)
        return guess

    def _shift_duals(self, solution: OCPSolution, shift: float,
                     scale: float = 1.0) -> dict[str, Array] | None:
        lay = self.layout
        lam_g = solution.raw.get("lam_g")
        lam_x = solution.raw.get("lam_x")
        if (lam_g is None or lam_x is None or lam_g.size != lay.ng
                or lam_x.size != lay.num_variables):
            return None
        n, m, N, rows = lay.n, lay.m, lay.N, lay.rows
        lg, lx = np.array(lam_g, float), np.array(lam_x, float)
        # node co-states: row block "x0" is node 0, gap j is node j + 1
        costate = np.vstack([lg[rows["x0"]], lg[rows["gap"]].reshape(N, n)])
        costate = _shift(costate, shift, scale=scale)
        lg[rows["x0"]] = costate[0]
        lg[rows["gap"]] = costate[1:].ravel()
        if "slope" in rows:                        # the held tail has slope 0: inactive
            blk = lg[rows["slope"]].reshape(N, -1)
            lg[rows["slope"]] = _shift(blk, shift, tail=0.0, scale=scale).ravel()
        if "U" in rows:
            blk = lg[rows["U"]].reshape(lay.nu_nodes, -1)
            lg[rows["U"]] = _shift(blk, shift, scale=scale).ravel()
        for name in ("X", "soft"):                 # rows at the nodes 1..N
            if name in rows:
                blk = lg[rows[name]].reshape(N, -1)
                lg[rows[name]] = _shift(blk, shift, scale=scale).ravel()
        nx, nu = lay.nx, lay.nu
        lx[:nx] = _shift(lx[:nx].reshape(N + 1, n), shift, scale=scale).ravel()
        lx[:n] = 0.0
        lx[nx:nx + nu] = _shift(lx[nx:nx + nu].reshape(lay.nu_nodes, m), shift,
                                scale=scale).ravel()
        if lay.ns:                                 # the slacks' bounds s_j >= 0, j = 1..N
            lx[lay.isl] = _shift(lx[lay.isl], shift, scale=scale)
        return {"lam_g": lg, "lam_x": lx}
