"""The binary wire format (apmpc.loop.wire): lossless round trips, DecodeError on anything else."""

from __future__ import annotations

import itertools
import json
import math
import struct

import numpy as np
import pytest

from apmpc.loop import wire
from apmpc.loop.protocol import (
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

K = np.array([[2.39, 7.69, 136.5, 64.3]])
SCHEDULES = {
    "sample-and-hold": SampleAndHold([[1.5], [-2.0], [0.25]], [0.3, 0.1, 0.1]),
    "sample-and-hold-2in": SampleAndHold([[1.0, -1.0]], [0.2]),
    "grid-linear": GridTrajectory([0.0, 0.1, 0.25, 0.5], [[0.0], [1.0], [-1.0], [0.5]], "linear"),
    "grid-hold": GridTrajectory([0.0, 0.2, 0.4], [[1.0, 2.0], [3.0, 4.0], [5.0, 6.0]], "hold"),
    "local-continuous": LocalFeedback(K, None),
    "local-sampled": LocalFeedback(K, 0.05, duration=2.5),
}
RULES = {
    "report-at": ReportAt(1.25),
    "no-report": NoReport(),
    "relative-error": RelativeErrorRule([1.0, -0.5, 0.0, 2.0], 0.3, 0.01, max_interval=10.0),
    "relative-error-unbounded": RelativeErrorRule([0.5, 0.5], 0.1, 0.02),
    "prediction-error": PredictionErrorRule(0.25, [[1.0, 0.0, 0.1], [0.5, -0.2, 0.05]],
                                            np.diag([1.0, 2.0, 3.0]), 1.5e-3),
}
FALLBACKS = {"hold-last": HoldLast(), "local": LocalFeedback(K, 0.1)}
CERTIFICATE = {"pattern": 3, "costs": {"1": 3.16, "2": 3.17}, "cost": 3.17, "active": True,
               "intervals": [0.1, 0.2], "array": np.array([1.0, 2.0]), "int": np.int64(4),
               "float": np.float64(0.5)}


def _same_array(a, b):
    a, b = np.asarray(a), np.asarray(b)
    return a.shape == b.shape and np.array_equal(a, b)


def _same_schedule(a, b):
    if type(a) is not type(b):
        return False
    if isinstance(a, SampleAndHold):
        return _same_array(a.values, b.values) and _same_array(a.durations, b.durations)
    if isinstance(a, GridTrajectory):
        return (_same_array(a.times, b.times) and _same_array(a.values, b.values)
                and a.interpolation == b.interpolation)
    if isinstance(a, LocalFeedback):
        return _same_array(a.K, b.K) and a.period == b.period and a.duration == b.duration
    return isinstance(a, HoldLast)


def _same_rule(a, b):
    if type(a) is not type(b):
        return False
    if isinstance(a, ReportAt):
        return a.t == b.t
    if isinstance(a, RelativeErrorRule):
        return (_same_array(a.x_ref, b.x_ref) and a.sigma == b.sigma
                and a.check_period == b.check_period and a.max_interval == b.max_interval)
    if isinstance(a, PredictionErrorRule):
        return (_same_array(a.predicted, b.predicted) and _same_array(a.W, b.W)
                and a.check_period == b.check_period and a.threshold == b.threshold)
    return isinstance(a, NoReport)


@pytest.mark.parametrize("reason", ["initial", "scheduled", "event", "schedule-end", "retry"])
def test_state_report_round_trip(reason):
    """A StateReport survives encode/decode bit for bit, for every report reason."""
    msg = StateReport(seq=123456, t=12.345678901234, x=[1.0, -2.5e-17, np.pi, 1e300],
                      reason=reason)
    data = wire.encode(msg)
    assert data[:2] == wire.MAGIC and data[2] == wire.VERSION
    back = wire.decode(data)
    assert isinstance(back, StateReport)
    assert (back.seq, back.t, back.reason) == (msg.seq, msg.t, msg.reason)
    assert _same_array(back.x, msg.x)
    # header (16) + reason (1) + n (2) + 8 per float
    assert len(data) == 16 + 3 + 8 * msg.x.size


@pytest.mark.parametrize("certificate", [False, True])
@pytest.mark.parametrize("fallback", list(FALLBACKS))
@pytest.mark.parametrize("rule", list(RULES))
@pytest.mark.parametrize("schedule", list(SCHEDULES))
def test_control_packet_round_trip(schedule, rule, fallback, certificate):
    """Every schedule x next-report rule x fallback, with and without certificate, round-trips."""
    msg = ControlPacket(t=3.7, schedule=SCHEDULES[schedule], next_report=RULES[rule],
                        fallback=FALLBACKS[fallback], start=3.75 if certificate else None,
                        mode="local" if schedule.startswith("local") else "mpc",
                        certificate=CERTIFICATE, reply_to=41, seq=17)
    data = wire.encode(msg, include_certificate=certificate)
    back = wire.decode(data)
    assert isinstance(back, ControlPacket)
    assert (back.t, back.start, back.mode, back.reply_to, back.seq) == (
        msg.t, msg.start, msg.mode, msg.reply_to, msg.seq)
    assert _same_schedule(back.schedule, msg.schedule)
    assert _same_rule(back.next_report, msg.next_report)
    assert _same_schedule(back.fallback, msg.fallback)
    if certificate:
        expected = json.loads(json.dumps(CERTIFICATE, default=lambda o: o.tolist()
                                         if isinstance(o, np.ndarray) else o.item()))
        assert back.certificate == expected
    else:
        assert back.certificate == {}
        assert len(data) < len(wire.encode(msg, include_certificate=True))
    assert back.schedule_end == pytest.approx(msg.schedule_end)
    assert back.interval() == msg.interval()


def test_certificate_with_numpy_bool_is_encodable():
    """Certificates hold numpy scalars (e.g. terminal_active from a QP solution): numpy booleans
    must be JSON-encodable like numpy floats and integers."""
    msg = ControlPacket(t=0.0, schedule=SCHEDULES["sample-and-hold"],
                        next_report=ReportAt(0.1), certificate={"terminal_active": np.bool_(True)},
                        seq=0)
    back = wire.decode(wire.encode(msg, include_certificate=True))
    assert back.certificate == {"terminal_active": True}


def _valid_messages():
    yield wire.encode(StateReport(3, 0.3, [1.0, 2.0, 3.0, 4.0], "event"))
    for s, r, f in itertools.product(SCHEDULES.values(), RULES.values(), FALLBACKS.values()):
        pkt = ControlPacket(t=1.0, schedule=s, next_report=r, fallback=f, certificate={"a": 1},
                            reply_to=2, seq=5)
        yield wire.encode(pkt, include_certificate=True)


VALID = list(_valid_messages())


def test_every_truncation_raises_decode_error():
    """Each proper prefix of a valid message is refused with DecodeError."""
    for data in VALID[:: max(1, len(VALID) // 12)]:
        for k in range(len(data)):
            with pytest.raises(wire.DecodeError):
                wire.decode(data[:k])


def test_bad_magic_wrong_version_and_trailing_bytes_raise_decode_error():
    """Magic, version and message length are checked."""
    data = VALID[1]
    with pytest.raises(wire.DecodeError, match="magic"):
        wire.decode(b"XY" + data[2:])
    for version in (0, wire.VERSION + 1, 255):
        with pytest.raises(wire.DecodeError, match="version"):
            wire.decode(data[:2] + bytes([version]) + data[3:])
    with pytest.raises(wire.DecodeError, match="trailing"):
        wire.decode(data + b"\x00")
    with pytest.raises(wire.DecodeError):
        wire.decode(data[:3] + bytes([9]) + data[4:])        # unknown message type
    with pytest.raises(wire.DecodeError):
        wire.decode(b"")


def _packet_bytes(schedule, rule, fallback, *, mode=0, cert=None):
    """A packet laid out by hand (module docstring of apmpc.loop.wire), to craft invalid fields."""
    head = struct.pack("<2sBBId", wire.MAGIC, wire.VERSION, 2, 1, 0.0)
    body = struct.pack("<idBB", 0, math.nan, mode, 0 if cert is None else 1)
    body += schedule + rule + fallback
    if cert is not None:
        body += struct.pack("<I", len(cert)) + cert
    return head + body


_HOLD = struct.pack("<BHH", 1, 1, 1) + struct.pack("<dd", 1.0, 0.1)
_AT = struct.pack("<Bd", 1, 0.1)
_HOLDLAST = struct.pack("<B", 4)


def test_hand_built_packet_matches_the_encoder():
    """The hand-built layout used below is the documented one (so the crafted cases are valid
    except for the one field each of them changes)."""
    data = _packet_bytes(_HOLD, _AT, _HOLDLAST)
    msg = wire.decode(data)
    assert isinstance(msg.schedule, SampleAndHold) and isinstance(msg.fallback, HoldLast)
    assert msg.mode == "mpc" and msg.start is None


@pytest.mark.parametrize("case", [
    "mode byte 7", "interpolation byte 9", "HoldLast as the schedule",
    "SampleAndHold as the fallback", "certificate not a JSON object",
])
def test_decode_rejects_invalid_field_values(case):
    """Values outside the protocol are DecodeError, as the report reason byte already is: an
    unknown mode or interpolation, a fallback-only tag as the schedule (the plant would crash on
    schedule.length), a schedule tag as the fallback, a certificate that is not a dict."""
    grid = struct.pack("<BHHB", 2, 2, 1, 9) + struct.pack("<4d", 0.0, 0.1, 0.0, 1.0)
    data = {
        "mode byte 7": _packet_bytes(_HOLD, _AT, _HOLDLAST, mode=7),
        "interpolation byte 9": _packet_bytes(grid, _AT, _HOLDLAST),
        "HoldLast as the schedule": _packet_bytes(_HOLDLAST, _AT, _HOLDLAST),
        "SampleAndHold as the fallback": _packet_bytes(_HOLD, _AT, _HOLD),
        "certificate not a JSON object": _packet_bytes(_HOLD, _AT, _HOLDLAST, cert=b"[1, 2]"),
    }[case]
    with pytest.raises(wire.DecodeError):
        wire.decode(data)


def test_deeply_nested_certificate_raises_decode_error():
    """A hostile certificate (deeply nested JSON) must give DecodeError, not RecursionError."""
    data = _packet_bytes(_HOLD, _AT, _HOLDLAST, cert=b"[" * 100000)
    with pytest.raises(wire.DecodeError):
        wire.decode(data)


def test_fuzz_random_and_mutated_bytes_only_raise_decode_error():
    """Random bytes, random bodies behind a valid header, and bit-flipped or spliced valid
    messages either decode or raise DecodeError -- never anything else."""
    rng = np.random.default_rng(2024)
    header_r = VALID[0][:16]
    header_p = VALID[1][:16]
    decoded = 0
    for k in range(6000):
        kind = k % 4
        if kind == 0:
            data = rng.bytes(int(rng.integers(0, 64)))
        elif kind == 1:
            data = (header_r if k % 8 == 1 else header_p) + rng.bytes(int(rng.integers(0, 96)))
        elif kind == 2:
            arr = bytearray(VALID[int(rng.integers(len(VALID)))])
            for _ in range(int(rng.integers(1, 4))):
                arr[int(rng.integers(len(arr)))] = int(rng.integers(256))
            data = bytes(arr)
        else:
            a = VALID[int(rng.integers(len(VALID)))]
            b = VALID[int(rng.integers(len(VALID)))]
            data = a[:int(rng.integers(len(a) + 1))] + b[int(rng.integers(len(b) + 1)):]
        try:
            msg = wire.decode(data)
        except wire.DecodeError:
            continue
        decoded += 1
        assert isinstance(msg, StateReport | ControlPacket)
    assert decoded > 0          # the mutations are not all trivially rejected
