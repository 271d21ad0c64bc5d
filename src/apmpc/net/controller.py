"""The controller process: the controller node of the loop behind an authenticated UDP socket.

Every accepted report is answered, to the address it came from, by the scenario's strategy
through the simulator's :class:`apmpc.controller_node.ControllerNode` (stale reports dropped,
solver failures answered with the strategy's failure packet).  A report from a new plant
session (a restarted plant) restarts the node and the strategy from their initialisation.  A
restarted controller has no memory: its strategy starts from its initialisation at the first
report it receives, and the plant accepts its packets because they answer the plant's newest
report.
"""

from __future__ import annotations

import asyncio
import statistics
import time
from collections import OrderedDict, deque
from collections.abc import Callable
from dataclasses import dataclass, field

from ..controller_node import ControllerNode
from ..ledger import Ledger
from ..protocol import ControlPacket, StateReport, report_problem
from ..scenario import Scenario
from .log import DropLog, EventLog
from .secure import MAX_DATAGRAM, Envelope
from .transport import Address, Endpoint, open_endpoint


@dataclass
class ControllerStatus:
    """What the live status line shows."""

    ledger: Ledger = field(default_factory=Ledger)
    decisions: int = 0
    failures: int = 0
    dropped: int = 0
    restarts: int = 0
    decision_times: deque[float] = field(default_factory=lambda: deque(maxlen=200))
    peer: Address | None = None

    def line(self) -> str:
        med = (statistics.median(self.decision_times) * 1e3
               if self.decision_times else float("nan"))
        return (f"controller reports {self.ledger.reports_received} "
                f"(stale {self.ledger.reports_stale})  decisions {self.decisions} "
                f"(failures {self.failures})  median decision {med:.3g} ms  "
                f"packets {self.ledger.packets_sent}  dropped {self.dropped}  "
                f"plant sessions {self.restarts + (self.peer is not None)}")


class ControllerProcess:
    """Serve one scenario's strategy on a UDP port.

    Parameters
    ----------
    scenario : Scenario
        The loaded scenario (its strategy answers the reports).
    listen : (host, port)
        Where to bind (port 0: any free port, see :attr:`address`).
    key : bytes
        The shared key.
    log : EventLog, optional
    idle_timeout : float, optional
        Stop after this many wall-clock seconds without an accepted report (default: serve
        until cancelled).
    status : callable, optional
        Receives the :class:`ControllerStatus` after every event.
    """

    def __init__(self, scenario: Scenario, listen: Address, key: bytes, *,
                 log: EventLog | None = None, idle_timeout: float | None = None,
                 max_size: int = MAX_DATAGRAM,
                 status: Callable[[ControllerStatus], None] | None = None):
        self.scenario = scenario
        self.listen = listen
        self.key = key
        self.log = log or EventLog(None)
        self.idle_timeout = idle_timeout
        self.max_size = max_size
        self.status_cb = status
        self.status = ControllerStatus()
        self.ledger = self.status.ledger
        self._node = ControllerNode(scenario.strategy, self.ledger)
        self._session: int | None = None
        self._retired: OrderedDict[int, None] = OrderedDict()
        self._last_activity = time.monotonic()
        self.endpoint: Endpoint | None = None
        self.ready = asyncio.Event()
        self._drops = DropLog(self.log)

    @property
    def address(self) -> Address:
        return self.endpoint.address  # type: ignore[union-attr]

    def _on_report(self, msg: StateReport | ControlPacket, peer: Address, size: int,
                   envelope: Envelope) -> None:
        ep = self.endpoint
        assert ep is not None
        if not isinstance(msg, StateReport):
            ep.count_drop("unexpected", peer, size)
            return
        if report_problem(msg, self.scenario.model.n) is not None:
            ep.count_drop("invalid", peer, size)
            return
        session = envelope.session
        if session in self._retired:          # a late datagram of a replaced plant session
            ep.count_drop("stale-session", peer, size)
            return
        self._last_activity = time.monotonic()
        if session != self._session:
            if self._session is not None:
                self._retire(self._session)
                self.status.restarts += 1
                self.log.write("restart", session=session, peer=list(peer))
                self.scenario.strategy.reset()
                self._node = ControllerNode(self.scenario.strategy, self.ledger)
            self._session = session
        self.status.peer = peer
        self.ledger.reports_received += 1
        self.ledger.bytes_up += size
        stale_before = self.ledger.reports_stale
        try:
            packet = self._node.receive(msg, msg.t)
        except Exception as exc:       # an infeasible start, or what the node does not handle
            self.log.write("report", t=msg.t, seq=msg.seq, session=session, reason=msg.reason,
                           stale=False, error=f"{type(exc).__name__}: {exc}")
            self.status.failures += 1
            self.scenario.strategy.reset()
            self._node = ControllerNode(self.scenario.strategy, self.ledger)
            self._update()
            return
        self.log.write("report", t=msg.t, seq=msg.seq, session=session, reason=msg.reason,
                       stale=self.ledger.reports_stale > stale_before)
        if packet is not None:
            d = self._node.last_decision
            self.status.decisions += 1
            self.status.failures += d.failure is not None
            self.status.decision_times.append(d.decision_time)
            if self.log.path is not None:
                self.log.write("decision", **d.as_dict(), solve_times=d.solve_times,
                               session=session)
            self._node.forget_decisions()     # logged: a long-running process keeps the last
            try:
                nbytes = ep.send(packet, peer)
            except ValueError as exc:         # larger than the datagram limit
                self.log.write("send-error", t=msg.t, seq=packet.seq, session=session,
                               error=str(exc))
            else:
                self.ledger.packets_sent += 1
                self.ledger.bytes_down += nbytes
                self.log.write("packet", t=msg.t, seq=packet.seq, reply_to=packet.reply_to,
                               bytes=nbytes, session=session)
        self._update()

    def _retire(self, session: int) -> None:
        """Remember a replaced plant session (bounded), so its late datagrams are dropped."""
        self._retired[session] = None
        while len(self._retired) > 64:
            self._retired.popitem(last=False)

    def _on_drop(self, reason: str, peer: Address, size: int) -> None:
        self.status.dropped += 1
        self._drops.drop(reason, peer, size)
        self._update()

    def _update(self) -> None:
        if self.status_cb is not None:
            self.status_cb(self.status)

    async def serve(self) -> Ledger:
        """Serve until cancelled or idle for ``idle_timeout``; returns the ledger."""
        self.endpoint = await open_endpoint(self.key, self.listen, on_message=self._on_report,
                                            on_drop=self._on_drop, max_size=self.max_size)
        sc = self.scenario
        self.log.write("start", scenario=sc.name, source=sc.source,
                       strategy=sc.strategy.name, listen=list(self.address),
                       session=self.endpoint.sealer.session)
        self._last_activity = time.monotonic()
        self.ready.set()
        try:
            while True:
                if self.idle_timeout is None:
                    await asyncio.sleep(3600)
                    continue
                idle = time.monotonic() - self._last_activity
                if idle >= self.idle_timeout:
                    break
                await asyncio.sleep(min(self.idle_timeout - idle, 0.5))
        finally:
            self._drops.flush()
            self.log.write("end", ledger=self.ledger.as_dict(), dropped=self.endpoint.dropped,
                           decisions=self.status.decisions)
            self.endpoint.close()
        return self.ledger

