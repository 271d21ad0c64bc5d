"""Continuous-time linear time-invariant plants, x'(t) = A x(t) + B u(t) (+ w(t)), eq. (3.1),
with outputs y = C x."""

from __future__ import annotations

import re
from typing import Any

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike

from .._validation import Array, as_float_array, as_matrix, as_vector, names, units
from ..errors import InputError

#: Relative tolerance of an equilibrium: (x_s, u_s) is one when
#: ||f(x_s, u_s)|| <= EQUILIBRIUM_TOL (1 + ||x_s||).
EQUILIBRIUM_TOL = 1e-8


def output_matrix(C: ArrayLike | None, n: int) -> Array:
    """The output matrix of y = C x: shape (p, n), p >= 1 (default the identity, y = x).

    A vector of n entries is one output row.  Raises InputError with key ``"C"``.
    """
    if C is None:
        return np.eye(n)
    arr = as_float_array(C, "C")
    if arr.ndim == 1 and arr.size == n:
        arr = arr.reshape(1, n)
    if arr.ndim != 2 or arr.shape[1] != n or arr.shape[0] == 0:
        got = "x".join(str(s) for s in arr.shape) if arr.ndim else "a scalar"
        raise InputError(f"expected shape (p, n) = (p, {n}): one row per output and one "
                         f"column per state, p >= 1; got {got}", key="C")
    return arr


def operating_point(x_s: ArrayLike, u_s: ArrayLike, n: int, m: int) -> tuple[Array, Array]:
    """(x_s, u_s) checked as vectors of n and m entries (keys ``"x_s"``, ``"u_s"``)."""
    return as_vector(x_s, "x_s", n), as_vector(u_s, "u_s", m)


def check_equilibrium(residual: Array, x_s: Array, what: str) -> None:
    """Raise InputError (key ``"x_s"``) unless ``||residual|| <= EQUILIBRIUM_TOL (1 + ||x_s||)``;
    ``what`` names the residual, e.g. ``"A x_s + B u_s"``."""
    size = float(np.linalg.norm(residual))
    if not np.isfinite(size) or size > EQUILIBRIUM_TOL * (1.0 + float(np.linalg.norm(x_s))):
        raise InputError(f"(x_s, u_s) is not an equilibrium: {what} = "
                         f"{np.array2string(residual, precision=4)} (norm {size:.3g}, allowed "
                         f"{EQUILIBRIUM_TOL:g} (1 + ||x_s||))", key="x_s")


class LinearModel:
    """A continuous LTI plant ``x' = A x + B u``.

    Parameters
    ----------
    A : array_like, shape (n, n), or a python-control ``StateSpace``
        State matrix.  A continuous-time ``control.StateSpace`` (or any object with ``A``, ``B``
        and ``dt == 0``) may be passed instead, in which case ``B`` must be omitted: its ``C``
        (when its ``D`` is zero), its name and its ``state_labels``, ``input_labels`` and
        ``output_labels`` are kept unless given here (:func:`apmpc.from_control`).
    B : array_like, shape (n, m)
        Input matrix.
    C : array_like, shape (p, n), optional
        Output matrix of y = C x (default the identity: every state is measured and
        referenced; for a ``StateSpace``, its ``C``).
    name : str, optional
        A label used in results and plots (default "linear", or the ``StateSpace``'s name).
    state_names, input_names, output_names : sequence of str, optional
        Labels of the states, inputs and outputs (default ``x1..xn``, ``u1..um``, ``y1..yp``).
    state_units, input_units : sequence of str, optional
        Their units (e.g. ``["m", "m/s"]``, ``["N"]``; attributes default None), used in the
        axis labels of figures ("position [m]").

    Attributes
    ----------
    A, B, C : ndarray
        The matrices; ``n``, ``m``, ``p`` their sizes.
    operating_point : (ndarray, ndarray) or None
        ``(x_s, u_s)`` for a model in error coordinates made by :meth:`about`, else None.

    Notes
    -----
    python-control is never imported by apmpc: a ``StateSpace`` is recognised by its attributes,
    so apmpc does not depend on that package.  apmpc's outputs are y = C x: a ``StateSpace``
    with a direct feedthrough ``D != 0`` needs ``C`` given here.
    """

    is_linear = True
    is_input_affine = True

    def __init__(self, A: ArrayLike | Any, B: ArrayLike | None = None, *,
                 C: ArrayLike | None = None, name: str | None = None,
                 state_names: list[str] | None = None, input_names: list[str] | None = None,
                 state_units: list[str] | None = None, input_units: list[str] | None = None,
                 output_names: list[str] | None = None):
        if B is None:
            sys = state_space_parts(A, outputs=C is None)
            A, B, C = sys["A"], sys["B"], sys.get("C", C)
            name = sys["name"] if name is None else name
            state_names = sys["state_names"] if state_names is None else state_names
            input_names = sys["input_names"] if input_names is None else input_names
            output_names = sys.get("output_names") if output_names is None else output_names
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
        self.C: Array = output_matrix(C, n)
        self.operating_point: tuple[Array, Array] | None = None
        self.name = "linear" if name is None else name
        self._output_names = (None if output_names is None
                              else names(output_names, "output_names", self.C.shape[0]))
        self.state_names = (names(state_names, "state_names", n) if state_names is not None
                            else [f"x{i + 1}" for i in range(n)])
        self.input_names = (names(input_names, "input_names", self.m)
                            if input_names is not None
                            else [f"u{j + 1}" for j in range(self.m)])
        self.state_units: list[str] | None = (units(state_units, "state_units", n)
                                              if state_units is not None else None)
        self.input_units: list[str] | None = (units(input_units, "input_units", self.m)
                                              if input_units is not None else None)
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

    @property
    def p(self) -> int:
        """Number of outputs (rows of C)."""
        return self.C.shape[0]

    @property
    def output_names(self) -> list[str]:
        """Labels of the outputs y = C x: those given (a ``StateSpace``'s ``output_labels``)
        while C keeps their number of rows, else ``y1..yp``."""
        given = self._output_names
        return (list(given) if given is not None and len(given) == self.p
                else [f"y{i + 1}" for i in range(self.p)])

    def rhs(self, x: ArrayLike, u: ArrayLike) -> Array:
        """The vector field A x + B u."""
        return self.A @ np.asarray(x, float) + self.B @ np.asarray(u, float)

    def linearization(self) -> tuple[Array, Array]:
        """(A_f, B_f) at the origin, eq. (5.3); for an LTI plant simply (A, B)."""
        return self.A.copy(), self.B.copy()

    def input_matrix(self, x: ArrayLike) -> Array:
        """g(x) of the input-affine form f(x) + g(x) u; here the constant B."""
        return self.B.copy()

    def about(self, x_s: ArrayLike, u_s: ArrayLike) -> LinearModel:
        """The plant in error coordinates e = x - x_s, v = u - u_s: e' = A e + B v.

        The matrices A, B, C are unchanged; what changes is the meaning of the coordinates, in
        which the origin is again an equilibrium (Assumption 2.1).  The outputs of the new
        model are deviations C e = y - C x_s.

        Parameters
        ----------
        x_s, u_s : array_like
            A steady state, A x_s + B u_s = 0 (e.g. from
            :func:`apmpc.numerics.targets.steady_state`).

        Raises
        ------
        InputError
            key ``"x_s"`` when ||A x_s + B u_s|| > 1e-8 (1 + ||x_s||); ``"x_s"`` / ``"u_s"``
            for a wrong size.
        """
        xs, us = operating_point(x_s, u_s, self.n, self.m)
        check_equilibrium(self.A @ xs + self.B @ us, xs, "A x_s + B u_s")
        shifted = LinearModel(self.A, self.B, C=self.C, name=f"{self.name} about (x_s, u_s)",
                              state_names=self.state_names, input_names=self.input_names,
                              state_units=self.state_units, input_units=self.input_units,
                              output_names=self.output_names)
        if self.operating_point is not None:
            xs, us = xs + self.operating_point[0], us + self.operating_point[1]
        shifted.operating_point = (xs, us)
        return shifted

    def __repr__(self) -> str:
        return f"LinearModel(name={self.name!r}, n={self.n}, m={self.m})"


#: The names python-control gives a system it was not told the name of ("sys[3]").
_GENERATED_NAME = re.compile(r"sys\[\d+\]")


def state_space_parts(sys: Any, *, outputs: bool = True, who: str = "apmpc",
                      key: str = "A") -> dict[str, Any]:
    """What a continuous-time python-control ``StateSpace`` (any object with ``A``, ``B`` and
    ``dt``) gives a :class:`LinearModel`: ``A``, ``B``, ``name`` (None when python-control
    generated it), ``state_names`` and ``input_names`` (its ``state_labels`` and
    ``input_labels``, None when absent) and, with ``outputs``, ``C`` and ``output_names``.

    Raises
    ------
    InputError
        (key ``key``) for an object without A and B or a discrete-time system (``who`` names
        what needs the continuous one); key ``"D"`` for a direct feedthrough D != 0 when the
        outputs are read (apmpc's outputs are y = C x).
    """
    if not (hasattr(sys, "A") and hasattr(sys, "B")):
        raise InputError("give A and B, or a continuous-time StateSpace object", key="B")
    dt = getattr(sys, "dt", 0)
    if dt not in (0, None) and dt is not False:
        raise InputError(f"the StateSpace is discrete-time (dt = {dt}); {who} needs the "
                         "continuous-time plant and discretises it itself: pass the system "
                         "before sampling it", key=key)

    def labels(attr: str) -> list[str] | None:
        value = getattr(sys, attr, None)
        return None if value is None else [str(v) for v in value]

    name = getattr(sys, "name", None)
    parts: dict[str, Any] = {
        "A": np.asarray(sys.A, float), "B": np.asarray(sys.B, float),
        "name": name if isinstance(name, str) and name and not _GENERATED_NAME.fullmatch(name)
        else None,
        "state_names": labels("state_labels"), "input_names": labels("input_labels")}
    C = getattr(sys, "C", None)
    if outputs and C is not None and np.size(C):
        D = getattr(sys, "D", None)
        if D is not None and np.any(np.asarray(D, float)):
            raise InputError("the StateSpace has a direct feedthrough D != 0, but apmpc's "
                             "outputs are y = C x: pass C (e.g. C=sys.C to drop D)", key="D")
        parts["C"] = np.asarray(C, float)
        parts["output_names"] = labels("output_labels")
    return parts
