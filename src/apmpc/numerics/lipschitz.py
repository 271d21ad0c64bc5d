"""Sound Lipschitz constants of the plant, the costs and the value function (Chapter 4).

The self-triggered condition of Chapter 4 and the feasibility thresholds of Chapter 5 are only
as good as the constants they are built from: an *estimate* of ``L_phi`` (the largest Jacobian
norm seen on samples) can be too small, and then the error bound ``E_x`` of Lemma 4.4, the
value-function constant ``L_J`` of Lemma 4.2 and the thresholds (5.13), (5.16), (5.22) certify
nothing.  Every bound here is an **upper bound**, proved over a stated region:

- ``R_x = [x_lo, x_hi]``, a box of states, and
- ``U = [u_lo, u_hi]``, the (finite) box of inputs.

The thesis assumes global constants (Assumption 4.1 and (5.8) are stated "for all x in R^n"),
which most nonlinear plants do not have.  A bound over ``R_x`` is valid for the arguments of the
proofs as long as every trajectory they compare (the actual, the predicted and the candidate
ones) stays in ``R_x``; choosing ``R_x`` large enough is part of the modelling and is recorded
with the numbers (:func:`chapter4_constants`).

``L_phi`` (4.2) / (5.8) and ``L_G`` (Assumption 4.1) are suprema of Jacobian norms over
``R_x x U``, bounded by the interval branch and bound of
:mod:`apmpc.numerics.branch_and_bound` (its docstring has the method and the floating-point
margins); ``L_F`` and ``L_Vf`` (Lemma 4.1) are maxima over the vertices of ``R_x``, and ``L_J``
is the closed form (4.17).  The closed-form thresholds of Chapter 5, w~_max (5.16) and
Delta_k^min (5.22), are in :mod:`apmpc.numerics.feasibility_thresholds`.

From the Jacobian bound to a Lipschitz constant (mean value theorem)
-----------------------------------------------------------------------
For ``x1, x2`` in a **convex** set ``R_x`` (a box is convex) and a fixed ``u``,
``phi(x1, u) - phi(x2, u) = int_0^1 J(x2 + s (x1 - x2), u) ds (x1 - x2)``, so
``||phi(x1, u) - phi(x2, u)|| <= sup_{R_x x U} ||J|| ||x1 - x2||``, in the 2-norm and in the
P-norm alike.  On a non-convex region the segment may leave it and the supremum of the Jacobian
norm is not a Lipschitz constant; this module only works with boxes.
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike

from .._validation import (
    Array,
    as_matrix,
    as_vector,
    finite_box,
    positive_scalar,
    square_matrix,
)
from ..errors import InputError
from ..models.constraints import Constraints
from ..models.linear import LinearModel
from .branch_and_bound import EPS, TINY, Bound, Weight, constant_bound, sup_bound

if TYPE_CHECKING:
    from .terminal import TerminalIngredients

__all__ = [
    "Bound",
    "bound_input_gain",
    "chapter4_constants",
    "chapter5_lipschitz",
    "constants_region",
    "lipschitz_phi",
    "lipschitz_quadratic",
    "lipschitz_value_function",
    "outside_region",
]

_MAX_VERTEX_DIM = 12
#: The default region's margin: its half-width is this many times ||x0 - x_s||_inf
#: (:func:`constants_region`).
REGION_MARGIN = 2.0


# --- input checks -----------------------------------------------------------------------------

def _box(lo: ArrayLike | None, hi: ArrayLike | None, size: int, name: str) -> tuple[Array, Array]:
    """The finite box ``lo <= hi`` of ``size`` entries (scalars are broadcast) of the variables
    ``name`` ("x" or "u"; the keys are ``name_lo`` and ``name_hi``)."""
    if lo is None or hi is None:
        raise InputError(f"the box of {name} needs both bounds, {name}_lo and {name}_hi "
                         "(finite)", key=f"{name}_lo")
    for value, key in ((lo, f"{name}_lo"), (hi, f"{name}_hi")):
        try:
            unbounded = not np.all(np.isfinite(np.asarray(value, dtype=float)))
        except (TypeError, ValueError):
            unbounded = False                  # not numbers: finite_box says so
        if unbounded:
            raise InputError("the region must be bounded: every bound must be a finite number "
                             "(a Lipschitz constant over an unbounded set need not exist)",
                             key=key)
    return finite_box(lo, hi, size, f"{name}_lo", f"{name}_hi")


def _spd(P: ArrayLike, n: int, key: str = "P") -> Array:
    """``P`` symmetrised, an n x n positive definite matrix."""
    P = as_matrix(P, key, (n, n))
    P = 0.5 * (P + P.T)
    if np.linalg.eigvalsh(P)[0] <= 0:
        raise InputError("must be symmetric positive definite", key=key)
    return P


def _square(W: ArrayLike, key: str) -> Array:
    """``W`` symmetrised, a square matrix."""
    W = square_matrix(W, key)
    return 0.5 * (W + W.T)


# --- the plant ----------------------------------------------------------------------------------

def _dynamics(model: Any) -> tuple[ca.SX, ca.SX, ca.SX]:
    """(x, u, phi(x, u)) as SX from a model with ``casadi_function`` or a casadi.Function."""
    f = model if isinstance(model, ca.Function) else getattr(model, "casadi_function", None)
    if not isinstance(f, ca.Function) or f.n_in() != 2 or f.n_out() < 1:
        raise InputError("expected a LinearModel, a NonlinearModel or a casadi.Function "
                         "f(x, u) -> xdot", key="model")
    if not f.is_a("SXFunction"):
        f = f.expand()
    n, m = f.nnz_in(0), f.nnz_in(1)
    x, u = ca.SX.sym("x", n), ca.SX.sym("u", m)
    xdot = f(x, u)
    if isinstance(xdot, (list, tuple)):
        xdot = xdot[0]
    if xdot.numel() != n:
        raise InputError(f"f(x, u) returns {xdot.numel()} entries for {n} states", key="model")
    return x, u, ca.reshape(xdot, n, 1)


def _weight_for(norm: str, P: ArrayLike | None, n: int) -> Weight | None:
    if norm == "2":
        return None
    if norm == "P":
        if P is None:
            raise InputError('norm = "P" needs the weight matrix P (P_f of (5.8))', key="P")
        return Weight.from_P(_spd(P, n))
    raise InputError(f'norm must be "2" or "P", got {norm!r}', key="norm")


def _norm_text(norm: str) -> str:
    return ("induced 2-norm" if norm == "2" else
            "induced P-norm ||P^{1/2} J P^{-1/2}||_2 of (5.8)")



def lipschitz_phi(model: Any, x_lo: ArrayLike, x_hi: ArrayLike, u_lo: ArrayLike | None = None,
                  u_hi: ArrayLike | None = None, *, norm: str = "2", P: ArrayLike | None = None,
                  rel_tol: float = 0.05, atol: float = 1e-12, max_boxes: int = 200_000,
                  batch_size: int = 512, samples: int = 256) -> Bound:
    """Sound upper bound on ``L_phi`` of (4.2) (2-norm) or (5.8) (P-norm) over ``R_x x U``.

    ``L_phi = sup_{x in R_x, u in U} ||d phi/dx (x, u)||``: by the mean value theorem on the
    **convex** box ``R_x``, ``||phi(x1, u) - phi(x2, u)|| <= L_phi ||x1 - x2||`` for all
    ``x1, x2 in R_x`` and ``u in U`` (Assumption 4.1 restricted to the region; Assumption 5.3
    with ``norm="P"``).

    Parameters
    ----------
    model : LinearModel, NonlinearModel, InputAffineModel or casadi.Function
        The plant ``x' = phi(x, u)``.  A ``casadi.Function`` ``f(x, u)`` is accepted as well.
    x_lo, x_hi : array_like, shape (n,)
        The state box ``R_x`` (finite; scalars are broadcast).
    u_lo, u_hi : array_like, shape (m,), optional
        The input box ``U`` (finite).  Needed unless the Jacobian does not depend on ``u``;
        ignored for a ``LinearModel``.
    norm : {"2", "P"}
        The induced 2-norm (4.2), or the norm of ``||y||_P = sqrt(y' P y)`` (5.8), for which
        ``||J||_P = ||P^{1/2} J P^{-1/2}||_2``.
    P : array_like, shape (n, n), optional
        The SPD weight of the P-norm (``P_f`` in Chapter 5).
    rel_tol : float
        The branch and bound stops when the bound is within ``rel_tol`` (relative) plus
        ``atol`` of the best lower bound.
    atol : float
        Absolute tolerance (matters only when the Jacobian vanishes).
    max_boxes : int
        Budget of examined boxes; when spent the (sound, looser) bound is returned with
        ``converged=False``.
    batch_size : int
        Boxes bisected per vectorised round.
    samples : int
        Random sample points for the initial lower bound (seeded, reproducible).

    Returns
    -------
    Bound
        ``value`` >= the Jacobian norm at every point of ``R_x x U``; ``lower`` the largest
        norm attained at a sample point (``witness`` = ``[x; u]``).  For a ``LinearModel`` the
        value is ``||A||`` (resp. ``||A||_P``) itself, rounded up by the floating-point
        margins.
    """
    if isinstance(model, LinearModel):
        weight = _weight_for(norm, P, model.n)
        _box(x_lo, x_hi, model.n, "x")
        return constant_bound(model.A, weight, "L_phi = ||A|| (LTI plant)", _norm_text(norm))
    x, u, xdot = _dynamics(model)
    n, m = x.numel(), u.numel()
    weight = _weight_for(norm, P, n)
    xl, xh = _box(x_lo, x_hi, n, "x")
    J = ca.jacobian(xdot, x)
    if u_lo is None and u_hi is None and not ca.depends_on(J, u):
        ul = uh = np.zeros(m)  # the Jacobian is the same for every u
    else:
        ul, uh = _box(u_lo, u_hi, m, "u")
    z = ca.vertcat(x, u)
    return sup_bound(z, J, np.concatenate([xl, ul]), np.concatenate([xh, uh]), weight,
                      rel_tol=rel_tol, atol=atol, max_boxes=max_boxes, batch_size=batch_size,
                      samples=samples,
                      what=f"L_phi = sup ||d phi/dx|| over R_x x U ({_norm_text(norm)})")


def bound_input_gain(model: Any, x_lo: ArrayLike, x_hi: ArrayLike,
                     u_lo: ArrayLike | None = None, u_hi: ArrayLike | None = None, *,
                     rel_tol: float = 0.05, atol: float = 1e-12, max_boxes: int = 200_000,
                     batch_size: int = 512, samples: int = 256) -> Bound:
    """Sound upper bound on ``L_G = sup_{x in R_x} ||g(x)||_2`` of Assumption 4.1.

    For an input-affine plant ``x' = f(x) + g(x) u`` (4.1) ``L_G`` enters the error bound
    (4.22): ``||g(x)(u1 - u2)|| <= L_G ||u1 - u2||``.

    Parameters
    ----------
    model : LinearModel, InputAffineModel, NonlinearModel or casadi.Function
        For a ``LinearModel`` ``L_G = ||B||_2``; for an ``InputAffineModel`` ``g`` is its
        ``input_matrix_function``.  For any other model ``g(x) = d phi/du``: when that does not
        depend on ``u`` the plant is input-affine and ``L_G`` is its supremum over ``R_x``;
        otherwise the supremum of ``||d phi/du||`` over ``R_x x U`` is returned, which is the
        Lipschitz constant in ``u`` that (4.22) needs (``U`` convex), and ``u_lo, u_hi`` are
        required.
    x_lo, x_hi : array_like, shape (n,)
        The state box ``R_x`` (finite).
    u_lo, u_hi : array_like, shape (m,), optional
        The input box, only for plants that are not input-affine.
    rel_tol, atol, max_boxes, batch_size, samples
        As in :func:`lipschitz_phi`.

    Returns
    -------
    Bound
        ``witness`` is ``x`` (or ``[x; u]`` for a plant that is not input-affine).
    """
    kw: dict[str, Any] = dict(rel_tol=rel_tol, atol=atol, max_boxes=max_boxes,
                              batch_size=batch_size, samples=samples)
    if isinstance(model, LinearModel):
        _box(x_lo, x_hi, model.n, "x")
        return constant_bound(model.B, None, "L_G = ||B||_2 (LTI plant)", "induced 2-norm")
    g_fun = getattr(model, "input_matrix_function", None)
    if isinstance(g_fun, ca.Function):
        if not g_fun.is_a("SXFunction"):
            g_fun = g_fun.expand()
        n = g_fun.nnz_in(0)
        xl, xh = _box(x_lo, x_hi, n, "x")
        x = ca.SX.sym("x", n)
        G = g_fun(x)
        return sup_bound(x, G, xl, xh, None, what="L_G = sup ||g(x)||_2 over R_x", **kw)
    x, u, xdot = _dynamics(model)
    n, m = x.numel(), u.numel()
    xl, xh = _box(x_lo, x_hi, n, "x")
    G = ca.jacobian(xdot, u)
    if not ca.depends_on(G, u):
        return sup_bound(x, G, xl, xh, None,
                          what="L_G = sup ||g(x)||_2 over R_x, g = d phi/du (input-affine)",
                          **kw)
    if u_lo is None or u_hi is None:
        raise InputError("the plant is not input-affine (d phi/du depends on u): give the input "
                         "box u_lo, u_hi to bound sup ||d phi/du|| over R_x x U", key="u_lo")
    ul, uh = _box(u_lo, u_hi, m, "u")
    return sup_bound(ca.vertcat(x, u), G, np.concatenate([xl, ul]), np.concatenate([xh, uh]),
                      None, what="sup ||d phi/du||_2 over R_x x U (the plant is not "
                      "input-affine: the Lipschitz constant in u replaces L_G)", **kw)


# --- the costs and the value function ---------------------------------------------------------

def lipschitz_quadratic(W: ArrayLike, x_lo: ArrayLike, x_hi: ArrayLike) -> Bound:
    """Lipschitz constant of ``x -> x' W x`` over the box ``[x_lo, x_hi]`` (Lemma 4.1).

    The constant is ``sup ||2 W x||_2`` over the box (``W`` symmetrised; mean value theorem on
    the convex box).  ``x -> ||2 W x||`` is convex, so its maximum over a box is attained at a
    vertex: for ``n <= 12`` all ``2^n`` vertices are enumerated and the value is that maximum
    (rounded up by a floating-point margin).  For larger ``n`` the bound is
    ``min(|| 2 |W| r ||_2, 2 ||W||_2 ||r||_2)`` with ``r = max(|x_lo|, |x_hi|)``, and ``lower``
    comes from a vertex found by coordinate ascent.

    ``L_F`` of Lemma 4.1 is this with ``W = Q`` (``F = x'Qx + u'Ru``; the ``u`` part does not
    depend on ``x``), ``L_Vf`` with ``W = P`` (``V_f = x'Px``).

    Parameters
    ----------
    W : array_like, shape (n, n)
        The weight.
    x_lo, x_hi : array_like, shape (n,)
        The box (finite).

    Returns
    -------
    Bound
        ``witness`` is the maximising vertex.
    """
    Ws = _square(W, "W")
    n = Ws.shape[0]
    lo, hi = _box(x_lo, x_hi, n, "x")
    gamma = 4 * (n + 2) * EPS
    if n <= _MAX_VERTEX_DIM:
        bits = np.array(list(itertools.product((0, 1), repeat=n)), bool).reshape(-1, n)
        V = np.where(bits, hi, lo)
        g = 2.0 * V @ Ws.T
        norms = np.linalg.norm(g, axis=1)
        k = int(np.argmax(norms))
        lower = float(norms[k])
        # |fl(2 W v) - 2 W v| <= gamma |2W| |v|, then the norm's own rounding
        err = float(np.max(np.linalg.norm(gamma * (np.abs(V) @ np.abs(2 * Ws).T), axis=1)))
        value = (lower + err) * (1 + gamma) + TINY
        return Bound(value, lower, 0, f"sup ||2 W x||_2 over the box: maximum over its 2^{n} "
                     "vertices (a convex function attains its maximum over a box at a vertex)",
                     True, V[k].tolist())
    r = np.maximum(np.abs(lo), np.abs(hi))
    b1 = float(np.linalg.norm(2 * np.abs(Ws) @ r))
    b2 = 2 * float(np.linalg.norm(Ws, 2)) * float(np.linalg.norm(r))
    value = min(b1, b2) * (1 + 16 * n * EPS) * (1 + gamma) + TINY
    # lower bound: coordinate ascent over vertices from the sign pattern of W r
    v = np.where(Ws @ r >= 0, hi, lo)
    best = float(np.linalg.norm(2 * Ws @ v))
    for _ in range(3 * n):
        improved = False
        for j in range(n):
            w = v.copy()
            w[j] = lo[j] if v[j] == hi[j] else hi[j]
            val = float(np.linalg.norm(2 * Ws @ w))
            if val > best:
                v, best, improved = w, val, True
        if not improved:
            break
    return Bound(value, best, 0, f"sup ||2 W x||_2 over the box (n = {n} > {_MAX_VERTEX_DIM}): "
                 "min(||2|W| r||, 2||W|| ||r||), r = max(|x_lo|, |x_hi|)",
                 value <= best * 1.05, v.tolist())


def lipschitz_value_function(L_F: float, L_Vf: float, L_phi: float, T_p: float) -> float:
    """``L_J`` of Lemma 4.2, (4.17): ``(L_F/L_phi + L_Vf) e^{L_phi T_p} - L_F/L_phi``.

    Evaluated as ``L_Vf e^{L_phi T_p} + L_F (e^{L_phi T_p} - 1)/L_phi`` (``expm1``), which is
    the same number without the cancellation; for ``L_phi = 0`` it is the limit
    ``L_F T_p + L_Vf``.  ``L_J`` increases with each of ``L_F``, ``L_Vf`` and ``L_phi``, so
    upper bounds on them give an upper bound on ``L_J``.

    Parameters
    ----------
    L_F, L_Vf : float
        Lipschitz constants of the stage cost ``F`` and the terminal cost ``V_f`` in ``x``
        (Lemma 4.1), >= 0.
    L_phi : float
        Lipschitz constant of ``phi`` in ``x`` (4.2), >= 0.
    T_p : float
        Prediction horizon, > 0.

    Returns
    -------
    float
    """
    L_F = positive_scalar(L_F, "L_F", allow_zero=True)
    L_Vf = positive_scalar(L_Vf, "L_Vf", allow_zero=True)
    L_phi = positive_scalar(L_phi, "L_phi", allow_zero=True)
    T_p = positive_scalar(T_p, "T_p")
    if L_phi == 0:
        return L_F * T_p + L_Vf
    a = L_phi * T_p
    return L_Vf * math.exp(a) + L_F * math.expm1(a) / L_phi


# --- all Chapter 4 constants ------------------------------------------------------------------

def _pair(value: Any, lo_key: str, hi_key: str) -> tuple[Any, Any]:
    if isinstance(value, Mapping):
        return value.get(lo_key), value.get(hi_key)
    if isinstance(value, (tuple, list)) and len(value) == 2:
        return value[0], value[1]
    raise InputError(f"expected {{{lo_key!r}: .., {hi_key!r}: ..}} or a pair (lo, hi)",
                     key=lo_key)


def _finite_or_none(lo: Any, hi: Any, size: int) -> tuple[Array | None, Array | None]:
    """The input box when both ends are given and finite, else (None, None)."""
    if lo is None or hi is None:
        return None, None
    try:
        finite = bool(np.all(np.isfinite(np.asarray(lo, float)))
                      and np.all(np.isfinite(np.asarray(hi, float))))
    except (TypeError, ValueError):
        raise InputError(f"expected numbers, got {lo!r}, {hi!r}", key="u_min") from None
    if not finite:
        return None, None
    return _box(lo, hi, size, "u")


def chapter4_constants(model: Any, Q: ArrayLike, P: ArrayLike, constraints_or_boxes: Any,
                       T_p: float, region: Any = None, *, rel_tol: float = 0.05,
                       max_boxes: int = 200_000) -> dict[str, Any]:
    """Every constant of Chapter 4, bounded soundly over a stated region.

    ``L_phi`` (4.2) and ``L_G`` (Assumption 4.1) by :func:`lipschitz_phi` and
    :func:`bound_input_gain`, ``L_F`` and ``L_Vf`` (Lemma 4.1) by :func:`lipschitz_quadratic`
    with ``W = Q`` and ``W = P``, and ``L_J`` (4.17) by :func:`lipschitz_value_function`
    (rounded up by 16 ulps).

    Parameters
    ----------
    model : LinearModel, InputAffineModel or NonlinearModel
        The plant (4.1).
    Q : array_like, shape (n, n)
        Stage-cost weight, ``F = x'Qx + u'Ru``.
    P : array_like, shape (n, n)
        Terminal-cost weight, ``V_f = x'Px``.
    constraints_or_boxes : Constraints, dict or (u_min, u_max)
        The input box ``U`` (``u_min``, ``u_max``); a ``Constraints`` or a dict may also carry
        the state box (``x_min``, ``x_max``) used when ``region`` is None.  Infinite input
        bounds are accepted only where ``U`` is not needed (an LTI plant).
    T_p : float
        Prediction horizon.
    region : dict or (x_min, x_max), optional
        The state box ``R_x`` (finite).  It must contain every trajectory the proofs compare
        (for Lemma 4.2: the optimal and the candidate trajectories from the states of the
        stability region Sigma_V); the constants hold on it, not on R^n.
    rel_tol, max_boxes
        Passed to the branch and bound.

    Returns
    -------
    dict
        ``{"L_phi", "L_G", "L_F", "L_Vf", "L_J": float, "T_p": float,
        "region": {"x_min", "x_max", "u_min", "u_max"}, "method": str,
        "bounds": {name: Bound.as_dict()}}`` (JSON-ready).

    Raises
    ------
    InputError
        For a missing or unbounded region, or when a constant could not be bounded.
    """
    n = int(model.n)
    m = int(model.m)
    x_min: ArrayLike | None
    x_max: ArrayLike | None
    if isinstance(constraints_or_boxes, Constraints):
        u_min, u_max = constraints_or_boxes.u_min, constraints_or_boxes.u_max
        x_min, x_max = constraints_or_boxes.x_min, constraints_or_boxes.x_max
    elif isinstance(constraints_or_boxes, Mapping):
        u_min, u_max = _pair(constraints_or_boxes, "u_min", "u_max")
        x_min, x_max = constraints_or_boxes.get("x_min"), constraints_or_boxes.get("x_max")
    else:
        u_min, u_max = _pair(constraints_or_boxes, "u_min", "u_max")
        x_min = x_max = None
    if region is not None:
        x_min, x_max = _pair(region, "x_min", "x_max")
    if x_min is None or x_max is None:
        raise InputError("the state region R_x is needed: give region = (x_min, x_max) or "
                         "finite x_min, x_max in the constraints", key="region")
    xl, xh = _box(x_min, x_max, n, "x")
    ul, uh = _finite_or_none(u_min, u_max, m)
    T_p = positive_scalar(T_p, "T_p")
    kw: dict[str, Any] = dict(rel_tol=rel_tol, max_boxes=max_boxes)
    b_phi = lipschitz_phi(model, xl, xh, ul, uh, **kw)
    b_G = bound_input_gain(model, xl, xh, ul, uh, **kw)
    b_F = lipschitz_quadratic(_square(Q, "Q"), xl, xh)
    b_V = lipschitz_quadratic(_square(P, "P"), xl, xh)
    for name, b in (("L_phi", b_phi), ("L_G", b_G), ("L_F", b_F), ("L_Vf", b_V)):
        if not math.isfinite(b.value):
            raise InputError(f"{name} could not be bounded over the region ({b.method})",
                             key="region")
    L_J = lipschitz_value_function(b_F.value, b_V.value, b_phi.value, T_p) * (1 + 16 * EPS)

    def lst(a: Array | None) -> list[float] | None:
        return None if a is None else [float(v) for v in a]

    method = ("sound upper bounds over R_x x U: L_phi = sup ||d phi/dx||_2 (4.2) and "
              "L_G = sup ||g(x)||_2 (Assumption 4.1) by interval branch and bound (closed form "
              "for an LTI plant), L_F = sup ||2Qx||_2 and L_Vf = sup ||2Px||_2 (Lemma 4.1) over "
              "the vertices of R_x, L_J from (4.17); valid for trajectories that stay in R_x")
    return {
        "L_phi": b_phi.value, "L_G": b_G.value, "L_F": b_F.value, "L_Vf": b_V.value,
        "L_J": float(L_J), "T_p": T_p,
        "region": {"x_min": lst(xl), "x_max": lst(xh), "u_min": lst(ul), "u_max": lst(uh)},
        "method": method,
        "bounds": {"L_phi": b_phi.as_dict(), "L_G": b_G.as_dict(), "L_F": b_F.as_dict(),
                   "L_Vf": b_V.as_dict(),
                   "L_J": {"value": float(L_J), "method": "(4.17) from the bounds above, "
                           "rounded up by 16 ulps (L_J is increasing in L_F, L_Vf, L_phi)"}},
    }


# --- the region R_x of Chapters 4 and 5 --------------------------------------------------------

def constants_region(constraints: Constraints, terminal: TerminalIngredients, *,
                     region: Any = None, x0: ArrayLike | None = None) -> dict[str, Any] | None:
    """The state box R_x over which the Lipschitz constants of Chapters 4 and 5 are bounded
    (they hold for trajectories that stay in it), in the error coordinates of the target.

    ``region`` as given (x0, when known, must lie in it); else the state bounds x_min, x_max,
    and on every state without finite bounds a box around x0 and the target (the origin):
    centred on the target, of half-width the larger of ``REGION_MARGIN`` ||x0||_inf (x0 with
    a margin) and the half-width sqrt(level (P^-1)_ii) of Phi's bounding box (the terminal
    region, where the dual mode takes over).

    Parameters
    ----------
    constraints : Constraints
        The state bounds.
    terminal : TerminalIngredients
        P and the level of Phi.
    region : dict or (x_min, x_max), optional
        ``{"x_min": [...], "x_max": [...]}`` or a pair.
    x0 : array_like, optional
        The initial state (error coordinates).

    Returns
    -------
    dict or None
        ``{"x_min", "x_max", "source"}`` (lists; ``source`` says where the box came from:
        "given", "the state bounds" or the box around x0), or None when a state has no finite
        bound and x0 is not known.

    Raises
    ------
    InputError
        (key ``region``) for a malformed region, x_min >= x_max or x0 outside it.
    """
    n = constraints.n
    start = None if x0 is None else as_vector(x0, "x0", n)
    if region is not None:
        if isinstance(region, dict):
            if set(region) != {"x_min", "x_max"}:
                raise InputError("expected {x_min: [...], x_max: [...]}", key="region")
            pair = region["x_min"], region["x_max"]
        elif isinstance(region, list | tuple) and len(region) == 2:
            pair = region[0], region[1]
        else:
            raise InputError("expected {x_min: [...], x_max: [...]} or (x_min, x_max)",
                             key="region")
        lo, hi = as_vector(pair[0], "region.x_min", n), as_vector(pair[1], "region.x_max", n)
        if not np.all(lo < hi):
            raise InputError("expected x_min < x_max componentwise", key="region")
        if start is not None and not np.all((lo <= start) & (start <= hi)):
            raise InputError(f"x0 = {start.tolist()} lies outside the region: the constants "
                             "would not hold along the run", key="region")
        return {"x_min": lo.tolist(), "x_max": hi.tolist(), "source": "given"}
    lo, hi = constraints.x_min.astype(float), constraints.x_max.astype(float)
    open_ = ~(np.isfinite(lo) & np.isfinite(hi))
    if not open_.any():
        return {"x_min": lo.tolist(), "x_max": hi.tolist(), "source": "the state bounds"}
    if start is None:
        return None
    half = np.maximum(REGION_MARGIN * float(np.max(np.abs(start))),
                      np.sqrt(terminal.level * np.diag(np.linalg.inv(terminal.P))))
    lo, hi = np.where(open_, -half, lo), np.where(open_, half, hi)
    which = ("every state" if open_.all() else "the states " + ", ".join(
        str(i + 1) for i in np.flatnonzero(open_)) + " (the state bounds elsewhere)")
    return {"x_min": lo.tolist(), "x_max": hi.tolist(),
            "source": f"a box around x0 = {start.tolist()} and the target on {which}: "
                      f"centred on the target, half-width max({REGION_MARGIN:g} ||x0 - x_s||_inf, "
                      "Phi's bounding box); the constants hold while the state stays in it"}


def outside_region(region: dict[str, Any] | None, x: ArrayLike) -> bool:
    """Whether the state ``x`` lies outside the box ``region`` ({"x_min", "x_max"}, from
    :func:`constants_region`; None: no box, the constants hold everywhere)."""
    if region is None:
        return False
    lo, hi = np.asarray(region["x_min"]), np.asarray(region["x_max"])
    return not bool(np.all((lo <= x) & (x <= hi)))


# --- the constant of Chapter 5 ------------------------------------------------------------------

def chapter5_lipschitz(model: Any, P: ArrayLike, constraints: Constraints,
                       region: dict[str, Any] | None = None, *, rel_tol: float = 0.05,
                       max_boxes: int = 200_000) -> dict[str, Any]:
    """L_phi of (5.8), the Lipschitz constant of phi in the P_f-norm, bounded soundly: for an
    LTI plant ||A||_{P_f} (closed form, on all of R^n), for a nonlinear one the supremum of
    ||d phi/dx||_{P_f} over R_x x U (:func:`lipschitz_phi`, ``norm="P"``).  Algorithms 5.1
    and 5.2 call it for an L_phi not given, from Python and from a scenario file alike.

    Parameters
    ----------
    model : LinearModel or NonlinearModel
        The plant phi(x, u) (5.1).
    P : array_like, shape (n, n)
        P_f, the weight of the norm.
    constraints : Constraints
        The input box U (an unbounded input is accepted where the Jacobian does not depend
        on u).
    region : dict, optional
        The state box R_x ({"x_min", "x_max"}, e.g. from :func:`constants_region`); required
        for a nonlinear plant, not used for an LTI one.
    rel_tol, max_boxes
        Passed to the branch and bound.

    Returns
    -------
    dict
        ``{"L_phi": float, "L_phi_lower": float, "method": str, "region": {"x_min", "x_max",
        "u_min", "u_max"} or None}`` (JSON-ready; ``region`` None for an LTI plant, whose
        bound holds everywhere).

    Raises
    ------
    InputError
        (key ``region``) for a nonlinear plant without a region, or when L_phi could not be
        bounded over it.
    """
    n, m = int(model.n), int(model.m)
    if isinstance(model, LinearModel):
        bound = constant_bound(model.A, _weight_for("P", P, n), "L_phi = ||A||_P (LTI plant, "
                               "on all of R^n)", _norm_text("P"))
        box = None
    else:
        if region is None:
            raise InputError("L_phi of (5.8) is bounded over a state box R_x: give region = "
                             "{x_min, x_max} (or L_phi)", key="region")
        xl, xh = _box(region["x_min"], region["x_max"], n, "x")
        ul, uh = _finite_or_none(constraints.u_min, constraints.u_max, m)
        bound = lipschitz_phi(model, xl, xh, ul, uh, norm="P", P=P, rel_tol=rel_tol,
                              max_boxes=max_boxes)
        if not math.isfinite(bound.value):
            raise InputError(f"L_phi could not be bounded over the region ({bound.method})",
                             key="region")
        box = {"x_min": xl.tolist(), "x_max": xh.tolist(),
               "u_min": None if ul is None else ul.tolist(),
               "u_max": None if uh is None else uh.tolist()}
    return {"L_phi": bound.value, "L_phi_lower": bound.lower, "method": bound.method,
            "region": box}
