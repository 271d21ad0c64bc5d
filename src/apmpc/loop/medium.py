"""A shared medium: many loops' reports and packets on one channel of limited capacity, with
medium access control.

Every message of every loop -- the plant's reports and the controller's packets alike -- is a
datagram of the size its wire encoding has (:func:`apmpc.loop.wire.encode`).  It occupies the
medium for ``bytes / capacity`` seconds of scenario time, and the medium access control (MAC)
decides when it may start:

* :class:`TDMA` -- a frame of one slot per loop (loop i owns the slots starting at
  k F + i s, with the slot s and the frame F = L s for L loops); each loop's messages wait in a
  first-in first-out queue for their loop's next slot, one message per slot.  A message waits
  at most one frame for its slot, so the worst-case delay of a message is F + s
  (:meth:`TDMA.worst_case_delay`) when a loop has at most one message queued, the bound that
  sets the strategies' tau_d (Remarks 3.2 and 4.4).
* :class:`PriorityMAC` -- one queue for the whole medium, served without preemption whenever
  the medium is free, the most urgent message first: the smallest deadline (a packet's start,
  when the plant must apply it; a report's time, when it was measured), ties by arrival.
* :class:`CSMA` -- random access with carrier sense on a slotted medium: a message waits a
  random number of slots (0 .. ``window`` - 1) after it is submitted, or after the medium
  becomes free if it finds it busy; messages that start in the same slot collide and are all
  lost (no retransmission by the MAC: the loop's own retry timeout and fallback handle it).

A transmission that ends is then subject to the medium's :class:`~apmpc.loop.channel.Channel`
(its loss model and propagation delay): it arrives, or it is lost.  A message still queued at
the end of the run is counted as dropped.  For every loop, sent = delivered + lost + dropped
(:meth:`MediumStats.per_loop`).

Each MAC is a subclass of :class:`Medium` and an entry of :data:`MACS` (a :class:`MACInfo`:
name, summary, the network-file keys it takes and ``build``), registered exactly as a
third-party package's MACs, which come from the entry-point group ``apmpc.macs``;
:func:`make_medium` builds one by name.
"""

from __future__ import annotations

import heapq
import math
from abc import ABC, abstractmethod
from collections import deque
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from .._registry import Key, Registry
from .._validation import instance, positive_int, positive_scalar
from .._validation import seed as seed_value
from ..errors import InputError
from .channel import Channel

Direction = Literal["up", "down"]
Outcome = Literal["delivered", "lost", "collision", "dropped"]


@dataclass
class Message:
    """One datagram on the medium and what became of it.

    Attributes
    ----------
    loop : int
        Index of the loop it belongs to.
    direction : {"up", "down"}
        A report (plant -> controller) or a packet (controller -> plant).
    payload : object
        The report or the packet.
    size : int
        Bytes of its datagram.
    deadline : float
        Its urgency for the priority MAC: a packet's start, a report's time.
    expires : float
        A packet's deadline: the end of its schedule (arriving later, it is of no use: the
        plant has gone on without it); inf for a report.
    t_submit : float
        When it was handed to the MAC.
    t_start, t_end : float or None
        When it occupied the medium (None: never sent).
    t_arrival : float or None
        When it reached the other side (None: lost, collided or dropped).
    outcome : {"delivered", "lost", "collision", "dropped"} or None
        None while it waits or is on the medium.
    """

    loop: int
    direction: Direction
    payload: Any
    size: int
    deadline: float
    t_submit: float
    seq: int
    expires: float = math.inf
    t_start: float | None = None
    t_end: float | None = None
    t_arrival: float | None = None
    outcome: Outcome | None = None

    @property
    def queueing_delay(self) -> float | None:
        """t_start - t_submit (None when it never started)."""
        return None if self.t_start is None else self.t_start - self.t_submit


@dataclass
class MediumStats:
    """Everything the medium carried (every :class:`Message`), and its summaries."""

    capacity: float
    loops: int
    messages: list[Message] = field(default_factory=list)

    def per_loop(self) -> list[dict[str, int]]:
        """For every loop: sent, delivered, lost (by the channel), collisions, dropped (still
        queued at the end), bytes, late packets (arrived after their start: applied from their
        arrival on) and deadline misses (packets that arrived after their schedule's end)."""
        out = [{"sent": 0, "delivered": 0, "lost": 0, "collisions": 0, "dropped": 0,
                "late": 0, "deadline_misses": 0, "bytes": 0} for _ in range(self.loops)]
        for msg in self.messages:
            row = out[msg.loop]
            row["sent"] += 1
            row["bytes"] += msg.size
            key = {"delivered": "delivered", "lost": "lost", "collision": "collisions",
                   "dropped": "dropped", None: "dropped"}[msg.outcome]
            row[key] += 1
            arrival = msg.t_arrival
            if msg.direction == "down" and msg.outcome == "delivered" and arrival is not None:
                row["late"] += int(arrival > msg.deadline + 1e-9)
                row["deadline_misses"] += int(arrival > msg.expires + 1e-9)
        return out

    def busy_intervals(self) -> list[tuple[float, float]]:
        """(t_start, t_end) of every transmission, collided ones included."""
        return sorted((m.t_start, m.t_end) for m in self.messages
                      if m.t_start is not None and m.t_end is not None)

    def utilisation(self, duration: float, bin_width: float = 1.0) -> tuple[np.ndarray,
                                                                             np.ndarray]:
        """(bin start times, fraction of each bin the medium was busy); 1 is the capacity."""
        edges = np.arange(0.0, duration + bin_width, bin_width)
        busy = np.zeros(max(edges.size - 1, 1))
        for a, b in self.busy_intervals():
            lo = np.clip(edges[:-1], a, b)
            hi = np.clip(edges[1:], a, b)
            busy += np.maximum(hi - lo, 0.0)
        return edges[:-1], busy / bin_width

    def bytes_per_window(self, window: float = 1.0) -> float:
        """The most bytes carried (transmission time times capacity) in any window of length
        ``window``, over all window positions -- at most capacity x window for a medium that
        never overbooks.  The busy time B(t) in [0, t] is piecewise linear with kinks at the
        transmissions' ends, so the largest B(s + window) - B(s) is at a kink of either."""
        intervals = np.array(self.busy_intervals(), float).reshape(-1, 2)
        if intervals.size == 0:
            return 0.0
        kinks = np.unique(intervals.ravel())
        slope = np.zeros(kinks.size)
        np.add.at(slope, np.searchsorted(kinks, intervals[:, 0]), 1.0)
        np.add.at(slope, np.searchsorted(kinks, intervals[:, 1]), -1.0)
        active = np.cumsum(slope)[:-1]                 # intervals busy on [kink_j, kink_j+1)
        busy = np.concatenate([[0.0], np.cumsum(active * np.diff(kinks))])

        def B(t: np.ndarray) -> np.ndarray:
            return np.interp(t, kinks, busy)

        starts = np.concatenate([kinks, kinks - window])
        return float(np.max(B(starts + window) - B(starts))) * self.capacity

    def summary(self, duration: float) -> dict[str, Any]:
        """The channel's statistics of a network run (the JSON's ``channel``)."""
        delays = [d for m in self.messages if (d := m.queueing_delay) is not None]
        t, util = self.utilisation(duration)
        rows = self.per_loop()
        return {
            "capacity": self.capacity,
            "messages": len(self.messages),
            "bytes": int(sum(m.size for m in self.messages)),
            "delivered": sum(r["delivered"] for r in rows),
            "lost": sum(r["lost"] for r in rows),
            "collisions": sum(r["collisions"] for r in rows),
            "dropped": sum(r["dropped"] for r in rows),
            "late": sum(r["late"] for r in rows),
            "deadline_misses": sum(r["deadline_misses"] for r in rows),
            "queueing_delay": ({"mean": float(np.mean(delays)),
                                "median": float(np.median(delays)),
                                "p99": float(np.percentile(delays, 99)),
                                "max": float(np.max(delays))} if delays else None),
            "utilisation": {"bin": 1.0, "t": t.tolist(), "busy": util.tolist(),
                            "mean": float(util.mean()), "max": float(util.max())},
            "max_bytes_per_second": self.bytes_per_window(1.0),
            "per_loop": rows,
        }


class Medium(ABC):
    """One shared channel: capacity, a MAC, and the channel's loss and delay after it.

    Parameters
    ----------
    capacity : float
        Bytes per second of scenario time.
    loops : int
        Number of loops on it.
    channel : Channel, optional
        Loss model and propagation delay applied to every transmission that ends (default
        ideal).

    Notes
    -----
    The runner calls :meth:`submit` when a node sends, :meth:`next_event` for the next time the
    MAC must act, and :meth:`advance` to let it act up to a time; :meth:`advance` returns the
    messages that finished (delivered with their arrival time, or lost).
    """

    name = ""

    def __init__(self, capacity: float, loops: int, channel: Channel | None = None):
        self.capacity = positive_scalar(capacity, "capacity")
        self.loops = positive_int(loops, "count")
        self.channel = channel or Channel()
        self.stats = MediumStats(self.capacity, self.loops)
        self._seq = 0

    def airtime(self, size: int) -> float:
        """How long a datagram of ``size`` bytes occupies the medium."""
        return size / self.capacity

    def submit(self, t: float, loop: int, direction: Direction, payload: Any, size: int,
               deadline: float, expires: float = math.inf) -> Message:
        """Hand a message to the MAC at time ``t`` (``deadline``, ``expires``: see
        :class:`Message`)."""
        msg = Message(loop, direction, payload, int(size), float(deadline), float(t), self._seq,
                      float(expires))
        self._seq += 1
        self.stats.messages.append(msg)
        self._enqueue(msg)
        return msg

    def _finish(self, msg: Message, t_start: float, finished: list[Message]) -> float:
        """``msg`` occupies the medium from ``t_start``; through the channel afterwards.
        Returns the end of its transmission."""
        msg.t_start = t_start
        msg.t_end = end = t_start + self.airtime(msg.size)
        arrival = self.channel.transmit(end)
        msg.outcome = "lost" if arrival is None else "delivered"
        msg.t_arrival = arrival
        finished.append(msg)
        return end

    @abstractmethod
    def _enqueue(self, msg: Message) -> None:
        """Queue a submitted message."""

    @abstractmethod
    def next_event(self) -> float:
        """The next time the MAC acts (inf: nothing queued)."""

    @abstractmethod
    def advance(self, t: float) -> list[Message]:
        """Let the MAC act up to ``t``; the messages whose transmission started by then (with
        their outcome and arrival time, which may lie after ``t``)."""

    def close(self) -> None:
        """The run is over: everything still queued is dropped."""
        for msg in self.stats.messages:
            if msg.outcome is None and msg.t_start is None:
                msg.outcome = "dropped"

    def worst_case_delay(self) -> float | None:
        """The largest delay from submission to the end of transmission a message can see with
        at most one message queued per loop (None: the MAC has no such bound)."""
        return None

    def describe(self) -> dict[str, Any]:
        return {"capacity": self.capacity, "mac": self.name, "loops": self.loops,
                **self.channel.describe()}


class TDMA(Medium):
    """Time-division multiple access: loop i owns the slot [k F + i s, k F + (i + 1) s) of every
    frame F = loops * s; one message per slot, first in first out per loop (module docstring).

    Raises
    ------
    InputError
        (key ``slot``) when a datagram's airtime exceeds the slot.
    """

    name = "tdma"

    def __init__(self, capacity: float, loops: int, slot: float,
                 channel: Channel | None = None):
        super().__init__(capacity, loops, channel)
        self.slot = positive_scalar(slot, "slot")
        self.frame = self.slot * self.loops
        self._queues: list[deque[Message]] = [deque() for _ in range(self.loops)]
        self._free = [0.0] * self.loops         # the loop's next slot may start at or after

    def _next_slot(self, loop: int, t: float) -> float:
        """The start of loop's first slot at or after t."""
        offset = loop * self.slot
        k = math.ceil((t - offset) / self.frame - 1e-9)
        return offset + max(k, 0) * self.frame

    def _enqueue(self, msg: Message) -> None:
        if self.airtime(msg.size) > self.slot * (1 + 1e-12):
            raise InputError(f"a datagram of {msg.size} bytes takes {self.airtime(msg.size):g} "
                             f"s at capacity {self.capacity:g} B/s, longer than the slot "
                             f"{self.slot:g} s; use longer slots or more capacity", key="slot")
        self._queues[msg.loop].append(msg)

    def _head_start(self, loop: int) -> float:
        msg = self._queues[loop][0]
        return self._next_slot(loop, max(msg.t_submit, self._free[loop]))

    def next_event(self) -> float:
        return min((self._head_start(i) for i in range(self.loops) if self._queues[i]),
                   default=math.inf)

    def advance(self, t: float) -> list[Message]:
        finished: list[Message] = []
        for i, queue in enumerate(self._queues):
            while queue and self._head_start(i) <= t + 1e-12:
                start = self._head_start(i)
                msg = queue.popleft()
                self._free[i] = start + self.slot
                self._finish(msg, start, finished)
        return finished

    def worst_case_delay(self) -> float:
        """F + s: a whole frame's wait for the loop's slot, then the slot itself."""
        return self.frame + self.slot

    def describe(self) -> dict[str, Any]:
        return {**super().describe(), "slot": self.slot, "frame": self.frame}


class PriorityMAC(Medium):
    """One queue served without preemption, the smallest deadline first (module docstring)."""

    name = "priority"

    def __init__(self, capacity: float, loops: int, channel: Channel | None = None):
        super().__init__(capacity, loops, channel)
        self._queue: list[tuple[float, int, Message]] = []
        self._free = 0.0                        # the medium is busy until then

    def _enqueue(self, msg: Message) -> None:
        heapq.heappush(self._queue, (msg.deadline, msg.seq, msg))

    def _ready(self) -> float:
        """When the medium can start its next message: free, and something submitted."""
        first = min(m.t_submit for _, _, m in self._queue)
        return max(self._free, first)

    def next_event(self) -> float:
        return self._ready() if self._queue else math.inf

    def advance(self, t: float) -> list[Message]:
        finished: list[Message] = []
        while self._queue and self._ready() <= t + 1e-12:
            start = self._ready()
            waiting = [item for item in self._queue if item[2].t_submit <= start + 1e-12]
            best = min(waiting)
            self._queue.remove(best)
            heapq.heapify(self._queue)
            self._free = self._finish(best[2], start, finished)
        return finished


class CSMA(Medium):
    """Slotted random access with carrier sense and collisions (module docstring).

    Parameters
    ----------
    slot : float
        The contention slot: attempts start at its multiples.
    window : int
        Backoffs are drawn uniformly from 0 .. window - 1 slots.
    seed : int
        Seed of the backoffs.
    """

    name = "csma"

    def __init__(self, capacity: float, loops: int, slot: float, window: int = 8,
                 seed: int = 0, channel: Channel | None = None):
        super().__init__(capacity, loops, channel)
        self.slot = positive_scalar(slot, "slot")
        self.window = positive_int(window, "window")
        self.seed = seed_value(seed, "seed")
        self._rng = np.random.default_rng(self.seed)
        self._attempts: list[tuple[float, int, Message]] = []
        self._busy_until = 0.0

    def _slot_at_or_after(self, t: float) -> float:
        return math.ceil(t / self.slot - 1e-9) * self.slot

    def _backoff(self, t: float) -> float:
        return self._slot_at_or_after(t) + int(self._rng.integers(self.window)) * self.slot

    def _enqueue(self, msg: Message) -> None:
        heapq.heappush(self._attempts, (self._backoff(msg.t_submit), msg.seq, msg))

    def next_event(self) -> float:
        return self._attempts[0][0] if self._attempts else math.inf

    def advance(self, t: float) -> list[Message]:
        finished: list[Message] = []
        while self._attempts and self._attempts[0][0] <= t + 1e-12:
            at = self._attempts[0][0]
            group = []
            while self._attempts and abs(self._attempts[0][0] - at) <= 1e-12:
                group.append(heapq.heappop(self._attempts)[2])
            if at < self._busy_until - 1e-12:        # busy: sense, defer, back off again
                for msg in group:
                    heapq.heappush(self._attempts, (self._backoff(self._busy_until), msg.seq,
                                                    msg))
                continue
            if len(group) == 1:
                self._busy_until = self._finish(group[0], at, finished)
                continue
            ends = []
            for msg in group:                          # a collision: every one is lost
                msg.t_start, msg.t_end = at, at + self.airtime(msg.size)
                ends.append(msg.t_end)
                msg.outcome = "collision"
                finished.append(msg)
            self._busy_until = max(ends)
        return finished

    def describe(self) -> dict[str, Any]:
        return {**super().describe(), "slot": self.slot, "window": self.window,
                "mac_seed": self.seed}


@dataclass(frozen=True)
class MACInfo:
    """A registered medium access control (an entry of :data:`MACS`).

    Attributes
    ----------
    name : str
        The name a network file's ``[channel] mac`` gives.
    aliases : tuple of str
        Other names accepted for it.
    summary : str
        One line for ``apmpc list``.
    keys : mapping of str to Key
        The ``[channel]`` keys of the network file it takes, with their types, defaults (the
        default ``"required"`` marks one that must be given), units and meanings.
    build : callable
        ``build(capacity, loops, channel, seed, **keys) -> Medium``: ``capacity`` in bytes per
        second, ``loops`` on the medium, the ``channel`` every transmission goes through after
        the MAC, the ``seed`` of the MAC's own random stream, and the keys given.
    """

    name: str
    aliases: tuple[str, ...]
    summary: str
    keys: Mapping[str, Key]
    build: Callable[..., Medium] = field(repr=False)


def _check(entry: MACInfo) -> None:
    """The fields of a MACInfo have their types (an InputError naming the field)."""
    instance(entry, "entry", MACInfo, "a MACInfo")
    fields: tuple[tuple[str, Any, str], ...] = (
        ("name", str, "a string"), ("aliases", tuple, "a tuple of strings"),
        ("summary", str, "a string"), ("keys", Mapping, "a mapping of [channel] keys to Key"),
        ("build", Callable, "a function build(capacity, loops, channel, seed, **keys) -> "
                            "Medium"))
    for name, kinds, what in fields:
        instance(getattr(entry, name), f"entry.{name}", kinds, what)
    if not all(isinstance(k, str) and isinstance(v, Key) for k, v in entry.keys.items()):
        raise InputError("expected [channel] key names (strings), each with a Key",
                         key="entry.keys", source="argument")


def _tdma(capacity: float, loops: int, channel: Channel, seed: int, *, slot: float) -> TDMA:
    return TDMA(capacity, loops, slot, channel)


def _priority(capacity: float, loops: int, channel: Channel, seed: int) -> PriorityMAC:
    return PriorityMAC(capacity, loops, channel)


def _csma(capacity: float, loops: int, channel: Channel, seed: int, *, slot: float,
          window: int = 8) -> CSMA:
    return CSMA(capacity, loops, slot, window, seed, channel)


#: The MACs of a shared medium (a network file's ``[channel] mac``): the built-in ones, and
#: those of third-party packages registered under the entry-point group ``apmpc.macs`` (a
#: MACInfo, or a list of them; :mod:`apmpc._registry`).
MACS: Registry[MACInfo] = Registry("MAC", "apmpc.macs", MACInfo, check=_check)
_SLOT = "s"
for _entry in (
        MACInfo("tdma", (), "time-division: one slot per loop in every frame, first in first "
                "out per loop; worst-case delay F + s",
                {"slot": Key("number > 0", "required", "each loop's slot; the frame is F = "
                             "loops x slot", _SLOT, "s")}, _tdma),
        MACInfo("priority", (), "one queue, the most urgent message (smallest deadline) first, "
                "no preemption", {}, _priority),
        MACInfo("csma", (), "slotted random access with carrier sense; messages starting in "
                "the same slot collide and are lost",
                {"slot": Key("number > 0", "required", "the contention slot", _SLOT),
                 "window": Key("integer >= 1", "8", "backoffs are drawn uniformly from "
                               "0 .. window - 1 slots")}, _csma),
):
    MACS.add(_entry)


def mac_keys() -> tuple[str, ...]:
    """Every key a registered MAC takes, plug-ins' included, in the order of the registry."""
    return tuple(dict.fromkeys(k for entry in MACS.entries() for k in entry.keys))


def make_medium(mac: str, *, capacity: float, loops: int, channel: Channel | None = None,
                seed: int = 0, **keys: Any) -> Medium:
    """The medium of a MAC name or alias (:data:`MACS`).

    Parameters
    ----------
    mac : str
        The MAC.
    capacity : float
        Bytes per second of scenario time.
    loops : int
        Number of loops on it.
    channel : Channel, optional
        Loss model and propagation delay after the MAC (default ideal).
    seed : int
        Seed of the MAC's own random stream (CSMA's backoffs).
    **keys
        The MACs' keys (``slot``, ``window``, a plug-in's): the MAC takes those it has (its
        entry's ``keys``) and leaves the others, and those given as None.

    Raises
    ------
    InputError
        An unknown MAC (key ``mac``), or a key the MAC requires missing (``slot`` for TDMA
        and CSMA).
    """
    entry = MACS.choice(mac, "mac")
    given = {k: v for k, v in keys.items() if k in entry.keys and v is not None}
    for key, spec in entry.keys.items():
        if spec.default == "required" and key not in given:
            unit = f", in {spec.unit}" if spec.unit else ""
            raise InputError(f"is required by the {entry.name} MAC ({spec.meaning}{unit})",
                             key=key)
    return entry.build(capacity, loops, channel or Channel(), seed, **given)
