"""A load generator: many emulated plants in one process against one controller process, each
with its own socket, session, plant id and key, sending real authenticated datagrams
(``apmpc loadgen``, ``benchmarks/controller_capacity.py``).

Each emulated plant sends its reports at its own phase, whatever the answers, at one of two
cadences: ``"base"`` (the default), a report every ``interval`` seconds of wall time (default
the strategy's base interval: the most a plant of this strategy reports when nothing is lost,
a worst case for an aperiodic scheme); ``"scheme"``, the intervals of the replayed run itself
(t_{k+1} - t_k of its decisions, in wall seconds: what plants running the scheme send when
nothing is lost, e.g. every i_k delta for Algorithm 3.1).  The reports replay the states of
the scenario's simulated closed loop at its decisions (``Scenario.run``), in order and
cyclically from a per-plant starting point, with ``seq`` increasing and ``t`` shifted by a
constant per cycle, so that a stateful strategy (Algorithm 3.1) sees report times and states
of a run of its own.  The answer latency of a report is the wall time from just before its
datagram is sent to when the answering packet (``reply_to``) has been opened and decoded.
"""

from __future__ import annotations

import asyncio
import itertools
import random
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from .._validation import Array
from ..errors import InputError
from ..loop.protocol import ControlPacket, StateReport
from ..scenario.loading import Scenario
from .secure import Envelope
from .transport import Address, Endpoint, open_endpoint

ANSWER_TIMEOUT = 2.0
"""A report unanswered for this many seconds counts as unanswered."""
CADENCES = ("base", "scheme")
"""When an emulated plant reports (module docstring)."""


def check_cadence(cadence: object, interval: float | None, replay: Replay | None = None, *,
                  keys: tuple[str, str] = ("cadence", "interval"),
                  source: str | None = "argument") -> str:
    """``cadence`` if it is one of :data:`CADENCES`, ``interval`` (which sets the base cadence)
    is not given with the scheme's, and the scheme's ``replay`` (when given) has intervals;
    else :class:`InputError` naming ``keys[0]`` or ``keys[1]`` (the option names of ``apmpc
    loadgen``, ``source=None``)."""
    if cadence not in CADENCES:
        raise InputError(f"expected one of {', '.join(CADENCES)}, got {cadence!r}",
                         key=keys[0], source=source)
    if cadence == "scheme" and interval is not None:
        raise InputError("sets the base cadence; the scheme's cadence takes the intervals "
                         "of the replayed run", key=keys[1], source=source)
    if cadence == "scheme" and replay is not None and not replay.period > 0:
        raise InputError("the replayed run's decisions all fall at one time: it has no "
                         "intervals to report at", key=keys[0], source=source)
    return str(cadence)


@dataclass
class Replay:
    """Report times and states of a closed loop, replayed cyclically (``t`` shifted by
    ``period`` per cycle)."""

    t: Array
    x: Array

    @property
    def period(self) -> float:
        return float(self.t[-1] - self.t[0]) + float(np.min(np.diff(self.t))
                                                     if self.t.size > 1 else 1.0)

    @property
    def mean_gap(self) -> float:
        """The mean interval between two reports (one cycle: ``period`` over its reports)."""
        return self.period / self.t.size

    def time(self, k: int) -> float:
        """t of the k-th decision replayed, counted from the first (cycle after cycle)."""
        i, cycle = k % self.t.size, k // self.t.size
        return float(self.t[i] - self.t[0]) + cycle * self.period

    def gap(self, seq: int, start: int) -> float:
        """t of the (``seq`` + 1)-th report less t of the ``seq``-th, of a plant starting at
        decision ``start``."""
        return self.time(start + seq + 1) - self.time(start + seq)

    def report(self, seq: int, start: int) -> StateReport:
        """The ``seq``-th report of a plant starting at decision ``start``."""
        k = start + seq
        return StateReport(seq, self.time(k), self.x[k % self.t.size],
                           "initial" if seq == 0 else "scheduled")


def replay_of(scenario: Scenario) -> Replay:
    """The report times and states of the scenario's simulated closed loop (its decisions)."""
    res = scenario.run()
    t = np.array([d["t"] for d in res.decisions], float)
    x = np.array([d["x"] for d in res.decisions], float).reshape(t.size, -1)
    return Replay(t, x)


@dataclass(eq=False)
class EmulatedPlant:
    """One emulated plant: its endpoint, the reports it sent and their answers."""

    index: int
    plant_id: int | None
    start: int
    phase: float
    endpoint: Endpoint | None = None
    seq: int = 0
    outstanding: dict[int, float] = field(default_factory=dict)    # seq -> send time
    answers: int = 0
    samples: list[tuple[float, float]] = field(default_factory=list)   # (sent, latency)
    unanswered: list[float] = field(default_factory=list)              # send times
    dropped: int = 0
    record: bool = False                # keep samples (only while measuring: bounded)

    def on_message(self, msg: StateReport | ControlPacket, peer: Address, size: int,
                   envelope: Envelope) -> None:
        now = time.monotonic()
        if not isinstance(msg, ControlPacket):
            return
        sent = self.outstanding.pop(msg.reply_to, None)
        if sent is None:
            return                      # a late answer to one counted as unanswered
        self.answers += 1
        if self.record:
            self.samples.append((sent, now - sent))

    def on_drop(self, reason: str, peer: Address, size: int, *_: object) -> None:
        self.dropped += 1

    def expire(self, now: float, timeout: float) -> None:
        for seq, sent in list(self.outstanding.items()):
            if now - sent > timeout:
                del self.outstanding[seq]
                if self.record:
                    self.unanswered.append(sent)


@dataclass
class Window:
    """What a measurement window saw: the latencies of the reports sent in it, the ones not
    answered, and how late the sends were against their schedule."""

    seconds: float
    plants: int
    latencies: list[float]
    unanswered: int
    send_lag: list[float]
    dropped: int
    """Datagrams the plants dropped (bad answers; counted in the last window of a
    measurement)."""

    def as_dict(self) -> dict[str, object]:
        lat = np.asarray(self.latencies, float)
        lag = np.asarray(self.send_lag, float)

        def q(a: np.ndarray, p: float) -> float | None:
            return float(np.percentile(a, p)) if a.size else None

        return {"seconds": self.seconds, "plants": self.plants, "answered": int(lat.size),
                "unanswered": self.unanswered, "dropped": self.dropped,
                "median": q(lat, 50), "p90": q(lat, 90), "p99": q(lat, 99),
                "max": float(lat.max()) if lat.size else None,
                "send_lag_p99": q(lag, 99)}


class LoadGenerator:
    """Emulated plants against a controller at ``controller``.

    Parameters
    ----------
    scenario : Scenario
        The controller's scenario (state size, base interval, the replayed closed loop).
    controller : (host, port)
    keys : sequence of (plant id or None, key)
        One per emulated plant, in the order they are added (None: version 1, the shared
        key).
    interval : float, optional
        Wall seconds between two reports of a plant at the ``"base"`` cadence (default the
        strategy's base interval).
    cadence : {"base", "scheme"}, optional
        Every ``interval``, or the replayed run's own intervals (module docstring).
    replay : Replay, optional
        Default :func:`replay_of` the scenario.
    seed : int
        Of the plants' starting points and phases.
    """

    def __init__(self, scenario: Scenario, controller: Address,
                 keys: Sequence[tuple[int | None, bytes]], *, interval: float | None = None,
                 cadence: str = "base", replay: Replay | None = None, seed: int = 1):
        check_cadence(cadence, interval)        # before replay_of simulates; then with it
        self.scenario = scenario
        self.controller = controller
        self.keys = list(keys)
        self.interval = float(interval or scenario.strategy.base_interval)
        self.replay = replay or replay_of(scenario)
        self.cadence = check_cadence(cadence, interval, self.replay)
        #: Mean wall seconds between two reports of a plant.
        self.mean_interval = self.interval if cadence == "base" else self.replay.mean_gap
        self.plants: list[EmulatedPlant] = []
        self._tasks: list[asyncio.Task[None]] = []
        self._lag: list[tuple[float, float]] = []            # (deadline, lateness)
        self._record = False
        self._rng = random.Random(seed)

    async def add(self, count: int) -> list[EmulatedPlant]:
        """Start ``count`` more plants (each opens its socket and starts reporting)."""
        if len(self.plants) + count > len(self.keys):
            raise InputError(f"{len(self.plants) + count} plants, but {len(self.keys)} keys",
                             key="count", source="argument")
        new = []
        for _ in range(count):
            i = len(self.plants)
            plant_id, key = self.keys[i]
            p = EmulatedPlant(i, plant_id, self._rng.randrange(self.replay.t.size),
                              self._rng.random() * self.mean_interval)
            p.endpoint = await open_endpoint(key, ("127.0.0.1", 0), on_message=p.on_message,
                                             on_drop=p.on_drop, plant_id=plant_id)
            self.plants.append(p)
            new.append(p)
            self._tasks.append(asyncio.create_task(self._run(p)))
        return new

    async def _run(self, p: EmulatedPlant) -> None:
        ep = p.endpoint
        assert ep is not None
        deadline = time.monotonic() + p.phase
        while True:
            now = time.monotonic()
            # (always awaited: a run with two decisions at one t has a gap of 0, and a send
            # that never yields would hold the event loop)
            await asyncio.sleep(max(deadline - now, 0.0))
            now = time.monotonic()
            if self._record:
                self._lag.append((deadline, now - deadline))
            report = self.replay.report(p.seq, p.start)
            datagram, _ = ep.seal(report)
            p.outstanding[report.seq] = time.monotonic()
            ep.send_sealed(datagram, self.controller)
            gap = self.interval if self.cadence == "base" else self.replay.gap(p.seq, p.start)
            p.seq += 1
            p.expire(now, ANSWER_TIMEOUT)
            deadline += gap
            if deadline < now - max(gap, self.mean_interval):   # far behind: skip, no burst
                deadline = now + gap

    async def warm_up(self, plants: Sequence[EmulatedPlant], timeout: float) -> int:
        """Wait until each of ``plants`` has had an answer (its session's strategy is built);
        returns how many have not after ``timeout`` seconds."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            waiting = sum(1 for p in plants if not p.answers)
            if not waiting:
                return 0
            await asyncio.sleep(0.1)
        return sum(1 for p in plants if not p.answers)

    async def measure(self, seconds: float, windows: int = 1) -> list[Window]:
        """The reports sent within the next ``windows`` consecutive windows of ``seconds``
        each and their answers (waiting up to :data:`ANSWER_TIMEOUT` after the last window
        for the last ones)."""
        self._set_record(True)
        dropped0 = sum(p.dropped for p in self.plants)
        edges = [time.monotonic()]
        for _ in range(windows):
            await asyncio.sleep(seconds)
            edges.append(time.monotonic())
        await asyncio.sleep(ANSWER_TIMEOUT + 0.1)
        now = time.monotonic()
        for p in self.plants:
            p.expire(now, ANSWER_TIMEOUT)
        out = []
        for t0, t1 in itertools.pairwise(edges):
            lat = [d for p in self.plants for sent, d in p.samples if t0 <= sent < t1]
            unanswered = sum(1 for p in self.plants for sent in p.unanswered if t0 <= sent < t1)
            lag = [d for when, d in self._lag if t0 <= when < t1]
            out.append(Window(t1 - t0, len(self.plants), lat, unanswered, lag, 0))
        out[-1].dropped = sum(p.dropped for p in self.plants) - dropped0
        self._set_record(False)
        return out

    def _set_record(self, on: bool) -> None:
        self._record = on
        self._lag = []
        for p in self.plants:
            p.record = on
            p.samples, p.unanswered = [], []

    def close(self) -> None:
        for task in self._tasks:
            task.cancel()
        for p in self.plants:
            if p.endpoint is not None:
                p.endpoint.close()
