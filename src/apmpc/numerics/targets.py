"""Steady-state targets: the admissible (x_s, u_s) at which a plant rests with its output at a
reference, so that the schemes (which regulate to the origin) can regulate to it in error
coordinates e = x - x_s, v = u - u_s.

The thesis assumes that the origin is an equilibrium, f(0, 0) = 0 (Assumption 2.1), and every
scheme steers the state to it.  To hold the plant elsewhere, first compute a steady state with
:func:`steady_state` (the "target calculator" of offset-free MPC: Muske & Rawlings, AIChE J.
39(2), 1993; Rawlings, Mayne & Diehl, *Model Predictive Control*, 2nd ed., 2017, Section 1.5),
then shift the plant and its constraints to it with ``model.about(x_s, u_s)`` and
``constraints.shifted(x_s, u_s)``: in error coordinates the origin is again an equilibrium,
inside the shifted constraints, and the thesis's results apply unchanged.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike

from .._validation import Array, as_float_array, as_vector
from ..errors import InputError
from ..models.constraints import Constraints
from ..models.linear import EQUILIBRIUM_TOL, LinearModel
from ..models.nonlinear import NonlinearModel
from .nlp_solvers import DEFAULT_NLP_SOLVER

#: Relative tolerance of the least-squares residual of the linear target equations: above it,
#: the reference is unreachable.
TARGET_RESIDUAL_TOL = 1e-8
#: Relative margin by which a steady state must lie inside every constraint row.
INTERIOR_MARGIN = 1e-9
_IPOPT: dict[str, Any] = {"ipopt.print_level": 0, "ipopt.sb": "yes", "print_time": False,
                          "ipopt.tol": 1e-12, "ipopt.max_iter": 500,
                          "ipopt.bound_relax_factor": 0.0}
_POLISH_STEPS = 10


@dataclass(frozen=True, eq=False)
class SteadyState:
    """A steady state of a plant: f(x, u) = 0 (A x + B u = 0 for an LTI plant), y = C x.

    Attributes
    ----------
    x, u : ndarray
        State and input at rest (read-only copies).
    y : ndarray or None
        The output at rest (None: not stated, for a steady state given by x and u alone).
    """

    x: Array
    u: Array
    y: Array | None = None

    def __post_init__(self) -> None:
        for name in ("x", "u", "y"):
            if getattr(self, name) is None:
                continue
            value = as_float_array(getattr(self, name), name).ravel()
            value.setflags(write=False)
            object.__setattr__(self, name, value)

    def as_dict(self) -> dict[str, list[float] | None]:
        """``{"x": [...], "u": [...], "y": [...]}`` (plain lists, for JSON; y None when not
        stated)."""
        return {"x": self.x.tolist(), "u": self.u.tolist(),
                "y": None if self.y is None else self.y.tolist()}


@dataclass(frozen=True)
class _Request:
    """What is given: the output reference ``y`` or the state ``x``, perhaps the input ``u``;
    ``key`` is the reference's parameter name."""

    y: Array | None
    x: Array | None
    u: Array | None
    key: str


def steady_state(model: LinearModel | NonlinearModel, *, y: ArrayLike | None = None,
                 x: ArrayLike | None = None, u: ArrayLike | None = None,
                 constraints: Constraints | None = None) -> SteadyState:
    """The admissible steady state (x_s, u_s) that puts the output at ``y`` (or the state at
    ``x``): the target calculation of offset-free MPC.

    Exactly one of ``y`` and ``x`` is given.  The target equations are ::

        [ A  B ] [ x_s ]   [   0   ]
        [ C  0 ] [ u_s ] = [ y_ref ]

    for an LTI plant (Muske & Rawlings 1993; Rawlings, Mayne & Diehl 2017, Section 1.5), and
    f(x_s, u_s) = 0, C x_s = y_ref for a nonlinear one; with ``x`` given, x_s = x and only
    u_s is sought; with ``u`` given too, u_s = u.  Shifting the plant to the result with
    ``model.about(x_s, u_s)`` restores the thesis's Assumption 2.1 (the origin is an
    equilibrium) in error coordinates.

    Parameters
    ----------
    model : LinearModel or NonlinearModel
        The plant, with its output matrix ``model.C`` (default identity).
    y : array_like, shape (p,), optional
        Output reference, y = C x_s.
    x : array_like, shape (n,), optional
        State reference, x_s = x.
    u : array_like, shape (m,), optional
        Pins the input, u_s = u.
    constraints : Constraints, optional
        X and U: the steady state must lie strictly inside both (by a relative margin
        ``INTERIOR_MARGIN``), so that the shifted constraints leave room around the origin.

    Returns
    -------
    SteadyState
        ``x``, ``u`` and ``y = C x``.

    Raises
    ------
    InputError
        Key ``"y"`` (or ``"x"``) when the reference is unreachable: the linear target
        equations have no exact solution (their least-squares residual exceeds
        ``TARGET_RESIDUAL_TOL`` relative to the equations' size), or no root of the nonlinear
        ones is found; the same key (``"u"`` / ``"x"`` when that value was pinned) when the
        steady state is outside, or on the boundary of, X or U, the message naming the
        constraint, e.g. ``u_s[1] = 12.3 > u_max[1] = 10``; the parameter's name for a wrong
        size or type.

    Notes
    -----
    Where the equations have many solutions (e.g. more inputs than outputs) the
    minimum-norm one, least ||(x_s, u_s)||_2 (in the units of the model), is returned: by
    ``numpy.linalg.lstsq`` for an LTI plant, falling back, only when that one is not
    admissible, to the least-norm solution inside the constraints (which then lies at the
    bounds it meets, inset by 10 ``INTERIOR_MARGIN``: pin ``u`` for more room); by IPOPT for a
    nonlinear plant (minimising ||(x_s, u_s)||^2 subject to the equations, the box constraints
    as variable bounds and the polytopic rows as inequalities; a nonlinear least-squares fit of
    the equations when they outnumber the unknowns), started from the target of the
    linearisation at the origin and refined by Gauss-Newton steps.  A nonlinear plant may have
    several isolated steady states for one reference; IPOPT finds one, a local solution near
    that start, inside the constraints where it can.  Every result satisfies
    ||f(x_s, u_s)|| <= EQUILIBRIUM_TOL (1 + ||x_s||), which ``model.about`` requires.
    """
    if not isinstance(model, LinearModel | NonlinearModel):
        raise InputError(f"expected a LinearModel or NonlinearModel, got "
                         f"{type(model).__name__}", key="model")
    if constraints is not None:
        if not isinstance(constraints, Constraints):
            raise InputError(f"expected a Constraints object, got "
                             f"{type(constraints).__name__}", key="constraints")
        constraints.check_dimensions(model.n, model.m)
    if (y is None) == (x is None):
        raise InputError("give exactly one of y (an output reference, y = C x_s) and x (a state "
                         f"reference), got {'both' if y is not None else 'neither'}", key="y")
    req = _Request(y=None if y is None else as_vector(y, "y", model.p),
                   x=None if x is None else as_vector(x, "x", model.n),
                   u=None if u is None else as_vector(u, "u", model.m),
                   key="y" if y is not None else "x")
    if isinstance(model, LinearModel):
        x_s, u_s, unique = _linear_target(model, req)
        if not unique and _inadmissibility(x_s, u_s, constraints, req) is not None:
            found = _casadi_target(model, req, constraints)
            if found is not None and _inadmissibility(*found, constraints, req) is None:
                x_s, u_s = found
    else:
        x_s, u_s = _nonlinear_target(model, req, constraints)
    failure = _inadmissibility(x_s, u_s, constraints, req)
    if failure is not None:
        raise failure
    return SteadyState(x=x_s, u=u_s, y=model.C @ x_s)


def _lstsq_target(A: Array, B: Array, C: Array, req: _Request
                  ) -> tuple[Array, Array, Array, Array]:
    """The minimum-norm least-squares solution z = (x, u) of the target equations
    M_full z = r_full (the given entries of z fixed), M_full, r_full and the columns of M_full
    of the unknowns."""
    n, m = B.shape
    M_full, r_full = np.hstack([A, B]), np.zeros(n)
    if req.y is not None:
        M_full = np.vstack([M_full, np.hstack([C, np.zeros((C.shape[0], m))])])
        r_full = np.concatenate([r_full, req.y])
    free = np.concatenate([np.full(n, req.x is None), np.full(m, req.u is None)])
    z = np.concatenate([np.zeros(n) if req.x is None else req.x,
                        np.zeros(m) if req.u is None else req.u])
    M = M_full[:, free]
    if free.any():
        z[free] = np.linalg.lstsq(M, r_full - M_full[:, ~free] @ z[~free], rcond=None)[0]
    return z, M_full, r_full, M


def _linear_target(model: LinearModel, req: _Request) -> tuple[Array, Array, bool]:
    """(x_s, u_s, unique) of an LTI plant, by least squares; InputError when the residual of
    the equations is not ~0."""
    z, M_full, r_full, M = _lstsq_target(model.A, model.B, model.C, req)
    residual = float(np.linalg.norm(M_full @ z - r_full))
    scale = max(float(np.linalg.norm(r_full)), float(np.linalg.norm(M_full, 2) * np.linalg.norm(z)))
    x_s, u_s = z[:model.n], z[model.n:]
    if residual > TARGET_RESIDUAL_TOL * scale or not _is_equilibrium(model, x_s, u_s, req):
        raise InputError(f"the target equations {_equations(req, linear=True)} have no exact "
                         f"solution (least-squares residual {residual:.3g}, "
                         f"{residual / scale if scale else np.inf:.3g} relative): this "
                         "reference is not reachable at steady state", key=req.key)
    return x_s, u_s, bool(np.linalg.matrix_rank(M) == M.shape[1])


def _equations(req: _Request, *, linear: bool) -> str:
    lhs = "A x_s + B u_s = 0" if linear else "f(x_s, u_s) = 0"
    parts = [lhs]
    parts.append("C x_s = y" if req.y is not None else "x_s = x")
    if req.u is not None:
        parts.append("u_s = u")
    return ", ".join(parts)


def _is_equilibrium(model: LinearModel | NonlinearModel, x_s: Array, u_s: Array,
                    req: _Request) -> bool:
    """The acceptance test of a steady state, the one ``model.about`` applies, plus
    ||C x_s - y|| <= EQUILIBRIUM_TOL (1 + ||y||)."""
    if not (np.all(np.isfinite(x_s)) and np.all(np.isfinite(u_s))):
        return False
    ok = bool(np.linalg.norm(model.rhs(x_s, u_s))
              <= EQUILIBRIUM_TOL * (1.0 + np.linalg.norm(x_s)))
    if req.y is not None:
        ok = ok and bool(np.linalg.norm(model.C @ x_s - req.y)
                         <= EQUILIBRIUM_TOL * (1.0 + np.linalg.norm(req.y)))
    return ok


def _nonlinear_target(model: NonlinearModel, req: _Request, constraints: Constraints | None
                      ) -> tuple[Array, Array]:
    """(x_s, u_s) of a nonlinear plant: first inside the constraints, else without them (so
    that an inadmissible steady state is reported with the constraint that rules it out)."""
    if req.x is not None and req.u is not None:
        if not _is_equilibrium(model, req.x, req.u, req):
            size = float(np.linalg.norm(model.rhs(req.x, req.u)))
            raise InputError(f"(x, u) is not an equilibrium: ||f(x, u)|| = {size:.3g}",
                             key="x")
        return req.x.copy(), req.u.copy()
    inside = None
    if constraints is not None:
        inside = _casadi_target(model, req, constraints)
        if inside is not None and _inadmissibility(*inside, constraints, req) is None:
            return inside
    anywhere = _casadi_target(model, req, None)
    if anywhere is not None:
        return anywhere
    if inside is not None:
        return inside
    raise InputError(f"no steady state found: IPOPT found no solution of "
                     f"{_equations(req, linear=False)}, starting from the target of the "
                     "linearisation at the origin; this reference may not be reachable at "
                     "steady state", key=req.key)


def _casadi_target(model: LinearModel | NonlinearModel, req: _Request,
                   constraints: Constraints | None) -> tuple[Array, Array] | None:
    """A root of the target equations by IPOPT (inside the constraints when given) and
    Gauss-Newton steps; None when none passes :func:`_is_equilibrium`."""
    n, m = model.n, model.m
    xs = ca.SX.sym("x", n) if req.x is None else ca.DM(req.x)
    us = ca.SX.sym("u", m) if req.u is None else ca.DM(req.u)
    free = [v for v, given in ((xs, req.x), (us, req.u)) if given is None]
    w = ca.vertcat(*free)
    eq = model.casadi_function(xs, us)
    if req.y is not None:
        eq = ca.vertcat(eq, ca.mtimes(ca.DM(model.C), xs) - ca.DM(req.y))
    lbw, ubw, rows, row_lo, row_hi = _variable_bounds(req, constraints, xs, us)
    w0 = np.clip(_initial_guess(model, req), lbw, ubw)
    residual = ca.Function("residual", [w], [eq, ca.jacobian(eq, w)])
    forms: list[tuple[ca.SX, ca.SX, np.ndarray, np.ndarray]] = []
    if eq.numel() <= w.numel():     # minimum norm subject to the equations
        forms.append((0.5 * ca.sumsqr(w), ca.vertcat(eq, rows),
                      np.concatenate([np.zeros(eq.numel()), row_lo]),
                      np.concatenate([np.zeros(eq.numel()), row_hi])))
    forms.append((0.5 * ca.sumsqr(eq) + 1e-10 * ca.sumsqr(w), rows, row_lo, row_hi))
    for objective, g, lbg, ubg in forms:
        solver = ca.nlpsol("steady_state", DEFAULT_NLP_SOLVER, {"x": w, "f": objective, "g": g},
                           _IPOPT)
        try:
            sol = solver(x0=w0, lbx=lbw, ubx=ubw, lbg=lbg, ubg=ubg)
        except RuntimeError:
            continue
        z = _polish(residual, np.asarray(sol["x"], float).ravel())
        x_s = z[:n] if req.x is None else req.x.copy()
        u_s = z[n if req.x is None else 0:] if req.u is None else req.u.copy()
        if _is_equilibrium(model, x_s, u_s, req):
            return x_s, u_s
    return None


def _variable_bounds(req: _Request, constraints: Constraints | None, xs: ca.SX | ca.DM,
                     us: ca.SX | ca.DM) -> tuple[Array, Array, ca.SX, Array, Array]:
    """Box bounds of the unknowns (x_s unless given, then u_s unless given) and the polytopic
    rows on them, lo <= rows <= hi."""
    lbw: list[Array] = []
    ubw: list[Array] = []
    rows: list[ca.SX] = []
    lo: list[Array] = []
    hi: list[Array] = []
    for sym, which, given in ((xs, "x", req.x), (us, "u", req.u)):
        if given is not None:
            continue
        if constraints is None:
            lbw.append(np.full(sym.numel(), -np.inf))
            ubw.append(np.full(sym.numel(), np.inf))
            continue
        lbw.append(_inset(getattr(constraints, f"{which}_min"), +1.0))
        ubw.append(_inset(getattr(constraints, f"{which}_max"), -1.0))
        poly = constraints.X if which == "x" else constraints.U
        if poly is not None:
            rows.append(ca.mtimes(ca.DM(poly[0]), sym))
            lo.append(np.full(poly[1].size, -np.inf))
            hi.append(_inset(poly[1], -1.0))
    return (np.concatenate(lbw), np.concatenate(ubw),
            ca.vertcat(*rows) if rows else ca.SX(0, 1),
            np.concatenate(lo) if lo else np.zeros(0), np.concatenate(hi) if hi else np.zeros(0))


def _inset(bound: Array, direction: float) -> Array:
    """Finite bounds moved inwards by 10 INTERIOR_MARGIN (1 + |bound|), so that a solution on
    them passes the admissibility test."""
    finite = np.isfinite(bound)
    step = np.where(finite, 10 * INTERIOR_MARGIN * (1.0 + np.abs(np.where(finite, bound, 0))), 0)
    return bound + direction * step


def _initial_guess(model: LinearModel | NonlinearModel, req: _Request) -> Array:
    """The unknowns' values at the target of the linearisation at the origin."""
    A, B = model.linearization()
    z = _lstsq_target(A, B, model.C, req)[0]
    free = np.concatenate([np.full(model.n, req.x is None), np.full(model.m, req.u is None)])
    return z[free]


def _polish(residual: ca.Function, w: Array) -> Array:
    """Gauss-Newton (minimum-norm) steps on the target equations while they reduce the
    residual."""
    r, J = (np.asarray(v, float) for v in residual(w))
    size = float(np.linalg.norm(r))
    for _ in range(_POLISH_STEPS):
        if size == 0.0 or not np.isfinite(size):
            break
        trial = w - np.linalg.lstsq(J, r.ravel(), rcond=None)[0]
        r_t, J_t = (np.asarray(v, float) for v in residual(trial))
        size_t = float(np.linalg.norm(r_t))
        if not size_t < size:
            break
        w, r, J, size = trial, r_t, J_t, size_t
    return w


def _inadmissibility(x_s: Array, u_s: Array, constraints: Constraints | None,
                     req: _Request) -> InputError | None:
    """The error naming the first constraint row that (x_s, u_s) violates or touches, or None
    when it lies strictly inside X and U."""
    if constraints is None:
        return None
    for z, sym, lo, hi, poly, given in (
            (u_s, "u", constraints.u_min, constraints.u_max, constraints.U, req.u),
            (x_s, "x", constraints.x_min, constraints.x_max, constraints.X, req.x)):
        key = sym if given is not None else req.key
        for j, (value, low, high) in enumerate(zip(z, lo, hi, strict=True)):
            for bound, name, outside in ((high, "max", value - high), (low, "min", low - value)):
                margin = INTERIOR_MARGIN * (1.0 + abs(bound))
                if np.isfinite(bound) and outside > -margin:
                    return InputError(_message(f"{sym}_s[{j + 1}]", value, f"{sym}_{name}"
                                               f"[{j + 1}]", bound, ">" if name == "max" else "<",
                                               outside), key=key)
        if poly is not None:
            H, h = poly
            for i, (value, bound) in enumerate(zip(H @ z, h, strict=True)):
                if value - bound > -INTERIOR_MARGIN * (1.0 + abs(bound)):
                    set_name = sym.upper()
                    return InputError(_message(f"(H {sym}_s)[{i + 1}]", value,
                                               f"{set_name}.h[{i + 1}]", bound, ">",
                                               value - bound), key=key)
    return None


def _message(what: str, value: float, bound_name: str, bound: float, op: str,
             outside: float) -> str:
    if outside > 0:
        return f"the steady state needs {what} = {value:.6g} {op} {bound_name} = {bound:.6g}"
    return (f"the steady state needs {what} = {value:.6g}, on the bound {bound_name} = "
            f"{bound:.6g}; a steady state must lie strictly inside the constraints so that the "
            "shifted problem has room around the origin")
