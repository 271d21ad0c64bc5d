"""A compact, versioned binary encoding of StateReport and ControlPacket (no pickle).

Layout (little endian)::

    header   : magic b"AP", version u8, type u8 (1 report, 2 packet), seq u32, t f64
    report   : reason u8, n u16, x f64[n]
    packet   : reply_to i32, start f64 (NaN: = t), mode u8, flags u8,
               schedule (tag u8 + body), next_report (tag u8 + body), fallback (tag u8 + body),
               [certificate: u32 length + UTF-8 JSON, when flags & 1]

Floats are IEEE doubles.  The ledger counts ``len(encode(msg))`` bytes per message, so byte
counts are those of a real datagram (without transport headers or authentication tags).
Certificates stay with the controller's decision log unless ``include_certificate=True``.
"""

from __future__ import annotations

import json
import math
import struct
from typing import Any

import numpy as np

from .._json import json_default
from .protocol import (
    ControlPacket,
    GridTrajectory,
    HoldLast,
    LocalFeedback,
    NoReport,
    PredictionErrorRule,
    RelativeErrorRule,
    ReportAt,
    SampleAndHold,
    StateReport,
)

MAGIC = b"AP"
VERSION = 1
_HEADER = struct.Struct("<2sBBId")
_REASONS = ("initial", "scheduled", "event", "schedule-end", "retry")


class DecodeError(ValueError):
    """The bytes are not a valid message of this protocol version."""


def _floats(a: np.ndarray) -> bytes:
    return np.ascontiguousarray(a, dtype="<f8").tobytes()


class _Reader:
    def __init__(self, data: bytes, offset: int):
        self.data = data
        self.pos = offset

    def unpack(self, fmt: str) -> tuple:
        s = struct.calcsize(fmt)
        if self.pos + s > len(self.data):
            raise DecodeError("message truncated")
        out = struct.unpack_from(fmt, self.data, self.pos)
        self.pos += s
        return out

    def floats(self, count: int) -> np.ndarray:
        s = 8 * count
        if self.pos + s > len(self.data):
            raise DecodeError("message truncated")
        out = np.frombuffer(self.data, dtype="<f8", count=count, offset=self.pos).astype(float)
        self.pos += s
        return out


def _nan_if_none(v: float | None) -> float:
    return math.nan if v is None else float(v)


def _encode_schedule(s: object) -> bytes:
    if isinstance(s, SampleAndHold):
        N, m = s.values.shape
        return struct.pack("<BHH", 1, N, m) + _floats(s.values) + _floats(s.durations)
    if isinstance(s, GridTrajectory):
        K, m = s.values.shape
        interp = 0 if s.interpolation == "linear" else 1
        return struct.pack("<BHHB", 2, K, m, interp) + _floats(s.times) + _floats(s.values)
    if isinstance(s, LocalFeedback) and s.law is not None:
        name = s.law.encode()
        return (struct.pack("<BH", 5, len(name)) + name
                + struct.pack("<dd", _nan_if_none(s.period), s.duration))
    if isinstance(s, LocalFeedback):
        m, n = s.K.shape
        return (struct.pack("<BHH", 3, m, n) + _floats(s.K)
                + struct.pack("<dd", _nan_if_none(s.period), s.duration))
    if isinstance(s, HoldLast):
        return struct.pack("<B", 4)
    raise TypeError(f"cannot encode schedule {type(s).__name__}")


def _decode_schedule(r: _Reader, allowed: tuple[int, ...]) -> Any:
    (tag,) = r.unpack("<B")
    if tag not in allowed:
        raise DecodeError(f"schedule tag {tag} is not allowed here")
    if tag == 1:
        N, m = r.unpack("<HH")
        values = r.floats(N * m).reshape(N, m)
        return SampleAndHold(values, r.floats(N))
    if tag == 2:
        K, m, interp = r.unpack("<HHB")
        if interp > 1:
            raise DecodeError("bad interpolation code")
        times = r.floats(K)
        return GridTrajectory(times, r.floats(K * m).reshape(K, m),
                              "linear" if interp == 0 else "hold")
    if tag == 3:
        m, n = r.unpack("<HH")
        K = r.floats(m * n).reshape(m, n)
        period, duration = r.unpack("<dd")
        return LocalFeedback(K, None if math.isnan(period) else period, duration)
    if tag == 4:
        return HoldLast()
    if tag == 5:
        (size,) = r.unpack("<H")
        if r.pos + size > len(r.data):
            raise DecodeError("message truncated")
        try:
            name = r.data[r.pos:r.pos + size].decode()
        except UnicodeDecodeError as exc:
            raise DecodeError("bad local-law name") from exc
        r.pos += size
        period, duration = r.unpack("<dd")
        return LocalFeedback(None, None if math.isnan(period) else period, duration, law=name)
    raise DecodeError(f"unknown schedule tag {tag}")


def _encode_rule(rule: object) -> bytes:
    if isinstance(rule, ReportAt):
        return struct.pack("<Bd", 1, rule.t)
    if isinstance(rule, NoReport):
        return struct.pack("<B", 2)
    if isinstance(rule, RelativeErrorRule):
        return (struct.pack("<BH", 3, rule.x_ref.size) + _floats(rule.x_ref)
                + struct.pack("<ddd", rule.sigma, rule.check_period, rule.max_interval))
    if isinstance(rule, PredictionErrorRule):
        M, n = rule.predicted.shape
        return (struct.pack("<BHH", 4, M, n) + _floats(rule.predicted) + _floats(rule.W)
                + struct.pack("<dd", rule.check_period, rule.threshold))
    raise TypeError(f"cannot encode next-report rule {type(rule).__name__}")


def _decode_rule(r: _Reader) -> Any:
    (tag,) = r.unpack("<B")
    if tag == 1:
        return ReportAt(r.unpack("<d")[0])
    if tag == 2:
        return NoReport()
    if tag == 3:
        (n,) = r.unpack("<H")
        x_ref = r.floats(n)
        sigma, check, max_interval = r.unpack("<ddd")
        return RelativeErrorRule(x_ref, sigma, check, max_interval)
    if tag == 4:
        M, n = r.unpack("<HH")
        predicted = r.floats(M * n).reshape(M, n)
        W = r.floats(n * n).reshape(n, n)
        check, threshold = r.unpack("<dd")
        return PredictionErrorRule(check, predicted, W, threshold)
    raise DecodeError(f"unknown next-report tag {tag}")


def encode(msg: StateReport | ControlPacket, *, include_certificate: bool = False) -> bytes:
    """The datagram payload of a message."""
    if isinstance(msg, StateReport):
        head = _HEADER.pack(MAGIC, VERSION, 1, msg.seq & 0xFFFFFFFF, msg.t)
        reason = _REASONS.index(msg.reason) if msg.reason in _REASONS else 1
        return head + struct.pack("<BH", reason, msg.x.size) + _floats(msg.x)
    if isinstance(msg, ControlPacket):
        head = _HEADER.pack(MAGIC, VERSION, 2, max(msg.seq, 0) & 0xFFFFFFFF, msg.t)
        flags = 1 if include_certificate else 0
        body = struct.pack("<idBB", msg.reply_to, _nan_if_none(msg.start),
                           0 if msg.mode == "mpc" else 1, flags)
        body += _encode_schedule(msg.schedule) + _encode_rule(msg.next_report)
        body += _encode_schedule(msg.fallback)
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
    r = _Reader(data, _HEADER.size)
    if kind == 1:
        reason, n = r.unpack("<BH")
        if reason >= len(_REASONS):
            raise DecodeError("bad report reason")
        msg: StateReport | ControlPacket = StateReport(seq, t, r.floats(n), _REASONS[reason])
    elif kind == 2:
        reply_to, start, mode, flags = r.unpack("<idBB")
        if mode > 1 or flags > 1:
            raise DecodeError("bad mode or flags")
        schedule = _decode_schedule(r, (1, 2, 3, 5))
        rule = _decode_rule(r)
        fallback = _decode_schedule(r, (3, 4, 5))
        cert: dict[str, Any] = {}
        if flags & 1:
            (size,) = r.unpack("<I")
            if r.pos + size > len(data):
                raise DecodeError("message truncated")
            try:
                cert = json.loads(data[r.pos:r.pos + size])
            except (ValueError, RecursionError) as exc:
                raise DecodeError("bad certificate") from exc
            if not isinstance(cert, dict):
                raise DecodeError("the certificate must be a JSON object")
            r.pos += size
        msg = ControlPacket(t=t, schedule=schedule, next_report=rule, fallback=fallback,
                            start=None if math.isnan(start) else start,
                            mode="mpc" if mode == 0 else "local", certificate=cert,
                            reply_to=reply_to, seq=seq)
    else:
        raise DecodeError(f"unknown message type {kind}")
    if r.pos != len(data):
        raise DecodeError("trailing bytes")
    return msg

