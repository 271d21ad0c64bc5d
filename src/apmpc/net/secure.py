"""Authenticated datagrams: an HMAC-SHA256 envelope around the wire encoding, with replay and
time-window checks.

Layout (little endian)::

    magic b"AN", version u8, flags u8 (0), session u64, seq u64, sent_at f64 (Unix time),
    payload (the :mod:`apmpc.loop.wire` bytes), tag (HMAC-SHA256 of everything before it, 32 bytes)

Every process draws a random 64-bit ``session`` when it starts and numbers its datagrams
``seq = 0, 1, ...``.  A receiver accepts a datagram only if, in this order:

1. it is not longer than ``max_size`` ("oversized");
2. it has a header and a tag ("malformed");
3. its tag verifies under the shared key ("unauthenticated"; compared in constant time);
4. its ``sent_at`` lies within ``window`` seconds of the receiver's clock, and is not older
   than the receiver itself (less ``max_skew``) ("out-of-window": from the future, too old to
   be checked against the replay state, or sent to a predecessor of a restarted receiver);
5. its ``(session, seq)`` has not been accepted before ("replayed"): per session, the
   highest ``seq`` and a 64-bit bitmap of the ones below it, as in IPsec's anti-replay
   window; anything older than the bitmap is refused.

A restarted peer has a new session and is accepted at once.  The key is read from a file and
never passed on a command line (:func:`load_key`).
"""

from __future__ import annotations

import hashlib
import hmac
import os
import secrets
import struct
import time
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from ..errors import InputError

MAGIC = b"AN"
VERSION = 1
HEADER = struct.Struct("<2sBBQQd")
TAG_SIZE = 32
MAX_DATAGRAM = 16384
"""Default size limit of a datagram, envelope included (bytes)."""
REPLAY_BITS = 64
KEY_ENV = "APMPC_KEY_FILE"
REASONS = ("oversized", "malformed", "unauthenticated", "out-of-window", "replayed")


def load_key(path: str | os.PathLike[str] | None = None) -> bytes:
    """The shared key from ``path``, or from the file named by ``$APMPC_KEY_FILE``.

    The file holds the key itself (surrounding whitespace is ignored); at least 16 bytes.  On
    POSIX systems it must be accessible by its owner only (mode 0600 or stricter, as ssh
    requires of a private key): a key others can read is refused.

    Raises
    ------
    InputError
        No file given, the file cannot be read or is accessible by group or others, or the
        key is too short.
    """
    key_name = "--key-file"
    if path is None:
        path = os.environ.get(KEY_ENV)
        key_name = KEY_ENV
    if not path:
        raise InputError(f"no key: give --key-file PATH or set {KEY_ENV} to a file holding "
                         "the shared key", key="--key-file")
    p = Path(path)
    try:
        with p.open("rb") as fh:
            mode = os.fstat(fh.fileno()).st_mode
            if os.name == "posix" and mode & 0o077:
                # as ssh refuses a private key others can read: the key is a shared secret
                raise InputError(f"the key file's permissions {mode & 0o777:04o} are too "
                                 "open: it must not be accessible by group or others "
                                 f"(chmod 600 {p})", key=key_name, source=str(p))
            key = fh.read(4097).strip()
    except OSError as exc:
        raise InputError(f"cannot read the key file: {exc.strerror}", key=key_name,
                         source=str(p)) from None
    if len(key) > 4096:
        raise InputError("the key file holds more than 4096 bytes; expected a key",
                         key=key_name, source=str(p))
    if len(key) < 16:
        raise InputError(f"the key has {len(key)} bytes; expected at least 16", key=key_name,
                         source=str(p))
    return key


def new_key_file(path: str | os.PathLike[str]) -> Path:
    """Write a fresh random key (64 hex characters) to ``path``, readable by the owner only."""
    p = Path(path)
    fd = os.open(p, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    os.fchmod(fd, 0o600)                         # also when the file existed
    with os.fdopen(fd, "w") as fh:
        fh.write(secrets.token_hex(32) + "\n")
    return p


class Rejected(Exception):
    """A datagram that must be dropped; ``reason`` is one of :data:`REASONS`."""

    def __init__(self, reason: str, detail: str = ""):
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason


@dataclass(frozen=True)
class Envelope:
    """The authenticated header of an accepted datagram."""

    session: int
    seq: int
    sent_at: float


def _tag(key: bytes, data: bytes) -> bytes:
    return hmac.new(key, data, hashlib.sha256).digest()


class Sealer:
    """Seals outgoing payloads: header, payload, tag; numbers them within one session."""

    def __init__(self, key: bytes, *, session: int | None = None,
                 clock: Callable[[], float] = time.time):
        self._key = key
        self.session = secrets.randbits(64) if session is None else int(session)
        self.seq = 0
        self._clock = clock

    def seal(self, payload: bytes, *, sent_at: float | None = None) -> bytes:
        head = HEADER.pack(MAGIC, VERSION, 0, self.session, self.seq,
                           self._clock() if sent_at is None else sent_at)
        self.seq += 1
        body = head + payload
        return body + _tag(self._key, body)


class _Window:
    """The anti-replay state of one session: highest seq and a bitmap of the ones below."""

    __slots__ = ("bits", "high")

    def __init__(self, seq: int):
        self.high = seq
        self.bits = 1

    def accept(self, seq: int) -> bool:
        if seq > self.high:
            shift = seq - self.high
            self.bits = ((self.bits << shift) | 1) & ((1 << REPLAY_BITS) - 1) \
                if shift < REPLAY_BITS else 1
            self.high = seq
            return True
        back = self.high - seq
        if back >= REPLAY_BITS or self.bits >> back & 1:
            return False
        self.bits |= 1 << back
        return True


class Opener:
    """Checks incoming datagrams (see the module docstring) and counts what it drops.

    Parameters
    ----------
    key : bytes
        The shared key.
    window : float
        Largest accepted |receiver clock - sent_at|, seconds.
    max_size : int
        Largest accepted datagram, bytes.
    max_sessions : int
        Peers' sessions remembered (the oldest is forgotten first).
    max_skew : float
        Datagrams sent more than this before the receiver was created are refused (a restarted
        receiver has no replay state of its predecessor's sessions; lost genuine ones are
        covered by the peer's retries).
    clock : callable
        The receiver's clock (Unix time).
    """

    def __init__(self, key: bytes, *, window: float = 30.0, max_size: int = MAX_DATAGRAM,
                 max_sessions: int = 64, max_skew: float = 2.0,
                 clock: Callable[[], float] = time.time):
        self._key = key
        self.window = float(window)
        self.max_size = int(max_size)
        self.max_sessions = int(max_sessions)
        self._clock = clock
        self.not_before = clock() - float(max_skew)
        self._sessions: OrderedDict[int, _Window] = OrderedDict()
        self.dropped: dict[str, int] = dict.fromkeys(REASONS, 0)

    def open(self, data: bytes) -> tuple[bytes, Envelope]:
        """The payload and header of an acceptable datagram; raises :class:`Rejected` (and
        counts it) otherwise."""
        try:
            return self._open(data)
        except Rejected as exc:
            self.dropped[exc.reason] += 1
            raise

    def _open(self, data: bytes) -> tuple[bytes, Envelope]:
        if len(data) > self.max_size:
            raise Rejected("oversized", f"{len(data)} bytes > {self.max_size}")
        if len(data) < HEADER.size + TAG_SIZE:
            raise Rejected("malformed", "shorter than header and tag")
        magic, version, _flags, session, seq, sent_at = HEADER.unpack_from(data, 0)
        if magic != MAGIC or version != VERSION:
            raise Rejected("malformed", "bad magic or version")
        body, tag = data[:-TAG_SIZE], data[-TAG_SIZE:]
        if not hmac.compare_digest(tag, _tag(self._key, body)):
            raise Rejected("unauthenticated", "the tag does not verify")
        if not abs(self._clock() - sent_at) <= self.window:      # also refuses NaN
            raise Rejected("out-of-window", f"sent_at {sent_at:.3f} is more than "
                                            f"{self.window:g} s from this clock")
        if sent_at < self.not_before:
            raise Rejected("out-of-window", "sent before this receiver started")
        w = self._sessions.get(session)
        if w is None:
            self._sessions[session] = _Window(seq)
            while len(self._sessions) > self.max_sessions:
                self._sessions.popitem(last=False)
        elif not w.accept(seq):
            raise Rejected("replayed", f"session {session:#x} seq {seq}")
        else:
            self._sessions.move_to_end(session)
        return body[HEADER.size:], Envelope(session, seq, sent_at)
