"""Continuous-time linear time-invariant plants, x'(t) = A x(t) + B u(t) (+ w(t)), eq. (3.1)."""

from __future__ import annotations

from typing import Any

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike

from .._validation import Array, as_matrix, names
from ..errors import InputError


class LinearModel:
    """A continuous LTI plant ``x' = A x + B u``.

    Parameters
    ----------
    A : array_like, shape (n, n), or a python-control ``StateSpace``
        State matrix.  A continuous-time ``control.StateSpace`` (or any object with ``A``, ``B``
        and ``dt == 0``) may be passed instead, in which case ``B`` must be omitted.
    B : array_like, shape (n, m)
        Input matrix.
    name : str, optional
        A label used in results and plots.
    state_names, input_names : sequence of str, optional
        Labels of the states and inputs (default ``x1..xn``, ``u1..um``).

    Notes
    -----
    python-control is never imported by apmpc: a ``StateSpace`` is recognised by its attributes,
    so apmpc does not depend on that package.
    """

    is_linear = True
    is_input_affine = True

    def __init__(self, A: ArrayLike | Any, B: ArrayLike | None = None, *, name: str = "linear",
                 state_names: list[str] | None = None, input_names: list[str] | None = None):
        if B is None:
            A, B = _from_state_space(A)
        self.A: Array = as_matrix(A, "A")
        n = self.A.shape[0]
        if self.A.shape[1] != n:
            raise InputError(f"must be square, got shape {self.A.shape[0]}x{self.A.shape[1]}",
                             key="A")
        if n == 0:
            raise InputError("expected at least one state (A is 0x0)", key="A")
        self.B: Array = as_matrix(B, "B", (n, None))
        if self.B.shape[1] == 0:
            raise InputError("expected at least one input (B has no columns)", key="B")
        if not np.any(self.B):
            raise InputError("is zero: the input does not act on the plant", key="B")
        self.name = name
        self.state_names = (names(state_names, "state_names", n) if state_names is not None
                            else [f"x{i + 1}" for i in range(n)])
        self.input_names = (names(input_names, "input_names", self.m)
                            if input_names is not None
                            else [f"u{j + 1}" for j in range(self.m)])
        x = ca.SX.sym("x", n)
        u = ca.SX.sym("u", self.m)
        xdot = ca.mtimes(self.A, x) + ca.mtimes(self.B, u)
        self.casadi_function = ca.Function("f", [x, u], [xdot], ["x", "u"], ["xdot"])

    @property
    def n(self) -> int:
        """Number of states."""
        return self.A.shape[0]

    @property
    def m(self) -> int:
        """Number of inputs."""
        return self.B.shape[1]

    def rhs(self, x: ArrayLike, u: ArrayLike) -> Array:
        """The vector field A x + B u."""
        return self.A @ np.asarray(x, float) + self.B @ np.asarray(u, float)

    def linearization(self) -> tuple[Array, Array]:
        """(A_f, B_f) at the origin, eq. (5.3); for an LTI plant simply (A, B)."""
        return self.A.copy(), self.B.copy()

    def input_matrix(self, x: ArrayLike) -> Array:
        """g(x) of the input-affine form f(x) + g(x) u; here the constant B."""
        return self.B.copy()

    def __repr__(self) -> str:
        return f"LinearModel(name={self.name!r}, n={self.n}, m={self.m})"


def _from_state_space(sys: Any) -> tuple[ArrayLike, ArrayLike]:
    if not (hasattr(sys, "A") and hasattr(sys, "B")):
        raise InputError("give A and B, or a continuous-time StateSpace object", key="B")
    dt = getattr(sys, "dt", 0)
    if dt not in (0, None) and dt is not False:
        raise InputError(f"the StateSpace is discrete-time (dt = {dt}); apmpc models continuous "
                         "plants and discretises them itself", key="A")
    return np.asarray(sys.A, float), np.asarray(sys.B, float)
