"""Nonlinear plants x' = f(x, u) written with CasADi operations (eq. (2.5)), and the
input-affine class x' = f(x) + g(x) u of Chapter 4 (eq. (4.1))."""

from __future__ import annotations

from collections.abc import Callable

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike

from .._validation import Array, names, positive_int
from ..errors import InputError


def _as_column(expr: object, size: int, what: str) -> ca.SX:
    if isinstance(expr, list | tuple):
        expr = ca.vertcat(*expr)
    expr = ca.SX(expr) if not isinstance(expr, ca.SX) else expr
    if expr.numel() != size:
        raise InputError(f"{what} returned {expr.numel()} entries, expected {size}",
                         key="dynamics")
    return ca.reshape(expr, size, 1)


class NonlinearModel:
    """A nonlinear plant ``x' = f(x, u)``.

    Parameters
    ----------
    f : callable
        ``f(x, u)`` returning the state derivative; ``x`` and ``u`` are CasADi column
        vectors, so ``f`` must use CasADi operations (``casadi.sin``, ``casadi.vertcat``...).
        A list of expressions is accepted as return value.
    n, m : int
        Numbers of states and inputs.
    name, state_names, input_names : optional
        Labels.

    Notes
    -----
    The origin must be an equilibrium, f(0, 0) = 0 (Assumption 2.1).  ``f`` is traced once into
    a ``casadi.Function`` (``casadi_function``) that the optimisers and integrators share.
    """

    is_linear = False
    is_input_affine = False

    def __init__(self, f: Callable[[ca.SX, ca.SX], object], n: int, m: int, *,
                 name: str = "nonlinear", state_names: list[str] | None = None,
                 input_names: list[str] | None = None):
        n = positive_int(n, "state_dim")
        m = positive_int(m, "input_dim")
        x = ca.SX.sym("x", n)
        u = ca.SX.sym("u", m)
        try:
            xdot = _as_column(f(x, u), n, "f(x, u)")
        except InputError:
            raise
        except (Exception, SystemExit) as exc:  # the user's function could not be traced
            raise InputError(f"f(x, u) could not be evaluated on CasADi symbols ({exc}); write it "
                             "with casadi operations", key="dynamics") from None
        self._init_common(x, u, xdot, name, state_names, input_names)

    def _init_common(self, x: ca.SX, u: ca.SX, xdot: ca.SX, name: str,
                     state_names: list[str] | None, input_names: list[str] | None) -> None:
        self.n = x.numel()
        self.m = u.numel()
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
        f00 = np.asarray(self.casadi_function(np.zeros(self.n), np.zeros(self.m))).ravel()
        if not np.all(np.isfinite(f00)) or np.max(np.abs(f00)) > 1e-9:
            raise InputError(f"the origin must be an equilibrium (Assumption 2.1), but "
                             f"f(0, 0) = {np.array2string(f00, precision=4)}", key="dynamics")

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
    """

    is_input_affine = True

    def __init__(self, f: Callable[[ca.SX], object], g: Callable[[ca.SX], object], n: int,
                 m: int, *, name: str = "input-affine", state_names: list[str] | None = None,
                 input_names: list[str] | None = None):
        n = positive_int(n, "state_dim")
        m = positive_int(m, "input_dim")
        x = ca.SX.sym("x", n)
        u = ca.SX.sym("u", m)
        try:
            drift = _as_column(f(x), n, "f(x)")
            gx = g(x)
            if isinstance(gx, list | tuple):
                gx = ca.vertcat(*[ca.horzcat(*row) if isinstance(row, list | tuple) else row
                                  for row in gx])
            gx = ca.SX(gx)
        except InputError:
            raise
        except (Exception, SystemExit) as exc:
            raise InputError(f"f(x) or g(x) could not be evaluated on CasADi symbols ({exc}); "
                             "write them with casadi operations", key="dynamics") from None
        if gx.shape != (n, m):
            raise InputError(f"g(x) must be {n}x{m}, got {gx.shape[0]}x{gx.shape[1]}",
                             key="dynamics")
        self.drift_function = ca.Function("f0", [x], [drift])
        self.input_matrix_function = ca.Function("g", [x], [gx])
        self._init_common(x, u, drift + ca.mtimes(gx, u), name, state_names, input_names)

    def input_matrix(self, x: ArrayLike) -> Array:
        """g(x)."""
        return np.asarray(self.input_matrix_function(np.asarray(x, float)))
