"""The controller process: the controller node of the loop behind an authenticated UDP socket,
serving many plant sessions at once.

Every accepted report is answered, to the address it came from and under the key it was sealed
with, by its plant session's own strategy through the simulator's
:class:`apmpc.loop.controller_node.ControllerNode` (stale reports dropped, solver failures
answered with the strategy's failure packet).

Sessions.  A plant session is the pair (plant id, session) of the envelope (the plant id is
None for version-1 datagrams, under the shared key).  The first report of a new session opens
it with a strategy instance and a ledger of its own: the scenario's strategy for the first
session the process serves, and for every later one a fresh instance (:func:`fresh_strategy`:
a session of the scenario's strategy sharing its problem data, well under a millisecond for the
linear schemes; the others are still built anew) in a worker thread, one build at a time, so
that a build never stalls the other sessions.  ``spares`` fresh instances (default
one) are kept built ahead: a new session takes one and is answered at once, and the worker
builds the next.  A session that finds none waits for a build: its newest report is held (an
older one it supersedes is counted as received and stale, as the node counts a reordered
report) and answered as soon as its strategy is ready (the plant retries meanwhile).  A build
that finishes for a session that no longer waits goes to the next waiting session, or becomes
a spare.

A session that sends nothing for ``session_timeout`` seconds expires (``session-close`` with
reason "idle"; it is served afresh if it comes back).  A plant id has one live session: a new
session of the same plant id (a restarted plant) replaces the old one at once (``restart``),
whose late reports are then dropped ("stale-session").  Version-1 sessions carry no plant id:
a restarted version-1 plant is a new session and its old one expires.  At most
``max_sessions`` are served at once: the reports of a further new session are dropped
("session-limit").  In memory a session keeps its strategy, its counters and its last
decision; the log has every decision.

An exception the node does not handle (an infeasible start, a guard of the strategy) ends the
plant session: it is logged (``session-end``) and told to ``notice``, nothing is sent, and the
session's further reports are dropped as "ended-session" (a restarted plant, a new session, is
served from the initialisation).  A burst of unauthenticated datagrams from one address (a
plant with another key, most likely), or of datagrams naming a plant id without a key here, is
told to ``notice`` once per address.

Workers.  :class:`ControllerWorkers` (``apmpc controller --workers N``) runs N such processes
behind one UDP port with SO_REUSEPORT, forked after the scenario and its strategy are built:
the kernel keeps each plant's datagrams on one worker, ``max_sessions`` counts the sessions of
all of them, and each writes its own log, in batches.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import multiprocessing
import os
import signal
import socket
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .._validation import file_path, instance, positive_int, positive_scalar
from ..errors import InputError
from ..loop.controller_node import ControllerNode
from ..loop.ledger import Ledger
from ..loop.protocol import ControlPacket, StateReport, report_problem
from ..loop.strategy import Strategy
from ..scenario.loading import (
    Scenario,
)
from .log import LOG_BATCH, LOG_INTERVAL, DropLog, EventLog
from .secure import (
    MAX_DATAGRAM,
    UNKNOWN_PLANT,
    Envelope,
    KeyRing,
    key_bytes,
    likely_key_mismatch,
)
from .sessions import (
    KEY_MISMATCH_BURST,
    MAX_SESSIONS,
    SESSION_TIMEOUT,
    ControllerStatus,
    PlantSession,
    SessionKey,
    fresh_strategy,
    peer_text,
)

__all__ = [
    "KEY_MISMATCH_BURST",
    "MAX_SESSIONS",
    "SESSION_TIMEOUT",
    "ControllerProcess",
    "ControllerStatus",
    "ControllerWorkers",
    "SessionKey",
    "WorkerDied",
    "WorkerShare",
    "fresh_strategy",
    "worker_log",
]
from .transport import (
    Address,
    Endpoint,
    address,
    callback,
    open_endpoint,
    reuseport_problem,
    reuseport_sockets,
)


class ControllerProcess:
    """Serve one scenario's strategy to many plant sessions on a UDP port.

    Parameters
    ----------
    scenario : Scenario
        The loaded scenario (each plant session gets its own instance of its strategy).
    listen : (host, port)
        Where to bind (port 0: any free port, see :attr:`address`).
    key : bytes or KeyRing
        The shared key, or the keys by plant id (and optionally the shared key).
    log : EventLog, optional
    idle_timeout : float, optional
        Stop after this many wall-clock seconds without an accepted report (default: serve
        until cancelled).
    session_timeout : float or None, optional
        A plant session that sends nothing for this many wall-clock seconds expires (None:
        never; default :data:`SESSION_TIMEOUT`).
    max_sessions : int, optional
        Plant sessions served at once (default :data:`MAX_SESSIONS`).
    max_size : int, optional
        Size limit of a datagram.
    status : callable, optional
        Receives the :class:`ControllerStatus` after every event.
    notice : callable, optional
        Receives a one-line message for what an operator must know, once per occurrence: a
        burst of unauthenticated datagrams from an address (a likely key mismatch) or of
        datagrams naming a plant id without a key, a plant session ended by a failure of the
        strategy, the first session refused by ``max_sessions``.
    build : callable, optional
        Makes the strategy of a new session (run in a worker thread; default
        :func:`fresh_strategy` of the scenario).
    spares : int, optional
        Fresh strategies kept built ahead for new sessions (the scenario's own counts as the
        first; 0: build when a session needs one).
    sock : socket.socket, optional
        Serve on this UDP socket, bound already (``listen`` is then its address): one of
        :func:`apmpc.net.transport.reuseport_sockets`, as a worker of
        :class:`ControllerWorkers`.
    share : WorkerShare, optional
        The shared memory of the workers of one controller (``max_sessions`` then counts
        the sessions of all of them, and ``idle_timeout`` runs from the last report any of
        them received).
    worker : int, optional
        This worker's index in ``share``.

    Raises
    ------
    InputError
        An argument of the wrong type or out of its range (one line naming it).
    """

    def __init__(self, scenario: Scenario, listen: Address, key: bytes | KeyRing, *,
                 log: EventLog | None = None, idle_timeout: float | None = None,
                 session_timeout: float | None = SESSION_TIMEOUT,
                 max_sessions: int = MAX_SESSIONS, max_size: int = MAX_DATAGRAM,
                 status: Callable[[ControllerStatus], None] | None = None,
                 notice: Callable[[str], None] | None = None,
                 build: Callable[[], Strategy] | None = None, spares: int = 1,
                 sock: socket.socket | None = None, share: WorkerShare | None = None,
                 worker: int = 0):
        self.scenario = instance(scenario, "scenario", Scenario,
                                 "a Scenario (apmpc.scenario.load_scenario)")
        self.listen = address(listen, "listen")
        self.key = key if isinstance(key, KeyRing) else key_bytes(key, "key")
        self.keys = self.key if isinstance(self.key, KeyRing) else KeyRing(shared=self.key)
        self.log = EventLog(None) if log is None else instance(log, "log", EventLog,
                                                               "an EventLog")
        self.idle_timeout = (None if idle_timeout is None
                             else positive_scalar(idle_timeout, "idle_timeout"))
        self.session_timeout = (None if session_timeout is None
                                else positive_scalar(session_timeout, "session_timeout"))
        self.max_sessions = positive_int(max_sessions, "max_sessions")
        self.max_size = positive_int(max_size, "max_size")
        self.status_cb = callback(status, "status")
        self.status = ControllerStatus()
        self.ledger = self.status.ledger
        self.notice_cb = callback(notice, "notice")
        build = callback(build, "build")
        self._build = build if build is not None else (lambda: fresh_strategy(scenario))
        self._sessions: OrderedDict[SessionKey, PlantSession] = OrderedDict()   # by activity
        self._by_plant: dict[int, SessionKey] = {}
        self._waiting: OrderedDict[SessionKey, None] = OrderedDict()
        self.spares = positive_int(spares, "spares", minimum=0)
        self._spare: list[Strategy] = [scenario.strategy]    # fresh: never used
        self._builds = 0                                      # in the worker thread
        self._executor: concurrent.futures.ThreadPoolExecutor | None = None
        self._memory = max(64, 2 * self.max_sessions)         # retired / ended remembered
        self._retired: OrderedDict[SessionKey, None] = OrderedDict()
        self._ended: OrderedDict[SessionKey, None] = OrderedDict()
        self._ended_count = 0
        self._closing = False
        self._limit_noticed = False
        self._last_activity = time.monotonic()
        self.endpoint: Endpoint | None = None
        self.ready = asyncio.Event()
        self.error: OSError | None = None      # why the socket could not be bound
        self._drops = DropLog(self.log)
        self._task: asyncio.Task[Any] | None = None
        self.stopped: str | None = None
        self._bursts: dict[str, OrderedDict[Address, int]] = {
            "unauthenticated": OrderedDict(), UNKNOWN_PLANT: OrderedDict()}
        self._sock = None if sock is None else instance(sock, "sock", socket.socket,
                                                         "a bound UDP socket")
        self.share = None if share is None else instance(share, "share", WorkerShare,
                                                         "a WorkerShare")
        self.worker = positive_int(worker, "worker", minimum=0)
        if self.share is not None and self.worker >= self.share.workers:
            raise InputError(f"expected a worker index below {self.share.workers}, got "
                             f"{worker}", key="worker", source="argument")

    @property
    def address(self) -> Address:
        return self.endpoint.address  # type: ignore[union-attr]

    @property
    def sessions(self) -> list[SessionKey]:
        """The live plant sessions, least recently active first."""
        return list(self._sessions)

    # ---- reports ---------------------------------------------------------------------------
    def _on_report(self, msg: StateReport | ControlPacket, peer: Address, size: int,
                   envelope: Envelope) -> None:
        ep = self.endpoint
        assert ep is not None
        key: SessionKey = (envelope.plant_id, envelope.session)
        if not isinstance(msg, StateReport) \
                or report_problem(msg, self.scenario.model.n) is not None:
            # attributed to the session if it is one served (the drop lines stay bounded)
            ep.count_drop("unexpected" if not isinstance(msg, StateReport) else "invalid",
                          peer, size, envelope if key in self._sessions else None)
            return
        if key in self._ended:                # a session ended by a failure
            ep.count_drop("ended-session", peer, size, envelope)
            return
        if key in self._retired:              # a late datagram of a replaced plant session
            ep.count_drop("stale-session", peer, size, envelope)
            return
        now = time.monotonic()
        s = self._sessions.get(key)
        if s is None:
            s = self._open_session(key, peer, now)
            if s is None:                     # as many sessions as it may serve
                ep.count_drop("session-limit", peer, size)
                self._notice_limit(peer)
                return
        else:
            self._sessions.move_to_end(key)
        s.last = self._last_activity = now
        if self.share is not None:
            self.share.activity[self.worker] = now
        s.peer = self.status.peer = peer
        if s.node is None:                    # its strategy is being built
            self._hold(s, (msg, peer, size, envelope))
            self._update()
            return
        self._serve(s, msg, peer, size, envelope)

    def _serve(self, s: PlantSession, msg: StateReport, peer: Address, size: int,
               envelope: Envelope) -> None:
        """Decide on a report with the session's strategy and answer it."""
        ep = self.endpoint
        assert ep is not None and s.node is not None
        self._count(s, reports_received=1, bytes_up=size)
        before = (s.ledger.reports_stale, s.ledger.ocp_solves)
        try:
            packet = s.node.receive(msg, msg.t)
        except Exception as exc:       # an infeasible start, or what the node does not handle
            self._sync(s, before)
            self._end_session(s, peer, msg, f"{type(exc).__name__}: {exc}", size)
            return
        self._sync(s, before)
        self.log.write("report", t=msg.t, seq=msg.seq, session=s.session, plant=s.plant,
                       reason=msg.reason, stale=s.ledger.reports_stale > before[0], bytes=size)
        if packet is not None:
            d = s.node.last_decision
            s.decisions += 1
            s.failures += d.failure is not None
            self.status.decisions += 1
            self.status.failures += d.failure is not None
            self.status.decision_times.append(d.decision_time)
            if self.log.path is not None:
                self.log.write("decision", **d.as_dict(), solve_times=d.solve_times,
                               session=s.session, plant=s.plant)
            s.node.forget_decisions()         # logged: a long-running process keeps the last
            try:
                datagram, nbytes = ep.seal(packet, to=envelope)
            except ValueError as exc:         # larger than the datagram limit
                self.log.write("send-error", t=msg.t, seq=packet.seq, session=s.session,
                               plant=s.plant, error=str(exc))
            else:                             # logged before it leaves (Endpoint.seal)
                self._count(s, packets_sent=1, bytes_down=nbytes)
                self.log.write("packet", t=msg.t, seq=packet.seq, reply_to=packet.reply_to,
                               bytes=nbytes, session=s.session, plant=s.plant)
                ep.send_sealed(datagram, peer)
        self._update()

    def _hold(self, s: PlantSession, item: tuple[StateReport, Address, int, Envelope]) -> None:
        """Keep the newest report of a session waiting for its strategy; the one it
        supersedes is received and stale."""
        old = s.pending
        if old is None:
            s.pending = item
        elif item[0].seq > old[0].seq:
            s.pending = item
            self._stale(s, old)
        else:
            self._stale(s, item)

    def _stale(self, s: PlantSession, item: tuple[StateReport, Address, int, Envelope]) -> None:
        msg, _peer, size, _env = item
        self._count(s, reports_received=1, bytes_up=size, reports_stale=1)
        self.log.write("report", t=msg.t, seq=msg.seq, session=s.session, plant=s.plant,
                       reason=msg.reason, stale=True, bytes=size, waiting=True)

    def _count(self, s: PlantSession, **deltas: int) -> None:
        """Add to the session's ledger and to the process's."""
        for name, d in deltas.items():
            setattr(s.ledger, name, getattr(s.ledger, name) + d)
            setattr(self.ledger, name, getattr(self.ledger, name) + d)

    def _sync(self, s: PlantSession, before: tuple[int, int]) -> None:
        """Carry what the node counted in the session's ledger to the process's."""
        self.ledger.reports_stale += s.ledger.reports_stale - before[0]
        self.ledger.ocp_solves += s.ledger.ocp_solves - before[1]

    # ---- sessions --------------------------------------------------------------------------
    def _open_session(self, key: SessionKey, peer: Address, now: float) -> PlantSession | None:
        """A new plant session (replacing its plant id's previous one); None when
        ``max_sessions`` are served."""
        plant, session = key
        old = None
        if plant is not None and (old_key := self._by_plant.get(plant)) is not None:
            old = self._sessions.get(old_key)
        if old is None and not self._take_slot():
            return None
        if old is not None:                   # a restarted plant: its old session goes
            self._close(old, "replaced")
            self._take_slot(force=True)       # (the slot the old one held)
            self._remember(self._retired, old.key)
            self.status.restarts += 1
            self.log.write("restart", session=session, plant=plant, replaced=old.session,
                           peer=list(peer))
        s = PlantSession(plant, session, peer, now, now)
        self._sessions[key] = s
        if plant is not None:
            self._by_plant[plant] = key
        self.status.sessions_total += 1
        self.status.sessions = len(self._sessions)
        strategy = self._spare.pop(0) if self._spare else None
        self.log.write("session-start", session=session, plant=plant, peer=list(peer),
                       strategy="ready" if strategy is not None else "building")
        if strategy is not None:
            s.node = ControllerNode(strategy, s.ledger)
        else:
            s.waiting_since = now
            self._waiting[key] = None
        self._request_builds()
        return s

    def _take_slot(self, force: bool = False) -> bool:
        """Count a new session against ``max_sessions`` (over all workers with a share);
        False when as many are served (``force``: count it anyway)."""
        if self.share is None:
            return force or len(self._sessions) < self.max_sessions
        live = self.share.live
        with live.get_lock():
            if not force and live.value >= self.max_sessions:
                return False
            live.value += 1
        return True

    def _close(self, s: PlantSession, reason: str) -> None:
        """Forget a session (its books go to the log: ``session-close``)."""
        if self._sessions.pop(s.key, None) is None:
            return
        if self.share is not None:
            with self.share.live.get_lock():
                self.share.live.value -= 1
        self._waiting.pop(s.key, None)
        if s.plant is not None and self._by_plant.get(s.plant) == s.key:
            del self._by_plant[s.plant]
        if s.pending is not None:             # held for a strategy it never got
            item, s.pending = s.pending, None
            self._stale(s, item)
        now = time.monotonic()
        self.log.write("session-close", session=s.session, plant=s.plant, reason=reason,
                       peer=list(s.peer), ledger=s.ledger.as_dict(), decisions=s.decisions,
                       failures=s.failures, seconds=now - s.started, idle=now - s.last)
        self.status.sessions = len(self._sessions)
        self.status.building = len(self._waiting)

    def _expire(self, now: float) -> None:
        """Close the sessions idle for ``session_timeout`` (least recently active first)."""
        if self.session_timeout is None:
            return
        while self._sessions:
            s = next(iter(self._sessions.values()))
            if now - s.last < self.session_timeout:
                break
            self._close(s, "idle")
            self._update()

    def _remember(self, memory: OrderedDict[SessionKey, None], key: SessionKey) -> None:
        memory[key] = None
        while len(memory) > self._memory:
            memory.popitem(last=False)

    def _end_session(self, s: PlantSession, peer: Address, msg: StateReport | None,
                     error: str, size: int = 0) -> None:
        """The strategy raised what the node does not handle (or could not be built): record
        it, send nothing, and drop the session's further reports (a new plant session starts
        afresh)."""
        t = msg.t if msg is not None else None
        seq = msg.seq if msg is not None else None
        if msg is not None:
            self.log.write("report", t=msg.t, seq=msg.seq, session=s.session, plant=s.plant,
                           reason=msg.reason, stale=False, bytes=size, error=error)
        self.log.write("session-end", t=t, seq=seq, session=s.session, plant=s.plant,
                       peer=list(peer), error=error)
        s.failures += 1
        self.status.failures += 1
        self._ended_count += 1
        self._remember(self._ended, s.key)
        self._close(s, "ended")
        when = f"on the report of t = {msg.t:.6g} " if msg is not None else ""
        self._notice(f"the strategy failed {when}from {peer_text(peer)} ({error}): that plant "
                     "session is ended, nothing more is sent to it")
        self._update()

    # ---- building strategies ---------------------------------------------------------------
    def _request_builds(self) -> None:
        """One build per waiting session and missing spare, run one at a time in the worker
        thread."""
        self.status.building = len(self._waiting)
        if self._closing:
            return
        try:
            loop = asyncio.get_running_loop()
        except RuntimeError:                  # not serving (a handler called directly)
            return
        while self._builds < len(self._waiting) + max(0, self.spares - len(self._spare)):
            if self._executor is None:
                self._executor = concurrent.futures.ThreadPoolExecutor(
                    max_workers=1, thread_name_prefix="apmpc-build")
            self._builds += 1
            fut = loop.run_in_executor(self._executor, self._timed_build)
            fut.add_done_callback(self._built)

    def _timed_build(self) -> tuple[Strategy, float]:
        t0 = time.perf_counter()
        strategy = self._build()
        return strategy, time.perf_counter() - t0

    def _built(self, fut: asyncio.Future[tuple[Strategy, float]]) -> None:
        self._builds -= 1
        if fut.cancelled() or self._closing:
            return
        exc = fut.exception()
        if exc is not None:
            error = getattr(exc, "one_line", lambda: f"{type(exc).__name__}: {exc}")()
            if self._waiting:
                s = self._sessions[next(iter(self._waiting))]
                self._end_session(s, s.peer, None, f"its strategy could not be built: {error}")
            else:                             # a spare: no more of them
                self.spares = 0
                self.log.write("build-error", error=error)
                self._notice(f"building a strategy for the next plant session failed "
                             f"({error}): new sessions wait for a build of their own")
            self._request_builds()
            return
        strategy, seconds = fut.result()
        if self._waiting:
            key = next(iter(self._waiting))
            del self._waiting[key]
            self._attach(self._sessions[key], strategy, seconds)
        elif len(self._spare) < max(self.spares, 1):
            self._spare.append(strategy)      # for the next new session
            self.log.write("spare-ready", build_seconds=seconds, spares=len(self._spare))
        self._request_builds()
        self._update()

    def _attach(self, s: PlantSession, strategy: Strategy, seconds: float) -> None:
        """A waiting session gets its strategy: its held report is answered now."""
        s.node = ControllerNode(strategy, s.ledger)
        waited = time.monotonic() - (s.waiting_since or s.started)
        self.log.write("session-ready", session=s.session, plant=s.plant,
                       build_seconds=seconds, waited=waited)
        self.status.building = len(self._waiting)
        if s.pending is not None:
            item, s.pending = s.pending, None
            self._serve(s, *item)

    # ---- drops and notices -----------------------------------------------------------------
    def _notice(self, text: str) -> None:
        if self.notice_cb is not None:
            self.notice_cb(text)

    def _notice_limit(self, peer: Address) -> None:
        if not self._limit_noticed:
            self._limit_noticed = True
            self.log.write("session-limit", peer=list(peer), max_sessions=self.max_sessions)
            self._notice(f"{self.max_sessions} plant sessions are served (--max-sessions): a "
                         f"new session from {peer_text(peer)} is refused, and so are further new "
                         "ones while none expires (dropped as session-limit)")

    def stop(self, reason: str = "interrupted") -> None:
        """Stop serving now (a signal): the log is closed with its ``end`` event."""
        self.stopped = reason
        if self._task is not None and not self._task.done():
            self._task.cancel()

    def _on_drop(self, reason: str, peer: Address, size: int,
                 envelope: Envelope | None = None) -> None:
        self.status.dropped += 1
        self.status.dropped_by[reason] = self.status.dropped_by.get(reason, 0) + 1
        if envelope is None:
            self._drops.drop(reason, peer, size)
        else:
            self._drops.drop(reason, peer, size, session=envelope.session,
                             plant=envelope.plant_id)
        rejected = self.endpoint.last_rejected if self.endpoint is not None else None
        if reason in self._bursts and (reason != "unauthenticated" or likely_key_mismatch(
                rejected, peer, {k: s.peer for k, s in self._sessions.items()})):
            self._count_burst(reason, peer)       # (a garbled datagram is no key mismatch)
        self._update()

    def _count_burst(self, reason: str, peer: Address) -> None:
        """Report once per address a burst of datagrams that fail the tag (most likely a
        plant with another key) or name a plant id without a key here (the addresses
        remembered are bounded)."""
        seen_by = self._bursts[reason]
        seen = seen_by.pop(peer, 0)
        seen_by[peer] = seen + 1 if seen >= 0 else seen
        while len(seen_by) > 256:
            seen_by.popitem(last=False)
        if seen + 1 != KEY_MISMATCH_BURST:
            return
        seen_by[peer] = -1                                  # reported: never again
        if reason == "unauthenticated":
            if self.keys.plants and self.keys.shared is None:
                advice = "does the plant there use the key file of its plant id?"
            elif self.keys.plants:
                advice = ("does the plant there use the same key file, or the key file of "
                          "its plant id?")
            else:
                advice = "does the plant there use the same key file?"
            self.log.write("key-mismatch", peer=list(peer), count=KEY_MISMATCH_BURST)
            self._notice(f"{KEY_MISMATCH_BURST} unauthenticated datagrams from {peer_text(peer)}: "
                         f"likely a key mismatch ({advice})")
            return
        rejected = self.endpoint.last_rejected if self.endpoint is not None else None
        plant = rejected.plant_id if rejected is not None else None
        self.log.write("unknown-plant", peer=list(peer), count=KEY_MISMATCH_BURST,
                       plant=plant)
        if plant is None:
            what = ("carry no plant id, and this controller has no shared key (--key-file): "
                    "does the plant there need its --plant-id?")
        else:
            what = (f"name plant id {plant}, which has no key here (is {plant}.key in the "
                    "--key-dir?)")
        self._notice(f"{KEY_MISMATCH_BURST} datagrams from {peer_text(peer)} {what}")

    def _update(self) -> None:
        if self.status_cb is not None:
            self.status_cb(self.status)

    # ---- running ---------------------------------------------------------------------------
    async def bind(self) -> Address:
        """Bind the socket and write the ``start`` event; raises OSError if it cannot be
        bound (also kept in :attr:`error`, and :attr:`ready` is set either way, so that
        nobody waits for a socket that will never exist)."""
        try:
            self.endpoint = await open_endpoint(
                self.keys, None if self._sock is not None else self.listen,
                on_message=self._on_report, on_drop=self._on_drop, max_size=self.max_size,
                replay_sessions=4 * self._memory, sock=self._sock)
        except OSError as exc:
            self.error = exc
            self.ready.set()
            raise
        sc = self.scenario
        self.log.write("start", scenario=sc.name, source=sc.source,
                       strategy=sc.strategy.name, listen=list(self.address),
                       session=self.endpoint.sealer.session,
                       shared_key=self.keys.shared is not None, plants=len(self.keys.plants),
                       session_timeout=self.session_timeout, max_sessions=self.max_sessions,
                       **({} if self.share is None else {
                           "worker": self.worker, "workers": self.share.workers,
                           **({"worker_logs": self.share.logs} if self.worker == 0 else {})}))
        self.log.flush()                      # (at once: who tails the log sees it serve)
        self._last_activity = time.monotonic()
        if self.share is not None:
            self.share.activity[self.worker] = self._last_activity
        self.ready.set()
        return self.address

    async def serve(self) -> Ledger:
        """Serve until cancelled or idle for ``idle_timeout`` (binding first unless
        :meth:`bind` was awaited); returns the ledger of all sessions together."""
        if self.endpoint is None:
            await self.bind()
        assert self.endpoint is not None
        self._task = asyncio.current_task()
        self._last_activity = time.monotonic()
        tick = 0.5 if self.session_timeout is None else min(0.5, self.session_timeout / 4)
        if self.log.batch > 1:                # the log's lines kept: written on the tick too
            tick = min(tick, max(self.log.interval, 0.01))
        try:
            while True:
                now = time.monotonic()
                self._expire(now)
                self.log.flush_due()
                if self.idle_timeout is None:
                    await asyncio.sleep(tick)
                    continue
                last = (self._last_activity if self.share is None
                        else max(self.share.activity))
                idle = now - last
                if idle >= self.idle_timeout:
                    break
                await asyncio.sleep(min(self.idle_timeout - idle, tick))
        finally:
            self._closing = True
            for s in list(self._sessions.values()):
                self._close(s, "stopped")
            if self._executor is not None:
                self._executor.shutdown(wait=False, cancel_futures=True)
            self._drops.flush()
            self.log.write("end", ledger=self.ledger.as_dict(), dropped=self.endpoint.dropped,
                           decisions=self.status.decisions, failures=self.status.failures,
                           ended_sessions=self._ended_count,
                           sessions=self.status.sessions_total,
                           **({"stopped": self.stopped} if self.stopped else {}))
            self.endpoint.close()
        return self.ledger


@dataclass(frozen=True, eq=False)
class WorkerShare:
    """What the worker processes of one controller share, made before the fork: ``live``,
    the plant sessions all of them serve (a ``multiprocessing.Value("i")`` with its lock,
    against ``max_sessions``), and ``activity``, the ``time.monotonic()`` of each worker's
    last report (a ``multiprocessing.Array("d")``, written by its worker alone: the common
    ``idle_timeout``); ``logs``: the file names of the logs of workers 1 ... N - 1."""

    workers: int
    logs: list[str]
    live: Any
    activity: Any


def worker_log(path: Path, worker: int) -> Path:
    """The log of worker ``worker``: the --log file for worker 0, ``STEM.wI.SUFFIX`` beside it
    for the others (``controller.jsonl``, ``controller.w1.jsonl``, ...)."""
    return path if worker == 0 else path.with_name(f"{path.stem}.w{worker}{path.suffix}")


class WorkerDied(RuntimeError):
    """A worker process of :class:`ControllerWorkers` exited while it was not told to (its
    message: one line naming it and how)."""


_STOP_TEXT = {"SIGINT": "interrupted (SIGINT)", "SIGTERM": "terminated (SIGTERM)"}


class ControllerWorkers:
    """``apmpc controller --workers N``: N worker processes, each a :class:`ControllerProcess`
    of the scenario, behind one UDP port.

    Sockets.  :meth:`bind` binds N UDP sockets to the port with SO_REUSEPORT
    (:func:`apmpc.net.transport.reuseport_sockets`) before the fork; worker i serves the i-th.
    Linux delivers a datagram to the socket that its hash of (source address, source port,
    destination address, destination port) picks: a plant -- one source address and port --
    stays on one worker as long as every worker's socket is open (checked on the running
    kernel by tests/test_controller_workers.py), so its session, its strategy's state and its
    replay window live in that worker alone, as in one process.  Without SO_REUSEPORT
    (:func:`apmpc.net.transport.reuseport_problem`: not Linux) there are no workers.

    Problem data.  The scenario, and the strategy it built, are loaded in this process before
    the fork (start method "fork"): every worker starts from them (their pages shared
    copy-on-write) and serves its first session with that strategy; a worker builds the
    strategies of its further sessions itself, in its thread (their build times are logged:
    ``spare-ready``, ``session-ready``).

    Sessions.  ``max_sessions`` counts the plant sessions of all the workers together (a
    counter in shared memory, :class:`WorkerShare`); ``idle_timeout`` runs from the last
    report any worker received; ``session_timeout``, the spares, the ended and replaced
    sessions and the notices (prefixed "worker I:") are a worker's own.  A restarted plant
    whose new socket hashes to another worker opens its new session there at once, and its
    old session (on the first worker, which never sees the new one) is not replaced but
    expires after ``session_timeout``, holding its slot of ``max_sessions`` until then.

    Logs.  Each worker writes its own log (:func:`worker_log`), in batches (:class:`EventLog`
    with :data:`apmpc.net.log.LOG_BATCH` lines, :data:`apmpc.net.log.LOG_INTERVAL` s, and at
    its end or a signal): a worker killed outright loses at most its last ``LOG_BATCH``
    lines, of at most its last 2 x ``LOG_INTERVAL`` seconds.  Worker 0's start event names
    the others' files: ``apmpc summarize --controller-log`` of worker 0's file reads them all
    (:func:`apmpc.net.log.controller_logs`).

    Stopping.  SIGINT or SIGTERM to this process (or to its process group: Ctrl-C) is passed
    to every worker, which writes its end event; :meth:`run` returns the signal's name.  A
    worker that exits otherwise (killed, an error) is reported by :class:`WorkerDied`, after
    the others are stopped with SIGTERM.

    Parameters
    ----------
    scenario, listen, key, idle_timeout, session_timeout, max_sessions, max_size, notice,
    spares
        As :class:`ControllerProcess` (the status line is not kept: N processes).
    workers : int
        Worker processes, at least 1.
    log : path, optional
        Worker 0's log (the others' beside it, :func:`worker_log`); None: no logs.

    Raises
    ------
    InputError
        An argument of the wrong type or out of its range.
    """

    def __init__(self, scenario: Scenario, listen: Address, key: bytes | KeyRing, *,
                 workers: int, log: str | os.PathLike[str] | None = None,
                 idle_timeout: float | None = None,
                 session_timeout: float | None = SESSION_TIMEOUT,
                 max_sessions: int = MAX_SESSIONS, max_size: int = MAX_DATAGRAM,
                 notice: Callable[[str], None] | None = None, spares: int = 1):
        self.scenario = instance(scenario, "scenario", Scenario,
                                 "a Scenario (apmpc.scenario.load_scenario)")
        self.listen = address(listen, "listen")
        self.key = key if isinstance(key, KeyRing) else key_bytes(key, "key")
        self.workers = positive_int(workers, "workers")
        self.log = None if log is None else Path(file_path(log, "log"))
        self.options: dict[str, Any] = {
            "idle_timeout": (None if idle_timeout is None
                             else positive_scalar(idle_timeout, "idle_timeout")),
            "session_timeout": (None if session_timeout is None
                                else positive_scalar(session_timeout, "session_timeout")),
            "max_sessions": positive_int(max_sessions, "max_sessions"),
            "max_size": positive_int(max_size, "max_size"),
            "spares": positive_int(spares, "spares", minimum=0)}
        self.notice = callback(notice, "notice")
        ctx = multiprocessing.get_context("fork") if reuseport_problem() is None else None
        self._ctx = ctx
        self.share = WorkerShare(
            self.workers, [worker_log(self.log, i).name for i in range(1, self.workers)]
            if self.log is not None else [],
            ctx.Value("i", 0) if ctx is not None else None,
            ctx.Array("d", self.workers, lock=False) if ctx is not None else None)
        self._socks: list[socket.socket] = []
        self.address: Address | None = None

    def bind(self) -> Address:
        """Bind the workers' sockets (raises OSError as a single bind would, or when
        SO_REUSEPORT is missing); the address bound."""
        self._socks = reuseport_sockets(self.listen, self.workers)
        host, port = self._socks[0].getsockname()[:2]
        self.address = (str(host), int(port))
        return self.address

    def run(self) -> str | None:
        """Fork the workers and wait for them: the name of the signal that stopped them
        ("SIGINT", "SIGTERM"), or None (they stopped after ``idle_timeout``).

        Raises
        ------
        WorkerDied
            A worker exited while it was not told to (the others are stopped first).
        """
        if not self._socks:
            self.bind()
        assert self._ctx is not None
        stops = {signal.SIGINT, signal.SIGTERM}
        # the workers start with the signals blocked, until their handlers are in place
        mask = signal.pthread_sigmask(signal.SIG_BLOCK, stops)
        procs: list[Any] = []
        seen: list[str] = []
        try:
            for i in range(self.workers):
                proc = self._ctx.Process(target=self._worker, args=(i, mask),
                                         name=f"apmpc-controller-w{i}")
                proc.start()
                procs.append(proc)
        except BaseException:
            for proc in procs:
                proc.kill()
            signal.pthread_sigmask(signal.SIG_SETMASK, mask)
            raise
        finally:
            for sock in self._socks:            # the workers hold them
                sock.close()
        previous = {sig: signal.signal(sig, lambda num, _frame:
                                       seen.append(signal.Signals(num).name))
                    for sig in stops}
        signal.pthread_sigmask(signal.SIG_SETMASK, mask)
        try:
            return self._watch(procs, seen)
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)

    def _watch(self, procs: list[Any], seen: list[str]) -> str | None:
        from multiprocessing.connection import wait
        died: str | None = None
        deadline: float | None = None           # set once the workers are told to stop
        while alive := [p for p in procs if p.exitcode is None]:
            if deadline is None and (seen or any(p.exitcode not in (None, 0) for p in procs)):
                if not seen:
                    p = next(p for p in procs if p.exitcode not in (None, 0))
                    how = (f"killed by {signal.Signals(-p.exitcode).name}" if p.exitcode < 0
                           else f"exited with status {p.exitcode}")
                    died = (f"worker {procs.index(p)} (pid {p.pid}) of the controller died "
                            f"({how}): the other workers are stopped")
                sig = signal.SIGINT if seen and seen[0] == "SIGINT" else signal.SIGTERM
                for q in alive:
                    os.kill(q.pid, sig)
                deadline = time.monotonic() + 30.0
            elif deadline is not None and time.monotonic() > deadline:
                for q in alive:                 # (its log keeps what it flushed)
                    q.kill()
            wait([p.sentinel for p in alive], timeout=0.2)
        for p in procs:
            p.join()
        if died is not None:
            raise WorkerDied(died)
        return seen[0] if seen else None

    def _worker(self, i: int, mask: set[signal.Signals]) -> None:
        """Worker ``i``, in its process: serve the i-th socket until idle or a signal."""
        for j, sock in enumerate(self._socks):
            if j != i:
                sock.close()
        log = EventLog(None if self.log is None else worker_log(self.log, i),
                       batch=LOG_BATCH, interval=LOG_INTERVAL)
        notice = self.notice
        proc = ControllerProcess(
            self.scenario, self.address or self.listen, self.key, log=log,
            notice=None if notice is None else (lambda text: notice(f"worker {i}: {text}")),
            sock=self._socks[i], share=self.share, worker=i, **self.options)

        async def main() -> None:
            loop = asyncio.get_running_loop()
            for name, text in _STOP_TEXT.items():
                loop.add_signal_handler(getattr(signal, name), proc.stop, text)
            signal.pthread_sigmask(signal.SIG_SETMASK, mask)
            await proc.serve()

        try:
            asyncio.run(main())
        except asyncio.CancelledError:
            if proc.stopped is None:
                raise
        finally:
            log.close()
