"""Problem 4.1 (and the variable-horizon Problem 5.1): the continuous-time OCP of a nonlinear
plant, by direct multiple shooting in CasADi.

The horizon [0, T] is cut into N shooting intervals of length h = T / N.  The input is either

* ``"hold"`` -- constant on each interval (u_0..u_{N-1}), or
* ``"linear"`` -- linear between the node values u_0..u_N (first-order hold), so that its slope
  exists and the bound ||du/dt|| <= K_u of (4.7) is the constraint
  ||u_{j+1} - u_j|| <= K_u h on every interval (thesis-notes, Chapter 4).

On each interval the state and the running cost int F(x, u) (F of (4.3)) are integrated by
``substeps`` steps of the classical Runge-Kutta method; the states at the nodes are decision
variables tied by continuity constraints.  The input bounds hold at the nodes and therefore on
the whole (piecewise linear) input; state bounds are imposed at the nodes.  The terminal
constraint is V_f(x_N) = x_N' P x_N <= level_f ((4.6), (5.11)).

How it is solved fast (``benchmarks/ocp_unicycle.py`` has the measurements):

* **Structured derivatives.**  The NLP is separable by interval, so its derivatives are built
  from one interval's: the Jacobian of the RK4 map Phi(x_j, u_j, u_{j+1}) and the (upper
  triangle of the) Hessian of sigma q_j - lambda_j' Phi_j, both small exact SX expressions, are
  evaluated on all N intervals and scattered into the sparse Jacobian / Lagrangian Hessian of the
  NLP (the slope, terminal and polytope constraints add their closed-form blocks).  IPOPT gets
  these as its ``grad_f``, ``jac_g`` and ``hess_lag``; no AD of the full NLP graph is needed.
* **Compiled and cached** (``jit=True``).  These functions (the N intervals as a loop, not
  inlined) are generated as C, compiled once with the system C compiler (``$CC``, gcc, cc or
  clang; ``-O2``) into a shared library whose name is the hash of the generated code, kept in
  ``$APMPC_CACHE_DIR/ocp`` (default ``~/.cache/apmpc/ocp``), and loaded with
  ``casadi.external``; a second construction of the same problem loads the library.  Without a
  working compiler the same functions run in CasADi's virtual machine (SX, inlined).
* **Primal-dual warm start.**  :meth:`ContinuousOCP.warm_start` shifts the previous solution's
  states, inputs *and* multipliers (continuity constraints, bounds, slope, polytope and
  terminal constraints) by the elapsed time; the next solve starts IPOPT from that primal-dual
  point (``warm_start_init_point``, mu_init = 1e-6 with the adaptive barrier update, bound
  pushes 1e-9: ``_IPOPT_WARM``) and typically needs 2-5 iterations instead of 14.
* **Attempts.**  A solve without multipliers (the first of a loop, or after :meth:`reset`)
  starts with the adaptive barrier update (``_IPOPT_COLD``: about half the iterations from a
  poor guess).  An attempt that does not succeed is repeated with IPOPT's defaults from the
  same primal guess -- the formulation's original behaviour -- so the faster settings never
  lose a solution the default ones find (``OCPSolution.raw["attempts"]``, ``counters``).
* The solver and the fine-grid function are called through CasADi's buffer interface on
  numpy arrays (the DM conversions of a plain call cost about 0.3 ms per solve).

The horizon T is a parameter, so Problem 5.1's shrinking horizon re-uses the same solver.  The
solution carries the state, input and cumulative cost on the fine grid of all RK sub-steps
(``OCPSolution``), so u*(t), x*(t) and int_0^t F(x*, u*) can be evaluated at any t.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike

from .._validation import Array
from ..errors import InfeasibleProblem, SolverFailure
from ..models.constraints import Constraints

Parametrization = Literal["hold", "linear"]
Derivatives = Literal["structured", "ad"]

_IPOPT_DEFAULTS: dict[str, Any] = {
    "ipopt.print_level": 0,
    "ipopt.sb": "yes",
    "print_time": False,
    "ipopt.tol": 1e-8,
    "ipopt.max_iter": 500,
}
# IPOPT's own final values are the solution; CasADi need not re-evaluate the gradient of the
# Lagrangian after the solve (it would need AD of the compiled functions).
_IPOPT_NO_REEVAL: dict[str, Any] = {
    "calc_lam_p": False, "calc_lam_x": False, "calc_f": False, "calc_g": False,
    "no_nlp_grad": True,
}
# First attempt of a solve without multipliers: IPOPT's adaptive barrier update needs about
# half the iterations of the monotone default from a poor guess (the first solve of a closed
# loop); a failure is repeated with IPOPT's defaults.
_IPOPT_COLD: dict[str, Any] = {"ipopt.mu_strategy": "adaptive"}
# Options of a solve started from a shifted primal-dual solution.
_IPOPT_WARM: dict[str, Any] = {
    "ipopt.warm_start_init_point": "yes",
    "ipopt.mu_strategy": "adaptive",
    "ipopt.mu_init": 1e-6,
    "ipopt.warm_start_bound_push": 1e-9,
    "ipopt.warm_start_bound_frac": 1e-9,
    "ipopt.warm_start_slack_bound_push": 1e-9,
    "ipopt.warm_start_slack_bound_frac": 1e-9,
    "ipopt.warm_start_mult_bound_push": 1e-9,
}
_SUCCESS = {"Solve_Succeeded", "Solved_To_Acceptable_Level"}
_INFEASIBLE = {"Infeasible_Problem_Detected", "Restoration_Failed"}
_CODE_VERSION = "1"        # bump when the generated functions change meaning


@dataclass
class OCPSolution:
    """Optimum of the continuous-time OCP from time 0 (relative to t_k).

    Attributes
    ----------
    cost : float
        J* = int_0^T F(x*, u*) + V_f(x*(T)).
    horizon : float
        T.
    nodes : ndarray, shape (N + 1,)
        Shooting-node times.
    x : ndarray, shape (N + 1, n)
        x* at the nodes.
    u : ndarray, shape (N + 1, m) ("linear") or (N, m) ("hold")
        The input's node values.
    t_fine, x_fine, cost_fine : ndarray
        Every RK sub-step: times, states and int_0^t F(x*, u*).
    parametrization : str
    status : str
        The solver's return status.
    iterations : int
        Solver iterations (of every attempt, when a warm solve was repeated cold).
    solve_time : float
        Wall time of the solver call(s).
    raw : dict
        ``w`` (the NLP variables), ``lam_g``, ``lam_x`` (multipliers), ``attempts`` (the
        solver attempts: "warm", "cold") and ``warm_duals`` (whether the first attempt started
        from shifted multipliers).
    costates : ndarray, shape (N + 1, n), optional
        lambda_j = dJ/dx_j, the sensitivity of the optimal cost-to-go to the state at node j:
        minus the multipliers of x_0 = x(t_k) (node 0, :attr:`value_gradient`) and of the
        shooting constraints x_{j+1} = phi_h(x_j, u_j) (nodes 1..N).
    """

    cost: float
    horizon: float
    nodes: Array
    x: Array
    u: Array
    t_fine: Array
    x_fine: Array
    cost_fine: Array
    parametrization: Parametrization
    status: str
    iterations: int
    solve_time: float
    raw: dict[str, Any] = field(default_factory=dict, repr=False)
    costates: Array | None = field(default=None, repr=False)

    def input_at(self, t: float | ArrayLike) -> Array:
        """u*(t) (t relative to the start of the horizon)."""
        t = np.clip(np.asarray(t, float), 0.0, self.horizon)
        if self.parametrization == "linear":
            return np.stack([np.interp(t, self.nodes, self.u[:, j])
                             for j in range(self.u.shape[1])], axis=-1)
        idx = np.clip(np.searchsorted(self.nodes, t, side="right") - 1, 0, self.u.shape[0] - 1)
        return self.u[idx]

    def state_at(self, t: float | ArrayLike) -> Array:
        """x*(t), linearly interpolated between the RK sub-steps."""
        t = np.clip(np.asarray(t, float), 0.0, self.horizon)
        return np.stack([np.interp(t, self.t_fine, self.x_fine[:, i])
                         for i in range(self.x_fine.shape[1])], axis=-1)

    @property
    def value_gradient(self) -> Array:
        """grad J*(x0): the sensitivity of the optimal cost to the initial state, from the
        multiplier of the constraint x(0) = x0 (the first n rows of g, X_0 - x0 = 0)."""
        n = self.x.shape[1]
        return -np.asarray(self.raw["lam_g"][:n], float)

    def running_cost(self, t: float | ArrayLike) -> Array:
        """int_0^t F(x*(s), u*(s)) ds."""
        return np.interp(np.clip(np.asarray(t, float), 0.0, self.horizon), self.t_fine,
                         self.cost_fine)


# ---- compiled code ---------------------------------------------------------------------------
def default_cache_dir() -> Path:
    """Where compiled OCP functions are kept: ``$APMPC_CACHE_DIR/ocp``, else
    ``$XDG_CACHE_HOME/apmpc/ocp``, else ``~/.cache/apmpc/ocp``."""
    base = os.environ.get("APMPC_CACHE_DIR")
    if base:
        return Path(base) / "ocp"
    xdg = os.environ.get("XDG_CACHE_HOME")
    return (Path(xdg) if xdg else Path.home() / ".cache") / "apmpc" / "ocp"


def _find_compiler() -> str | None:
    for cand in (os.environ.get("CC"), "gcc", "cc", "clang"):
        if cand and shutil.which(cand):
            return cand
    return None


def _compile_functions(functions: Sequence[ca.Function], cache_dir: Path | None,
                       flags: Sequence[str]) -> tuple[list[ca.Function], dict[str, Any]]:
    """Generate C for ``functions``, compile it into a shared library named by the hash of the
    code (reused when it exists) and load every function from it with ``casadi.external``."""
    compiler = _find_compiler()
    if compiler is None:
        raise RuntimeError("no C compiler found ($CC, gcc, cc, clang)")
    cg = ca.CodeGenerator("apmpc_ocp.c", {"with_header": False})
    for fn in functions:
        cg.add(fn)
    source = cg.dump()
    key = hashlib.sha256("\0".join([_CODE_VERSION, ca.__version__, compiler, *flags,
                                    source]).encode()).hexdigest()[:24]
    directory = Path(cache_dir) if cache_dir is not None else default_cache_dir()
    try:
        directory.mkdir(parents=True, exist_ok=True)
    except OSError:
        directory = Path(tempfile.gettempdir()) / f"apmpc-ocp-{os.getuid()}"
        directory.mkdir(parents=True, exist_ok=True)
    library = directory / f"ocp-{key}.so"
    info: dict[str, Any] = {"library": str(library), "compiler": compiler,
                            "flags": list(flags), "cached": library.is_file(),
                            "compile_time": 0.0}
    if not library.is_file():
        t0 = time.perf_counter()
        with tempfile.TemporaryDirectory(dir=directory) as tmp:
            src = Path(tmp) / "apmpc_ocp.c"
            src.write_text(source)
            out = Path(tmp) / library.name
            res = subprocess.run([compiler, *flags, "-fPIC", "-shared", str(src), "-o", str(out),
                                  "-lm"], capture_output=True, text=True, check=False)
            if res.returncode != 0 or not out.is_file():
                raise RuntimeError(f"{compiler} failed: {res.stderr.strip()[:500]}")
            os.replace(out, library)                # atomic: concurrent builds are safe
        info["compile_time"] = time.perf_counter() - t0
    return [ca.external(fn.name(), str(library)) for fn in functions], info


class _FastCall:
    """Evaluate a CasADi Function on numpy arrays through its buffer interface: no conversion
    to and from DM (which costs more than a compiled evaluation of the NLP functions)."""

    def __init__(self, fn: ca.Function):
        self.fn = fn
        self.names_in, self.names_out = fn.name_in(), fn.name_out()
        self._default = [fn.default_in(i) for i in range(fn.n_in())]
        self._in = [np.zeros(fn.nnz_in(i)) for i in range(fn.n_in())]
        self._out = [np.zeros(fn.nnz_out(i)) for i in range(fn.n_out())]
        self._buf, self._trigger = fn.buffer()
        for i, a in enumerate(self._in):
            self._buf.set_arg(i, memoryview(a))
        for i, a in enumerate(self._out):
            self._buf.set_res(i, memoryview(a))

    def __call__(self, **kwargs: Any) -> dict[str, Array]:
        for i, name in enumerate(self.names_in):
            value = kwargs.get(name)
            self._in[i][:] = self._default[i] if value is None else np.ravel(value)
        self._trigger()
        return {name: out.copy() for name, out in zip(self.names_out, self._out, strict=True)}

    def stats(self) -> dict[str, Any]:
        return self._buf.stats()


# ---- the problem -----------------------------------------------------------------------------
class _Scatter:
    """Triplets (row, col, k) meaning "entry (row, col) of a sparse matrix gets value k" of a
    value vector; the matrix is M @ values with a constant 0/1 matrix M (duplicates add up)."""

    def __init__(self) -> None:
        self.rows: list[Array] = []
        self.cols: list[Array] = []
        self.src: list[Array] = []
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


class ContinuousOCP:
    """The OCP of Problem 4.1 built once and solved repeatedly from different states.

    Parameters
    ----------
    model : LinearModel or NonlinearModel
        Provides ``casadi_function`` f(x, u).
    Q, R : array_like
        Stage cost F = x'Qx + u'Ru (4.3).
    P : array_like or None
        Terminal cost V_f = x'Px (None: no terminal cost, as in (5.4)).
    horizon : float
        Default horizon T (a different one may be passed to :meth:`solve`).
    intervals : int
        Number N of shooting intervals.
    constraints : Constraints, optional
        Input bounds, state bounds (at the nodes) and the slope bound du_max (K_u).
    terminal_weight, terminal_level : array_like, float, optional
        Terminal constraint x_N' W x_N <= level (W defaults to P).
    parametrization : {"hold", "linear"}
        Piecewise-constant or piecewise-linear input ("linear" is required by du_max).
    substeps : int
        RK4 steps per shooting interval.
    solver : str
        CasADi nlpsol plugin (default "ipopt").  The structured derivatives, the compiled code
        and the primal-dual warm start are used with IPOPT; another plugin gets the same NLP
        with CasADi's own derivatives.
    solver_options : dict, optional
        Options passed to ``casadi.nlpsol`` (merged with quiet IPOPT defaults); they apply to
        every attempt (an ``ipopt.mu_strategy`` given here replaces the adaptive first attempt).
    derivatives : {"structured", "ad"}
        "structured" (default): the interval-wise exact derivatives described in the module
        docstring; "ad": CasADi's AD of the whole inlined NLP (the original formulation, slower).
    jit : bool
        Compile the structured NLP functions to C (default True; cached, see
        :func:`default_cache_dir`).  Falls back silently to CasADi's virtual machine when no
        compiler is available or compilation fails (``jit_info`` says why).
    jit_flags : sequence of str
        Compiler flags (default ``("-O2",)``).
    jit_cache : str or Path, optional
        Directory of the compiled libraries (default :func:`default_cache_dir`).
    warm_start_duals : bool
        Warm-start the multipliers too (default True): :meth:`warm_start` shifts the previous
        multipliers and the next solve uses IPOPT's warm-start initialisation.  False: only the
        primal guess is shifted and IPOPT initialises as for a cold start.
    warm_start_options : dict, optional
        IPOPT options of warm-started solves, over ``solver_options`` and ``_IPOPT_WARM``
        (warm_start_init_point, adaptive mu, mu_init 1e-6, bound pushes 1e-9).

    Attributes
    ----------
    jit_active : bool
        Whether compiled code is in use.
    jit_info : dict
        The library, compiler, flags, whether it came from the cache, compile time, or the
        reason compilation was skipped.
    build_time : float
        Wall time of the construction (including a compilation).
    counters : dict
        Solves, solves started from shifted multipliers ("warm") and attempts repeated with
        IPOPT's defaults ("fallbacks").
    """

    def __init__(self, model: Any, Q: ArrayLike, R: ArrayLike, P: ArrayLike | None, *,
                 horizon: float, intervals: int, constraints: Constraints | None = None,
                 terminal_weight: ArrayLike | None = None, terminal_level: float | None = None,
                 parametrization: Parametrization = "hold", substeps: int = 4,
                 solver: str = "ipopt", solver_options: dict[str, Any] | None = None,
                 derivatives: Derivatives = "structured", jit: bool = True,
                 jit_flags: Sequence[str] = ("-O2",), jit_cache: str | os.PathLike | None = None,
                 warm_start_duals: bool = True,
                 warm_start_options: dict[str, Any] | None = None):
        t_build = time.perf_counter()
        self.model = model
        self.n, self.m = model.n, model.m
        self.Q = np.asarray(Q, float)
        self.R = np.asarray(R, float)
        self.P = None if P is None else np.asarray(P, float)
        self.horizon = float(horizon)
        self.N = int(intervals)
        self.constraints = constraints or Constraints(self.n, self.m)
        if self.constraints.du_max is not None and parametrization != "linear":
            raise ValueError("a slope bound du_max needs the piecewise-linear parametrization")
        if derivatives not in ("structured", "ad"):
            raise ValueError(f"derivatives must be 'structured' or 'ad', got {derivatives!r}")
        self.parametrization = parametrization
        self.substeps = int(substeps)
        self.W = (self.P if terminal_weight is None else np.asarray(terminal_weight, float))
        self.terminal_level = terminal_level
        if terminal_level is not None and self.W is None:
            raise ValueError("a terminal constraint needs a terminal weight")
        self.solver_name = solver
        self.derivatives = derivatives if solver == "ipopt" else "ad"
        self._user_options = dict(solver_options or {})
        opts = dict(_IPOPT_DEFAULTS) if solver == "ipopt" else {}
        opts.update(self._user_options)
        self.solver_options = opts
        self.warm_start_duals = bool(warm_start_duals) and solver == "ipopt"
        self.warm_start_options = {**_IPOPT_WARM, **(warm_start_options or {})}
        self.jit_requested = bool(jit)
        self.jit_active = False
        self.jit_info: dict[str, Any] = {}
        self.counters = {"solves": 0, "warm": 0, "fallbacks": 0}
        self._fast_calls: dict[int, tuple[ca.Function, _FastCall | None]] = {}
        self._layout()
        self._build(tuple(jit_flags), jit_cache)
        self._warm: dict[str, Any] | None = None
        self.build_time = time.perf_counter() - t_build

    # ---- construction ----------------------------------------------------------------------
    def _layout(self) -> None:
        """Index maps of the NLP variables w = [vec(X); vec(U)] and constraint rows."""
        n, m, N = self.n, self.m, self.N
        linear = self.parametrization == "linear"
        self._nu_nodes = nu = N + 1 if linear else N
        self._nx, self._nu = n * (N + 1), m * nu
        self._nz = n + (2 * m if linear else m)
        ix = np.arange(self._nx).reshape(N + 1, n)
        iu = self._nx + np.arange(self._nu).reshape(nu, m)
        self._ix, self._iu = ix, iu
        # the stage vector z_j = (x_j, u_j[, u_{j+1}]) of interval j in w
        self._zidx = np.array([np.concatenate([ix[j], iu[j], iu[j + 1]]) if linear
                               else np.concatenate([ix[j], iu[j]]) for j in range(N)])
        c = self.constraints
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
        if c.X is not None:
            block("X", c.X[1].size * N)
        if self.terminal_level is not None:
            block("terminal", 1)
        self._rows, self._ng = rows, r
        lbg, ubg = np.zeros(r), np.zeros(r)
        if "slope" in rows:
            lbg[rows["slope"]] = -np.inf          # ubg = (K_u h)^2 is set per solve
        if "U" in rows:
            lbg[rows["U"]], ubg[rows["U"]] = -np.inf, np.tile(c.U[1], nu)
        if "X" in rows:
            lbg[rows["X"]], ubg[rows["X"]] = -np.inf, np.tile(c.X[1], N)
        if "terminal" in rows:
            lbg[rows["terminal"]], ubg[rows["terminal"]] = -np.inf, self.terminal_level
        self._lbg, self._ubg = lbg, ubg
        lbx = np.concatenate([np.tile(c.x_min, N + 1), np.tile(c.u_min, nu)])
        ubx = np.concatenate([np.tile(c.x_max, N + 1), np.tile(c.u_max, nu)])
        lbx[:n], ubx[:n] = -np.inf, np.inf          # x_0 is fixed by the equality
        self._lbx, self._ubx = lbx, ubx

    def _interval(self) -> dict[str, Any]:
        """One shooting interval in SX: RK4 on [x; cost] with u(s) = ua + (ub - ua) s / h."""
        n, m, S = self.n, self.m, self.substeps
        linear = self.parametrization == "linear"
        f = self.model.casadi_function
        Q, R = ca.DM(self.Q), ca.DM(self.R)
        z = ca.SX.sym("z", self._nz)
        hs = ca.SX.sym("h")
        xs, ua = z[:n], z[n:n + m]
        ub = z[n + m:] if linear else ua
        dts = hs / S

        def u_at(s: Any) -> Any:
            return ua + (ub - ua) * s / hs

        def rhs(x: Any, u: Any) -> tuple[Any, Any]:
            return f(x, u), ca.bilin(Q, x, x) + ca.bilin(R, u, u)

        xk, qk = xs, ca.SX(0)
        traj_x, traj_q = [xs], [ca.SX(0)]
        for i in range(S):
            s0, s1 = i * dts, (i + 1) * dts
            sm = 0.5 * (s0 + s1)
            k1, l1 = rhs(xk, u_at(s0))
            k2, l2 = rhs(xk + 0.5 * dts * k1, u_at(sm))
            k3, l3 = rhs(xk + 0.5 * dts * k2, u_at(sm))
            k4, l4 = rhs(xk + dts * k3, u_at(s1))
            xk = xk + dts / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
            qk = qk + dts / 6 * (l1 + 2 * l2 + 2 * l3 + l4)
            traj_x.append(xk)
            traj_q.append(qk)
        return {"z": z, "h": hs, "xe": xk, "qe": qk, "traj_x": ca.horzcat(*traj_x),
                "traj_q": ca.horzcat(*traj_q)}

    def _functions(self, sym: type) -> dict[str, ca.Function]:
        """nlp (w, p) -> (f, g), grad_f, jac_g, hess_lag (IPOPT's signatures) and fine, from the
        interval's exact derivatives.  ``sym`` is ca.MX (a loop over the intervals, for code
        generation) or ca.SX (everything inlined, for CasADi's virtual machine)."""
        n, m, N = self.n, self.m, self.N
        iv = self._interval()
        z, hs, xe, qe = iv["z"], iv["h"], iv["xe"], iv["qe"]
        nz = self._nz
        lam = ca.SX.sym("lam", n)
        sig = ca.SX.sym("sigma")
        Jx = ca.jacobian(xe, z)
        Jq = ca.jacobian(qe, z)
        Hz = ca.triu(ca.hessian(sig * qe - ca.dot(lam, xe), z)[0])
        nzs = lambda e: ca.vertcat(*e.nonzeros()) if e.nnz() else ca.SX(0, 1)  # noqa: E731
        phi = ca.Function("apmpc_phi", [z, hs], [xe, qe])
        dphi = ca.Function("apmpc_dphi", [z, hs], [xe, qe, nzs(Jx), nzs(Jq)])
        d2phi = ca.Function("apmpc_d2phi", [z, hs, sig, lam], [nzs(Hz)])
        traj = ca.Function("apmpc_traj", [z, hs], [iv["traj_x"], iv["traj_q"]])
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

        w = sym.sym("w", self._nx + self._nu)
        p = sym.sym("p", n + 1)
        x0, T = p[:n], p[n]
        h = T / N
        Z = ca.reshape(w[self._zidx.ravel().tolist()], nz, N)
        Xm = ca.reshape(w[:self._nx], n, N + 1)
        Um = ca.reshape(w[self._nx:], m, self._nu_nodes)
        XN = Xm[:, N]
        c = self.constraints
        rows = self._rows
        Ps = None if self.P is None else 0.5 * (self.P + self.P.T)
        Ws = None if self.W is None else 0.5 * (self.W + self.W.T)
        D = Um[:, 1:] - Um[:, :-1] if "slope" in rows else None

        def cost_and_constraints(XE: Any, QE: Any) -> tuple[Any, Any]:
            f = ca.sum2(QE)
            if Ps is not None:
                f += ca.bilin(ca.DM(Ps), XN, XN)
            g = [Xm[:, 0] - x0, ca.vec(Xm[:, 1:] - XE)]
            if D is not None:
                g.append(ca.sum1(D * D).T if c.du_bounds is None else ca.vec(D * D))
            if "U" in rows:
                g.append(ca.vec(ca.mtimes(ca.DM(c.U[0]), Um)))
            if "X" in rows:
                g.append(ca.vec(ca.mtimes(ca.DM(c.X[0]), Xm[:, 1:])))
            if "terminal" in rows:
                g.append(ca.bilin(ca.DM(Ws), XN, XN))
            return f, ca.vertcat(*g)

        f, g = cost_and_constraints(*over_intervals(phi, Z, h))
        # the derivative functions evaluate the interval once for values and Jacobians
        XE, QE, JXv, JQv = over_intervals(dphi, Z, h)
        f_d, g_d = cost_and_constraints(XE, QE)
        nw, ng = self._nx + self._nu, self._ng
        zidx, ix, iu = self._zidx, self._ix, self._iu

        def local(sp: ca.Sparsity) -> tuple[Array, Array]:
            r, cc = sp.get_triplet()
            return np.asarray(r, int), np.asarray(cc, int)

        # gradient of f
        sc = _Scatter()
        _, jq_c = local(Jq.sparsity())
        sc.add(np.zeros(N * jq_c.size), zidx[:, jq_c].ravel(), ca.vec(JQv))
        if Ps is not None:
            sc.add(np.zeros(n), ix[N], 2 * ca.mtimes(ca.DM(Ps), XN))
        M, sp = sc.matrix((1, nw))
        grad = (ca.densify(ca.sparsity_cast(ca.mtimes(M, ca.vertcat(*sc.values)), sp).T)
                if M is not None else sym(nw, 1))
        # Jacobian of g
        sc = _Scatter()
        r0 = rows["gap"].start
        sc.add(np.arange(n), ix[0], ca.DM.ones(n))
        jx_r, jx_c = local(Jx.sparsity())
        sc.add((r0 + n * np.arange(N)[:, None] + jx_r).ravel(), zidx[:, jx_c].ravel(),
               -ca.vec(JXv))
        sc.add(r0 + np.arange(n * N), ix[1:].ravel(), ca.DM.ones(n * N))
        if "slope" in rows:
            rs = rows["slope"].start + (np.repeat(np.arange(N), m) if c.du_bounds is None
                                        else np.arange(m * N))
            sc.add(rs, iu[1:].ravel(), ca.vec(2 * D))
            sc.add(rs, iu[:-1].ravel(), ca.vec(-2 * D))
        for name, poly, idx in (("U", c.U, iu), ("X", c.X, ix[1:])):
            if name in rows:
                H = np.asarray(poly[0], float)
                hr, hc = np.nonzero(H)
                k = H.shape[0]
                blocks = np.arange(idx.shape[0])
                sc.add((rows[name].start + k * blocks[:, None] + hr).ravel(),
                       idx[:, hc].ravel(), ca.DM(np.tile(H[hr, hc], idx.shape[0])))
        if "terminal" in rows:
            sc.add(np.full(n, rows["terminal"].start), ix[N],
                   2 * ca.mtimes(ca.DM(Ws), XN))
        M, sp = sc.matrix((ng, nw))
        jac = ca.sparsity_cast(ca.mtimes(M, ca.vertcat(*sc.values)), sp)
        # Hessian of the Lagrangian (upper triangle)
        lam_f = sym.sym("lam_f")
        lam_g = sym.sym("lam_g", ng)
        LG = ca.reshape(lam_g[rows["gap"]], n, N)
        (HV,) = over_intervals(d2phi, Z, h, lam_f, LG)
        sc = _Scatter()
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
            if "terminal" in rows:
                term = term + 2 * lam_g[rows["terminal"].start] * ca.DM(Ws[tr, tc])
            sc.add(ix[N][tr], ix[N][tc], term)
        M, sp = sc.matrix((nw, nw), triu=True)
        hess = (ca.sparsity_cast(ca.mtimes(M, ca.vertcat(*sc.values)), sp) if M is not None
                else sym(sp))
        # the fine grid: x at every RK sub-step and the cumulative cost int_0^t F
        TX, TQ = over_intervals(traj, Z, h)
        S = self.substeps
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

    def _build(self, jit_flags: tuple[str, ...], jit_cache: Any) -> None:
        fns: dict[str, Any] | None = None
        if self.derivatives == "structured" and self.jit_requested:
            try:
                names = ("nlp", "grad_f", "jac_g", "hess_lag", "fine")
                mx = self._functions(ca.MX)
                compiled, info = _compile_functions([mx[k] for k in names], jit_cache,
                                                    jit_flags)
                fns = dict(zip(names, compiled, strict=True))
                self.jit_active, self.jit_info = True, info
            except Exception as exc:   # no compiler, unwritable cache, ...: run uncompiled
                self.jit_info = {"error": f"{type(exc).__name__}: {exc}"}
        elif self.jit_requested:
            self.jit_info = {"error": "compiled code needs derivatives='structured' and IPOPT"}
        if fns is None:
            fns = self._functions(ca.SX)
        self._fine_fn = fns["fine"]
        user = self._user_options
        if self.derivatives == "ad":
            w, p, f, g = fns["_sx"]
            oracle: Any = {"x": w, "p": p, "f": f, "g": g}
            self._solver = ca.nlpsol("ocp", self.solver_name, oracle, self.solver_options)
            self._solver_first = self._solver_warm = None
            if self.solver_name != "ipopt":
                return
            # the other attempts share the derivative functions CasADi generated once
            derivs = {"grad_f": self._solver.get_function("nlp_grad_f"),
                      "jac_g": self._solver.get_function("nlp_jac_g")}
            if self._solver.has_function("nlp_hess_l"):
                derivs["hess_lag"] = self._solver.get_function("nlp_hess_l")
        else:
            oracle = fns["nlp"]
            derivs = {"grad_f": fns["grad_f"], "jac_g": fns["jac_g"],
                      "hess_lag": fns["hess_lag"], **_IPOPT_NO_REEVAL}
            self._solver = ca.nlpsol("ocp", "ipopt", oracle, {**self.solver_options, **derivs})
        first = {**_IPOPT_DEFAULTS, **_IPOPT_COLD, **user}
        self._solver_first = (ca.nlpsol("ocp_first", "ipopt", oracle, {**first, **derivs})
                              if first != self.solver_options else None)
        warm = {**self.solver_options, **self.warm_start_options}
        self._solver_warm = (ca.nlpsol("ocp_warm", "ipopt", oracle, {**warm, **derivs})
                             if self.warm_start_duals else None)

    @property
    def num_variables(self) -> int:
        return self._nx + self._nu

    # ---- solving ---------------------------------------------------------------------------
    def _unpack(self, w: Array) -> tuple[Array, Array]:
        X = w[:self._nx].reshape(self.N + 1, self.n)
        U = w[self._nx:].reshape(self._nu_nodes, self.m)
        return X, U

    def _initial_guess(self, x0: Array) -> tuple[Array, Array]:
        X = np.tile(x0, (self.N + 1, 1))
        U = np.zeros((self._nu_nodes, self.m))
        U = np.clip(U, self.constraints.u_min, self.constraints.u_max)
        return X, U

    @staticmethod
    def _shift(values: Array, shift: float, tail: float | None = None,
               scale: float = 1.0) -> Array:
        """values[scale i + shift] along axis 0 (linear interpolation; beyond the end: the
        last value, or ``tail``).  ``scale`` != 1 resamples onto a grid of another spacing."""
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

    def _shift_duals(self, solution: OCPSolution, shift: float,
                     scale: float = 1.0) -> dict[str, Array] | None:
        lam_g = solution.raw.get("lam_g")
        lam_x = solution.raw.get("lam_x")
        if (lam_g is None or lam_x is None or lam_g.size != self._ng
                or lam_x.size != self.num_variables):
            return None
        n, m, N, rows = self.n, self.m, self.N, self._rows
        lg, lx = np.array(lam_g, float), np.array(lam_x, float)
        # node co-states: row block "x0" is node 0, gap j is node j + 1
        costate = np.vstack([lg[rows["x0"]], lg[rows["gap"]].reshape(N, n)])
        costate = self._shift(costate, shift, scale=scale)
        lg[rows["x0"]] = costate[0]
        lg[rows["gap"]] = costate[1:].ravel()
        if "slope" in rows:                        # the held tail has slope 0: inactive
            blk = lg[rows["slope"]].reshape(N, -1)
            lg[rows["slope"]] = self._shift(blk, shift, tail=0.0, scale=scale).ravel()
        if "U" in rows:
            blk = lg[rows["U"]].reshape(self._nu_nodes, -1)
            lg[rows["U"]] = self._shift(blk, shift, scale=scale).ravel()
        if "X" in rows:
            blk = lg[rows["X"]].reshape(N, -1)
            lg[rows["X"]] = self._shift(blk, shift, scale=scale).ravel()
        lx[:self._nx] = self._shift(lx[:self._nx].reshape(N + 1, n), shift,
                                  scale=scale).ravel()
        lx[:n] = 0.0
        lx[self._nx:] = self._shift(lx[self._nx:].reshape(self._nu_nodes, m), shift,
                                  scale=scale).ravel()
        return {"lam_g": lg, "lam_x": lx}

    def warm_start(self, solution: OCPSolution, elapsed: float,
                   horizon: float | None = None) -> None:
        """Use ``solution`` shifted by ``elapsed`` as the next initial guess (the tail is held
        at its last value); with ``warm_start_duals`` its multipliers are shifted too.  With a
        ``horizon`` different from the solution's (the shrinking horizon of Chapter 5) the
        guess is resampled onto the new grid."""
        T = solution.horizon
        h = T / self.N
        h_new = (T if horizon is None else float(horizon)) / self.N
        tn = np.minimum(np.arange(self.N + 1) * h_new + elapsed, T)
        X = solution.state_at(tn)
        if self.parametrization == "linear":
            U = solution.input_at(tn)
        else:
            U = solution.input_at(np.minimum(np.arange(self.N) * h_new + elapsed, T))
        self._warm = {"X": X, "U": U}
        if self.warm_start_duals:
            duals = self._shift_duals(solution, elapsed / h, scale=h_new / h)
            if duals is not None:
                self._warm.update(duals)

    def reset(self) -> None:
        """Forget the warm start."""
        self._warm = None

    def _fast(self, fn: ca.Function) -> _FastCall | None:
        """The buffered evaluator of ``fn`` (created at its first use), or None when CasADi
        offers no buffer interface (then ``fn`` is called plainly)."""
        key = id(fn)
        if key not in self._fast_calls:
            try:
                self._fast_calls[key] = (fn, _FastCall(fn))
            except Exception:
                self._fast_calls[key] = (fn, None)
        return self._fast_calls[key][1]

    def _call(self, solver: ca.Function, args: dict[str, Any]) -> tuple[dict, dict, float]:
        fast = self._fast(solver)
        t0 = time.perf_counter()
        if fast is not None:
            out = fast(**args)
            elapsed = time.perf_counter() - t0
            return out, fast.stats(), elapsed
        out = solver(**args)
        elapsed = time.perf_counter() - t0
        return out, solver.stats(), elapsed

    def solve(self, x0: ArrayLike, horizon: float | None = None) -> OCPSolution:
        """Solve from x(t_k) = x0 over the horizon T (default the constructor's).

        Raises
        ------
        InfeasibleProblem
            When the solver reports the problem infeasible (for example, the terminal set
            cannot be reached within T).
        SolverFailure
            On any other unsuccessful return.
        """
        x0 = np.asarray(x0, float)
        T = self.horizon if horizon is None else float(horizon)
        warm = self._warm
        if warm is not None:
            X, U = warm["X"].copy(), warm["U"].copy()
            X[0] = x0
        else:
            X, U = self._initial_guess(x0)
        w0 = np.concatenate([X.ravel(), U.ravel()])
        ubg = self._ubg
        if "slope" in self._rows:
            ubg = ubg.copy()
            c = self.constraints
            K = c.du_max if c.du_bounds is None else np.tile(c.du_bounds, self.N)
            ubg[self._rows["slope"]] = (K * T / self.N) ** 2
        args = {"x0": w0, "p": np.concatenate([x0, [T]]), "lbx": self._lbx, "ubx": self._ubx,
                "lbg": self._lbg, "ubg": ubg}
        self.counters["solves"] += 1
        plan: list[tuple[str, ca.Function, dict[str, Any]]] = []
        if warm is not None and "lam_g" in warm and self._solver_warm is not None:
            self.counters["warm"] += 1
            plan.append(("warm", self._solver_warm,
                         {**args, "lam_g0": warm["lam_g"], "lam_x0": warm["lam_x"]}))
        elif self._solver_first is not None:
            plan.append(("adaptive", self._solver_first, args))
        plan.append(("cold" if warm is None else "primal-warm", self._solver, args))
        attempts: list[str] = []
        iterations, solve_time = 0, 0.0
        for k, (name, solver, solver_args) in enumerate(plan):
            out, stats, dt = self._call(solver, solver_args)
            attempts.append(name)
            iterations += int(stats.get("iter_count", 0))
            solve_time += dt
            status = str(stats.get("return_status", "unknown"))
            if stats.get("success", False) or status in _SUCCESS:
                break
            if k + 1 < len(plan):
                self.counters["fallbacks"] += 1
        if status in _INFEASIBLE:
            raise InfeasibleProblem(f"the OCP has no solution at this state ({status}): the "
                                    f"terminal set may not be reachable within T = {T:g}")
        if not stats.get("success", False) and status not in _SUCCESS:
            raise SolverFailure(f"{self.solver_name} returned '{status}'")
        w = np.asarray(out["x"], float).ravel()
        X, U = self._unpack(w)
        t_fine, x_fine, c_fine = self._fine(w, x0, T)
        lam_g = np.asarray(out["lam_g"], float).ravel()
        costates = -np.concatenate([lam_g[self._rows["x0"]],
                                    lam_g[self._rows["gap"]]]).reshape(self.N + 1, self.n)
        return OCPSolution(cost=float(np.ravel(out["f"])[0]), horizon=T,
                           nodes=np.linspace(0.0, T, self.N + 1), x=X, u=U, t_fine=t_fine,
                           x_fine=x_fine, cost_fine=c_fine,
                           parametrization=self.parametrization, status=status,
                           iterations=iterations, solve_time=solve_time,
                           raw={"w": w, "lam_g": lam_g,
                                "lam_x": np.asarray(out["lam_x"], float).ravel(),
                                "attempts": attempts, "warm_duals": attempts[0] == "warm"},
                           costates=costates)

    def _fine(self, w: Array, x0: Array, T: float) -> tuple[Array, Array, Array]:
        fast = self._fast(self._fine_fn)
        p = np.concatenate([x0, [T]])
        if fast is not None:
            out = fast(i0=w, i1=p)
            xf, cf = out["o0"].reshape(-1, self.n), out["o1"]
        else:
            res = self._fine_fn(w, p)
            xf, cf = np.asarray(res[0]).T, np.asarray(res[1]).ravel()
        t_fine = np.linspace(0.0, T, self.N * self.substeps + 1)
        return t_fine, xf, cf
