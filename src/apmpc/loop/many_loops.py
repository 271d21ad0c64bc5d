"""Many closed loops on one shared medium, simulated together on one virtual clock.

Each loop is a :class:`~apmpc.loop.simulation.ClosedLoop` -- its own plant node, controller
node, strategy, ledger and exactly propagated model -- whose link is a :class:`SharedLink`:
reports and packets go through one :class:`~apmpc.loop.medium.Medium` that every loop shares.
A packet misses its deadline when it arrives after its schedule's end (the plant has gone on
without it, to its fallback).
The controller answers a report the instant it arrives (plus the medium's computation delay,
when one is given), and its packet goes back through the same medium.

:func:`run_loops` is a discrete-event simulation over all of them: at every step it takes the
earliest of the loops' own next instants, the MAC's next action and the next arrival of a
report at the controller, and lets exactly that happen, so that every loop sees its messages
at the times the medium delivers them.  A loop that fails (an exception inside its strategy)
stops with the failure recorded; the others run on.
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from ..errors import InputError
from .channel import Channel
from .controller_node import ControllerNode
from .ledger import Ledger
from .medium import Medium, Message
from .protocol import ControlPacket, StateReport
from .result import Result
from .simulation import ClosedLoop
from .wire import encode

_EPS = 1e-10


class SharedLink:
    """The link of one loop on the shared medium (a :class:`~apmpc.loop.engine.PlantLink`).

    Reports are submitted to the medium; the runner hands a report that reached the controller
    to :meth:`answer`, and a packet that reached the plant to :meth:`arrive`.  ``compute`` is
    the channel whose computation delay (``compute_delay``) separates a report's arrival from
    its packet's submission (default none).
    """

    def __init__(self, index: int, medium: Medium, controller: ControllerNode,
                 ledger: Ledger, compute: Channel | None = None):
        self.index = index
        self.medium = medium
        self.controller = controller
        self.ledger = ledger
        self.compute = compute or Channel()
        self._inbox: list[tuple[float, int, ControlPacket]] = []
        self._order = 0

    # ---- the plant's side (PlantLink) --------------------------------------------------------
    def send(self, report: StateReport) -> None:
        size = len(encode(report))
        self.ledger.reports_sent += 1
        self.ledger.bytes_up += size
        self.medium.submit(report.t, self.index, "up", report, size, report.t)

    def deliver(self, t: float, receive: Callable[[ControlPacket], bool]) -> bool:
        moved = False
        while self._inbox and self._inbox[0][0] <= t + _EPS:
            _, _, packet = heapq.heappop(self._inbox)
            self.ledger.packets_received += 1
            receive(packet)
            moved = True
        return moved

    def next_arrival(self) -> float:
        return self._inbox[0][0] if self._inbox else math.inf

    # ---- the controller's side ---------------------------------------------------------------
    def answer(self, report: StateReport, t: float) -> None:
        """The report reached the controller at ``t``: decide, and submit the packet after
        the computation delay of ``compute`` (:meth:`apmpc.loop.channel.Channel.departure`)."""
        answer = self.controller.answer(report, t)
        if answer is None:
            return
        packet, size = answer
        wall = self.controller.last_decision.decision_time
        self.medium.submit(self.compute.departure(t, wall), self.index, "down", packet, size,
                           packet.schedule_start, packet.schedule_end)

    def arrive(self, t: float, packet: ControlPacket) -> None:
        """The packet reached the plant at ``t`` (it is taken at the plant's next settle)."""
        heapq.heappush(self._inbox, (t, self._order, packet))
        self._order += 1

    def lost(self, msg: Message) -> None:
        """The medium lost, collided or dropped ``msg``."""
        if msg.direction == "up":
            self.ledger.reports_lost += 1
        else:
            self.ledger.packets_lost += 1

    def drain(self) -> list[dict[str, Any]]:
        """After the end: packets in flight are received without being applied (the books
        balance: sent = received + lost)."""
        while self._inbox:
            heapq.heappop(self._inbox)
            self.ledger.packets_received += 1
        return []


@dataclass
class NetworkRun:
    """The result of :func:`run_loops`: one run result per loop and the medium's statistics.

    Attributes
    ----------
    results : list of Result
        Per loop, as :func:`~apmpc.loop.simulation.simulate` gives it.
    channel : dict
        :meth:`apmpc.loop.medium.MediumStats.summary`, with the medium's description, and
        per loop ``fallbacks``: how often its plant's schedule ran out before a newer packet
        arrived, so that it fell back, and ``fallback_time``: how long it ran on its fallback
        law in all (seconds; the loop's ``metrics["fallback_time"]``).
    """

    results: list[Result]
    channel: dict[str, Any]

    def to_dict(self) -> dict[str, Any]:
        return {"channel": self.channel, "loops": [r.to_dict() for r in self.results]}


def run_loops(loops: Sequence[ClosedLoop], medium: Medium, duration: float,
              progress: Callable[[float, float], None] | None = None) -> NetworkRun:
    """Run every loop over [0, ``duration``] on ``medium`` (see the module docstring).

    Each loop must have been built with a :class:`SharedLink` on this medium, at the index of
    its position in ``loops``.
    """
    links: list[SharedLink] = [loop.link for loop in loops]
    for i, link in enumerate(links):
        if not isinstance(link, SharedLink) or link.medium is not medium or link.index != i:
            raise ValueError(f"loop {i} is not linked to this medium at index {i}")
    arrivals: list[tuple[float, int, Message]] = []       # reports on their way to the controller
    order = 0
    active = set(range(len(loops)))

    def guarded(i: int, step: Callable[..., None], *args: Any) -> None:
        try:
            step(*args)
        except KeyboardInterrupt as exc:
            loops[i].interrupted_by(exc)
            active.discard(i)
            raise
        except InputError:                     # the medium's set-up, not this loop's run
            raise
        except Exception as exc:
            loops[i].failed(exc)
            active.discard(i)

    def settle(i: int) -> None:
        guarded(i, loops[i].engine.settle)
        if i in active and loops[i].engine.done:
            active.discard(i)

    def carry(finished: list[Message]) -> None:
        nonlocal order
        for msg in finished:
            link = links[msg.loop]
            if msg.outcome != "delivered":
                link.lost(msg)
                continue
            assert msg.t_arrival is not None          # the medium sets it on delivery
            if msg.direction == "up":
                heapq.heappush(arrivals, (msg.t_arrival, order, msg))
                order += 1
            else:
                link.arrive(msg.t_arrival, msg.payload)

    for i, loop in enumerate(loops):
        guarded(i, loop.engine.start)
    t = 0.0
    for i in list(active):
        settle(i)
    nexts = {i: loops[i].engine.plan() for i in active}
    while active:
        t_mac = medium.next_event()
        t_up = arrivals[0][0] if arrivals else math.inf
        t = min(min(nexts[i] for i in active), t_mac, t_up)
        if t > duration + _EPS:
            t = duration
        if t_mac <= t + _EPS:
            carry(medium.advance(t))
        while arrivals and arrivals[0][0] <= t + _EPS:
            _, _, msg = heapq.heappop(arrivals)
            if msg.loop in active:
                guarded(msg.loop, links[msg.loop].answer, msg.payload, t)
            else:
                links[msg.loop].ledger.reports_received += 1
        carry(medium.advance(t))
        for i in list(active):
            nxt = loops[i].engine.plan()
            if nxt <= t + _EPS or links[i].next_arrival() <= t + _EPS:
                guarded(i, loops[i].engine.advance, t)
                if i in active:
                    settle(i)
        for i in active:
            nexts[i] = loops[i].engine.plan()
        if progress is not None:
            progress(t, duration)
    medium.close()
    for msg in medium.stats.messages:         # still queued at the end: dropped
        if msg.outcome == "dropped":
            links[msg.loop].lost(msg)
    while arrivals:                           # reports in flight at the end: received
        _, _, msg = heapq.heappop(arrivals)
        links[msg.loop].ledger.reports_received += 1
    results = [loop.result() for loop in loops]
    channel = {**medium.describe(), **medium.stats.summary(duration)}
    for row, loop, res in zip(channel["per_loop"], loops, results, strict=True):
        row["fallbacks"] = len(loop.fallbacks)
        row["fallback_time"] = res.metrics["fallback_time"]
    return NetworkRun(results, channel)
