"""Per-decision solve time of Problem 3.1 (Example 3.2) with DAQP and the other QP solvers.

What is solved
--------------
Example 3.2 of the thesis: the cart-pendulum (l = 2), Q = I, R = 0.1, |u| <= 10, delta = 0.1,
N_p = 100 (T_p = 10), sampling pattern i = 1, the terminal constraint dropped
(``terminal_level=None``; the terminal weight P_f and the pre-stabilising gain K are those of
``discrete_terminal``).  The same QP is written in two formulations:

* **condensed** -- the project's own, pre-stabilised form of :class:`apmpc.ocp.SampledDataQP`:
  100 variables v (u_j = K x_j + v_j), J = 1/2 v'Hv + (F x0)'v + x0'C x0, 100 dense
  two-sided rows lo - D x0 <= A_con v <= hi - D x0;
* **sparse** -- states as variables, z = (x_0, u_0, x_1, u_1, ..., u_99, x_100) (504 variables),
  J = sum_j [x_j; u_j]' Gamma(delta) [x_j; u_j] + x_100' P_f x_100 (block diagonal), the
  dynamics x_{j+1} = A_d x_j + B_d u_j and x_0 = x(t_k) as 404 equality rows, |u_j| <= 10 as
  bounds.  Only the right-hand side of x_0 = x(t_k) depends on the state.

The states x(t_k) are those reported along closed loops of ``PeriodicLinearMPC`` (301 decisions
each, 30 s): sequence ``x0=1`` starts at [1, 0, 0, 0] (no input constraint is ever active), the
second at a larger cart offset (default 10, ``--offset``): |u| = 10 is then active in the first
20 decisions (2 s).  The offset 4 suggested in the brief converges but never reaches the bound
(max |u| = 9.57); the bound becomes active from an offset of about 4.2, and the loop still
converges from 30.

How it is measured
------------------
Every solver is driven through the library's own adapter (:mod:`apmpc.numerics.solvers`, the same
code ``SampledDataQP(..., solver=...)`` runs): each formulation is written once as an
``apmpc.numerics.solvers.QP`` (condensed: dense H and A_con, no bounds; sparse: sparse H, the
equalities as rows with lo = hi, |u_j| <= 10 as bounds) and handed to ``make_solver``.  The
adapter maps it onto the solver's own form: OSQP gets the bounds as identity rows, PIQP the
equalities as A z = b and the bounds as x_l, x_u, Clarabel the equalities in the zero cone and
the finite ends as nonnegative rows, HiGHS a free column as the column bound +-1e6 (its QP
solver stops with "Solve error" on free columns; the adapter reports a solution on that bound
as failed); OSQP repeats a failed warm-started solve once from scratch (inside the timed
region, so a failed OSQP decision costs two solves).  Every candidate is set up ONCE (the
set-up time is reported separately), solved WARMUP = 10 times untimed on each sequence, and
then, for each decision in order, updated parametrically and solved -- warm-started where the
solver can be (DAQP keeps its working set, OSQP its iterates; PIQP and Clarabel are
interior-point methods without warm start; HiGHS's QP solver does not hot-start; CVXPY re-uses
its cached Clarabel solver through ``solver.update``).  The parametric data (F x0, lo - D x0,
... in each formulation) are computed before timing, so the timed region, ``time.perf_counter``
around the adapter's ``update`` + ``solve``, holds the solver and the adapter's thin layer
(bound bookkeeping and the result record, 1-2 us) only (for the condensed form that data costs
~2 us more per decision).  CVXPY is timed around ``x0.value = ...; problem.solve(...)`` -- the
whole call: parameter canonicalisation, the Clarabel update and solve, unpacking; Clarabel's
own solve time inside it is a second row.  Every solver gets the tolerance 1e-9 (the adapters'
defaults: OSQP eps_abs = eps_rel = 1e-9 with polishing, here at most 20000 iterations; PIQP
eps_abs = eps_rel; Clarabel tol_gap_abs/rel, tol_feas; DAQP primal_tol; HiGHS primal/dual
feasibility) and runs single-threaded.

The timed sweeps run in rounds, each round sweeping every candidate through both sequences in
turn, so drifts of the machine hit all candidates alike.  Round 0 fixes how many sweeps
(``reps``) a candidate gets: as many as fit a time budget (12 s, --quick 1 s), at least 2
(--quick 1) and at most 40 (--quick 3).  Garbage collection is off inside a sweep, and the
C-level stdout is muted around the sweeps (OSQP prints "Polishing not needed" even when quiet).

How to read the table
---------------------
For every decision the median over the timed sweeps is its solve time; median / p90 / max are
over the 301 decisions of a sequence (max is the hardest decision, not an OS hiccup of one
sweep; ``max_raw_us`` in the JSON is the largest single sample).  ``ratio`` is the median over
DAQP's median in the same process.  The reference is DAQP's solution of the same decision:
``du`` is max |u - u_daqp| over all decisions, sweeps and the whole input sequence (u in
[-10, 10]; ``du0`` the first input only, the one a periodic MPC applies); ``dJ`` is the largest
|J - J_daqp| / max(J_daqp, 1e-6) with J the optimal value evaluated from the solver's own primal
solution in its own formulation (condensed: 1/2 v'Hv + f'v + x0'Cx0; sparse: the block-diagonal
quadratic form of z).  The floor 1e-6 keeps the comparison absolute once the loop has
converged (J falls to 1e-14).  Agreement: ``ok`` if du <= 1e-7 and dJ <= 1e-9, ``close`` if
du <= 1e-5 (1e-6 of the input range) and dJ <= 1e-6 -- what the interior-point solutions reach: they
stop up to ~2e-7 inside an active bound, which moves the inputs after the active stretch by up
to ~4e-6 --,
``DISAGREES`` otherwise, ``FAILED`` when a solve did not report success (those solves are timed,
but left out of du and dJ).

Usage:  ``python benchmarks/qp_solvers.py [--quick] [--offset 10]``; the results also go to
benchmarks/results/qp_solvers.json.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path
from typing import Any, ClassVar

import cvxpy as cp
import numpy as np
import scipy.sparse as sp
from _stats import machine

from apmpc import Constraints, PeriodicLinearMPC, cart_pendulum, simulate
from apmpc.numerics.discretization import SampledData
from apmpc.numerics.solvers import QP, HiGHSSolver, SolverResult, make_solver
from apmpc.numerics.terminal import discrete_terminal
from apmpc.ocp import SampledDataQP

TOL = 1e-9                 # tolerance asked of every solver that has one
# agreement with DAQP: "ok" within the first pair, "close" within the second, else DISAGREES
AGREE_OK = {"du": 1e-7, "dJ": 1e-9}
AGREE_CLOSE = {"du": 1e-5, "dJ": 1e-6}     # 1e-6 of the input range |u| <= 10
J_FLOOR = 1e-6             # denominator floor of the relative cost difference
U_MAX = 10.0
DELTA, N_P = 0.1, 100
WARMUP = 10               # untimed solves per sequence before timing


# ---- the problem --------------------------------------------------------------------------
class Problem:
    """Example 3.2: the condensed QP of the library and the same QP in sparse form."""

    def __init__(self) -> None:
        self.plant = cart_pendulum(l=2.0)
        self.Q, self.R = np.eye(4), np.array([[0.1]])
        self.cons = Constraints(4, 1, u_min=-U_MAX, u_max=U_MAX)
        self.term = discrete_terminal(self.plant, self.Q, self.R, DELTA, self.cons,
                                      epsilon=0.01)
        sd = SampledData(self.plant.A, self.plant.B, self.Q, self.R)
        self.qp = SampledDataQP(sd, self.term.P, self.term.K, DELTA, N_P, 1, self.cons, None)
        self.n, self.m, self.N = self.qp.n, self.qp.m, self.qp.N
        self._sparse(*sd(DELTA))

    def _sparse(self, Ad: np.ndarray, Bd: np.ndarray, Gamma: np.ndarray) -> None:
        n, m, N = self.n, self.m, self.N
        self.Ad, self.Bd, self.Gamma = Ad, Bd, Gamma
        nz = N * (n + m) + n
        self.nz = nz
        self.ix = np.array([[j * (n + m) + a for a in range(n)] for j in range(N + 1)])
        self.iu = np.array([[j * (n + m) + n + a for a in range(m)] for j in range(N)])
        # J = z' W z  ->  1/2 z' P z with P = 2 W (block diagonal in this ordering)
        W = sp.block_diag([Gamma] * N + [self.term.P], format="csc")
        self.P_sparse = (2.0 * W).tocsc()
        # equalities: x_0 = x(t_k);  x_{j+1} - A_d x_j - B_d u_j = 0
        E = sp.lil_matrix((n * (N + 1), nz))
        for a in range(n):
            E[a, self.ix[0, a]] = 1.0
        for j in range(N):
            r = n * (j + 1)
            E[r:r + n, self.ix[j + 1]] = np.eye(n)
            E[r:r + n, self.ix[j]] = -Ad
            E[r:r + n, self.iu[j]] = -Bd
        self.A_eq = E.tocsc()
        # |u_j| <= 10 as bounds (the adapters of the solvers without bounds make them rows)
        self.z_lo = np.full(nz, -np.inf)
        self.z_hi = np.full(nz, np.inf)
        self.z_lo[self.iu.ravel()] = -U_MAX
        self.z_hi[self.iu.ravel()] = U_MAX

    def b_eq(self, x0: np.ndarray) -> np.ndarray:
        b = np.zeros(self.n * (self.N + 1))
        b[:self.n] = x0
        return b

    def condensed_data(self, x0: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """f, lower, upper of the condensed QP at x0."""
        shift = self.qp.D_con @ x0
        return self.qp.F @ x0, self.qp.lo - shift, self.qp.hi - shift

    def u_of_v(self, x0: np.ndarray, v: np.ndarray) -> np.ndarray:
        return (np.einsum("jab,b->ja", self.qp.Phi_u, x0)
                + np.einsum("jab,b->ja", self.qp.S_u, v)).ravel()

    def cost_condensed(self, x0: np.ndarray, v: np.ndarray) -> float:
        qp = self.qp
        return float(0.5 * v @ qp.H @ v + (qp.F @ x0) @ v + x0 @ qp.C @ x0)

    def cost_sparse(self, z: np.ndarray) -> float:
        return float(0.5 * z @ (self.P_sparse @ z))


def closed_loop_states(prob: Problem, offset: float) -> np.ndarray:
    mpc = PeriodicLinearMPC(prob.plant, prob.Q, prob.R, horizon=N_P * DELTA, delta=DELTA,
                            constraints=prob.cons, terminal=prob.term)
    res = simulate(prob.plant, mpc, [offset, 0.0, 0.0, 0.0], 30.0)
    if not res.completed or res.failures:
        raise SystemExit(f"the closed loop from cart offset {offset} did not complete")
    states = np.array([d["x"] for d in res.decisions])
    if np.linalg.norm(states[-1]) > 1e-3:
        raise SystemExit(f"the closed loop from cart offset {offset} does not converge")
    return states


# ---- the candidates -----------------------------------------------------------------------
class Candidate:
    """One solver in one formulation: ``setup()`` once, ``load(x0)`` (untimed: the parametric
    data), ``step(data)`` (timed: update + solve), ``ok()`` / ``status_text()``,
    ``result(x0)`` -> (u, J)."""

    name = ""
    formulation = ""
    note = ""

    def __init__(self, prob: Problem) -> None:
        self.prob = prob

    def setup(self) -> None:
        raise NotImplementedError

    def load(self, x0: np.ndarray) -> Any:
        raise NotImplementedError

    def step(self, data: Any) -> None:
        raise NotImplementedError

    def ok(self) -> bool:
        raise NotImplementedError

    def status_text(self) -> str:
        raise NotImplementedError

    def result(self, x0: np.ndarray) -> tuple[np.ndarray, float]:
        raise NotImplementedError


class Adapter(Candidate):
    """One formulation solved by the library's adapter ``solver`` (apmpc.numerics.solvers)."""

    solver = ""
    options: ClassVar[dict] = {}

    def problem(self) -> QP:
        raise NotImplementedError

    def setup(self) -> None:
        self.adapter = make_solver(self.problem(), self.solver, self.options)

    def step(self, data: dict) -> None:
        self.adapter.update(**data)
        self.out: SolverResult = self.adapter.solve()

    def ok(self) -> bool:
        return self.out.status == "optimal"

    def status_text(self) -> str:
        return f"{self.out.message} ({self.out.code})"


class Condensed(Adapter):
    """The condensed QP: dense H, A_con; the state enters f and the ends of the rows."""

    formulation = "condensed"

    def problem(self) -> QP:
        qp = self.prob.qp
        return QP(qp.H, np.zeros(qp.H.shape[0]), qp.A_con, qp.lo, qp.hi)

    def load(self, x0: np.ndarray) -> dict:
        f, lo, hi = self.prob.condensed_data(x0)
        return {"f": f, "lo": lo, "hi": hi}

    def result(self, x0):
        v = np.asarray(self.out.x, float)
        return self.prob.u_of_v(x0, v), self.prob.cost_condensed(x0, v)


class Sparse(Adapter):
    """States as variables: the dynamics and x_0 = x(t_k) as rows with lo = hi (only the x_0
    ends depend on the state), |u_j| <= 10 as bounds."""

    formulation = "sparse"

    def problem(self) -> QP:
        p = self.prob
        self.b0 = p.b_eq(np.zeros(p.n))
        return QP(p.P_sparse, np.zeros(p.nz), p.A_eq, self.b0, self.b0, p.z_lo, p.z_hi)

    def load(self, x0: np.ndarray) -> dict:
        b = self.b0.copy()
        b[:self.prob.n] = x0
        return {"lo": b, "hi": b}

    def result(self, x0):
        z = np.asarray(self.out.x, float)
        return z[self.prob.iu.ravel()], self.prob.cost_sparse(z)


# OSQP: the adapter's defaults, with the iteration budget this benchmark has always used
OSQP_OPTIONS = {"max_iter": 20_000}
PIQP_OPTIONS = {"num_threads": 1}


class DAQP(Condensed):
    name, solver = "DAQP", "daqp"
    note = "daqp.Model: setup once, update(f, bupper, blower), solve (keeps its working set)"


class OSQPCondensed(Condensed):
    name, solver, options = "OSQP", "osqp", OSQP_OPTIONS
    note = "dense H (full upper triangle), A_con as CSC; update(q, l, u); warm_starting, polishing"


class OSQPSparse(Sparse):
    name, solver, options = "OSQP", "osqp", OSQP_OPTIONS
    note = "states as variables, |u| <= 10 as rows; update(l, u); warm_starting, polishing"


class PIQPDense(Condensed):
    name, solver, options = "PIQP", "piqp", PIQP_OPTIONS
    note = "piqp.DenseSolver, G = A_con with h_l, h_u; update(c, h_l, h_u); IPM, no warm start"


class PIQPSparse(Sparse):
    name, solver, options = "PIQP", "piqp", PIQP_OPTIONS
    note = "piqp.SparseSolver, A z = b (dynamics), |u| <= 10 as x_l, x_u; update(b); IPM"


class ClarabelCondensed(Condensed):
    name, solver = "Clarabel", "clarabel"
    note = "[A_con; -A_con] v + s = [hi; -lo], s >= 0; solver.update(q, b); IPM, no warm start"


class ClarabelSparse(Sparse):
    name, solver = "Clarabel", "clarabel"
    note = "dynamics in the zero cone, |u| <= 10 as 200 nonnegative rows; solver.update(b); IPM"


class HiGHSCondensed(Condensed):
    name, solver = "HiGHS", "highs"
    note = ("highspy QP (active set): changeColsCost + changeRowsBounds, run; the adapter's "
            "inactive bounds |v| <= 1e6; no hot start (same iterations when re-solved)")


class CVXPYSparse(Candidate):
    name, formulation = "CVXPY+Clarabel", "sparse"
    note = ("cp.Parameter x0, per-stage quad_form costs, vectorised dynamics; "
            "problem.solve(solver=CLARABEL, warm_start=True); timed: the whole solve call")
    inner = False

    def setup(self) -> None:
        p = self.prob
        n, m, N = p.n, p.m, p.N
        self.x0 = cp.Parameter(n)
        self.x = cp.Variable((N + 1, n))
        self.u = cp.Variable((N, m))
        cost = sum(cp.quad_form(cp.hstack([self.x[j], self.u[j]]), p.Gamma) for j in range(N))
        cost += cp.quad_form(self.x[N], p.term.P)
        constraints = [self.x[0] == self.x0,
                       p.Ad @ self.x[:-1].T + p.Bd @ self.u.T == self.x[1:].T,
                       self.u >= -U_MAX, self.u <= U_MAX]
        self.problem = cp.Problem(cp.Minimize(cost), constraints)
        assert self.problem.is_dpp()
        self.x0.value = np.zeros(n)
        self.problem.solve(**self.kwargs())       # the DPP compilation happens here

    @staticmethod
    def kwargs() -> dict:
        # warm_start=True: CVXPY re-uses its cached Clarabel solver through solver.update
        return {"solver": cp.CLARABEL, "warm_start": True, "tol_gap_abs": TOL,
                "tol_gap_rel": TOL, "tol_feas": TOL, "max_threads": 1,
                "direct_solve_method": "qdldl"}

    def load(self, x0):
        return (x0,)

    def step(self, data: tuple) -> None:
        self.x0.value = data[0]
        self.problem.solve(**self.kwargs())

    def ok(self) -> bool:
        return self.problem.status == cp.OPTIMAL

    def status_text(self) -> str:
        return str(self.problem.status)

    def result(self, x0):
        z = np.zeros(self.prob.nz)
        z[self.prob.ix.ravel()] = self.x.value.ravel()
        z[self.prob.iu.ravel()] = self.u.value.ravel()
        return z[self.prob.iu.ravel()], self.prob.cost_sparse(z)

    def inner_time(self) -> float:
        return float(self.problem.solver_stats.solve_time)


CANDIDATES = [DAQP, OSQPCondensed, OSQPSparse, PIQPDense, PIQPSparse, ClarabelCondensed,
              ClarabelSparse, HiGHSCondensed, CVXPYSparse]


# ---- the measurement ----------------------------------------------------------------------
class Record:
    """Per-candidate, per-sequence samples and agreement with DAQP."""

    def __init__(self) -> None:
        self.samples: list[np.ndarray] = []
        self.inner: list[np.ndarray] = []
        self.du = 0.0
        self.du0 = 0.0
        self.dJ = 0.0
        self.viol = 0.0
        self.failures = 0           # over all sweeps
        self.failed: set[int] = set()   # decisions that failed at least once
        self.statuses: dict[str, int] = {}  # status of the failed solves


@contextmanager
def muted():
    """Send the C-level stdout to /dev/null (OSQP prints "Polishing not needed ..." even with
    verbose off).  Set up once around whole sweeps, never inside a timed region."""
    sys.stdout.flush()
    fd = os.dup(1)
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 1)
            yield
    finally:
        os.dup2(fd, 1)
        os.close(fd)


def sweep(cand: Candidate, data: list[tuple], states: np.ndarray, rec: Record,
          ref: list[tuple[np.ndarray, float]] | None, timed: bool
          ) -> list[tuple[np.ndarray, float]]:
    """One pass of ``cand`` through the sequence; returns its (u, J) per decision."""
    times = np.empty(len(data))
    inner = np.empty(len(data))
    is_cvxpy = isinstance(cand, CVXPYSparse)
    out = []
    perf = time.perf_counter
    gc.disable()
    try:
        for k, d in enumerate(data):
            t0 = perf()
            cand.step(d)
            times[k] = perf() - t0
            if is_cvxpy:
                inner[k] = cand.inner_time()
            if not cand.ok():
                rec.failures += 1
                rec.failed.add(k)
                st = cand.status_text()
                rec.statuses[st] = rec.statuses.get(st, 0) + 1
                out.append((np.full(cand.prob.N * cand.prob.m, np.nan), np.nan))
                continue
            u, J = cand.result(states[k])
            out.append((u, J))
            rec.viol = max(rec.viol, float(np.max(np.abs(u))) - U_MAX)
            if ref is not None:
                u_ref, J_ref = ref[k]
                rec.du = max(rec.du, float(np.max(np.abs(u - u_ref))))
                rec.du0 = max(rec.du0, float(np.max(np.abs(u[0] - u_ref[0]))))
                rec.dJ = max(rec.dJ, abs(J - J_ref) / max(J_ref, J_FLOOR))
    finally:
        gc.enable()
    if timed:
        rec.samples.append(times)
        if is_cvxpy:
            rec.inner.append(inner)
    return out


def stats_us(per_decision: np.ndarray) -> dict[str, float]:
    return {"median_us": 1e6 * float(np.median(per_decision)),
            "p90_us": 1e6 * float(np.percentile(per_decision, 90)),
            "max_us": 1e6 * float(per_decision.max())}


def nproc() -> int:
    try:
        return int(subprocess.run(["nproc"], capture_output=True, text=True, check=True).stdout)
    except (OSError, ValueError, subprocess.CalledProcessError):
        return len(os.sched_getaffinity(0))


def measure(prob: Problem, seqs: dict[str, np.ndarray], quick: bool) -> dict:
    """Set up, warm up, sweep; returns everything the report needs."""
    # per-candidate budget of timed sweeps (s) and the bounds on their number
    budget, min_reps, max_reps = (1.0, 1, 3) if quick else (12.0, 2, 40)
    cands = [cls(prob) for cls in CANDIDATES]
    setup_s = {}
    for c in cands:
        t0 = time.perf_counter()
        c.setup()
        setup_s[c] = time.perf_counter() - t0
    records = {c: {s: Record() for s in seqs} for c in cands}
    data = {c: {s: [c.load(x0) for x0 in x] for s, x in seqs.items()} for c in cands}
    daqp_c = cands[0]
    # warm-up: a few solves per sequence, then DAQP's untimed reference sweep
    for c in cands:
        for s in seqs:
            for d in data[c][s][:WARMUP]:
                c.step(d)
    refs = {s: sweep(daqp_c, data[daqp_c][s], x, Record(), None, timed=False)
            for s, x in seqs.items()}
    # round 0 (timed) for everyone gives the sweep time that fixes the number of sweeps
    reps: dict[Candidate, int] = {}
    t_start = time.perf_counter()
    r = 0
    while r == 0 or r < max(reps.values()):
        for c in cands:
            if r and r >= reps[c]:
                continue
            t0 = time.perf_counter()
            for s, x in seqs.items():
                sweep(c, data[c][s], x, records[c][s], refs[s], timed=True)
            if r == 0:
                reps[c] = int(np.clip(budget // (time.perf_counter() - t0), min_reps, max_reps))
        r += 1
    return {"cands": cands, "setup_s": setup_s, "records": records, "refs": refs,
            "reps": reps, "timed_s": time.perf_counter() - t_start}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer timed sweeps (~30 s)")
    ap.add_argument("--offset", type=float, default=10.0,
                    help="cart offset of the second sequence (default 10)")
    ap.add_argument("--out", type=Path,
                    default=Path(__file__).parent / "results" / "qp_solvers.json")
    args = ap.parse_args()
    t_all = time.perf_counter()

    prob = Problem()
    seqs = {"x0=1": closed_loop_states(prob, 1.0),
            f"x0={args.offset:g}": closed_loop_states(prob, args.offset)}
    H = prob.qp.H
    print(f"Example 3.2, pattern 1: condensed {H.shape[0]} variables x "
          f"{prob.qp.A_con.shape[0]} dense rows (H = {H[0, 0]:.4g} I up to "
          f"{np.abs(H - np.diag(np.diag(H))).max():.0e}: K, P_f are the sampled-data LQR); "
          f"sparse {prob.nz} variables, {prob.A_eq.shape[0]} equalities + "
          f"{prob.N * prob.m} bounds", flush=True)

    with muted():
        m = measure(prob, seqs, args.quick)
    cands, records, refs, reps = m["cands"], m["records"], m["refs"], m["reps"]
    active = {s: int(sum(np.any(np.abs(u) > U_MAX - 1e-7) for u, _ in refs[s])) for s in seqs}
    S_u = prob.qp.S_u.reshape(prob.N * prob.m, -1)      # u = Phi_u x0 + S_u v
    v_max = max(float(np.max(np.abs(np.linalg.solve(S_u, u - prob.u_of_v(x0, 0 * u)))))
                for s in seqs for (u, _), x0 in zip(refs[s], seqs[s], strict=True))

    # ---- report ----------------------------------------------------------------------------
    rows = []
    for s in seqs:
        daqp_med = float(np.median(np.median(records[cands[0]][s].samples, axis=0)))
        for c in cands:
            rec = records[c][s]
            variants = [(c.name, np.median(np.array(rec.samples), axis=0))]
            if rec.inner:
                variants.append(("  Clarabel inside CVXPY", np.median(np.array(rec.inner),
                                                                       axis=0)))
            for label, times in variants:
                st = stats_us(times)
                flag = ("FAILED" if rec.failures else
                        "ok" if rec.du <= AGREE_OK["du"] and rec.dJ <= AGREE_OK["dJ"] else
                        "close" if rec.du <= AGREE_CLOSE["du"] and rec.dJ <= AGREE_CLOSE["dJ"]
                        else "DISAGREES")
                rows.append({"sequence": s, "solver": label, "formulation": c.formulation,
                             **st, "max_raw_us": 1e6 * float(np.max(rec.samples)),
                             "ratio_to_daqp": 1e-6 * st["median_us"] / daqp_med,
                             "max_abs_du": rec.du, "max_abs_du0": rec.du0,
                             "max_rel_dJ": rec.dJ, "max_bound_violation": max(rec.viol, 0.0),
                             "failed_solves": rec.failures,
                             "failed_decisions": sorted(rec.failed),
                             "failed_statuses": rec.statuses, "agreement": flag,
                             "reps": reps[c], "setup_ms": 1e3 * m["setup_s"][c],
                             "note": c.note})

    facts = machine()
    facts["nproc"] = nproc()
    hdr = (f"{'solver':<24} {'form':<9} {'median us':>10} {'p90':>9} {'max':>9} {'ratio':>7} "
           f"{'max|du|':>8} {'max|du0|':>8} {'max dJ':>8} {'reps':>4}  agreement")
    for s in seqs:
        print(f"\n== sequence {s}: {len(seqs[s])} decisions, |u| = {U_MAX:g} active in "
              f"{active[s]} ==")
        print(hdr)
        for row in rows:
            if row["sequence"] != s:
                continue
            flag = row["agreement"]
            if row["failed_solves"]:
                dec = row["failed_decisions"]
                flag += (f" ({row['failed_solves']} solves {row['failed_statuses']}, "
                         f"decisions {dec[:8]}{' ...' if len(dec) > 8 else ''})")
            print(f"{row['solver']:<24} {row['formulation']:<9} {row['median_us']:>10.1f} "
                  f"{row['p90_us']:>9.1f} {row['max_us']:>9.1f} "
                  f"{row['ratio_to_daqp']:>7.1f} {row['max_abs_du']:>8.1e} "
                  f"{row['max_abs_du0']:>8.1e} {row['max_rel_dJ']:>8.1e} {row['reps']:>4}  "
                  f"{flag}")
    print("\ntimes: per decision the median over its sweeps, then median / p90 / max "
          "over the decisions; ratio = median / DAQP's median (same sequence, same process)\n"
          "du = max |u - u_daqp| over decisions, sweeps and the 100 inputs (du0: first input "
          f"only); dJ = max |J - J_daqp| / max(J_daqp, {J_FLOOR:g})\n"
          f"agreement: ok if du <= {AGREE_OK['du']:g} and dJ <= {AGREE_OK['dJ']:g}, close if "
          f"du <= {AGREE_CLOSE['du']:g} and dJ <= {AGREE_CLOSE['dJ']:g}, else DISAGREES; FAILED "
          "if a solve did not report success (those are timed but left out of du, dJ)")
    print("set-up (once), ms: " + ", ".join(
        f"{c.name} {c.formulation} {1e3 * m['setup_s'][c]:.1f}" for c in cands))
    print(f"largest |v| of DAQP's solutions {v_max:.3g} (HiGHS column bounds "
          f"{HiGHSSolver.FREE_BOUND:g} inactive)")
    total = time.perf_counter() - t_all
    print(f"timed sweeps {m['timed_s']:.1f} s, whole run {total:.1f} s")
    print("machine: python {python}, nproc {nproc}, {platform}".format(**facts))
    print("versions: " + ", ".join(f"{k} {v}" for k, v in facts["versions"].items()))

    result = {"problem": {"example": "3.2", "pattern": 1, "N_p": N_P, "delta": DELTA,
                          "u_max": U_MAX, "terminal_constraint": "dropped",
                          "condensed": {"variables": int(H.shape[0]),
                                        "rows": int(prob.qp.A_con.shape[0])},
                          "sparse": {"variables": int(prob.nz),
                                     "equalities": int(prob.A_eq.shape[0]),
                                     "bounds": int(prob.N * prob.m)}},
              "sequences": {s: {"x0": seqs[s][0].tolist(), "decisions": len(seqs[s]),
                                "decisions_with_active_bound": active[s]} for s in seqs},
              "tolerance": TOL,
              "agreement_thresholds": {"ok": AGREE_OK, "close": AGREE_CLOSE,
                                       "dJ_denominator_floor": J_FLOOR},
              "warmup_solves_per_sequence": WARMUP, "quick": args.quick,
              "timed_seconds": m["timed_s"], "total_seconds": total, "rows": rows,
              "machine": facts}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
