"""Nonlinear plants x' = f(x, u) written with CasADi operations (or numpy functions CasADi
maps onto its own; eq. (2.5)), and the input-affine class x' = f(x) + g(x) u of Chapter 4
(eq. (4.1))."""

from __future__ import annotations

import warnings
from collections.abc import Callable
from typing import Any

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike

from .._validation import Array, names, positive_int, units
from ..errors import InputError
from .linear import check_equilibrium, operating_point, output_matrix

#: Spare entries of the symbols a failing function is traced again on, to tell a wrong
#: ``state_dim`` or ``input_dim`` (it reads x[n] or u[m]) from other errors.
_SPARE = 8
_LETTER = {"state_dim": "x", "input_dim": "u"}


def _trace(fn: Callable[..., object], *args: ca.SX) -> object:
    """``fn(*args)`` on CasADi symbols.  numpy functions applied to them (``np.sin(x[0])``,
    ``np.array([...])``) give CasADi values, as with casadi operations; CasADi's FutureWarning
    about them is not shown."""
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=r"\s*casadi: a numpy function was called",
                                category=FutureWarning)
        return fn(*args)


def _sx(expr: Any) -> ca.SX:
    """A returned expression as an SX (a list is stacked, a list of rows is a matrix)."""
    if isinstance(expr, np.ndarray) and expr.dtype == object:
        expr = expr.tolist()
    if isinstance(expr, list | tuple):
        expr = ca.vertcat(*[ca.horzcat(*row) if isinstance(row, list | tuple) else row
                            for row in expr])
    return ca.SX(expr) if not isinstance(expr, ca.SX) else expr


def _as_column(expr: object, size: int, what: str) -> ca.SX:
    expr = _sx(expr)
    if expr.numel() != size:
        count = expr.numel()
        raise InputError(f"{what} returned {count} value{'' if count == 1 else 's'} but "
                         f"state_dim = {size}", key="state_dim")
    return ca.reshape(expr, size, 1)


def _size_error(what: str, fn: Callable[..., object], dims: dict[str, int],
                exc: BaseException) -> InputError:
    """Why ``fn`` could not be traced: the entry beyond ``state_dim`` / ``input_dim`` it reads
    (found by tracing it on longer symbols), else the error itself."""
    spare = {key: ca.SX.sym(_LETTER[key], size + _SPARE) for key, size in dims.items()}
    try:
        wide = _sx(_trace(fn, *spare.values()))
    except (Exception, SystemExit):
        wide = None
    if wide is not None:
        for key, sym in spare.items():
            used = [i for i in range(sym.numel()) if ca.depends_on(wide, sym[i])]
            if used and used[-1] >= dims[key]:
                return InputError(f"{what} reads {_LETTER[key]}[{used[-1]}] but {key} = "
                                  f"{dims[key]}", key=key)
    return InputError(f"{what} could not be evaluated on CasADi symbols "
                      f"({type(exc).__name__}: {exc}); write it with casadi or numpy "
                      "operations", key="dynamics")


class NonlinearModel:
    """A nonlinear plant ``x' = f(x, u)``.

    Parameters
    ----------
    f : callable
        ``f(x, u)`` returning the state derivative; ``x`` and ``u`` are CasADi column
        vectors, so ``f`` must use CasADi operations (``casadi.sin``, ``casadi.vertcat``...)
        or numpy functions that CasADi maps onto its own (``numpy.sin``, ``numpy.array``).
        A list of expressions is accepted as return value.
    n, m : int
        Numbers of states and inputs.
    C : array_like, shape (p, n), optional
        Output matrix of y = C x (default the identity); attributes ``C`` and ``p``.
    name, state_names, input_names : optional
        Labels.
    state_units, input_units : list of str, optional
        Units of the states and inputs (attributes default None), for figures' axis labels.

    Attributes
    ----------
    operating_point : (ndarray, ndarray) or None
        ``(x_s, u_s)`` for a model in error coordinates made by :meth:`about`, else None.

    Notes
    -----
    The schemes need the origin to be an equilibrium, f(0, 0) = 0 (Assumption 2.1;
    :meth:`require_equilibrium`); a plant that runs about another steady state is controlled in
    error coordinates, :meth:`about`.  ``f`` is traced once into a ``casadi.Function``
    (``casadi_function``) that the optimisers and integrators share.
    """

    is_linear = False
    is_input_affine = False
    state_units: list[str] | None = None
    input_units: list[str] | None = None

    def __init__(self, f: Callable[[ca.SX, ca.SX], object], n: int, m: int, *,
                 C: ArrayLike | None = None, name: str = "nonlinear",
                 state_names: list[str] | None = None, input_names: list[str] | None = None,
                 state_units: list[str] | None = None, input_units: list[str] | None = None):
        n = positive_int(n, "state_dim")
        m = positive_int(m, "input_dim")
        x = ca.SX.sym("x", n)
        u = ca.SX.sym("u", m)
        try:
            xdot = _trace(f, x, u)
        except (Exception, SystemExit) as exc:  # the user's function could not be traced
            raise _size_error("f(x, u)", f, {"state_dim": n, "input_dim": m}, exc) from None
        xdot = _as_column(xdot, n, "f(x, u)")
        self._init_common(x, u, xdot, name, state_names, input_names, output_matrix(C, n))
        self._set_units(state_units, input_units)

    def _set_units(self, state_units: list[str] | None, input_units: list[str] | None) -> None:
        self.state_units = (units(state_units, "state_units", self.n)
                            if state_units is not None else None)
        self.input_units = (units(input_units, "input_units", self.m)
                            if input_units is not None else None)

    def _init_common(self, x: ca.SX, u: ca.SX, xdot: ca.SX, name: str,
                     state_names: list[str] | None, input_names: list[str] | None,
                     C: Array) -> None:
        self.n = x.numel()
        self.m = u.numel()
        self.C: Array = C
        self.operating_point: tuple[Array, Array] | None = None
        self.name = name
        self.state_names = (names(state_names, "state_names", self.n)
                            if state_names is not None
                            else [f"x{i + 1}" for i in range(self.n)])
        self.input_names = (names(input_names, "input_names", self.m)
                            if input_names is not None
                            else [f"u{j + 1}" for j in range(self.m)])
        self.casadi_function = ca.Function("f", [x, u], [xdot], ["x", "u"], ["xdot"])
        self._jac = ca.Function("jacobians", [x, u],
                                [ca.jacobian(xdot, x), ca.jacobian(xdot, u)])

    def require_equilibrium(self, key: str = "model") -> None:
        """Check Assumption 2.1, f(0, 0) = 0, which every scheme of the thesis relies on.

        A plant that runs about another steady state is accepted as a model; a strategy needs
        it in error coordinates, :meth:`about` (with ``apmpc.numerics.targets.steady_state``
        for the steady state of a reference).

        Raises
        ------
        InputError
            When ||f(0, 0)|| > 1e-9 or is not finite (key ``key``).
        """
        f00 = np.asarray(self.casadi_function(np.zeros(self.n), np.zeros(self.m))).ravel()
        if not np.all(np.isfinite(f00)) or np.max(np.abs(f00)) > 1e-9:
            raise InputError(f"the origin must be an equilibrium (Assumption 2.1), but "
                             f"f(0, 0) = {np.array2string(f00, precision=4)}: control it about a "
                             "steady state, model.about(x_s, u_s)", key=key)

    @property
    def p(self) -> int:
        """Number of outputs (rows of C)."""
        return self.C.shape[0]

    def rhs(self, x: ArrayLike, u: ArrayLike) -> Array:
        """The vector field at (x, u)."""
        return np.asarray(self.casadi_function(np.asarray(x, float), np.asarray(u, float))).ravel()

    def jacobians(self, x: ArrayLike, u: ArrayLike) -> tuple[Array, Array]:
        """(df/dx, df/du) at (x, u)."""
        jx, ju = self._jac(np.asarray(x, float), np.asarray(u, float))
        return np.asarray(jx), np.asarray(ju)

    def linearization(self) -> tuple[Array, Array]:
        """(A_f, B_f) = (df/dx, df/du) at the origin, eq. (5.3)."""
        return self.jacobians(np.zeros(self.n), np.zeros(self.m))

    def about(self, x_s: ArrayLike, u_s: ArrayLike) -> NonlinearModel:
        """The plant in error coordinates e = x - x_s, v = u - u_s: e' = f_e(e, v) with
        f_e(e, v) = f(x_s + e, u_s + v).

        The origin of the new model is an equilibrium, f_e(0, 0) = 0, which is what the
        thesis's Assumption 2.1 asks of a plant; every scheme can then regulate it to the
        origin, i.e. the original plant to (x_s, u_s).  State and input names, n, m and C are
        kept (its outputs are deviations C e = y - C x_s); ``linearization()`` of the new model
        is the Jacobian of f at (x_s, u_s).  An :class:`InputAffineModel` stays input-affine.

        Parameters
        ----------
        x_s, u_s : array_like
            A steady state, f(x_s, u_s) = 0 (e.g. from
            :func:`apmpc.numerics.targets.steady_state`).

        Raises
        ------
        InputError
            key ``"x_s"`` when ||f(x_s, u_s)|| > 1e-8 (1 + ||x_s||); ``"x_s"`` / ``"u_s"`` for
            a wrong size.
        """
        xs, us = operating_point(x_s, u_s, self.n, self.m)
        check_equilibrium(self.rhs(xs, us), xs, "f(x_s, u_s)")
        e = ca.SX.sym("x", self.n)
        v = ca.SX.sym("u", self.m)
        shifted = self._shifted(e, v, xs, us)
        if self.operating_point is not None:
            xs, us = xs + self.operating_point[0], us + self.operating_point[1]
        shifted.operating_point = (xs, us)
        return shifted

    def _shifted(self, e: ca.SX, v: ca.SX, x_s: Array, u_s: Array) -> NonlinearModel:
        """A NonlinearModel with f_e(e, v) = f(x_s + e, u_s + v) (see :meth:`about`)."""
        out = NonlinearModel.__new__(NonlinearModel)
        xdot = self.casadi_function(ca.DM(x_s) + e, ca.DM(u_s) + v)
        out._init_common(e, v, xdot, *self._shifted_labels())
        out._set_units(self.state_units, self.input_units)
        return out

    def _shifted_labels(self) -> tuple[str, list[str], list[str], Array]:
        return (f"{self.name} about (x_s, u_s)", list(self.state_names), list(self.input_names),
                self.C.copy())

    def __repr__(self) -> str:
        return f"{type(self).__name__}(name={self.name!r}, n={self.n}, m={self.m})"


class InputAffineModel(NonlinearModel):
    """An input-affine plant ``x' = f(x) + g(x) u`` (eq. (4.1)).

    Parameters
    ----------
    f : callable
        Drift ``f(x)`` (CasADi operations), with f(0) = 0.
    g : callable
        Input matrix ``g(x)``, returning an n x m CasADi matrix (or nested lists).
    n, m : int
        Numbers of states and inputs.
    C : array_like, shape (p, n), optional
        Output matrix of y = C x (default the identity).
    name, state_names, input_names : optional
        Labels.
    state_units, input_units : list of str, optional
        Units of the states and inputs (attributes default None), for figures' axis labels.
    """

    is_input_affine = True

    def __init__(self, f: Callable[[ca.SX], object], g: Callable[[ca.SX], object], n: int,
                 m: int, *, C: ArrayLike | None = None, name: str = "input-affine",
                 state_names: list[str] | None = None, input_names: list[str] | None = None,
                 state_units: list[str] | None = None, input_units: list[str] | None = None):
        n = positive_int(n, "state_dim")
        m = positive_int(m, "input_dim")
        x = ca.SX.sym("x", n)
        u = ca.SX.sym("u", m)
        traced = {}
        for what, fn in (("f(x)", f), ("g(x)", g)):
            try:
                traced[what] = _sx(_trace(fn, x))
            except (Exception, SystemExit) as exc:
                raise _size_error(what, fn, {"state_dim": n}, exc) from None
        drift = _as_column(traced["f(x)"], n, "f(x)")
        gx = traced["g(x)"]
        if gx.shape != (n, m):
            raise InputError(f"g(x) must be {n}x{m}, got {gx.shape[0]}x{gx.shape[1]}",
                             key="dynamics")
        self._init_affine(x, u, drift, gx, name, state_names, input_names, output_matrix(C, n))
        self._set_units(state_units, input_units)

    def _init_affine(self, x: ca.SX, u: ca.SX, drift: ca.SX, gx: ca.SX, name: str,
                     state_names: list[str] | None, input_names: list[str] | None,
                     C: Array) -> None:
        self.drift_function = ca.Function("f0", [x], [drift])
        self.input_matrix_function = ca.Function("g", [x], [gx])
        self._init_common(x, u, drift + ca.mtimes(gx, u), name, state_names, input_names, C)

    def _shifted(self, e: ca.SX, v: ca.SX, x_s: Array, u_s: Array) -> InputAffineModel:
        """f_e(e) + g_e(e) v with f_e(e) = f(x_s + e) + g(x_s + e) u_s, g_e(e) = g(x_s + e)."""
        g_e = self.input_matrix_function(ca.DM(x_s) + e)
        drift = self.drift_function(ca.DM(x_s) + e) + ca.mtimes(g_e, ca.DM(u_s))
        out = InputAffineModel.__new__(InputAffineModel)
        out._init_affine(e, v, drift, g_e, *self._shifted_labels())
        out._set_units(self.state_units, self.input_units)
        return out

    def input_matrix(self, x: ArrayLike) -> Array:
        """g(x)."""
        return np.asarray(self.input_matrix_function(np.asarray(x, float)))
