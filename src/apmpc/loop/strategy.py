"""The controller-side strategy interface: ``decide(t, x) -> ControlPacket``."""

from __future__ import annotations

import math
import time
from abc import ABC, abstractmethod
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from .._validation import Array, as_vector
from ..errors import InputError
from ..models.constraints import Constraints
from .protocol import ControlPacket, Fallback, HoldLast, LocalFeedback, ReportAt, SampleAndHold


class SolveLog:
    """Wall times of the OCP solves made by a strategy since the last :meth:`drain`."""

    def __init__(self) -> None:
        self._times: list[float] = []

    def record(self, seconds: float) -> None:
        self._times.append(seconds)

    def timed(self):
        """Context manager that records the time of the block it wraps."""
        return _Timer(self)

    def drain(self) -> list[float]:
        out, self._times = self._times, []
        return out


class _Timer:
    def __init__(self, log: SolveLog):
        self.log = log

    def __enter__(self) -> _Timer:
        self.t0 = time.perf_counter()
        return self

    def __exit__(self, *exc: object) -> None:
        self.log.record(time.perf_counter() - self.t0)


class Strategy(ABC):
    """A controller-side scheme with one job: turn a reported state into a ControlPacket.

    Subclasses set ``name``, ``model`` and ``base_interval`` (the shortest interval the scheme
    uses, delta), may set ``terminal`` (terminal ingredients; used for the fallback and for the
    terminal-entry metric) and ``Q``, ``R`` (the stage cost), and implement :meth:`_decide`
    (:meth:`decide` validates the report and calls it).
    A strategy never sees the plant's state except through :meth:`decide`.
    """

    name: str = "strategy"
    base_interval: float
    terminal: Any = None
    min_interval: float = 0.0
    """Floor of a self-triggered interval t_{k+1} - t_k (see :meth:`apply_floor`)."""

    def __init__(self) -> None:
        self.solves = SolveLog()
        self._last_u: Array | None = None
        self._warnings: dict[str, str] = {}

    def reset(self) -> None:
        """Forget everything learnt in a previous run."""
        self.solves.drain()
        self._last_u = None
        self._warnings = {}

    def warn_once(self, key: str, message: str) -> None:
        """Record a warning for the run result, once per ``key`` and run (for example: a floor
        applied to a self-triggered interval)."""
        self._warnings.setdefault(key, message)

    @staticmethod
    def own_constraints(model: Any, constraints: Constraints | None) -> Constraints:
        """``constraints`` (or none) checked against the model's sizes, for a constructor."""
        c = Constraints(model.n, model.m) if constraints is None else constraints
        if not isinstance(c, Constraints):
            raise InputError(f"expected apmpc.Constraints, got {type(c).__name__}",
                             key="constraints")
        c.check_dimensions(model.n, model.m)
        return c

    def apply_floor(self, t: float, requested: float) -> tuple[float, dict[str, float] | None]:
        """A self-triggered interval after the floor :attr:`min_interval`: the interval to use,
        and the certificate's ``floor`` record {requested, applied} when the floor lengthened
        it (warned about once per run)."""
        if requested >= self.min_interval:
            return requested, None
        self.warn_once("floor", f"the self-triggered condition admitted only {requested:.3g} s "
                       f"at t = {t:g}; the floor min_interval = {self.min_interval:g} s was "
                       "applied (every floored decision is marked in its certificate)")
        return self.min_interval, {"requested": requested, "applied": self.min_interval}

    @property
    def warnings(self) -> list[str]:
        """The warnings recorded since the last :meth:`reset`, in order."""
        return list(self._warnings.values())

    def restart(self) -> None:
        """Start again from the initialisation within the same run (after a failure).  By
        default the same as :meth:`reset`; a strategy whose run-wide constants are fixed at
        t_0 (Chapter 5's T_0*) keeps them."""
        self.reset()

    def decide(self, t: float, x: ArrayLike) -> ControlPacket:
        """The packet answering the state ``x`` measured at ``t``.

        Raises
        ------
        InputError
            When ``t`` is not a finite number or ``x`` is not a finite state of the model's
            size (key ``t`` or ``x``); a strategy never answers a state it cannot read.
        """
        if isinstance(t, bool) or not isinstance(t, int | float) or not math.isfinite(t):
            raise InputError(f"expected a finite time, got {t!r}", key="t")
        state = as_vector(x, "x", self.model.n)
        if not np.all(np.isfinite(state)):
            raise InputError(f"expected a finite state, got {state.tolist()}", key="x")
        return self._decide(float(t), state)

    @abstractmethod
    def _decide(self, t: float, x: Array) -> ControlPacket:
        """The strategy's decision at a validated (t, x): what :meth:`decide` returns."""

    def fallback(self) -> Fallback:
        """What the plant applies when a schedule runs out: the local controller of the terminal
        ingredients, sampled every ``base_interval``, when there is one; else hold the input."""
        K = getattr(self.terminal, "K", None)
        if K is not None:
            return LocalFeedback(K, period=self.base_interval)
        return HoldLast()

    def failure_packet(self, t: float, x: Array) -> ControlPacket:
        """The packet sent when :meth:`decide` failed: the fallback for one base interval, then
        report again.  The strategy restarts from its initialisation at the next decision."""
        fb = self.fallback()
        interval = self.base_interval
        if isinstance(fb, LocalFeedback):
            schedule = LocalFeedback(fb.K, fb.period, duration=interval, law=fb.law)
        else:
            u = self._last_u if self._last_u is not None else np.zeros(self.model.m)
            schedule = SampleAndHold(u[None, :], [interval])
        return ControlPacket(t=t, schedule=schedule, next_report=ReportAt(t + interval),
                             fallback=fb, mode="local", certificate={"failure": True})

    def settings(self) -> dict[str, Any]:
        """Every parameter of the strategy as resolved (for results)."""
        return {}

    def local_laws(self) -> dict[str, Any]:
        """Nonlinear local controllers the plant must have installed, by name (casadi
        Functions x -> u); empty for strategies whose local controller is u = K x."""
        return {}

    def infeasible_start_hint(self) -> tuple[str, str]:
        """(scenario key, advice) reported when the first decision is infeasible."""
        return "[controller] horizon", "try a longer horizon or a smaller initial state"

    def constants(self) -> dict[str, Any]:
        """Derived constants the strategy uses (Lipschitz constants, bounds...)."""
        return {}
