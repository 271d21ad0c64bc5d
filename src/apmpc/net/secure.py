"""Authenticated datagrams: an HMAC-SHA256 envelope around the wire encoding, with replay and
time-window checks, under one shared key or a key per plant.

Layouts (little endian)::

    version 1:  magic b"AN", version u8 (1), flags u8 (0), session u64, seq u64,
                sent_at f64 (Unix time), payload, tag
    version 2:  magic b"AN", version u8 (2), flags u8 (0), plant_id u64, session u64, seq u64,
                sent_at f64 (Unix time), payload, tag

``payload`` is the :mod:`apmpc.loop.wire` encoding, ``tag`` the HMAC-SHA256 (32 bytes) of
everything before it.  Version 1 is sealed with the shared key (``--key-file``); version 2
carries the plant id and is sealed with that plant's own key (``--key-dir DIR`` holding
``PLANT_ID.key`` at the controller, ``--plant-id ID --key-file K`` at the plant), also on the
controller's answers.  The plant id is covered by the tag: a plant knowing only its own key
cannot seal a datagram that verifies under another plant's key.

Every process draws a random 64-bit ``session`` when it starts and numbers its datagrams
``seq = 0, 1, ...``.  A receiver accepts a datagram only if, in this order:

1. it is not longer than ``max_size`` ("oversized");
2. it has a known version, a header and a tag, and no flag set in version 2 ("malformed");
3. a key exists for it: the plant id's key for version 2, the shared key for version 1
   ("unknown-plant");
4. its tag verifies under that key ("unauthenticated"; compared in constant time).  Only
   such a datagram may be taken for a key mismatch, and not when it names a session
   authenticated from the address it comes from: that is one of the peer's own datagrams
   damaged in transit (a flipped bit, a cut tag), not one sealed under another key
   (:func:`likely_key_mismatch`);
5. its ``sent_at`` lies within ``window`` seconds of the receiver's clock, and is not older
   than the receiver itself (less ``max_skew``) ("out-of-window": from the future, too old to
   be checked against the replay state, or sent to a predecessor of a restarted receiver);
6. its ``(plant id, session, seq)`` has not been accepted before ("replayed"): per plant id
   and session, the highest ``seq`` and a 64-bit bitmap of the ones below it, as in IPsec's
   anti-replay window; anything older than the bitmap is refused.  When the state of a session
   is forgotten (at most ``max_sessions`` are remembered), a datagram of a session not
   remembered must be newer than the newest one accepted from any forgotten session of that
   plant id (or of the version-1 peers), so that forgetting opens no door to replays.

Replay state is kept per plant id: a plant cannot move the window of another plant's session
by sealing datagrams with its session number under its own key.  A restarted peer has a new
session and is accepted at once.  Keys are read from files and never passed on a command line
(:func:`load_key`, :func:`load_key_dir`).
"""

from __future__ import annotations

import hashlib
import hmac
import math
import os
import re
import secrets
import stat
import struct
import time
from collections import OrderedDict
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path

from .._validation import file_path, instance, positive_int
from ..errors import InputError

MAGIC = b"AN"
VERSION = 1
"""The envelope without a plant id (one shared key)."""
VERSION_PLANT = 2
"""The envelope with a plant id (a key per plant)."""
HEADER = struct.Struct("<2sBBQQd")
HEADER_PLANT = struct.Struct("<2sBBQQQd")
TAG_SIZE = 32
MAX_DATAGRAM = 16384
"""Default size limit of a datagram, envelope included (bytes)."""
REPLAY_BITS = 64
KEY_ENV = "APMPC_KEY_FILE"
PLANT_ID_MAX = 2**64 - 1
KEY_SUFFIX = ".key"
REASONS = ("oversized", "malformed", "unauthenticated", "out-of-window", "replayed")
"""Why an :class:`Opener` drops a datagram (and ``"unknown-plant"``, counted once it occurs
or when the opener holds plant keys)."""
UNKNOWN_PLANT = "unknown-plant"
_PLANT_ID = re.compile(r"0|[1-9][0-9]{0,19}")
KEY_MIN, KEY_MAX = 16, 4096
"""The bytes a key holds: at least, at most."""


def key_bytes(value: object, key: str) -> bytes:
    """A key given from Python: bytes, :data:`KEY_MIN` to :data:`KEY_MAX` of them (what
    :func:`load_key` returns)."""
    k: bytes = instance(value, key, bytes,
                        "the key as bytes (apmpc.net.load_key reads a key file)")
    if not KEY_MIN <= len(k) <= KEY_MAX:
        raise InputError(f"the key has {len(k)} bytes; expected {KEY_MIN} to {KEY_MAX}",
                         key=key, source="argument")
    return k


def plant_id_number(value: object, key: str) -> int:
    """A plant id given from Python: an integer 0 ... 2**64 - 1."""
    pid = positive_int(value, key, minimum=0)
    if pid > PLANT_ID_MAX:
        raise InputError(f"expected a plant id from 0 to {PLANT_ID_MAX}, got {pid}", key=key)
    return pid


def _option(value: object) -> str:
    """The ``key`` argument of the functions below: the option their errors name."""
    return instance(value, "key", str, "the name of the option that errors name (a str)")


def _read_key(p: Path, key_name: str) -> bytes:
    """The key held by the file ``p`` (see :func:`load_key`); errors name ``key_name``."""
    try:
        with p.open("rb") as fh:
            st = os.fstat(fh.fileno())
            if not stat.S_ISREG(st.st_mode):
                raise InputError("is not a regular file; expected a key file", key=key_name,
                                 source=str(p))
            if os.name == "posix" and st.st_mode & 0o077:
                # as ssh refuses a private key others can read: the key is a secret
                raise InputError(f"the key file's permissions {st.st_mode & 0o777:04o} are too "
                                 "open: it must not be accessible by group or others "
                                 f"(chmod 600 {p})", key=key_name, source=str(p))
            key = fh.read(4097).strip()
    except OSError as exc:
        raise InputError(f"cannot read the key file: {exc.strerror}", key=key_name,
                         source=str(p)) from None
    if len(key) > KEY_MAX:
        raise InputError(f"the key file holds more than {KEY_MAX} bytes; expected a key",
                         key=key_name, source=str(p))
    if len(key) < KEY_MIN:
        raise InputError(f"the key has {len(key)} bytes; expected at least {KEY_MIN}",
                         key=key_name, source=str(p))
    return key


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
    else:
        path = file_path(path, "path")
    if not path:
        raise InputError(f"no key: give --key-file PATH or set {KEY_ENV} to a file holding "
                         "the shared key", key="--key-file")
    return _read_key(Path(path), key_name)


def parse_plant_id(text: str, key: str = "--plant-id") -> int:
    """A plant id: a decimal integer 0 ... 2**64 - 1, written without sign, spaces or leading
    zeros (it names the key file ``PLANT_ID.key``).

    Raises
    ------
    InputError
        Anything else.
    """
    key = _option(key)
    if not isinstance(text, str):
        raise InputError(f"expected a plant id as text (a str), got {type(text).__name__}",
                         key=key, source="argument")
    if not _PLANT_ID.fullmatch(text) or int(text) > PLANT_ID_MAX:
        raise InputError(f"expected a plant id, a decimal integer from 0 to {PLANT_ID_MAX} "
                         f"without leading zeros, got {text!r}", key=key)
    return int(text)


def load_key_dir(path: str | os.PathLike[str], key: str = "--key-dir") -> dict[int, bytes]:
    """The plants' keys of a directory: ``{plant_id: key}`` from its files ``PLANT_ID.key``.

    Each file obeys the rules of :func:`load_key` (at least 16 bytes, accessible by its owner
    only).  Files not ending in ``.key`` are ignored.  The directory must not be writable by
    group or others (nobody else may add or replace a plant), and no two plants may share a
    key (a plant's key is what tells it from the others).

    Raises
    ------
    InputError
        The directory cannot be read, is writable by group or others, or holds no key file;
        a ``.key`` file's name is not a plant id (see :func:`parse_plant_id`), or the file is
        refused by :func:`load_key`'s rules; two plants share a key.
    """
    key = _option(key)
    d = Path(file_path(path, "path"))
    try:
        st = d.stat()
    except OSError as exc:
        raise InputError(f"cannot read the key directory: {exc.strerror}", key=key,
                         source=str(d)) from None
    if not stat.S_ISDIR(st.st_mode):
        raise InputError("is not a directory; expected a directory of PLANT_ID.key files",
                         key=key, source=str(d))
    if os.name == "posix" and st.st_mode & 0o022:
        raise InputError(f"the key directory's permissions {st.st_mode & 0o777:04o} are too "
                         "open: it must not be writable by group or others "
                         f"(chmod 700 {d})", key=key, source=str(d))
    try:
        names = sorted(e.name for e in os.scandir(d) if e.name.endswith(KEY_SUFFIX))
    except OSError as exc:
        raise InputError(f"cannot read the key directory: {exc.strerror}", key=key,
                         source=str(d)) from None
    keys: dict[int, bytes] = {}
    owner: dict[bytes, int] = {}
    for name in names:
        stem = name[:-len(KEY_SUFFIX)]
        if not _PLANT_ID.fullmatch(stem) or int(stem) > PLANT_ID_MAX:
            raise InputError(f"{name!r} is not named PLANT_ID.key (a decimal integer from 0 "
                             f"to {PLANT_ID_MAX} without leading zeros)", key=key,
                             source=str(d / name))
        plant_id = int(stem)
        k = _read_key(d / name, key)
        if k in owner:
            raise InputError(f"plants {owner[k]} and {plant_id} have the same key: each plant "
                             "needs its own (apmpc.net.new_key_file writes one)", key=key,
                             source=str(d))
        owner[k] = plant_id
        keys[plant_id] = k
    if not keys:
        raise InputError("holds no key file; expected files named PLANT_ID.key", key=key,
                         source=str(d))
    return keys


def new_key_file(path: str | os.PathLike[str]) -> Path:
    """Write a fresh random key (64 hex characters) to ``path``, readable by the owner only.

    Raises
    ------
    InputError
        ``path`` is not a path, or the file cannot be written (the OS error is named).
    """
    p = Path(file_path(path, "path"))
    try:
        with os.fdopen(os.open(p, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600), "w") as fh:
            os.fchmod(fh.fileno(), 0o600)        # also when the file existed
            fh.write(secrets.token_hex(32) + "\n")
    except OSError as exc:
        raise InputError(f"cannot write the key file: {exc.strerror}", key="path",
                         source=str(p)) from None
    return p


@dataclass(frozen=True, eq=False)
class KeyRing:
    """The keys a receiver verifies with.

    Attributes
    ----------
    shared : bytes or None
        The shared key: version-1 datagrams (no plant id).
    plants : mapping of int to bytes
        Each plant id's own key: version-2 datagrams.
    """

    shared: bytes | None = None
    plants: Mapping[int, bytes] = field(default_factory=dict)

    def key_of(self, plant_id: int | None) -> bytes | None:
        """The key of a plant id (None: the shared key); None if there is none."""
        return self.shared if plant_id is None else self.plants.get(plant_id)


class Rejected(Exception):
    """A datagram that must be dropped; ``reason`` is one of :data:`REASONS` or
    ``"unknown-plant"``; ``plant_id`` and ``session`` are the plant id and session the
    datagram claims (version 2 for the plant id; not authenticated when the reason is
    "unknown-plant" or "unauthenticated"; None before the header is read)."""

    def __init__(self, reason: str, detail: str = "", plant_id: int | None = None,
                 session: int | None = None):
        super().__init__(f"{reason}: {detail}" if detail else reason)
        self.reason = reason
        self.plant_id = plant_id
        self.session = session


def likely_key_mismatch(rejected: Rejected | None, peer: object,
                        peers: Mapping[tuple[int | None, int | None], object]) -> bool:
    """Whether a rejected datagram from ``peer`` may count towards "likely a key mismatch"
    (module docstring, check 4): its tag failed ("unauthenticated"; a malformed datagram --
    bad magic, version or length -- never does), and it is not garbled: the session it names
    was not authenticated from ``peer`` (``peers``: the address of every session authenticated
    here, by (plant id, session))."""
    return rejected is not None and rejected.reason == "unauthenticated" and \
        peers.get((rejected.plant_id, rejected.session)) != peer


@dataclass(frozen=True)
class Envelope:
    """The authenticated header of an accepted datagram (``plant_id``: None for version 1)."""

    session: int
    seq: int
    sent_at: float
    plant_id: int | None = None


def _tag(key: bytes, data: bytes) -> bytes:
    return hmac.new(key, data, hashlib.sha256).digest()


class Sealer:
    """Seals outgoing payloads: header, payload, tag; numbers them within one session.

    Parameters
    ----------
    key : bytes or None
        The key of :meth:`seal` (None: only :meth:`seal_with` can be used).
    plant_id : int, optional
        Seal as this plant (envelope version 2); default version 1 (shared key).
    session : int, optional
        Default: random.
    clock : callable
    """

    def __init__(self, key: bytes | None, *, plant_id: int | None = None,
                 session: int | None = None, clock: Callable[[], float] = time.time):
        self._key = key
        self.plant_id = plant_id
        self.session = secrets.randbits(64) if session is None else int(session)
        self.seq = 0
        self._clock = clock

    def seal(self, payload: bytes, *, sent_at: float | None = None) -> bytes:
        """The datagram of ``payload`` under this sealer's own key and plant id."""
        if self._key is None:
            raise InputError("this sealer has no key of its own: use seal_with", key="key",
                             source="argument")
        return self.seal_with(self._key, self.plant_id, payload, sent_at=sent_at)

    def seal_with(self, key: bytes, plant_id: int | None, payload: bytes, *,
                  sent_at: float | None = None) -> bytes:
        """The datagram of ``payload`` under ``key``, version 2 for ``plant_id`` (version 1
        if None); numbered in this sealer's session (a controller answers each plant under
        that plant's key)."""
        when = self._clock() if sent_at is None else sent_at
        if plant_id is None:
            head = HEADER.pack(MAGIC, VERSION, 0, self.session, self.seq, when)
        else:
            head = HEADER_PLANT.pack(MAGIC, VERSION_PLANT, 0, plant_id, self.session,
                                     self.seq, when)
        self.seq += 1
        body = head + payload
        return body + _tag(key, body)


class _Window:
    """The anti-replay state of one session: highest seq and a bitmap of the ones below, and
    the newest send time accepted."""

    __slots__ = ("bits", "high", "newest")

    def __init__(self, seq: int, sent_at: float):
        self.high = seq
        self.bits = 1
        self.newest = sent_at

    def accept(self, seq: int, sent_at: float) -> bool:
        if seq > self.high:
            shift = seq - self.high
            self.bits = ((self.bits << shift) | 1) & ((1 << REPLAY_BITS) - 1) \
                if shift < REPLAY_BITS else 1
            self.high = seq
        else:
            back = self.high - seq
            if back >= REPLAY_BITS or self.bits >> back & 1:
                return False
            self.bits |= 1 << back
        self.newest = max(self.newest, sent_at)
        return True


class Opener:
    """Checks incoming datagrams (see the module docstring) and counts what it drops.

    Parameters
    ----------
    key : bytes or KeyRing
        The shared key, or the keys by plant id (and optionally the shared key).
    window : float
        Largest accepted |receiver clock - sent_at|, seconds.
    max_size : int
        Largest accepted datagram, bytes.
    max_sessions : int
        Peers' sessions remembered (the least recently active is forgotten first).
    max_skew : float
        Datagrams sent more than this before the receiver was created are refused (a restarted
        receiver has no replay state of its predecessor's sessions; lost genuine ones are
        covered by the peer's retries).
    clock : callable
        The receiver's clock (Unix time).
    """

    def __init__(self, key: bytes | KeyRing, *, window: float = 30.0,
                 max_size: int = MAX_DATAGRAM, max_sessions: int = 64, max_skew: float = 2.0,
                 clock: Callable[[], float] = time.time):
        self.keys = key if isinstance(key, KeyRing) else KeyRing(shared=key)
        self.window = float(window)
        self.max_size = int(max_size)
        self.max_sessions = int(max_sessions)
        self._clock = clock
        self.not_before = clock() - float(max_skew)
        self._sessions: OrderedDict[tuple[int | None, int], _Window] = OrderedDict()
        self._floor: dict[int | None, float] = {}    # per plant id: newest of forgotten ones
        self.dropped: dict[str, int] = dict.fromkeys(
            REASONS + ((UNKNOWN_PLANT,) if self.keys.plants else ()), 0)

    def open(self, data: bytes) -> tuple[bytes, Envelope]:
        """The payload and header of an acceptable datagram; raises :class:`Rejected` (and
        counts it) otherwise."""
        try:
            return self._open(data)
        except Rejected as exc:
            self.dropped[exc.reason] = self.dropped.get(exc.reason, 0) + 1
            raise

    def _open(self, data: bytes) -> tuple[bytes, Envelope]:
        if len(data) > self.max_size:
            raise Rejected("oversized", f"{len(data)} bytes > {self.max_size}")
        if len(data) < HEADER.size + TAG_SIZE:
            raise Rejected("malformed", "shorter than header and tag")
        if data[:2] != MAGIC or data[2] not in (VERSION, VERSION_PLANT):
            raise Rejected("malformed", "bad magic or version")
        plant_id: int | None
        if data[2] == VERSION:
            head = HEADER
            _magic, _version, _flags, session, seq, sent_at = HEADER.unpack_from(data, 0)
            plant_id = None
        else:
            head = HEADER_PLANT
            if len(data) < HEADER_PLANT.size + TAG_SIZE:
                raise Rejected("malformed", "shorter than header and tag")
            _magic, _version, flags, plant_id, session, seq, sent_at = \
                HEADER_PLANT.unpack_from(data, 0)
            if flags:
                raise Rejected("malformed", f"unknown flags {flags:#04x}")
        key = self.keys.key_of(plant_id)
        if key is None:
            raise Rejected(UNKNOWN_PLANT, "a datagram without a plant id, and no shared key"
                           if plant_id is None else f"no key for plant id {plant_id}",
                           plant_id)
        body, tag = data[:-TAG_SIZE], data[-TAG_SIZE:]
        if not hmac.compare_digest(tag, _tag(key, body)):
            raise Rejected("unauthenticated", "the tag does not verify", plant_id, session)
        if not abs(self._clock() - sent_at) <= self.window:      # also refuses NaN
            raise Rejected("out-of-window", f"sent_at {sent_at:.3f} is more than "
                                            f"{self.window:g} s from this clock", plant_id)
        if sent_at < self.not_before:
            raise Rejected("out-of-window", "sent before this receiver started", plant_id)
        sid = (plant_id, session)
        w = self._sessions.get(sid)
        if w is None:
            if sent_at <= self._floor.get(plant_id, -math.inf):
                raise Rejected("replayed", f"session {session:#x} is not remembered and seq "
                               f"{seq} is not newer than a forgotten session", plant_id)
            self._sessions[sid] = _Window(seq, sent_at)
            while len(self._sessions) > self.max_sessions:
                (old_plant, _), old = self._sessions.popitem(last=False)
                self._floor[old_plant] = max(self._floor.get(old_plant, -math.inf),
                                             old.newest)
        elif not w.accept(seq, sent_at):
            raise Rejected("replayed", f"session {session:#x} seq {seq}", plant_id)
        else:
            self._sessions.move_to_end(sid)
        return body[head.size:], Envelope(session, seq, sent_at, plant_id)
