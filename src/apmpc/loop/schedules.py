"""What a control packet tells the plant to apply (:mod:`apmpc.loop.protocol`): the input
laws of the plant's actuator (:class:`Hold`, :class:`Ramp`, :class:`Feedback`), and the
schedules and fallbacks that produce them over time, registered by wire tag in
:data:`SCHEDULES` (:class:`SampleAndHold`, :class:`GridTrajectory`, :class:`LocalFeedback`,
:class:`HoldLast`).  A new schedule or fallback is one subclass of :class:`Schedule` or
:class:`Fallback` decorated with ``@SCHEDULES.register``.
"""

from __future__ import annotations

import math
import struct
from abc import abstractmethod
from collections.abc import Callable, Collection
from dataclasses import dataclass
from typing import Any, Literal, Self

import numpy as np

from .._validation import Array
from ..errors import InputError
from .codec import (
    Bodiless,
    DecodeError,
    Reader,
    Registry,
    Tagged,
    nan_if_none,
    none_if_nan,
    pack_floats,
    pack_optional_floats,
)

# --------------------------------------------------------------------------------------------
# Input laws: what the plant's actuator does on an interval on which nothing else changes.


@dataclass(frozen=True, eq=False)
class Hold:
    """u(t) = u (zero-order hold)."""

    u: Array

    def value(self, t: float, x: Array) -> Array:
        return self.u


@dataclass(frozen=True, eq=False)
class Ramp:
    """u(t) = u0 + slope (t - t0): first-order hold between two grid values."""

    t0: float
    u0: Array
    slope: Array

    def value(self, t: float, x: Array) -> Array:
        return self.u0 + self.slope * (t - self.t0)


@dataclass(frozen=True, eq=False)
class Feedback:
    """u(t) = K x(t), or u(t) = kappa(x(t)) for a plant-side controller ``name`` with the
    numeric map ``fn``, evaluated continuously at the plant (Remark 4.1, second option).

    With an offset (``x_ref``, ``u_ref``; None = 0) the law is u = u_ref + K (x - x_ref), or
    u_ref + kappa(x - x_ref): a local controller of the shifted problem around a setpoint.
    """

    K: Array | None
    fn: Callable[[Array], Array] | None = None
    name: str | None = None
    x_ref: Array | None = None
    u_ref: Array | None = None

    def value(self, t: float, x: Array) -> Array:
        return feedback_value(self.K, self.fn, x, self.x_ref, self.u_ref)


def feedback_value(K: Array | None, fn: Callable[[Array], Array] | None, x: Array,
                   x_ref: Array | None = None, u_ref: Array | None = None) -> Array:
    """u = u_ref + K (x - x_ref), or u_ref + fn(x - x_ref) when ``fn`` is given (None offsets:
    zero, and then exactly K x or fn(x))."""
    e = x if x_ref is None else x - x_ref
    u = fn(e) if fn is not None else K @ e  # type: ignore[operator]
    return u if u_ref is None else u_ref + u


InputLaw = Hold | Ramp | Feedback


def all_finite(*values: Any) -> bool:
    """Whether every entry of every value is a finite number."""
    return all(bool(np.all(np.isfinite(np.asarray(v, float)))) for v in values)


# --------------------------------------------------------------------------------------------
# Schedules and fallbacks


class InputPlan(Tagged):
    """What the plant applies over a span of time: a :class:`Schedule`, a :class:`Fallback`
    or both (:class:`LocalFeedback`).  Encoded under a tag of :data:`SCHEDULES`."""

    @property
    @abstractmethod
    def length(self) -> float:
        """Total time covered (inf: until a newer packet arrives)."""

    @abstractmethod
    def problem(self, n: int, m: int, laws: Collection[str] = ()) -> str | None:
        """Why a plant with n states, m inputs and the local controllers ``laws`` cannot apply
        this (None: it can)."""

class Schedule(InputPlan):
    """What a packet tells the plant to apply from the packet's start on."""

    @abstractmethod
    def last_input(self) -> Array | None:
        """The input held at the end of the schedule (None: computed at the plant)."""

    def describe(self) -> str:
        """What the plant does under this schedule, in words (for the failure log)."""
        return f"hold the last input for {self.length:g} s, then report again"


class OpenLoopSchedule(Schedule):
    """A schedule that fixes the input as a function of time alone, known in advance: the plant
    applies its :meth:`pieces`.  Its input values are ``values``, one row per sample or grid
    point."""

    values: Array

    @abstractmethod
    def pieces(self, start: float) -> list[tuple[float, float, InputLaw]]:
        """[(t_a, t_b, law)] covering [start, start + length]."""

    def last_input(self) -> Array:
        """The input held at the end of the schedule."""
        return self.values[-1]


class Fallback(InputPlan):
    """What the plant applies when the schedule runs out before a newer packet arrives."""


SCHEDULES: Registry[InputPlan] = Registry("schedule", InputPlan)
"""The schedules and fallbacks by wire tag: 1 :class:`SampleAndHold`, 2 :class:`GridTrajectory`,
3 and 5 :class:`LocalFeedback` (gain K, named law), 6 and 7 the same with an offset,
4 :class:`HoldLast`."""


@SCHEDULES.register
@dataclass(frozen=True, eq=False)
class SampleAndHold(OpenLoopSchedule):
    """Input samples ``values[j]`` held for ``durations[j]``, one after the other (eq. (4.34)).

    Parameters
    ----------
    values : array_like, shape (N, m)
        The samples u*(t_k), u*(t_k + delta_1), ...
    durations : array_like, shape (N,)
        Their hold times delta_1, ..., delta_N (> 0).
    """

    values: Array
    durations: Array

    wire_tags = (1,)

    def __post_init__(self) -> None:
        object.__setattr__(self, "values", np.atleast_2d(np.asarray(self.values, float)))
        object.__setattr__(self, "durations", np.atleast_1d(np.asarray(self.durations, float)))

    @property
    def length(self) -> float:
        """Total time the schedule covers."""
        return float(np.sum(self.durations))

    def pieces(self, start: float) -> list[tuple[float, float, InputLaw]]:
        """[(t_a, t_b, law)] covering [start, start + length]."""
        out: list[tuple[float, float, InputLaw]] = []
        t = start
        for u, d in zip(self.values, self.durations, strict=True):
            out.append((t, t + float(d), Hold(u)))
            t += float(d)
        return out

    def problem(self, n: int, m: int, laws: Collection[str] = ()) -> str | None:
        k = self.durations.size
        if k == 0 or self.values.shape != (k, m) or not all_finite(self.values, self.durations) \
                or np.any(self.durations <= 0):
            return "bad sample-and-hold schedule"
        return None

    def encode(self) -> bytes:
        """N u16, m u16, values f64[N m], durations f64[N]."""
        N, m = self.values.shape
        return struct.pack("<HH", N, m) + pack_floats(self.values) + pack_floats(self.durations)

    @classmethod
    def decode(cls, r: Reader, tag: int) -> Self:
        N, m = r.unpack("<HH")
        values = r.floats(N * m).reshape(N, m)
        return cls(values, r.floats(N))


@SCHEDULES.register
@dataclass(frozen=True, eq=False)
class GridTrajectory(OpenLoopSchedule):
    """An input trajectory on a grid: u(start + times[j]) = values[j], linear or held between.

    Parameters
    ----------
    times : array_like, shape (K + 1,)
        Grid times relative to the schedule's start (increasing, times[0] = 0).
    values : array_like, shape (K + 1, m)
        Input values at the grid times.
    interpolation : {"linear", "hold"}
        First-order hold (the piecewise-linear input of Problem 4.1) or zero-order hold.
    """

    times: Array
    values: Array
    interpolation: Literal["linear", "hold"] = "linear"

    wire_tags = (2,)

    def __post_init__(self) -> None:
        object.__setattr__(self, "times", np.asarray(self.times, float).ravel())
        object.__setattr__(self, "values", np.atleast_2d(np.asarray(self.values, float)))

    @property
    def length(self) -> float:
        return float(self.times[-1])

    def pieces(self, start: float) -> list[tuple[float, float, InputLaw]]:
        """[(t_a, t_b, law)] covering [start, start + length] (empty grid intervals skipped)."""
        out: list[tuple[float, float, InputLaw]] = []
        for j in range(self.times.size - 1):
            ta, tb = start + self.times[j], start + self.times[j + 1]
            if tb <= ta:
                continue
            if self.interpolation == "hold":
                out.append((ta, tb, Hold(self.values[j])))
            else:
                slope = (self.values[j + 1] - self.values[j]) / (tb - ta)
                out.append((ta, tb, Ramp(ta, self.values[j], slope)))
        return out

    def problem(self, n: int, m: int, laws: Collection[str] = ()) -> str | None:
        k = self.times.size
        if k < 2 or self.values.shape != (k, m) or not all_finite(self.times, self.values) \
                or self.times[0] != 0 or np.any(np.diff(self.times) < 0):
            return "bad grid trajectory"
        return None

    def encode(self) -> bytes:
        """K u16, m u16, interpolation u8 (0 linear, 1 hold), times f64[K], values f64[K m]."""
        K, m = self.values.shape
        interp = 0 if self.interpolation == "linear" else 1
        return struct.pack("<HHB", K, m, interp) + pack_floats(self.times) \
            + pack_floats(self.values)

    @classmethod
    def decode(cls, r: Reader, tag: int) -> Self:
        K, m, interp = r.unpack("<HHB")
        if interp > 1:
            raise DecodeError("bad interpolation code")
        times = r.floats(K)
        return cls(times, r.floats(K * m).reshape(K, m), "linear" if interp == 0 else "hold")


@SCHEDULES.register
@dataclass(frozen=True, eq=False)
class LocalFeedback(Schedule, Fallback):
    """The local controller kappa(x) = K x run at the plant (dual mode, Remark 4.1).

    Parameters
    ----------
    K : array_like, shape (m, n), or None
        The local gain (None when ``law`` names a nonlinear local controller).
    period : float or None
        Sample-and-hold period delta_l of the plant-side controller (each sample is a plant-side
        measurement, no communication); None applies ``u = K x`` continuously.
    duration : float
        How long the schedule lasts (inf: until a newer packet arrives).
    law : str, optional
        Name of a nonlinear local controller kappa installed at the plant (the packet carries
        the name, the plant its implementation), used instead of K.
    x_ref : array_like, shape (n,), optional
        State offset (None: 0).
    u_ref : array_like, shape (m,), optional
        Input offset (None: 0).  With an offset the plant applies u = u_ref + K (x - x_ref),
        or u_ref + kappa(x - x_ref): the local controller of the shifted problem around a
        steady state (x_ref = x_s, u_ref = u_s).
    """

    K: Array | None
    period: float | None = None
    duration: float = math.inf
    law: str | None = None
    x_ref: Array | None = None
    u_ref: Array | None = None

    _TAG_GAIN = 3
    _TAG_LAW = 5
    _TAG_GAIN_OFFSET = 6
    _TAG_LAW_OFFSET = 7
    wire_tags = (_TAG_GAIN, _TAG_LAW, _TAG_GAIN_OFFSET, _TAG_LAW_OFFSET)

    def __post_init__(self) -> None:
        if self.K is None and self.law is None:
            raise InputError("a local feedback needs a gain K or a named law", key="K, law",
                             source="argument")
        if self.K is not None:
            object.__setattr__(self, "K", np.atleast_2d(np.asarray(self.K, float)))
        for name in ("x_ref", "u_ref"):
            value = getattr(self, name)
            if value is not None:
                object.__setattr__(self, name, np.atleast_1d(np.asarray(value, float)))

    @property
    def has_offset(self) -> bool:
        """Whether the law is shifted (x_ref or u_ref given)."""
        return self.x_ref is not None or self.u_ref is not None

    @property
    def length(self) -> float:
        return self.duration

    def last_input(self) -> None:
        """None: the input at the end depends on the state (computed at the plant)."""
        return None

    def describe(self) -> str:
        law = "u = u_ref + K (x - x_ref)" if self.has_offset else "u = K x"
        return f"local feedback {law} for {self.duration:g} s, then report again"

    def problem(self, n: int, m: int, laws: Collection[str] = ()) -> str | None:
        if self.law is not None and self.law not in laws:
            return f"no local controller named {self.law!r}"
        if self.law is None and (self.K is None or self.K.shape != (m, n)
                                 or not all_finite(self.K)):
            return "bad local gain"
        if self.period is not None and not (math.isfinite(self.period) and self.period > 0):
            return "bad local period"
        if not self.duration > 0:                       # inf allowed; NaN and <= 0 not
            return "bad local duration"
        for ref, size in ((self.x_ref, n), (self.u_ref, m)):
            if ref is not None and (ref.shape != (size,) or not all_finite(ref)):
                return "bad local offset"
        return None

    @property
    def wire_tag(self) -> int:
        """3 for a gain K, 5 for a named law; 6 and 7 for the same with an offset."""
        if self.has_offset:
            return self._TAG_GAIN_OFFSET if self.law is None else self._TAG_LAW_OFFSET
        return self._TAG_GAIN if self.law is None else self._TAG_LAW

    def encode(self) -> bytes:
        """Tags 3 and 6: m u16, n u16, K f64[m n]; tags 5 and 7: name length u16, UTF-8 name;
        then period f64 (NaN: continuous), duration f64; tags 6 and 7 then x_ref and u_ref,
        each as size u16 (0: None) and f64[size]."""
        tail = struct.pack("<dd", nan_if_none(self.period), self.duration)
        if self.has_offset:
            tail += pack_optional_floats(self.x_ref) + pack_optional_floats(self.u_ref)
        if self.law is not None:
            name = self.law.encode()
            return struct.pack("<H", len(name)) + name + tail
        K = np.asarray(self.K)                          # not None without a law
        m, n = K.shape
        return struct.pack("<HH", m, n) + pack_floats(K) + tail

    @classmethod
    def decode(cls, r: Reader, tag: int) -> Self:
        K, law = None, None
        if tag in (cls._TAG_LAW, cls._TAG_LAW_OFFSET):
            (size,) = r.unpack("<H")
            try:
                law = r.raw(size).decode()
            except UnicodeDecodeError as exc:
                raise DecodeError("bad local-law name") from exc
        else:
            m, n = r.unpack("<HH")
            K = r.floats(m * n).reshape(m, n)
        period, duration = r.unpack("<dd")
        x_ref = u_ref = None
        if tag in (cls._TAG_GAIN_OFFSET, cls._TAG_LAW_OFFSET):
            x_ref, u_ref = r.optional_floats(), r.optional_floats()
            if x_ref is None and u_ref is None:
                raise DecodeError("a shifted local feedback without an offset")
        return cls(K, none_if_nan(period), duration, law=law, x_ref=x_ref, u_ref=u_ref)


@SCHEDULES.register
@dataclass(frozen=True)
class HoldLast(Bodiless, Fallback):
    """Fallback: keep applying the last input the plant applied."""

    wire_tags = (4,)

    @property
    def length(self) -> float:
        """inf: held until a newer packet arrives."""
        return math.inf
