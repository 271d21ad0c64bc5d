"""The controller process: the controller node of the loop behind an authenticated UDP socket.

Every accepted report is answered, to the address it came from, by the scenario's strategy
through the simulator's :class:`apmpc.loop.controller_node.ControllerNode` (stale reports dropped,
solver failures answered with the strategy's failure packet).  A report from a new plant
session (a restarted plant) restarts the node and the strategy from their initialisation.  A
restarted controller has no memory: its strategy starts from its initialisation at the first
report it receives, and the plant accepts its packets because they answer the plant's newest
report.

An exception the node does not handle (an infeasible start, a guard of the strategy) ends the
plant session: it is logged (``session-end``) and told to ``notice``, nothing is sent, and the
session's further reports are dropped as "ended-session" (a restarted plant, a new session, is
served from the initialisation).  A burst of unauthenticated datagrams from one address (a
plant with another key, most likely) is told to ``notice`` once per address.
"""

from __future__ import annotations

import asyncio
import statistics
import time
from collections import OrderedDict, deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from ..loop.controller_node import ControllerNode
from ..loop.ledger import Ledger
from ..loop.protocol import ControlPacket, StateReport, report_problem
from ..scenario.loading import Scenario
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
    dropped_by: dict[str, int] = field(default_factory=dict)

    def line(self) -> str:
        med = (f"{statistics.median(self.decision_times) * 1e3:.3g} ms"
               if self.decision_times else "-")
        why = ", ".join(f"{k} {v}" for k, v in self.dropped_by.items() if v)
        return (f"controller reports {self.ledger.reports_received} "
                f"(stale {self.ledger.reports_stale})  decisions {self.decisions} "
                f"(failures {self.failures})  median decision {med}  "
                f"packets {self.ledger.packets_sent}  dropped {self.dropped}"
                f"{f' ({why})' if why else ''}  "
                f"plant sessions {self.restarts + (self.peer is not None)}")


KEY_MISMATCH_BURST = 3
"""Unauthenticated datagrams from one address that are reported as a likely key mismatch."""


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
    notice : callable, optional
        Receives a one-line message for what an operator must know, once per occurrence: a
        burst of unauthenticated datagrams from an address (a likely key mismatch), a plant
        session ended by a failure of the strategy.
    """

    def __init__(self, scenario: Scenario, listen: Address, key: bytes, *,
                 log: EventLog | None = None, idle_timeout: float | None = None,
                 max_size: int = MAX_DATAGRAM,
                 status: Callable[[ControllerStatus], None] | None = None,
                 notice: Callable[[str], None] | None = None):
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
        self.error: OSError | None = None      # why the socket could not be bound
        self._drops = DropLog(self.log)
        self.notice_cb = notice
        self._ended: OrderedDict[int, None] = OrderedDict()
        self._task: asyncio.Task[Any] | None = None
        self.stopped: str | None = None
        self._unauthenticated: OrderedDict[Address, int] = OrderedDict()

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
        if session in self._ended:            # a session ended by a failure
            ep.count_drop("ended-session", peer, size)
            return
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
            self._end_session(session, peer, msg, f"{type(exc).__name__}: {exc}")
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
                datagram, nbytes = ep.seal(packet)
            except ValueError as exc:         # larger than the datagram limit
                self.log.write("send-error", t=msg.t, seq=packet.seq, session=session,
                               error=str(exc))
            else:                             # logged before it leaves (Endpoint.seal)
                self.ledger.packets_sent += 1
                self.ledger.bytes_down += nbytes
                self.log.write("packet", t=msg.t, seq=packet.seq, reply_to=packet.reply_to,
                               bytes=nbytes, session=session)
                ep.send_sealed(datagram, peer)
        self._update()

    def _end_session(self, session: int, peer: Address, msg: StateReport, error: str) -> None:
        """The strategy raised what the node does not handle: record it, send nothing, and
        drop the session's further reports (a new plant session starts afresh)."""
        self.log.write("report", t=msg.t, seq=msg.seq, session=session, reason=msg.reason,
                       stale=False, error=error)
        self.log.write("session-end", t=msg.t, seq=msg.seq, session=session,
                       peer=list(peer), error=error)
        self.status.failures += 1
        self._ended[session] = None
        while len(self._ended) > 64:
            self._ended.popitem(last=False)
        self._session = None
        self.scenario.strategy.reset()
        self._node = ControllerNode(self.scenario.strategy, self.ledger)
        self._notice(f"the strategy failed on the report of t = {msg.t:.6g} from "
                     f"{_fmt(peer)} ({error}): that plant session is ended, nothing more is "
                     "sent to it")
        self._update()

    def _notice(self, text: str) -> None:
        if self.notice_cb is not None:
            self.notice_cb(text)

    def stop(self, reason: str = "interrupted") -> None:
        """Stop serving now (a signal): the log is closed with its ``end`` event."""
        self.stopped = reason
        if self._task is not None and not self._task.done():
            self._task.cancel()

    def _retire(self, session: int) -> None:
        """Remember a replaced plant session (bounded), so its late datagrams are dropped."""
        self._retired[session] = None
        while len(self._retired) > 64:
            self._retired.popitem(last=False)

    def _on_drop(self, reason: str, peer: Address, size: int) -> None:
        self.status.dropped += 1
        self.status.dropped_by[reason] = self.status.dropped_by.get(reason, 0) + 1
        self._drops.drop(reason, peer, size)
        if reason == "unauthenticated":
            self._count_unauthenticated(peer)
        self._update()

    def _count_unauthenticated(self, peer: Address) -> None:
        """Report once per address a burst of datagrams that fail the tag: most likely a
        plant with another key (the addresses remembered are bounded)."""
        seen = self._unauthenticated.pop(peer, 0)
        self._unauthenticated[peer] = seen + 1 if seen >= 0 else seen
        while len(self._unauthenticated) > 256:
            self._unauthenticated.popitem(last=False)
        if seen + 1 == KEY_MISMATCH_BURST:
            self._unauthenticated[peer] = -1             # reported: never again
            self.log.write("key-mismatch", peer=list(peer), count=KEY_MISMATCH_BURST)
            self._notice(f"{KEY_MISMATCH_BURST} unauthenticated datagrams from {_fmt(peer)}: "
                         "likely a key mismatch (does the plant there use the same key "
                         "file?)")

    def _update(self) -> None:
        if self.status_cb is not None:
            self.status_cb(self.status)

    async def bind(self) -> Address:
        """Bind the socket and write the ``start`` event; raises OSError if it cannot be
        bound (also kept in :attr:`error`, and :attr:`ready` is set either way, so that
        nobody waits for a socket that will never exist)."""
        try:
            self.endpoint = await open_endpoint(self.key, self.listen,
                                                on_message=self._on_report,
                                                on_drop=self._on_drop, max_size=self.max_size)
        except OSError as exc:
            self.error = exc
            self.ready.set()
            raise
        sc = self.scenario
        self.log.write("start", scenario=sc.name, source=sc.source,
                       strategy=sc.strategy.name, listen=list(self.address),
                       session=self.endpoint.sealer.session)
        self._last_activity = time.monotonic()
        self.ready.set()
        return self.address

    async def serve(self) -> Ledger:
        """Serve until cancelled or idle for ``idle_timeout`` (binding first unless
        :meth:`bind` was awaited); returns the ledger."""
        if self.endpoint is None:
            await self.bind()
        assert self.endpoint is not None
        self._task = asyncio.current_task()
        self._last_activity = time.monotonic()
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
                           decisions=self.status.decisions, failures=self.status.failures,
                           ended_sessions=len(self._ended),
                           **({"stopped": self.stopped} if self.stopped else {}))
            self.endpoint.close()
        return self.ledger


def _fmt(peer: Address) -> str:
    host, port = peer
    return f"[{host}]:{port}" if ":" in host else f"{host}:{port}"
