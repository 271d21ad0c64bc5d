"""The building blocks of the wire format: reading and writing fields, and the registries that
map a part's tag byte to its class.

A *part* of a message (a schedule, a fallback, a next-report rule) is encoded as one tag byte
followed by a body.  Each part class declares its tags (:attr:`Tagged.wire_tags`), writes its
body (:meth:`Tagged.encode`) and reads it back (:meth:`Tagged.decode`); a :class:`Registry`,
filled by decorating the classes with :meth:`Registry.register`, maps tags to classes.  The
message layout itself (header, field order) is in :mod:`apmpc.loop.wire`; this module knows
nothing about the protocol's classes.
"""

from __future__ import annotations

import math
import struct
from abc import ABC, abstractmethod
from collections.abc import Collection
from typing import Any, ClassVar, Generic, Self, TypeVar

import numpy as np

from ..errors import InputError


class DecodeError(ValueError):
    """The bytes are not a valid message of this protocol version."""


def pack_floats(a: np.ndarray) -> bytes:
    """The values of ``a`` as little-endian IEEE doubles, in C order."""
    return np.ascontiguousarray(a, dtype="<f8").tobytes()


def nan_if_none(v: float | None) -> float:
    """An optional float as a double (None -> NaN)."""
    return math.nan if v is None else float(v)


def none_if_nan(v: float) -> float | None:
    """The inverse of :func:`nan_if_none`."""
    return None if math.isnan(v) else v


def pack_optional_floats(a: np.ndarray | None) -> bytes:
    """An optional vector: its size u16 (0: None), then its values (:func:`pack_floats`); read
    back by :meth:`Reader.optional_floats`."""
    if a is None:
        return struct.pack("<H", 0)
    return struct.pack("<H", a.size) + pack_floats(a)


class Reader:
    """Reads a message field by field from ``offset`` on; every read past the end raises
    :class:`DecodeError` ("message truncated")."""

    def __init__(self, data: bytes, offset: int):
        self.data = data
        self.pos = offset

    def _take(self, size: int) -> int:
        if self.pos + size > len(self.data):
            raise DecodeError("message truncated")
        start = self.pos
        self.pos += size
        return start

    def unpack(self, fmt: str) -> tuple[Any, ...]:
        """The fields of the :mod:`struct` format ``fmt`` at the current position."""
        return struct.unpack_from(fmt, self.data, self._take(struct.calcsize(fmt)))

    def floats(self, count: int) -> np.ndarray:
        """``count`` little-endian doubles, as a new float array."""
        start = self._take(8 * count)
        return np.frombuffer(self.data, dtype="<f8", count=count, offset=start).astype(float)

    def optional_floats(self) -> np.ndarray | None:
        """An optional vector written by :func:`pack_optional_floats` (None for size 0)."""
        (size,) = self.unpack("<H")
        return self.floats(size) if size else None

    def raw(self, size: int) -> bytes:
        """The next ``size`` bytes."""
        start = self._take(size)
        return self.data[start:start + size]


class Tagged(ABC):
    """A part of a message with its own tag byte and body.

    Attributes
    ----------
    wire_tags : tuple of int
        Every tag the class is decoded from (0-255, unique within its registry); the first is
        the one :attr:`wire_tag` gives unless the class overrides it.
    """

    wire_tags: ClassVar[tuple[int, ...]]

    @property
    def wire_tag(self) -> int:
        """The tag this part is encoded with."""
        return self.wire_tags[0]

    @abstractmethod
    def encode(self) -> bytes:
        """The body of this part (without its tag)."""

    @classmethod
    @abstractmethod
    def decode(cls, r: Reader, tag: int) -> Self:
        """Read a body encoded with ``tag`` (one of :attr:`wire_tags`); raises
        :class:`DecodeError` on an invalid one."""


class Bodiless:
    """A part with no fields (a fallback or rule named by its tag alone): an empty body, no
    problem for any plant, and a fresh instance when decoded."""

    def problem(self, n: int, m: int, laws: Collection[str] = ()) -> str | None:
        """None: nothing to check."""
        return None

    def encode(self) -> bytes:
        """No body."""
        return b""

    @classmethod
    def decode(cls, r: Reader, tag: int) -> Self:
        """Nothing to read."""
        return cls()


T = TypeVar("T", bound=Tagged)
R = TypeVar("R", bound=Tagged)


class Registry(Generic[T]):
    """Tags -> classes for one kind of message part (all subclasses of ``base``).

    Parameters
    ----------
    what : str
        The part's name in error messages ("schedule", "next-report rule").
    base : type
        The class every registered class derives from.
    """

    def __init__(self, what: str, base: type[T]):
        self.what = what
        self.base = base
        self._classes: dict[int, type[T]] = {}

    def register(self, cls: type[T]) -> type[T]:
        """Register ``cls`` under its :attr:`~Tagged.wire_tags` (a class decorator).

        Raises
        ------
        TypeError
            ``cls`` does not derive from the registry's base.
        ValueError
            One of its tags is out of range or already taken by another class.
        """
        if not issubclass(cls, self.base):
            raise TypeError(f"a {self.what} must derive from {self.base.__name__}")
        for tag in cls.wire_tags:
            if not 0 <= tag <= 255:
                raise InputError(f"{self.what} tag {tag} is not a byte",
                                 key=f"{cls.__name__}.wire_tags", source="argument")
            if self._classes.get(tag, cls) is not cls:
                raise InputError(f"{self.what} tag {tag} is taken by "
                                 f"{self._classes[tag].__name__}",
                                 key=f"{cls.__name__}.wire_tags", source="argument")
        for tag in cls.wire_tags:
            self._classes[tag] = cls
        return cls

    def unregister(self, cls: type[T]) -> None:
        """Remove ``cls`` and its tags."""
        for tag in cls.wire_tags:
            if self._classes.get(tag) is cls:
                del self._classes[tag]

    def classes(self) -> dict[int, type[T]]:
        """The registered classes by tag."""
        return dict(self._classes)

    def tags(self, role: type) -> frozenset[int]:
        """The tags whose classes may stand where a ``role`` is expected (e.g. the tags allowed
        as a packet's schedule and as its fallback)."""
        return frozenset(tag for tag, cls in self._classes.items() if issubclass(cls, role))

    def encode(self, part: T) -> bytes:
        """Tag byte and body of ``part``; TypeError for an unregistered class."""
        if type(part) not in self._classes.values():
            raise TypeError(f"cannot encode {self.what} {type(part).__name__}")
        return struct.pack("<B", part.wire_tag) + part.encode()

    def decode(self, r: Reader, role: type[R]) -> R:
        """Read a tagged part that must be a ``role`` (a subclass of the base, or the base)."""
        (tag,) = r.unpack("<B")
        cls = self._classes.get(tag)
        if cls is None:
            raise DecodeError(f"unknown {self.what} tag {tag}")
        if not issubclass(cls, role):
            raise DecodeError(f"{self.what} tag {tag} is not allowed here")
        return cls.decode(r, tag)
