"""Delay compensation by forward prediction (Remarks 3.2 and 4.4), for the periodic schemes.

With a delay bound tau_d the packet answering the report of t_k starts d delta later,
d = ceil(tau_d / delta): the controller predicts x(t_k + d delta) with its model under the
inputs the plant applies meanwhile -- those the controller has already sent -- and decides
from the prediction.

* :func:`delay_steps` gives d and refuses a delay bound the horizon cannot absorb.
* :class:`SentInputs` remembers the last packet (its start, its schedule, and the input held
  before it starts) and gives the input pieces the plant applies on [t, t + d delta] as
  planned: the input held before the packet, the packet's schedule, then its last input.
* :class:`Prediction` propagates the model's state over such pieces: exactly for an LTI model
  (:func:`apmpc.numerics.discretization.zoh` for a hold, one matrix exponential for a ramp),
  with CVODES at the plant's tolerances (:data:`apmpc.loop.propagation.NONLINEAR_TOLERANCES`)
  for a nonlinear one.
"""

from __future__ import annotations

import math
from collections import deque
from typing import Any

import casadi as ca
import numpy as np
from scipy.linalg import expm

from .._validation import Array
from ..errors import InputError
from ..loop.propagation import NONLINEAR_TOLERANCES
from ..loop.protocol import Hold, InputLaw, OpenLoopSchedule, Ramp
from ..models import LinearModel, NonlinearModel
from ..numerics.discretization import zoh

Pieces = list[tuple[float, float, InputLaw]]


def delay_steps(tau_d: float, delta: float, horizon: float) -> int:
    """d = ceil(tau_d / delta), the whole periods by which a packet starts after the report it
    answers.

    Raises
    ------
    InputError
        (key ``tau_d``) unless d delta < T_p = ``horizon``: the inputs of the d periods a
        packet covers, and the prediction over d delta, must lie within the horizon.
    """
    d = math.ceil(tau_d / delta - 1e-9)
    if d * delta >= horizon * (1.0 - 1e-9):
        largest = (math.ceil(horizon / delta - 1e-9) - 1) * delta
        raise InputError(f"tau_d = {tau_d:g} needs ceil(tau_d / delta) delta < T_p = "
                         f"{horizon:g}; the largest delay bound this horizon and delta take is "
                         f"{largest:g}", key="tau_d")
    return d


class SentInputs:
    """The last packets sent, as the plant applies them when they arrive in time: each from
    its start until the next one starts, its last input held after its schedule ends, and
    before the first of them the input held when it was sent."""

    def __init__(self) -> None:
        # the two latest suffice: a report comes no earlier than the older one's start
        self._packets: deque[tuple[float, OpenLoopSchedule]] = deque(maxlen=2)
        self._before: Array | None = None

    def reset(self) -> None:
        self._packets.clear()
        self._before = None

    def sent(self, start: float, schedule: OpenLoopSchedule, held: Array) -> None:
        """Record a packet whose ``schedule`` starts at ``start``, sent while the plant held
        ``held`` (both in the coordinates of the prediction)."""
        if not self._packets:
            self._before = np.asarray(held, float)
        elif len(self._packets) == self._packets.maxlen:
            self._before = self._packets[0][1].last_input()
        self._packets.append((start, schedule))

    def pieces(self, t0: float, t1: float, held: Array) -> Pieces:
        """The input pieces (t_a, t_b, law) on [t0, t1] (``held`` throughout when no packet
        was sent)."""
        packets = list(self._packets)
        if not packets:
            return [(t0, t1, Hold(np.asarray(held, float)))]
        assert self._before is not None          # set with the first packet
        out = _clip([(-math.inf, math.inf, Hold(self._before))], t0, min(t1, packets[0][0]))
        for j, (start, schedule) in enumerate(packets):
            until = packets[j + 1][0] if j + 1 < len(packets) else math.inf
            tail = (start + schedule.length, math.inf, Hold(schedule.last_input()))
            out += _clip([*schedule.pieces(start), tail], max(t0, start), min(t1, until))
        return out


def _clip(pieces: Pieces, lo: float, hi: float) -> Pieces:
    """The parts of ``pieces`` inside [lo, hi] (a ramp cut at its left end restarts there)."""
    out: Pieces = []
    for ta, tb, law in pieces:
        a, b = max(ta, lo), min(tb, hi)
        if b - a > 1e-12:
            if isinstance(law, Ramp) and a > ta:
                law = Ramp(a, law.value(a, np.empty(0)), law.slope)
            out.append((a, b, law))
    return out


#: Hold lengths whose zero-order-hold matrices a :class:`Prediction` keeps: the whole periods
#: recur; the odd lengths after a retry would otherwise grow the cache for the whole run.
HOLD_CACHE = 64


class Prediction:
    """x(t_b) from x(t_a) under input pieces, with the strategy's model."""

    def __init__(self, model: LinearModel | NonlinearModel):
        self.model = model
        self._holds: dict[float, tuple[Array, Array]] = {}
        self._integrator: Any = None

    def __call__(self, x: Array, pieces: Pieces) -> Array:
        x = np.asarray(x, float)
        for ta, tb, law in pieces:
            x = self._step(x, tb - ta, law)
        return x

    def _step(self, x: Array, h: float, law: InputLaw) -> Array:
        if isinstance(law, Hold):
            u0, slope = law.u, np.zeros_like(law.u)
        elif isinstance(law, Ramp):
            u0, slope = law.u0, law.slope
        else:
            raise TypeError(f"cannot predict under {type(law).__name__}")
        if isinstance(self.model, LinearModel):
            return self._linear(self.model, x, h, u0, slope)
        if self._integrator is None:
            self._integrator = self._scaled_integrator()
        p = np.concatenate([u0, slope, [h]])
        return np.asarray(self._integrator(x0=x, p=p)["xf"], float).ravel()

    def _linear(self, model: LinearModel, x: Array, h: float, u0: Array, slope: Array
                ) -> Array:
        """Exact: a hold by the zero-order-hold matrices (A_h, B_h); a ramp by e^{F h} of
        z = [x; u; du/dt]."""
        A, B = model.A, model.B
        if not np.any(slope):
            key = round(h, 12)
            if key not in self._holds:
                if len(self._holds) >= HOLD_CACHE:          # the oldest length goes
                    del self._holds[next(iter(self._holds))]
                self._holds[key] = zoh(A, B, h)
            A_h, B_h = self._holds[key]
            return A_h @ x + B_h @ u0
        n, m = B.shape
        F = np.zeros((n + 2 * m, n + 2 * m))
        F[:n, :n], F[:n, n:n + m], F[n:n + m, n + m:] = A, B, np.eye(m)
        return (expm(F * h) @ np.concatenate([x, u0, slope]))[:n]

    def _scaled_integrator(self) -> Any:
        """CVODES on s in [0, 1] for x' = f(x, u0 + r t), t = h s: one integrator for holds
        (r = 0) and ramps of any length h (parameters [u0; r; h])."""
        n, m = self.model.n, self.model.m
        x, p = ca.SX.sym("x", n), ca.SX.sym("p", 2 * m + 1)
        u0, r, h = p[:m], p[m:2 * m], p[2 * m]
        s = ca.SX.sym("s")
        ode = h * self.model.casadi_function(x, u0 + r * h * s)
        dae = {"x": x, "p": p, "t": s, "ode": ode}
        return ca.integrator("delay_prediction", "cvodes", dae, 0.0, 1.0,
                             NONLINEAR_TOLERANCES)
