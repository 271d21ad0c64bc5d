"""The one event engine of the plant's side of the loop, for the simulator and the network.

Between two events (a report, a packet arrival, a plant-side check or sample, a breakpoint of
the schedule or of the disturbance grid) the input law is fixed.  The engine repeats three
steps::

    settle(t)          deliver what has arrived by t, let the plant node act (maybe report),
                       until nothing more happens at t;
    t_next = plan(t)   the applied law, and the next instant at which something is due;
    advance(t_reach)   the plant (model or hardware) from t to t_reach under that law.

What differs between a simulation and a run over a network is only *who* drives the engine and
*what* it talks to:

* the **clock**: :func:`apmpc.simulate` jumps to ``t_next`` at once (a virtual clock);
  :class:`apmpc.net.plant.PlantProcess` sleeps until the wall clock reaches it, or less when a
  packet comes in, and advances to the time reached;
* the **link** (:class:`PlantLink`): the simulator's :class:`VirtualNetwork` carries messages
  through seeded :class:`~apmpc.loop.channel.Channel` objects to an in-process
  :class:`~apmpc.loop.controller_node.ControllerNode`; the network's link sends datagrams;
* the **drive** (:class:`Drive`): :class:`ModelDrive` propagates the scenario's model exactly
  (with its disturbance); hardware is driven through an adapter.

The retry timeout of an unanswered report has one policy, :func:`retry_timeout`.
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Callable, Sequence
from typing import Any, Protocol

import numpy as np

from .._validation import (
    Array,
    as_vector,
    finite_number,
    instance,
    positive_scalar,
    symmetric_psd,
)
from ..errors import InputError
from ..models import Disturbance, LinearModel, NoDisturbance, NonlinearModel
from .channel import Channel, default_timeout
from .controller_node import ControllerNode
from .ledger import Ledger
from .metrics import active_index
from .plant_node import PlantNode
from .propagation import CostTarget, Recorder, make_propagator
from .protocol import ControlPacket, InputLaw, StateReport
from .strategy import Strategy
from .wire import encode

_EPS = 1e-10
MAX_SETTLE = 100000
"""Rounds of deliveries and plant actions allowed at one instant before the loop is declared
not to settle."""


def retry_timeout(uplink: Channel, downlink: Channel, strategy: Strategy, *,
                  reliable: bool = False) -> float:
    """The retransmission timeout of an unanswered report (the one policy of the loop).

    One base interval of the strategy, at least twice the worst round trip of the channels, and
    at least twice the delay bound tau_d the strategy compensates (Remarks 3.2 and 4.4: an
    answer may legitimately take that long).  ``reliable`` (a simulated loop whose channels can
    neither lose nor delay): never repeat, infinity.
    """
    if reliable:
        return math.inf
    return max(default_timeout(uplink, downlink, strategy.base_interval),
               2.0 * strategy.tau_d)


def numeric_law(fn: Any) -> Callable[[Array], Array]:
    """A casadi Function x -> u as a numpy map."""
    return lambda x: np.asarray(fn(x), float).ravel()


class Drive(Protocol):
    """What the engine propagates: the scenario's model or real hardware."""

    recorder: Recorder
    exact_cost: bool
    """Whether ``recorder.cost`` is the run's exact running cost (the model's drive: yes;
    hardware: no)."""

    @property
    def x(self) -> Array:
        """The state the engine last read (read only)."""
        ...

    def next_wake(self, t: float) -> float:
        """The next instant the drive itself must be visited (a sampling instant; inf)."""
        ...

    def set_law(self, t: float, law: InputLaw) -> None:
        """Apply ``law`` from ``t`` on."""
        ...

    def advance(self, t: float) -> Array:
        """The state at ``t`` under the law set last."""
        ...

    def close(self, u_last: Array) -> None:
        """The run is over (``u_last``: the input the plant applied last)."""
        ...


class ModelDrive:
    """The scenario's model, propagated exactly from event to event under the applied law
    (:mod:`apmpc.loop.propagation`), with the additive disturbance fixed between the
    breakpoints of its grid.

    ``targets`` is the setpoint schedule of a tracking run
    (:meth:`apmpc.loop.strategy.Strategy.target_schedule`: ``t``, ``x_s``, ``u_s`` per
    segment); the recorded running cost is then measured about the active (x_s, u_s), and the
    propagation is split at every segment start."""

    exact_cost = True

    def __init__(self, model: LinearModel | NonlinearModel, x0: Array, Q: Array, R: Array,
                 output_step: float, disturbance: Disturbance | None,
                 local_laws: dict[str, Any], reltol: float | None = None,
                 targets: Sequence[dict[str, Any]] | None = None):
        instance(model, "model", LinearModel | NonlinearModel, "a LinearModel or NonlinearModel")
        self.x = as_vector(x0, "x0", model.n).copy()
        Q, R = (symmetric_psd(Q, "Q", model.n, definite=False),
                symmetric_psd(R, "R", model.m, definite=False))
        output_step = positive_scalar(output_step, "output_step")
        if disturbance is not None:
            instance(disturbance, "disturbance", Disturbance, "a Disturbance or None")
        instance(local_laws, "local_laws", dict, "a dict of the strategy's local laws")
        if reltol is not None:
            positive_scalar(reltol, "reltol")
        if targets is not None:
            instance(targets, "targets", list | tuple,
                     "a setpoint schedule (a list of dicts with t, x_s and u_s)")
        self.t = 0.0
        self.disturbance = disturbance or NoDisturbance(model.n)
        self.recorder = Recorder(model.n, model.m)
        self._prop = make_propagator(model, Q, R, output_step, local_laws, reltol)
        self.law: InputLaw | None = None
        self._starts: list[float] = []
        self._targets: list[CostTarget] = []
        for i, seg in enumerate(targets or ()):
            instance(seg, f"targets[{i}]", dict, "a dict with t, x_s and u_s")
            missing = [k for k in ("t", "x_s", "u_s") if k not in seg]
            if missing:
                raise InputError(f"has no {', '.join(missing)}", key=f"targets[{i}]")
            self._starts.append(finite_number(seg["t"], f"targets[{i}].t"))
            self._targets.append(CostTarget(as_vector(seg["x_s"], f"targets[{i}].x_s", model.n),
                                            as_vector(seg["u_s"], f"targets[{i}].u_s", model.m)))

    def _target(self, t: float) -> CostTarget | None:
        return self._targets[active_index(self._starts, t)] if self._targets else None

    def next_wake(self, t: float) -> float:
        return math.inf

    def set_law(self, t: float, law: InputLaw) -> None:
        self.law = law

    def advance(self, t: float) -> Array:
        """x(t), under the law set last, from the previous call's time."""
        if t > self.t + _EPS and self.law is not None:
            a = self.t
            changes = [s for s in self._starts if a + _EPS < s < t - _EPS]
            for b in [*sorted({*self.disturbance.breakpoints(a, t), *changes}), t]:
                self.x = self._prop.advance(a, self.x, b, self.law, self.disturbance.value(a),
                                            self.recorder, self._target(a))
                a = b
            if not np.all(np.isfinite(self.x)):
                raise FloatingPointError(f"the plant's state became non-finite at t = {t:g}")
        self.t = max(self.t, t)
        return self.x

    def close(self, u_last: Array) -> None:
        """Record the final sample: x at the last time reached, with the input applied there
        (``u_last`` when no law was ever set); nothing when the state is not finite."""
        if np.all(np.isfinite(self.x)):
            u = self.law.value(self.t, self.x) if self.law is not None else u_last
            self.recorder.append(self.t, self.x, u)


class PlantLink(Protocol):
    """The plant's side of the network, as the engine sees it."""

    def send(self, report: StateReport) -> None:
        """Send a report (counted, logged, maybe lost)."""
        ...

    def deliver(self, t: float, receive: Callable[[ControlPacket], bool]) -> bool:
        """Hand every packet that has reached the plant by ``t`` to ``receive`` (the plant
        node's, which says whether it was applied); True if there was any."""
        ...

    def next_arrival(self) -> float:
        """The earliest instant at which a message is known to arrive (inf: unknown)."""
        ...


class PlantLoop:
    """The event engine of the plant's side of the loop (see the module docstring).

    Parameters
    ----------
    node : PlantNode
        The plant-side logic (schedules, next-report rules, fallback, retries).
    drive : Drive
        What is propagated.
    link : PlantLink
        Where reports go and packets come from.
    duration : float
        End of the run (scenario time).
    on_fallback : callable, optional
        Called with t when the plant switches to a fallback.
    """

    def __init__(self, node: PlantNode, drive: Drive, link: PlantLink, duration: float, *,
                 on_fallback: Callable[[float], None] | None = None):
        self.node, self.drive, self.link = node, drive, link
        self.duration = float(duration)
        self.on_fallback = on_fallback
        self.t = 0.0
        self.x = drive.x
        self.law: InputLaw | None = None

    @property
    def done(self) -> bool:
        """The run has reached its duration."""
        return self.t >= self.duration - _EPS

    def start(self) -> None:
        """The initial report at t_0 = 0."""
        self.link.send(self.node.initial_report(0.0, self.x))

    def settle(self) -> None:
        """Everything due at the current time, until nothing more happens at that instant."""
        t, x, node = self.t, self.x, self.node
        for _ in range(MAX_SETTLE):
            moved = self.link.deliver(t, lambda packet: node.receive(packet, t))
            was_fallback = node.in_fallback
            report = node.act(t, x)
            if self.on_fallback is not None and node.in_fallback and not was_fallback:
                self.on_fallback(t)
            if report is not None:
                self.link.send(report)
                moved = True
            if not moved:
                return
        raise RuntimeError(f"the loop does not settle at t = {t:g}")

    def plan(self) -> float:
        """Set the law applied from now on; the next instant at which something is due."""
        t = self.t
        law, t_law = self.node.law(t)
        self.law = law
        self.drive.set_law(t, law)
        t_next = min(t_law, self.node.next_action(), self.drive.next_wake(t),
                     self.link.next_arrival(), self.duration)
        return max(t_next, t)

    def advance(self, t_reached: float) -> None:
        """Propagate to ``t_reached`` (>= now) under the planned law."""
        self.x = self.drive.advance(t_reached)
        if t_reached > self.t + _EPS and self.law is not None:
            self.node.applied(self.law.value(t_reached, self.x))
        self.t = max(self.t, t_reached)

    def run(self, progress: Callable[[float, float], None] | None = None) -> None:
        """Drive the engine on a virtual clock (every wait is instantaneous)."""
        self.start()
        while True:
            self.settle()
            if self.done:
                return
            self.advance(self.plan())
            if progress is not None:
                progress(self.t, self.duration)


class VirtualNetwork:
    """The simulator's network: two seeded channels and an in-process controller node.

    Messages are events in one time-ordered queue; a report that reaches the controller is
    answered at once, and the packet goes out on the downlink after the downlink's computation
    delay (none by default: the decision takes no scenario time).  Every message's bytes are
    those of its datagram (:func:`apmpc.loop.wire.encode`).
    """

    def __init__(self, controller: ControllerNode, uplink: Channel, downlink: Channel,
                 ledger: Ledger):
        self.controller = controller
        self.uplink, self.downlink = uplink, downlink
        self.ledger = ledger
        self._queue: list[tuple[float, int, StateReport | ControlPacket]] = []
        self._order = 0

    def _push(self, t: float, msg: StateReport | ControlPacket) -> None:
        heapq.heappush(self._queue, (t, self._order, msg))
        self._order += 1

    def send(self, report: StateReport) -> None:
        led = self.ledger
        led.reports_sent += 1
        led.bytes_up += len(encode(report))
        ta = self.uplink.transmit(report.t)
        if ta is None:
            led.reports_lost += 1
        else:
            self._push(ta, report)

    def _answer(self, report: StateReport, t: float) -> None:
        answer = self.controller.answer(report, t)
        if answer is None:
            return
        packet, _ = answer
        # the downlink's computation delay: the packet leaves after the decision (a fixed time,
        # or the measured wall time of the decision scaled); its stamped start is the strategy's
        wall = self.controller.last_decision.decision_time
        ta = self.downlink.transmit(self.downlink.departure(t, wall))
        if ta is None:
            self.ledger.packets_lost += 1
        else:
            self._push(ta, packet)

    def deliver(self, t: float, receive: Callable[[ControlPacket], bool]) -> bool:
        moved = False
        while self._queue and self._queue[0][0] <= t + _EPS:
            _, _, msg = heapq.heappop(self._queue)
            if isinstance(msg, StateReport):
                self._answer(msg, t)
            else:
                self.ledger.packets_received += 1
                receive(msg)
            moved = True
        return moved

    def next_arrival(self) -> float:
        return self._queue[0][0] if self._queue else math.inf

    def drain(self) -> list[dict[str, Any]]:
        """After the end: deliver what is still in flight without applying it, so that sent =
        received + lost; the failures of late decisions (recorded, never raised)."""
        failures = []
        while self._queue:
            ta, _, msg = heapq.heappop(self._queue)
            try:
                if isinstance(msg, StateReport):
                    self._answer(msg, ta)
                else:
                    self.ledger.packets_received += 1
            except Exception as exc:  # a failing late decision must not lose the run
                failures.append({"t": ta, "reason": f"{type(exc).__name__}: {exc}",
                                 "fallback": "message in flight at the end dropped"})
        return failures
