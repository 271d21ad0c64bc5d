"""A compact, versioned binary encoding of StateReport and ControlPacket (no pickle).

Layout (little endian)::

    header   : magic b"AP", version u8, type u8 (1 report, 2 packet), seq u32, t f64
    report   : reason u8 (bits 0-2: the reason, bits 3-6: the plant's faults), n u16, x f64[n]
    packet   : reply_to i32, start f64 (NaN: = t), mode u8, flags u8,
               schedule (tag u8 + body), next_report (tag u8 + body), fallback (tag u8 + body),
               [certificate: u32 length + UTF-8 JSON, when flags & 1]

A tagged part is encoded by its own class (``encode``/``decode`` of the classes in
:mod:`apmpc.loop.protocol`), found by tag in :data:`~apmpc.loop.protocol.SCHEDULES` (schedule and
fallback: 1 SampleAndHold, 2 GridTrajectory, 3 LocalFeedback with K, 5 LocalFeedback with a named
law, 6 and 7 the same with a setpoint offset (x_ref, u_ref) -- as schedule; 3, 4 HoldLast, 5, 6, 7
-- as fallback) and :data:`~apmpc.loop.protocol.NEXT_REPORTS` (1 ReportAt, 2 NoReport,
3 RelativeErrorRule, 4 PredictionErrorRule, 5 RelativeErrorRule with an origin or a deadline,
6 PredictionErrorRule with a deadline).  A message without setpoint offsets or deadlines uses
only the tags of version 1's first release, byte for byte.

Floats are IEEE doubles.  The ledger counts ``len(encode(msg))`` bytes per message, so byte
counts are those of a real datagram (without transport headers or authentication tags).
Certificates stay with the controller's decision log unless ``include_certificate=True``.
"""

from __future__ import annotations

import json
import struct
from typing import Any

from .._json import json_default
from .codec import DecodeError, Reader, nan_if_none, none_if_nan, pack_floats
from .faults import fault_bits, faults_of_bits
from .protocol import (
    NEXT_REPORTS,
    SCHEDULES,
    ControlPacket,
    Fallback,
    NextReport,
    Schedule,
    StateReport,
)

__all__ = ["MAGIC", "VERSION", "DecodeError", "decode", "encode"]

MAGIC = b"AP"
VERSION = 1
_HEADER = struct.Struct("<2sBBId")
_REASONS = ("initial", "scheduled", "event", "schedule-end", "retry")
_REASON_BITS = 3


def encode(msg: StateReport | ControlPacket, *, include_certificate: bool = False) -> bytes:
    """The datagram payload of a message."""
    if isinstance(msg, StateReport):
        head = _HEADER.pack(MAGIC, VERSION, 1, msg.seq & 0xFFFFFFFF, msg.t)
        reason = _REASONS.index(msg.reason) if msg.reason in _REASONS else 1
        reason |= fault_bits(msg.faults) << _REASON_BITS
        return head + struct.pack("<BH", reason, msg.x.size) + pack_floats(msg.x)
    if isinstance(msg, ControlPacket):
        head = _HEADER.pack(MAGIC, VERSION, 2, max(msg.seq, 0) & 0xFFFFFFFF, msg.t)
        flags = 1 if include_certificate else 0
        body = struct.pack("<idBB", msg.reply_to, nan_if_none(msg.start),
                           0 if msg.mode == "mpc" else 1, flags)
        body += SCHEDULES.encode(msg.schedule) + NEXT_REPORTS.encode(msg.next_report)
        body += SCHEDULES.encode(msg.fallback)
        if include_certificate:
            cert = json.dumps(msg.certificate, default=json_default).encode()
            body += struct.pack("<I", len(cert)) + cert
        return head + body
    raise TypeError(f"cannot encode {type(msg).__name__}")


def decode(data: bytes) -> StateReport | ControlPacket:
    """Parse a datagram payload; raises :class:`DecodeError` on anything malformed."""
    if len(data) < _HEADER.size:
        raise DecodeError("message shorter than the header")
    magic, version, kind, seq, t = _HEADER.unpack_from(data, 0)
    if magic != MAGIC:
        raise DecodeError("bad magic")
    if version != VERSION:
        raise DecodeError(f"unsupported protocol version {version}")
    r = Reader(data, _HEADER.size)
    if kind == 1:
        byte, n = r.unpack("<BH")
        reason = byte & ((1 << _REASON_BITS) - 1)
        if reason >= len(_REASONS):
            raise DecodeError("bad report reason")
        try:
            faults = faults_of_bits(byte >> _REASON_BITS)
        except ValueError as exc:
            raise DecodeError(str(exc)) from None
        msg: StateReport | ControlPacket = StateReport(seq, t, r.floats(n), _REASONS[reason],
                                                       faults)
    elif kind == 2:
        reply_to, start, mode, flags = r.unpack("<idBB")
        if mode > 1 or flags > 1:
            raise DecodeError("bad mode or flags")
        schedule = SCHEDULES.decode(r, Schedule)
        rule = NEXT_REPORTS.decode(r, NextReport)
        fallback = SCHEDULES.decode(r, Fallback)
        cert: dict[str, Any] = {}
        if flags & 1:
            (size,) = r.unpack("<I")
            try:
                cert = json.loads(r.raw(size))
            except (ValueError, RecursionError) as exc:
                raise DecodeError("bad certificate") from exc
            if not isinstance(cert, dict):
                raise DecodeError("the certificate must be a JSON object")
        msg = ControlPacket(t=t, schedule=schedule, next_report=rule, fallback=fallback,
                            start=none_if_nan(start),
                            mode="mpc" if mode == 0 else "local", certificate=cert,
                            reply_to=reply_to, seq=seq)
    else:
        raise DecodeError(f"unknown message type {kind}")
    if r.pos != len(data):
        raise DecodeError("trailing bytes")
    return msg

