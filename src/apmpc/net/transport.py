"""UDP endpoints with asyncio: authenticated, size-limited datagrams carrying the wire
encoding of :class:`StateReport` and :class:`ControlPacket`.

Whatever cannot be accepted -- oversized, malformed, of a plant id without a key here
("unknown-plant"), unauthenticated, replayed, out of the time window (:mod:`apmpc.net.secure`),
or authenticated but not a valid message ("undecodable"), not the kind this side expects or
answering nothing it sent ("unexpected"), inconsistent with this side's plant ("invalid",
:func:`apmpc.loop.protocol.packet_problem`), from a peer session that has been replaced
("stale-session"), from a peer session the controller ended after a failure of its strategy
("ended-session"), from a new plant session when the controller serves as many as it may
("session-limit") -- is dropped, counted by reason and reported to ``on_drop``; it never
reaches the loop.  An exception of the receiving side's handler is
counted as "handler-error" and never escapes into the event loop.  The UDP source address is
not authenticated: answers go to the address an authenticated report came from.
"""

from __future__ import annotations

import asyncio
import errno
import re
import socket
import sys
from collections.abc import Callable
from typing import Any

from .._validation import instance, positive_int
from ..errors import InputError
from ..loop.protocol import ControlPacket, StateReport
from ..loop.wire import DecodeError, decode, encode
from .secure import (
    MAX_DATAGRAM,
    REASONS,
    UNKNOWN_PLANT,
    Envelope,
    KeyRing,
    Opener,
    Rejected,
    Sealer,
)

Message = StateReport | ControlPacket
Address = tuple[str, int]
DROP_REASONS = (*REASONS, UNKNOWN_PLANT, "undecodable", "unexpected", "invalid",
                "stale-session", "ended-session", "session-limit", "handler-error")


class Endpoint(asyncio.DatagramProtocol):
    """One side's socket: seals what it sends, opens and decodes what it receives.

    Parameters
    ----------
    key : bytes or KeyRing
        The shared key; with ``plant_id``, the plant's own key; or the keys of a controller
        that serves plants with their own keys (:class:`apmpc.net.secure.KeyRing`).
    on_message : callable
        ``on_message(msg, peer, size, envelope)`` for every accepted message (``size``: its
        wire bytes, without the envelope; ``envelope``: its authenticated session, seq and
        send time).
    on_drop : callable, optional
        ``on_drop(reason, peer, size)`` for every dropped datagram (and ``envelope`` as a
        fourth argument for a message dropped by :meth:`count_drop` with its envelope).
    max_size : int
        Size limit of a datagram, both ways.
    window : float
        Accepted clock difference of a datagram's send time, seconds.
    plant_id : int, optional
        This side is the plant with this id: it seals as that plant (envelope version 2) and
        accepts only datagrams sealed for that plant under ``key``.
    replay_sessions : int
        Peer sessions whose replay state is remembered.
    """

    def __init__(self, key: bytes | KeyRing,
                 on_message: Callable[[Message, Address, int, Envelope], None], *,
                 on_drop: Callable[..., None] | None = None,
                 max_size: int = MAX_DATAGRAM, window: float = 30.0,
                 plant_id: int | None = None, replay_sessions: int = 64):
        if isinstance(key, KeyRing):
            ring = key
        else:
            ring = KeyRing(shared=key) if plant_id is None else KeyRing(plants={plant_id: key})
        self.keys = ring
        self.plant_id = plant_id
        self.sealer = Sealer(ring.key_of(plant_id), plant_id=plant_id)
        self.opener = Opener(ring, window=window, max_size=max_size,
                             max_sessions=replay_sessions)
        self.last_rejected: Rejected | None = None
        self.max_size = max_size
        self.on_message = on_message
        self.on_drop = on_drop
        self.dropped: dict[str, int] = dict.fromkeys(DROP_REASONS, 0)
        self.send_errors = 0
        self.transport: asyncio.DatagramTransport | None = None

    # ---- asyncio.DatagramProtocol ----------------------------------------------------------
    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        self.transport = transport  # type: ignore[assignment]

    def datagram_received(self, data: bytes, addr: Any) -> None:
        peer = (str(addr[0]), int(addr[1]))
        try:
            payload, env = self.opener.open(data)
        except Rejected as exc:
            self.last_rejected = exc          # (the plant id it claims, for a notice)
            self._dropped(exc.reason, peer, len(data))
            return
        try:
            msg = decode(payload)
        except DecodeError:
            self._dropped("undecodable", peer, len(data))
            return
        try:
            self.on_message(msg, peer, len(payload), env)
        except Exception:               # a bug of the handler must not stop the socket
            self._dropped("handler-error", peer, len(data))

    def error_received(self, exc: Exception) -> None:   # ICMP port unreachable and the like
        self.send_errors += 1

    # ---- use -------------------------------------------------------------------------------
    def count_drop(self, reason: str, peer: Address, size: int,
                   envelope: Envelope | None = None) -> None:
        """Drop an accepted message the receiver does not want (``"unexpected"``); with its
        ``envelope``, ``on_drop`` receives it too (``on_drop(reason, peer, size, envelope)``:
        the drop is attributed to that peer session)."""
        self._dropped(reason, peer, size, envelope)

    def _dropped(self, reason: str, peer: Address, size: int,
                 envelope: Envelope | None = None) -> None:
        self.dropped[reason] = self.dropped.get(reason, 0) + 1
        if self.on_drop is not None:
            if envelope is None:
                self.on_drop(reason, peer, size)
            else:
                self.on_drop(reason, peer, size, envelope)

    def seal(self, msg: Message, *, to: Envelope | None = None) -> tuple[bytes, int]:
        """The authenticated datagram of a message and its wire size (what the ledger counts,
        without the envelope).  A message too large for ``max_size`` raises ValueError.

        ``to``: the envelope of the datagram being answered -- sealed for its plant id under
        that plant's key (version 1 under the shared key when it has none); default this
        side's own identity.

        Sealing first lets a process log a message before it leaves (write-ahead): a process
        killed in between then shows a message sent and lost, never one received that its
        sender's log does not know."""
        payload = encode(msg)
        if to is None:
            datagram = self.sealer.seal(payload)
        else:
            key = self.keys.key_of(to.plant_id)
            if key is None:
                raise ValueError(f"no key to answer plant id {to.plant_id}")
            datagram = self.sealer.seal_with(key, to.plant_id, payload)
        if len(datagram) > self.max_size:
            raise ValueError(f"a {type(msg).__name__} of {len(datagram)} bytes exceeds the "
                             f"datagram limit of {self.max_size} bytes")
        return datagram, len(payload)

    def send_sealed(self, datagram: bytes, peer: Address) -> None:
        """Send a datagram made by :meth:`seal`."""
        if self.transport is not None:
            self.transport.sendto(datagram, peer)

    def send(self, msg: Message, peer: Address) -> int:
        """:meth:`seal` and :meth:`send_sealed` in one step; returns the wire size."""
        datagram, size = self.seal(msg)
        self.send_sealed(datagram, peer)
        return size

    @property
    def address(self) -> Address:
        """The local (host, port) the socket is bound to."""
        host, port = self.transport.get_extra_info("sockname")[:2]  # type: ignore[union-attr]
        return str(host), int(port)

    def close(self) -> None:
        if self.transport is not None:
            self.transport.close()


async def open_endpoint(key: bytes | KeyRing, local: Address | None, *,
                        on_message: Callable[[Message, Address, int, Envelope], None],
                        on_drop: Callable[..., None] | None = None,
                        max_size: int = MAX_DATAGRAM, plant_id: int | None = None,
                        replay_sessions: int = 64,
                        sock: socket.socket | None = None) -> Endpoint:
    """Bind a UDP socket at ``local`` and return its :class:`Endpoint` (the parameters are
    :class:`Endpoint`'s), or serve on ``sock``, a UDP socket bound already (``local``
    None; :func:`reuseport_sockets`)."""
    loop = asyncio.get_running_loop()
    _, proto = await loop.create_datagram_endpoint(
        lambda: Endpoint(key, on_message, on_drop=on_drop, max_size=max_size,
                         plant_id=plant_id, replay_sessions=replay_sessions),
        **({"local_addr": local} if sock is None else {"sock": sock}))
    return proto


def reuseport_problem() -> str | None:
    """Why this system cannot put several UDP sockets on one port (None: it can): Linux's
    SO_REUSEPORT, which delivers a datagram to the socket its hash of (source address, source
    port, destination address, destination port) picks, so that one peer socket's datagrams
    all reach the same socket while the sockets of the port stay open."""
    if not sys.platform.startswith("linux"):
        return (f"SO_REUSEPORT spreads UDP datagrams by their source only on Linux (this is "
                f"{sys.platform})")
    if not hasattr(socket, "SO_REUSEPORT"):
        return "socket.SO_REUSEPORT is not available in this Python"
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
            probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
    except OSError as exc:
        return f"the kernel refuses SO_REUSEPORT ({exc.strerror or exc})"
    return None


def reuseport_sockets(local: Address, count: int) -> list[socket.socket]:
    """``count`` non-blocking UDP sockets bound to ``local`` with SO_REUSEPORT (port 0: the
    first picks a free port, the others join it).  A port in use already, even by a group of
    SO_REUSEPORT sockets of another process, raises OSError (EADDRINUSE) as a single bind
    would: the address is first bound without SO_REUSEPORT, then released (Linux admits
    sockets to a group only of the same user).

    Raises
    ------
    OSError
        The address cannot be bound, or SO_REUSEPORT is missing (:func:`reuseport_problem`).
    """
    count = positive_int(count, "count")
    if (why := reuseport_problem()) is not None:
        raise OSError(errno.ENOPROTOOPT, why)
    host, port = address(local, "local")
    family, _, _, _, addr = socket.getaddrinfo(host, port, type=socket.SOCK_DGRAM)[0]
    socks: list[socket.socket] = []
    try:
        with socket.socket(family, socket.SOCK_DGRAM) as probe:
            probe.bind(addr)                  # EADDRINUSE as without the workers
            if port == 0:
                addr = probe.getsockname()
        for _ in range(count):
            s = socket.socket(family, socket.SOCK_DGRAM)
            socks.append(s)
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
            s.bind(addr)
            s.setblocking(False)
    except OSError:
        for s in socks:
            s.close()
        raise
    return socks


def parse_address(text: str, key: str) -> Address:
    """``HOST:PORT`` (IPv4 or a name; ``[v6]:PORT`` for IPv6); errors name ``key`` (the
    option the text came from)."""
    instance(key, "key", str, "the name of the option that errors name (a str)")
    if not isinstance(text, str):
        raise InputError(f"expected HOST:PORT as text (a str), got {type(text).__name__}",
                         key=key, source="argument")
    host, sep, port = text.rpartition(":")
    host = host.strip("[]")
    if not sep or not host or not re.fullmatch(r"[0-9]{1,5}", port) or int(port) > 65535:
        raise InputError(f"expected HOST:PORT, got {text!r:.60}", key=key)
    return host, int(port)


def address(value: object, key: str) -> Address:
    """A (host, port) pair given from Python: a non-empty host name or address (str) and a
    port 0 ... 65535 (0: any free port, where one is bound)."""
    if not (isinstance(value, tuple | list) and len(value) == 2 and isinstance(value[0], str)
            and value[0]):
        raise InputError(f"expected (host, port), e.g. (\"127.0.0.1\", 9000), got "
                         f"{value!r:.60}", key=key, source="argument")
    port = positive_int(value[1], f"{key}[1]", minimum=0)
    if port > 65535:
        raise InputError(f"expected a port from 0 to 65535, got {port}", key=f"{key}[1]",
                         source="argument")
    return value[0], port


def callback(value: object, key: str) -> Callable[..., Any] | None:
    """None or a callable given from Python (a process's ``status``, ``notice``, ...)."""
    # collections.abc.Callable is an ABC isinstance accepts; mypy types it as a special form
    return None if value is None else instance(value, key, Callable,  # type: ignore[arg-type]
                                               "a callable or None")
