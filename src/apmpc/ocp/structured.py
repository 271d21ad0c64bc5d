"""The structured derivatives of the multiple-shooting NLP, built from one interval's.

The NLP is separable by interval, so its derivatives are assembled from those of a single
shooting interval: the Jacobian of the RK4 map Phi(x_j, u_j[, u_{j+1}]) (and of its running
cost q_j) and the upper triangle of the Hessian of sigma q_j - lambda_j' Phi_j, both small exact
SX expressions, are evaluated on all N intervals and scattered (:class:`Scatter`) into the
sparse gradient, constraint Jacobian and Lagrangian Hessian of the NLP; the slope, polytope,
soft-row and terminal constraints and the exact penalty on the soft rows' slacks add their
closed-form blocks.  IPOPT gets these as its ``grad_f``, ``jac_g`` and ``hess_lag``; no AD of
the full NLP graph is needed.

With ``ca.MX`` the intervals are a loop (``Function.map``, "serial"), which is what
:mod:`apmpc.ocp.codegen` compiles; with ``ca.SX`` everything is inlined for CasADi's virtual
machine.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike

from .._validation import Array
from ..models.constraints import Constraints
from .layout import Index, ShootingLayout


@dataclass(frozen=True)
class ShootingInterval:
    """One shooting interval of length h in SX: the stage vector z = (x_j, u_j[, u_{j+1}]), its
    end state Phi and running cost q = int F, and every RK sub-step.

    Attributes
    ----------
    z : casadi.SX, shape (nz, 1)
    h : casadi.SX
        The interval's length (a symbol: the horizon T is a parameter of the NLP).
    xe, qe : casadi.SX
        Phi(z, h) (n) and q(z, h) (scalar).
    traj_x, traj_q : casadi.SX, shape (n, S + 1) and (1, S + 1)
        The state and the cumulative cost at the S + 1 sub-step times.
    """

    z: ca.SX
    h: ca.SX
    xe: ca.SX
    qe: ca.SX
    traj_x: ca.SX
    traj_q: ca.SX


class Scatter:
    """Triplets (row, col, k) meaning "entry (row, col) of a sparse matrix gets value k" of a
    value vector; the matrix is M @ values with a constant 0/1 matrix M (duplicates add up)."""

    def __init__(self) -> None:
        self.rows: list[Index] = []
        self.cols: list[Index] = []
        self.src: list[Index] = []
        self.values: list[Any] = []
        self.count = 0

    def add(self, rows: ArrayLike, cols: ArrayLike, value: Any, size: int | None = None,
            src: ArrayLike | None = None) -> None:
        """Append the entries (rows[i], cols[i]) = value[src[i]] (src defaults to 0..len-1)."""
        rows, cols = np.atleast_1d(np.asarray(rows, int)), np.atleast_1d(np.asarray(cols, int))
        size = rows.size if size is None else size
        s = np.arange(rows.size) if src is None else np.asarray(src, int)
        self.rows.append(rows)
        self.cols.append(cols)
        self.src.append(self.count + s)
        self.values.append(value)
        self.count += size

    def matrix(self, shape: tuple[int, int], triu: bool = False) -> Any:
        """(M, sparsity) of the matrix of ``shape`` (its upper triangle with ``triu``: entries
        below the diagonal are moved above it); M is None when there are no entries."""
        r = np.concatenate(self.rows) if self.rows else np.zeros(0, int)
        c = np.concatenate(self.cols) if self.cols else np.zeros(0, int)
        s = np.concatenate(self.src) if self.src else np.zeros(0, int)
        if triu:
            r, c = np.minimum(r, c), np.maximum(r, c)
        sp = ca.Sparsity.triplet(shape[0], shape[1], r.tolist(), c.tolist())
        if sp.nnz() == 0:
            return None, sp
        # position of every triplet among the nonzeros of sp (column-major)
        colind = np.asarray(sp.colind())
        row = np.asarray(sp.row())
        lookup = {(int(row[k]), int(cj)): k
                  for cj in range(shape[1]) for k in range(colind[cj], colind[cj + 1])}
        pos = [lookup[(int(a), int(b))] for a, b in zip(r, c, strict=True)]
        M = ca.DM.triplet(pos, s.tolist(), ca.DM.ones(len(pos)), sp.nnz(), self.count)
        return M, sp


def nlp_functions(interval: ShootingInterval, layout: ShootingLayout, constraints: Constraints,
                  P: Array | None, W: Array | None, substeps: int, sym: Any
                  ) -> dict[str, Any]:
    """The NLP of Problem 4.1 and its derivatives in IPOPT's signatures, from one interval's.

    Parameters
    ----------
    interval : ShootingInterval
        One interval's RK4 map (built afresh for every call: its symbols end up in the
        functions).
    layout : ShootingLayout
        The variables and constraint rows.
    constraints : Constraints
        The per-input slope bounds and polytopes the constraint rows stand for, and the
        coefficients (c1, c2) of the exact penalty sum c1 s + (c2 / 2) s^2 on the slacks of
        the soft state rows (``Constraints.soft_penalty_coefficients``).
    P, W : ndarray or None
        The terminal cost x_N' P x_N and the terminal constraint's weight (symmetrised here).
    substeps : int
        RK4 steps S per interval (the fine grid).
    sym : type
        ``ca.MX`` (a loop over the intervals, for code generation) or ``ca.SX`` (everything
        inlined, for CasADi's virtual machine).

    Returns
    -------
    dict
        ``nlp`` (w, p) -> (f, g), ``grad_f``, ``jac_g``, ``hess_lag`` (upper triangle) and
        ``fine`` (w, p) -> (x, int_0^t F at every RK sub-step), with p = (x(t_k), T); ``_sx`` is
        (w, p, f, g) when ``sym`` is ``ca.SX``, else None.
    """
    n, m, N = layout.n, layout.m, layout.N
    z, hs, xe, qe = interval.z, interval.h, interval.xe, interval.qe
    nz = layout.nz
    lam = ca.SX.sym("lam", n)
    sig = ca.SX.sym("sigma")
    Jx = ca.jacobian(xe, z)
    Jq = ca.jacobian(qe, z)
    Hz = ca.triu(ca.hessian(sig * qe - ca.dot(lam, xe), z)[0])
    nzs = lambda e: ca.vertcat(*e.nonzeros()) if e.nnz() else ca.SX(0, 1)  # noqa: E731
    phi = ca.Function("apmpc_phi", [z, hs], [xe, qe])
    dphi = ca.Function("apmpc_dphi", [z, hs], [xe, qe, nzs(Jx), nzs(Jq)])
    d2phi = ca.Function("apmpc_d2phi", [z, hs, sig, lam], [nzs(Hz)])
    traj = ca.Function("apmpc_traj", [z, hs], [interval.traj_x, interval.traj_q])
    mapped = "serial" if sym is ca.MX else None

    def over_intervals(fn: ca.Function, *args: Any) -> list[Any]:
        if mapped is None:
            outs = [fn(*[a[:, j] if a.size2() == N else a for a in args])
                    for j in range(N)]
            outs = [o if isinstance(o, tuple | list) else (o,) for o in outs]
            return [ca.horzcat(*[o[k] for o in outs]) for k in range(len(outs[0]))]
        full = [a if a.size2() == N else ca.repmat(a, 1, N) for a in args]
        res = fn.map(N, mapped)(*full)
        return list(res) if isinstance(res, tuple | list) else [res]

    w = sym.sym("w", layout.num_variables)
    p = sym.sym("p", n + 1)
    x0, T = p[:n], p[n]
    h = T / N
    Z = ca.reshape(w[layout.zidx.ravel().tolist()], nz, N)
    Xm = ca.reshape(w[:layout.nx], n, N + 1)
    Um = ca.reshape(w[layout.nx:layout.nx + layout.nu], m, layout.nu_nodes)
    XN = Xm[:, N]
    c = constraints
    rows = layout.rows
    # the slacks s_1..s_N of the k soft state rows (column j - 1 is s_j) and their penalty
    ks, ns = layout.soft_h.size, layout.ns
    Sm = ca.reshape(w[layout.nx + layout.nu:], ks, N) if ns else None
    c1, c2 = c.soft_penalty_coefficients
    Ps = None if P is None else 0.5 * (P + P.T)
    Ws = None if W is None else 0.5 * (W + W.T)
    D = Um[:, 1:] - Um[:, :-1] if "slope" in rows else None

    def cost_and_constraints(XE: Any, QE: Any) -> tuple[Any, Any]:
        f = ca.sum2(QE)
        if Ps is not None:
            f += ca.bilin(ca.DM(Ps), XN, XN)
        if Sm is not None:                       # sum c1 s + (c2 / 2) s^2
            f += c1 * ca.sum1(ca.vec(Sm)) + 0.5 * c2 * ca.sumsqr(Sm)
        g = [Xm[:, 0] - x0, ca.vec(Xm[:, 1:] - XE)]
        if D is not None:
            g.append(ca.sum1(D * D).T if c.du_bounds is None else ca.vec(D * D))
        if "U" in rows and c.U is not None:
            g.append(ca.vec(ca.mtimes(ca.DM(c.U[0]), Um)))
        if "X" in rows and c.X is not None:
            g.append(ca.vec(ca.mtimes(ca.DM(c.X[0]), Xm[:, 1:])))
        if Sm is not None:                       # H_s x_j - s_j <= h_s
            g.append(ca.vec(ca.mtimes(ca.DM(layout.soft_H), Xm[:, 1:]) - Sm))
        if "terminal" in rows and Ws is not None:
            g.append(ca.bilin(ca.DM(Ws), XN, XN))
        return f, ca.vertcat(*g)

    f, g = cost_and_constraints(*over_intervals(phi, Z, h))
    # the derivative functions evaluate the interval once for values and Jacobians
    XE, QE, JXv, JQv = over_intervals(dphi, Z, h)
    f_d, g_d = cost_and_constraints(XE, QE)
    nw, ng = layout.num_variables, layout.ng
    zidx, ix, iu, isl = layout.zidx, layout.ix, layout.iu, layout.isl

    def local(sp: ca.Sparsity) -> tuple[Index, Index]:
        r, cc = sp.get_triplet()
        return np.asarray(r, int), np.asarray(cc, int)

    # gradient of f
    sc = Scatter()
    _, jq_c = local(Jq.sparsity())
    sc.add(np.zeros(N * jq_c.size), zidx[:, jq_c].ravel(), ca.vec(JQv))
    if Ps is not None:
        sc.add(np.zeros(n), ix[N], 2 * ca.mtimes(ca.DM(Ps), XN))
    if Sm is not None:
        sc.add(np.zeros(ns), isl.ravel(), c1 + c2 * ca.vec(Sm))
    M, sp = sc.matrix((1, nw))
    grad = (ca.densify(ca.sparsity_cast(ca.mtimes(M, ca.vertcat(*sc.values)), sp).T)
            if M is not None else sym(nw, 1))
    # Jacobian of g
    sc = Scatter()
    r0 = rows["gap"].start
    sc.add(np.arange(n), ix[0], ca.DM.ones(n))
    jx_r, jx_c = local(Jx.sparsity())
    sc.add((r0 + n * np.arange(N)[:, None] + jx_r).ravel(), zidx[:, jx_c].ravel(),
           -ca.vec(JXv))
    sc.add(r0 + np.arange(n * N), ix[1:].ravel(), ca.DM.ones(n * N))
    if "slope" in rows and D is not None:
        rs = rows["slope"].start + (np.repeat(np.arange(N), m) if c.du_bounds is None
                                    else np.arange(m * N))
        sc.add(rs, iu[1:].ravel(), ca.vec(2 * D))
        sc.add(rs, iu[:-1].ravel(), ca.vec(-2 * D))
    for name, poly, idx in (("U", c.U, iu), ("X", c.X, ix[1:]),
                            ("soft", (layout.soft_H, layout.soft_h), ix[1:])):
        if name in rows and poly is not None:
            H = np.asarray(poly[0], float)
            hr, hc = np.nonzero(H)
            k = H.shape[0]
            blocks = np.arange(idx.shape[0])
            sc.add((rows[name].start + k * blocks[:, None] + hr).ravel(),
                   idx[:, hc].ravel(), ca.DM(np.tile(H[hr, hc], idx.shape[0])))
    if Sm is not None:
        sc.add(rows["soft"].start + np.arange(ns), isl.ravel(), -ca.DM.ones(ns))
    if "terminal" in rows and Ws is not None:
        sc.add(np.full(n, rows["terminal"].start), ix[N],
               2 * ca.mtimes(ca.DM(Ws), XN))
    M, sp = sc.matrix((ng, nw))
    jac = ca.sparsity_cast(ca.mtimes(M, ca.vertcat(*sc.values)), sp)
    # Hessian of the Lagrangian (upper triangle)
    lam_f = sym.sym("lam_f")
    lam_g = sym.sym("lam_g", ng)
    LG = ca.reshape(lam_g[rows["gap"]], n, N)
    (HV,) = over_intervals(d2phi, Z, h, lam_f, LG)
    sc = Scatter()
    h_r, h_c = local(Hz.sparsity())
    if h_r.size:
        sc.add(zidx[:, h_r].ravel(), zidx[:, h_c].ravel(), ca.vec(HV))
    if "slope" in rows:
        mu = lam_g[rows["slope"]]
        mu2 = (ca.vec(ca.repmat(2 * mu.T, m, 1)) if c.du_bounds is None   # (m N): 2 mu_j
               else 2 * mu)
        a, b = iu[:-1].ravel(), iu[1:].ravel()
        sc.add(np.concatenate([a, b, a]), np.concatenate([a, b, b]), ca.vertcat(mu2, -mu2),
               size=2 * m * N, src=np.concatenate([np.arange(m * N), np.arange(m * N),
                                                   m * N + np.arange(m * N)]))
    if Ps is not None or "terminal" in rows:
        tr, tc = np.triu_indices(n)
        term = 0
        if Ps is not None:
            term = term + 2 * lam_f * ca.DM(Ps[tr, tc])
        if "terminal" in rows and Ws is not None:
            term = term + 2 * lam_g[rows["terminal"].start] * ca.DM(Ws[tr, tc])
        sc.add(ix[N][tr], ix[N][tc], term)
    if Sm is not None:                           # sigma c2 on each slack's diagonal
        sc.add(isl.ravel(), isl.ravel(), ca.repmat(c2 * lam_f, ns, 1))
    M, sp = sc.matrix((nw, nw), triu=True)
    hess = (ca.sparsity_cast(ca.mtimes(M, ca.vertcat(*sc.values)), sp) if M is not None
            else sym(sp))
    # the fine grid: x at every RK sub-step and the cumulative cost int_0^t F
    TX, TQ = over_intervals(traj, Z, h)
    S = substeps
    sub = (np.arange(N)[:, None] * (S + 1) + np.arange(1, S + 1)).ravel().tolist()
    ends = (np.arange(N) * (S + 1) + S).tolist()
    XF = ca.horzcat(Xm[:, 0], TX[:, sub])
    acc = ca.horzcat(0, ca.cumsum(TQ[:, ends][:, :-1], 1)) if N > 1 else sym(1, 1)
    CF = ca.horzcat(0, ca.vec(ca.reshape(TQ[:, sub], S, N) + ca.repmat(acc, S, 1)).T)
    return {
        "nlp": ca.Function("apmpc_nlp", [w, p], [f, g], ["x", "p"], ["f", "g"]),
        "grad_f": ca.Function("apmpc_grad_f", [w, p], [f_d, grad], ["x", "p"],
                              ["f", "grad_f_x"]),
        "jac_g": ca.Function("apmpc_jac_g", [w, p], [g_d, jac], ["x", "p"],
                             ["g", "jac_g_x"]),
        "hess_lag": ca.Function("apmpc_hess_lag", [w, p, lam_f, lam_g], [hess],
                                ["x", "p", "lam_f", "lam_g"], ["triu_hess_gamma_x_x"]),
        "fine": ca.Function("apmpc_fine", [w, p], [XF, CF]),
        "_sx": (w, p, f, g) if sym is ca.SX else None,
    }
