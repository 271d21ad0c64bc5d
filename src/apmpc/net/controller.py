"""The controller process: the controller node of the loop behind an authenticated UDP socket,
serving many plant sessions at once.

Every accepted report is answered, to the address it came from and under the key it was sealed
with, by its plant session's own strategy through the simulator's
:class:`apmpc.loop.controller_node.ControllerNode` (stale reports dropped, solver failures
answered with the strategy's failure packet).

Sessions.  A plant session is the pair (plant id, session) of the envelope (the plant id is
None for version-1 datagrams, under the shared key).  The first report of a new session opens
it with a strategy instance and a ledger of its own: the scenario's strategy for the first
session the process serves, and for every later one a fresh instance built from the scenario
(:func:`fresh_strategy`) in a worker thread, one build at a time, so that a build (up to
seconds for Algorithm 3.1) never stalls the other sessions.  ``spares`` fresh instances (default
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
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import copy
import statistics
import time
from collections import OrderedDict, deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from .._validation import instance, positive_int, positive_scalar
from ..loop.controller_node import ControllerNode
from ..loop.ledger import Ledger
from ..loop.protocol import ControlPacket, StateReport, report_problem
from ..loop.strategy import Strategy
from ..scenario.loading import (
    EXAMPLE_PREFIX,
    EXAMPLES_DIR,
    THESIS_PREFIX,
    Scenario,
    scenario_from_dict,
)
from .log import DropLog, EventLog
from .secure import (
    MAX_DATAGRAM,
    UNKNOWN_PLANT,
    Envelope,
    KeyRing,
    key_bytes,
    likely_key_mismatch,
)
from .transport import Address, Endpoint, address, callback, open_endpoint

SESSION_TIMEOUT = 60.0
"""Default wall-clock seconds without a report after which a plant session expires."""
MAX_SESSIONS = 100
"""Default largest number of plant sessions served at once."""
KEY_MISMATCH_BURST = 3
"""Unauthenticated datagrams from one address that are reported as a likely key mismatch."""

SessionKey = tuple[int | None, int]
"""(plant id or None, session) of a plant session."""


@dataclass
class ControllerStatus:
    """What the live status line shows (``ledger``: all sessions together)."""

    ledger: Ledger = field(default_factory=Ledger)
    decisions: int = 0
    failures: int = 0
    dropped: int = 0
    restarts: int = 0
    decision_times: deque[float] = field(default_factory=lambda: deque(maxlen=200))
    peer: Address | None = None
    dropped_by: dict[str, int] = field(default_factory=dict)
    sessions: int = 0
    """Plant sessions served now."""
    sessions_total: int = 0
    """Plant sessions opened since the start."""
    building: int = 0
    """Sessions waiting for their strategy."""

    def line(self) -> str:
        med = (f"{statistics.median(self.decision_times) * 1e3:.3g} ms"
               if self.decision_times else "-")
        why = ", ".join(f"{k} {v}" for k, v in self.dropped_by.items() if v)
        live = f"live {self.sessions}" + (f", building {self.building}" if self.building
                                          else "")
        return (f"controller reports {self.ledger.reports_received} "
                f"(stale {self.ledger.reports_stale})  decisions {self.decisions} "
                f"(failures {self.failures})  median decision {med}  "
                f"packets {self.ledger.packets_sent}  dropped {self.dropped}"
                f"{f' ({why})' if why else ''}  "
                f"plant sessions {self.sessions_total} ({live})")


def fresh_strategy(scenario: Scenario) -> Strategy:
    """A new instance of the scenario's strategy, built from its table as
    :func:`apmpc.scenario.loading.load_scenario` built the scenario's (the file is not read
    again: an edit since does not change what a long-running controller serves).

    Raises
    ------
    InputError
        ``scenario`` is not a Scenario, or as loading the scenario would (for example a
        dynamics file that is gone).
    """
    source = instance(scenario, "scenario", Scenario,
                      "a Scenario (apmpc.scenario.load_scenario)").source
    base: Path | None
    if source.startswith(THESIS_PREFIX):
        base = None
    elif source.startswith(EXAMPLE_PREFIX):
        base = EXAMPLES_DIR
    else:
        base = Path(source).parent
    return scenario_from_dict(copy.deepcopy(scenario.data), source=source, base=base).strategy


@dataclass(eq=False)
class _Session:
    """One plant session: its strategy's node (None while the strategy is built), its ledger
    and counters, the report held while it waits."""

    plant: int | None
    session: int
    peer: Address
    started: float                      # monotonic
    last: float                         # monotonic, last datagram
    ledger: Ledger = field(default_factory=Ledger)
    node: ControllerNode | None = None
    pending: tuple[StateReport, Address, int, Envelope] | None = None
    decisions: int = 0
    failures: int = 0
    waiting_since: float | None = None

    @property
    def key(self) -> SessionKey:
        return self.plant, self.session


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
                 build: Callable[[], Strategy] | None = None, spares: int = 1):
        self.scenario = instance(scenario, "scenario", Scenario,
                                 "a Scenario (apmpc.scenario.load_scenario)")
        self.listen = address(listen, "listen")
        self.key = key if isinstance(key, KeyRing) else key_bytes(key, "key")
        self.keys = key if isinstance(key, KeyRing) else KeyRing(shared=self.key)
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
        self._sessions: OrderedDict[SessionKey, _Session] = OrderedDict()   # by activity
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
        s.peer = self.status.peer = peer
        if s.node is None:                    # its strategy is being built
            self._hold(s, (msg, peer, size, envelope))
            self._update()
            return
        self._serve(s, msg, peer, size, envelope)

    def _serve(self, s: _Session, msg: StateReport, peer: Address, size: int,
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

    def _hold(self, s: _Session, item: tuple[StateReport, Address, int, Envelope]) -> None:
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

    def _stale(self, s: _Session, item: tuple[StateReport, Address, int, Envelope]) -> None:
        msg, _peer, size, _env = item
        self._count(s, reports_received=1, bytes_up=size, reports_stale=1)
        self.log.write("report", t=msg.t, seq=msg.seq, session=s.session, plant=s.plant,
                       reason=msg.reason, stale=True, bytes=size, waiting=True)

    def _count(self, s: _Session, **deltas: int) -> None:
        """Add to the session's ledger and to the process's."""
        for name, d in deltas.items():
            setattr(s.ledger, name, getattr(s.ledger, name) + d)
            setattr(self.ledger, name, getattr(self.ledger, name) + d)

    def _sync(self, s: _Session, before: tuple[int, int]) -> None:
        """Carry what the node counted in the session's ledger to the process's."""
        self.ledger.reports_stale += s.ledger.reports_stale - before[0]
        self.ledger.ocp_solves += s.ledger.ocp_solves - before[1]

    # ---- sessions --------------------------------------------------------------------------
    def _open_session(self, key: SessionKey, peer: Address, now: float) -> _Session | None:
        """A new plant session (replacing its plant id's previous one); None when
        ``max_sessions`` are served."""
        plant, session = key
        old = None
        if plant is not None and (old_key := self._by_plant.get(plant)) is not None:
            old = self._sessions.get(old_key)
        if old is None and len(self._sessions) >= self.max_sessions:
            return None
        if old is not None:                   # a restarted plant: its old session goes
            self._close(old, "replaced")
            self._remember(self._retired, old.key)
            self.status.restarts += 1
            self.log.write("restart", session=session, plant=plant, replaced=old.session,
                           peer=list(peer))
        s = _Session(plant, session, peer, now, now)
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

    def _close(self, s: _Session, reason: str) -> None:
        """Forget a session (its books go to the log: ``session-close``)."""
        if self._sessions.pop(s.key, None) is None:
            return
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

    def _end_session(self, s: _Session, peer: Address, msg: StateReport | None,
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
        self._notice(f"the strategy failed {when}from {_fmt(peer)} ({error}): that plant "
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

    def _attach(self, s: _Session, strategy: Strategy, seconds: float) -> None:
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
                         f"new session from {_fmt(peer)} is refused, and so are further new "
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
            self._notice(f"{KEY_MISMATCH_BURST} unauthenticated datagrams from {_fmt(peer)}: "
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
        self._notice(f"{KEY_MISMATCH_BURST} datagrams from {_fmt(peer)} {what}")

    def _update(self) -> None:
        if self.status_cb is not None:
            self.status_cb(self.status)

    # ---- running ---------------------------------------------------------------------------
    async def bind(self) -> Address:
        """Bind the socket and write the ``start`` event; raises OSError if it cannot be
        bound (also kept in :attr:`error`, and :attr:`ready` is set either way, so that
        nobody waits for a socket that will never exist)."""
        try:
            self.endpoint = await open_endpoint(self.keys, self.listen,
                                                on_message=self._on_report,
                                                on_drop=self._on_drop, max_size=self.max_size,
                                                replay_sessions=4 * self._memory)
        except OSError as exc:
            self.error = exc
            self.ready.set()
            raise
        sc = self.scenario
        self.log.write("start", scenario=sc.name, source=sc.source,
                       strategy=sc.strategy.name, listen=list(self.address),
                       session=self.endpoint.sealer.session,
                       shared_key=self.keys.shared is not None, plants=len(self.keys.plants),
                       session_timeout=self.session_timeout, max_sessions=self.max_sessions)
        self._last_activity = time.monotonic()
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
        try:
            while True:
                now = time.monotonic()
                self._expire(now)
                if self.idle_timeout is None:
                    await asyncio.sleep(tick)
                    continue
                idle = now - self._last_activity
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


def _fmt(peer: Address) -> str:
    host, port = peer
    return f"[{host}]:{port}" if ":" in host else f"{host}:{port}"
