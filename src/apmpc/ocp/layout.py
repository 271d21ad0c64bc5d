"""Where every node state, input and constraint row of the multiple-shooting NLP sits.

The NLP variables are ``w = [vec(X); vec(U); vec(S)]``: the states x_0..x_N at the N + 1
shooting nodes, then the inputs' node values (u_0..u_{N-1} for a held input, u_0..u_N for a
piecewise-linear one), then the slacks s_1..s_N of the soft state rows (k per node, node-major;
none when nothing is soft, see :meth:`apmpc.models.constraints.Constraints.soft_state_polytope`).
The constraint vector g is a sequence of named row blocks:

* ``"x0"`` -- x_0 - x(t_k) = 0 (n rows),
* ``"gap"`` -- the continuity constraints x_{j+1} - Phi(x_j, u_j[, u_{j+1}]) = 0 (n N rows),
* ``"slope"`` -- ||u_{j+1} - u_j||^2 <= (K_u h)^2 of (4.7), one row per interval, or one per
  input and interval for per-input bounds (only with a slope bound),
* ``"U"``, ``"X"`` -- the polytopes H u <= k at the input nodes and H x <= k at the nodes
  1..N (only when given; ``"X"`` only when it is hard),
* ``"soft"`` -- the soft state rows relaxed by their slacks, H_s x_j - s_j <= h_s at the nodes
  1..N (k N rows, only when some state row is soft; the slacks' penalty is in the cost),
* ``"terminal"`` -- V_f(x_N) = x_N' W x_N <= level_f of (4.6), (5.11) (one row, only with a
  terminal level).

:class:`ShootingLayout` holds these index maps and the bounds of w and g; the slope rows' upper
bound depends on the horizon and is set per solve.  The hard state bounds are bounds of w at
the nodes 1..N (x_0 is fixed by the ``"x0"`` rows and never constrained), the soft ones are
``"soft"`` rows; the slacks are bounded below by 0.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from .._validation import Array
from ..models.constraints import Constraints

Index = NDArray[np.intp]


@dataclass(frozen=True)
class ShootingLayout:
    """Index maps of w = [vec(X); vec(U); vec(S)] and of the constraint rows, with their
    bounds.

    Attributes
    ----------
    n, m, N : int
        States, inputs and shooting intervals.
    linear : bool
        Piecewise-linear input (node values u_0..u_N) rather than a held one (u_0..u_{N-1}).
    nu_nodes : int
        Number of input node values (N + 1 or N).
    nx, nu : int
        Number of state and input entries of w (n (N + 1) and m nu_nodes).
    nz : int
        Size of the stage vector z_j = (x_j, u_j[, u_{j+1}]) of one interval.
    ix : ndarray of int, shape (N + 1, n)
        Position of x_j in w.
    iu : ndarray of int, shape (nu_nodes, m)
        Position of u_j in w.
    zidx : ndarray of int, shape (N, nz)
        Position of z_j in w.
    ns : int
        Number of slack entries of w (k N for k soft state rows; 0 when nothing is soft).
    isl : ndarray of int, shape (N, k)
        Position of the slack s_j of node j = 1..N in w (row j - 1).
    soft_H, soft_h : ndarray, shape (k, n) and (k,)
        The soft state rows H_s x <= h_s
        (:meth:`~apmpc.models.constraints.Constraints.soft_state_polytope`).
    rows : dict of str to slice
        The row blocks of g (module docstring).
    ng : int
        Number of rows of g.
    lbg, ubg : ndarray, shape (ng,)
        Bounds of g (the slope rows' upper bound is set per solve).
    lbx, ubx : ndarray, shape (nx + nu + ns,)
        Bounds of w: the hard state bounds at the nodes 1..N (x_0 is free here: the "x0" rows
        fix it), the input bounds, and s >= 0.
    """

    n: int
    m: int
    N: int
    linear: bool
    nu_nodes: int
    nx: int
    nu: int
    nz: int
    ix: Index
    iu: Index
    zidx: Index
    rows: dict[str, slice]
    ng: int
    lbg: Array
    ubg: Array
    lbx: Array
    ubx: Array
    ns: int
    isl: Index
    soft_H: Array
    soft_h: Array

    @classmethod
    def build(cls, n: int, m: int, N: int, linear: bool, constraints: Constraints,
              terminal_level: float | None) -> ShootingLayout:
        """The layout of N intervals with the constraint rows ``constraints`` and
        ``terminal_level`` (None: no terminal constraint) call for."""
        nu = N + 1 if linear else N
        nx, nuw = n * (N + 1), m * nu
        nz = n + (2 * m if linear else m)
        ix = np.arange(nx).reshape(N + 1, n)
        iu = nx + np.arange(nuw).reshape(nu, m)
        # the stage vector z_j = (x_j, u_j[, u_{j+1}]) of interval j in w
        zidx = np.array([np.concatenate([ix[j], iu[j], iu[j + 1]]) if linear
                         else np.concatenate([ix[j], iu[j]]) for j in range(N)])
        c = constraints
        soft_H, soft_h = c.soft_state_polytope()
        k = soft_h.size
        ns = k * N
        isl = nx + nuw + np.arange(ns).reshape(N, k)       # s_1..s_N, node-major
        rows: dict[str, slice] = {}
        r = 0

        def block(name: str, size: int) -> None:
            nonlocal r
            rows[name] = slice(r, r + size)
            r += size

        block("x0", n)
        block("gap", n * N)
        if c.du_max is not None:         # ||u_{j+1} - u_j||^2 <= (K_u h)^2, or per input
            block("slope", N if c.du_bounds is None else m * N)
        if c.U is not None:
            block("U", c.U[1].size * nu)
        if c.X is not None and "X" not in c.soft_rows:
            block("X", c.X[1].size * N)
        if ns:                           # H_s x_j - s_j <= h_s, j = 1..N
            block("soft", ns)
        if terminal_level is not None:
            block("terminal", 1)
        lbg, ubg = np.zeros(r), np.zeros(r)
        if "slope" in rows:
            lbg[rows["slope"]] = -np.inf          # ubg = (K_u h)^2 is set per solve
        if "U" in rows and c.U is not None:
            lbg[rows["U"]], ubg[rows["U"]] = -np.inf, np.tile(c.U[1], nu)
        if "X" in rows and c.X is not None:
            lbg[rows["X"]], ubg[rows["X"]] = -np.inf, np.tile(c.X[1], N)
        if "soft" in rows:
            lbg[rows["soft"]], ubg[rows["soft"]] = -np.inf, np.tile(soft_h, N)
        if "terminal" in rows:
            lbg[rows["terminal"]], ubg[rows["terminal"]] = -np.inf, terminal_level
        x_min, x_max = c.hard_state_box()           # the soft sides are "soft" rows
        lbx = np.concatenate([np.tile(x_min, N + 1), np.tile(c.u_min, nu), np.zeros(ns)])
        ubx = np.concatenate([np.tile(x_max, N + 1), np.tile(c.u_max, nu),
                              np.full(ns, np.inf)])
        lbx[:n], ubx[:n] = -np.inf, np.inf          # x_0 is fixed by the equality
        return cls(n=n, m=m, N=N, linear=linear, nu_nodes=nu, nx=nx, nu=nuw, nz=nz, ix=ix,
                   iu=iu, zidx=zidx, rows=rows, ng=r, lbg=lbg, ubg=ubg, lbx=lbx, ubx=ubx,
                   ns=ns, isl=isl, soft_H=soft_H, soft_h=soft_h)

    @property
    def num_variables(self) -> int:
        """Size of w."""
        return self.nx + self.nu + self.ns
