"""Propagation of the true plant between events, and the trajectory recorder.

* LTI plants are propagated **exactly**: on an interval where the input law and the disturbance
  are fixed, the plant and its input generator form an autonomous linear system z' = F z, so
  z(t) = e^{F t} z(0) and the running cost int x'Qx + u'Ru is z(0)' G z(0) with G from one Van
  Loan exponential (:func:`apmpc.numerics.discretization.van_loan`).  About a setpoint
  (:class:`CostTarget`) z gains a constant 1 and the cost is int (x - x_s)'Q(x - x_s) +
  (u - u_s)'R(u - u_s).
* Nonlinear plants are integrated with CasADi's CVODES (BDF, variable step) at the tolerances in
  :data:`NONLINEAR_TOLERANCES` (or a relative tolerance ``reltol`` given per run, absolute
  tolerance ``reltol / 10``), with the running cost as a quadrature state.

Both record the state and the applied input at the start of every interval and at every point of
a global output grid ``j * output_step`` inside it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from .._validation import Array
from ..models import LinearModel, NonlinearModel
from ..numerics.discretization import van_loan
from .protocol import Feedback, Hold, InputLaw, Ramp

NONLINEAR_TOLERANCES = {"abstol": 1e-10, "reltol": 1e-9}
_CACHE_LIMIT = 20000


def _gain(law: InputLaw) -> Array:
    """K of a linear feedback u = K x (+ c): the laws the exact and the closed-loop propagation
    lift have one (a plant-side controller ``name`` has ``fn`` instead)."""
    assert isinstance(law, Feedback) and law.K is not None
    return law.K


def _offset(law: Feedback) -> Array | None:
    """c of a linear feedback with an offset, u = u_ref + K (x - x_ref) = K x + c; None
    without one (u = K x)."""
    if law.x_ref is None and law.u_ref is None:
        return None
    return law.value(0.0, np.zeros(_gain(law).shape[1]))   # u_ref - K x_ref


@dataclass(frozen=True, eq=False)
class CostTarget:
    """The steady state (x_s, u_s) the recorded running cost is measured about:
    (x - x_s)'Q(x - x_s) + (u - u_s)'R(u - u_s) (a run that tracks setpoints)."""

    x_s: Array
    u_s: Array

    def cost_constant(self, Q: Array, R: Array) -> float:
        """x_s'Q x_s + u_s'R u_s."""
        return float(self.x_s @ Q @ self.x_s + self.u_s @ R @ self.u_s)


class Recorder:
    """Growable buffers (capacity doubling) of the sampled trajectory t, x(t), u(t).

    ``u[j]`` is the input applied from ``t[j]`` on (plot with ``drawstyle="steps-post"``).
    """

    def __init__(self, n: int, m: int, capacity: int = 1024):
        self.n, self.m = n, m
        self._t = np.empty(capacity)
        self._x = np.empty((capacity, n))
        self._u = np.empty((capacity, m))
        self.size = 0
        self.cost = 0.0

    def append(self, t: float, x: Array, u: Array) -> None:
        if self.size and t <= self._t[self.size - 1] + 1e-12:
            # same instant as the last sample: the newer input replaces the older
            self._x[self.size - 1] = x
            self._u[self.size - 1] = u
            return
        if self.size == self._t.size:
            cap = 2 * self._t.size
            self._t = np.resize(self._t, cap)
            self._x = np.resize(self._x, (cap, self.n))
            self._u = np.resize(self._u, (cap, self.m))
        self._t[self.size] = t
        self._x[self.size] = x
        self._u[self.size] = u
        self.size += 1

    def row(self, j: int) -> tuple[float, Array, Array]:
        """Sample j: (t, x, u), without copying the buffers."""
        return float(self._t[j]), self._x[j], self._u[j]

    @property
    def t(self) -> Array:
        return self._t[:self.size].copy()

    @property
    def x(self) -> Array:
        return self._x[:self.size].copy()

    @property
    def u(self) -> Array:
        return self._u[:self.size].copy()


def _grid_points(t0: float, t1: float, step: float) -> Array:
    """Global grid points j * step strictly inside (t0, t1)."""
    j0 = math.floor(t0 / step + 1e-9) + 1
    j1 = math.ceil(t1 / step - 1e-9) - 1
    if j1 < j0:
        return np.empty(0)
    pts = np.arange(j0, j1 + 1, dtype=np.float64) * step
    return pts[(pts > t0 + 1e-12) & (pts < t1 - 1e-12)]


class LinearPropagator:
    """Exact propagation of x' = A x + B u + w under a fixed input law and constant w.

    Parameters
    ----------
    model : LinearModel
    Q, R : ndarray
        Weights of the running cost recorded in the result.
    output_step : float
        Step of the output grid.
    """

    def __init__(self, model: LinearModel, Q: Array, R: Array, output_step: float):
        self.A, self.B = model.A, model.B
        self.n, self.m = model.n, model.m
        self.Q, self.R = Q, R
        self.output_step = output_step
        self._systems: dict[tuple[Any, ...], tuple[Array, Array]] = {}
        self._expm: dict[tuple[Any, ...], Array] = {}
        self._gram: dict[tuple[Any, ...], tuple[Array, Array]] = {}

    def _system(self, law: InputLaw, target: CostTarget | None
                ) -> tuple[tuple[Any, ...], Array, Array]:
        """(key, F, W) of the lifted system z' = F z under ``law`` and its running cost z'Wz.

        x = E_x z and u = E_u z, so W = E_x'Q E_x + E_u'R E_u; about a target (x_s, u_s) the
        lift gains a constant 1 and W the affine terms of (x - x_s)'Q(x - x_s) +
        (u - u_s)'R(u - u_s)."""
        n, m = self.n, self.m
        if isinstance(law, Hold):
            key: tuple[Any, ...] = ("hold",)
        elif isinstance(law, Ramp):
            key = ("ramp",)
        elif law.name is not None:
            raise NotImplementedError(f"the exact LTI propagation has no nonlinear local "
                                      f"controller ({law.name!r}); use a linear gain K")
        else:                         # an offset u = u_ref + K (x - x_ref) = K x + c
            key = ("fb" if _offset(law) is None else "fb+c", _gain(law).tobytes())
        if target is not None:
            key = (*key, target.x_s.tobytes(), target.u_s.tobytes())
        if key not in self._systems:
            A, B = self.A, self.B
            if key[0] == "hold":      # z = [x; u; w]
                p = n + m + n
                F = np.zeros((p, p))
                F[:n, :n], F[:n, n:n + m], F[:n, n + m:] = A, B, np.eye(n)
                Eu = np.eye(p)[n:n + m]
            elif key[0] == "ramp":    # z = [x; u; du/dt; w]
                p = n + 2 * m + n
                F = np.zeros((p, p))
                F[:n, :n], F[:n, n:n + m], F[:n, n + 2 * m:] = A, B, np.eye(n)
                F[n:n + m, n + m:n + 2 * m] = np.eye(m)
                Eu = np.eye(p)[n:n + m]
            elif key[0] == "fb":      # z = [x; w], u = K x
                K = _gain(law)
                p = 2 * n
                F = np.zeros((p, p))
                F[:n, :n], F[:n, n:] = A + B @ K, np.eye(n)
                Eu = np.hstack([K, np.zeros((m, n))])
            else:                     # z = [x; c; w], u = K x + c
                K = _gain(law)
                p = n + m + n
                F = np.zeros((p, p))
                F[:n, :n], F[:n, n:n + m], F[:n, n + m:] = A + B @ K, B, np.eye(n)
                Eu = np.hstack([K, np.eye(m), np.zeros((m, n))])
            Ex = np.eye(p)[:n]
            W = Ex.T @ self.Q @ Ex + Eu.T @ self.R @ Eu
            if target is not None:    # z = [z; 1]
                lin = Ex.T @ self.Q @ target.x_s + Eu.T @ self.R @ target.u_s
                F = np.pad(F, ((0, 1), (0, 1)))
                W = np.block([[W, -lin[:, None]],
                              [-lin[None, :], np.array([[target.cost_constant(self.Q,
                                                                              self.R)]])]])
            self._systems[key] = (F, W)
        F, W = self._systems[key]
        return key, F, W

    def _phi(self, key: tuple[Any, ...], F: Array, tau: float) -> Array:
        k = (key, round(tau, 12))
        out = self._expm.get(k)
        if out is None:
            out = van_loan(F, np.zeros_like(F), tau)[0]
            if len(self._expm) < _CACHE_LIMIT:
                self._expm[k] = out
        return out

    def _cost(self, key: tuple[Any, ...], F: Array, W: Array, tau: float) -> Array:
        k = (key, round(tau, 12))
        out = self._gram.get(k)
        if out is None:
            out = van_loan(F, W, tau)
            if len(self._gram) < _CACHE_LIMIT:
                self._gram[k] = out
        return out[1]

    @staticmethod
    def _lift(law: InputLaw, t0: float, x0: Array, w: Array, target: CostTarget | None
              ) -> Array:
        one = () if target is None else ([1.0],)
        if isinstance(law, Hold):
            return np.concatenate([x0, law.u, w, *one])
        if isinstance(law, Ramp):
            return np.concatenate([x0, law.value(t0, x0), law.slope, w, *one])
        c = _offset(law)
        return (np.concatenate([x0, w, *one]) if c is None
                else np.concatenate([x0, c, w, *one]))

    def advance(self, t0: float, x0: Array, t1: float, law: InputLaw, w: Array,
                recorder: Recorder, target: CostTarget | None = None) -> Array:
        """x(t1) from x(t0) = x0; records the samples in [t0, t1) and adds the cost (about
        ``target`` when given)."""
        key, F, W = self._system(law, target)
        z0 = self._lift(law, t0, x0, w, target)
        n = self.n
        recorder.append(t0, x0, law.value(t0, x0))
        z, t = z0, t0
        for tg in _grid_points(t0, t1, self.output_step):
            z = self._phi(key, F, tg - t) @ z
            t = tg
            xg = z[:n]
            recorder.append(tg, xg, law.value(tg, xg))
        z = self._phi(key, F, t1 - t) @ z
        recorder.cost += float(z0 @ self._cost(key, F, W, t1 - t0) @ z0)
        return z[:n]


class NonlinearPropagator:
    """CVODES integration of x' = f(x, u) + w under a fixed input law and constant w.

    ``local_laws`` maps names of nonlinear local controllers kappa (casadi Functions x -> u)
    to closed-loop integrators, for plant-side dual mode (Remark 4.1)."""

    def __init__(self, model: NonlinearModel, Q: Array, R: Array, output_step: float,
                 local_laws: dict[str, ca.Function] | None = None,
                 reltol: float | None = None):
        self.n, self.m = model.n, model.m
        self.output_step = output_step
        n, m = self.n, self.m
        x = ca.SX.sym("x", n)
        w = ca.SX.sym("w", n)
        tau = ca.SX.sym("tau")
        s = ca.SX.sym("s")
        f = model.casadi_function
        opts = (dict(NONLINEAR_TOLERANCES) if reltol is None
                else {"abstol": reltol / 10.0, "reltol": reltol})
        # the running cost about the target (x_s, u_s) (0, 0 without one)
        xs, us = ca.SX.sym("x_s", n), ca.SX.sym("u_s", m)

        def quad(u_expr: ca.SX) -> ca.SX:
            return tau * (ca.bilin(Q, x - xs, x - xs) + ca.bilin(R, u_expr - us, u_expr - us))

        # open-loop law: u = u0 + slope * (tau * s)
        u0 = ca.SX.sym("u0", m)
        slope = ca.SX.sym("slope", m)
        u = u0 + slope * tau * s
        dae = {"x": x, "t": s, "p": ca.vertcat(u0, slope, w, tau, xs, us),
               "ode": tau * (f(x, u) + w), "quad": quad(u)}
        self._open = ca.integrator("plant_open", "cvodes", dae, 0.0, 1.0, opts)
        # closed-loop law: u = K x
        K = ca.SX.sym("K", m, n)
        ufb = ca.mtimes(K, x)
        dae_fb = {"x": x, "p": ca.vertcat(ca.vec(K), w, tau, xs, us),
                  "ode": tau * (f(x, ufb) + w), "quad": quad(ufb)}
        self._closed = ca.integrator("plant_feedback", "cvodes", dae_fb, 0.0, 1.0, opts)
        # with an offset: u = K x + c (c = u_ref - K x_ref)
        c = ca.SX.sym("c", m)
        ufc = ca.mtimes(K, x) + c
        dae_fc = {"x": x, "p": ca.vertcat(ca.vec(K), c, w, tau, xs, us),
                  "ode": tau * (f(x, ufc) + w), "quad": quad(ufc)}
        self._closed_offset = ca.integrator("plant_feedback_offset", "cvodes", dae_fc, 0.0,
                                            1.0, opts)
        self._laws: dict[str, ca.Function] = {}
        self._laws_offset: dict[str, ca.Function] = {}
        x_ref, u_ref = ca.SX.sym("x_ref", n), ca.SX.sym("u_ref", m)
        for name, kappa in (local_laws or {}).items():
            uk = kappa(x)
            dae_k = {"x": x, "p": ca.vertcat(w, tau, xs, us), "ode": tau * (f(x, uk) + w),
                     "quad": quad(uk)}
            self._laws[name] = ca.integrator(f"plant_{name}", "cvodes", dae_k, 0.0, 1.0, opts)
            uo = u_ref + kappa(x - x_ref)          # u_ref + kappa(x - x_ref)
            dae_o = {"x": x, "p": ca.vertcat(x_ref, u_ref, w, tau, xs, us),
                     "ode": tau * (f(x, uo) + w), "quad": quad(uo)}
            self._laws_offset[name] = ca.integrator(f"plant_{name}_offset", "cvodes", dae_o,
                                                    0.0, 1.0, opts)

    def _step(self, law: InputLaw, ta: float, xa: Array, tb: float, w: Array,
              target: CostTarget | None) -> tuple[Array, float]:
        tau = tb - ta
        about = (np.zeros(self.n + self.m) if target is None
                 else np.concatenate([target.x_s, target.u_s]))
        if isinstance(law, Feedback) and law.name is not None:
            if law.x_ref is None and law.u_ref is None:
                out = self._laws[law.name](x0=xa, p=np.concatenate([w, [tau], about]))
            else:
                x_ref = np.zeros(self.n) if law.x_ref is None else law.x_ref
                u_ref = np.zeros(self.m) if law.u_ref is None else law.u_ref
                out = self._laws_offset[law.name](
                    x0=xa, p=np.concatenate([x_ref, u_ref, w, [tau], about]))
        elif isinstance(law, Feedback):
            c = _offset(law)
            if c is None:
                p = np.concatenate([_gain(law).ravel(order="F"), w, [tau], about])
                out = self._closed(x0=xa, p=p)
            else:
                p = np.concatenate([_gain(law).ravel(order="F"), c, w, [tau], about])
                out = self._closed_offset(x0=xa, p=p)
        else:
            u0 = law.value(ta, xa)
            slope = law.slope if isinstance(law, Ramp) else np.zeros(self.m)
            out = self._open(x0=xa, p=np.concatenate([u0, slope, w, [tau], about]))
        return np.asarray(out["xf"]).ravel(), float(out["qf"])

    def advance(self, t0: float, x0: Array, t1: float, law: InputLaw, w: Array,
                recorder: Recorder, target: CostTarget | None = None) -> Array:
        """x(t1) from x(t0) = x0; records the samples in [t0, t1) and adds the cost (about
        ``target`` when given)."""
        recorder.append(t0, x0, law.value(t0, x0))
        x, t = x0, t0
        for tg in [*_grid_points(t0, t1, self.output_step), t1]:
            x, c = self._step(law, t, x, tg, w, target)
            recorder.cost += c
            t = tg
            if tg < t1:
                recorder.append(tg, x, law.value(tg, x))
        return x


def make_propagator(model: LinearModel | NonlinearModel, Q: Array, R: Array,
                    output_step: float, local_laws: dict[str, ca.Function] | None = None,
                    reltol: float | None = None) -> LinearPropagator | NonlinearPropagator:
    """The exact propagator for an LTI plant, CVODES otherwise (``reltol``: its relative
    tolerance, default :data:`NONLINEAR_TOLERANCES`)."""
    if isinstance(model, LinearModel):
        return LinearPropagator(model, Q, R, output_step)
    return NonlinearPropagator(model, Q, R, output_step, local_laws, reltol)
