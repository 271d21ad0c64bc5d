"""The protocol's schedules and next-report rules as classes (apmpc.loop.protocol): one registry
of wire tags, bytes identical to the wire format before the classes carried their own codecs, and
a new rule added as one class plus its registration."""

from __future__ import annotations

import dataclasses
import math
import struct
from collections.abc import Collection, Iterator
from dataclasses import dataclass
from typing import Self

import numpy as np
import pytest

from apmpc.loop import wire
from apmpc.loop.codec import Reader
from apmpc.loop.controller_node import ControllerNode
from apmpc.loop.ledger import Ledger
from apmpc.loop.plant_node import PlantNode
from apmpc.loop.protocol import (
    NEXT_REPORTS,
    SCHEDULES,
    ControlPacket,
    EventRule,
    Fallback,
    GridTrajectory,
    HoldLast,
    LocalFeedback,
    NextReport,
    NoReport,
    PredictionErrorRule,
    RelativeErrorRule,
    ReportAt,
    SampleAndHold,
    Schedule,
    StateReport,
    packet_problem,
)

K = np.array([[2.0, -0.5, 1.25]])
HOLD = SampleAndHold([[1.5], [-2.0]], [0.3, 0.1])
SCHEDULE_EXAMPLES = {
    "SampleAndHold": HOLD,
    "GridTrajectory-linear": GridTrajectory([0.0, 0.1, 0.25], [[0.0], [1.0], [-1.0]], "linear"),
    "GridTrajectory-hold": GridTrajectory([0.0, 0.2], [[1.0, 2.0], [3.0, 4.0]], "hold"),
    "LocalFeedback-K": LocalFeedback(K, 0.05, duration=2.5),
    "LocalFeedback-K-continuous": LocalFeedback(K, None),
    "LocalFeedback-law": LocalFeedback(None, 0.1, duration=1.0, law="sat"),
}
RULE_EXAMPLES = {
    "ReportAt": ReportAt(1.25),
    "NoReport": NoReport(),
    "RelativeErrorRule": RelativeErrorRule([1.0, -0.5, 0.0], 0.3, 0.01, max_interval=10.0),
    "RelativeErrorRule-unbounded": RelativeErrorRule([0.5, 0.5], 0.1, 0.02),
    "PredictionErrorRule": PredictionErrorRule(0.25, [[1.0, 0.0, 0.1], [0.5, -0.2, 0.05]],
                                               np.diag([1.0, 2.0, 3.0]), 1.5e-3),
}
FALLBACK_EXAMPLES = {
    "HoldLast": HoldLast(),
    "LocalFeedback-K": LocalFeedback(K, 0.1),
    "LocalFeedback-law": LocalFeedback(None, None, law="sat"),
}


def _packet(**kw) -> ControlPacket:
    return ControlPacket(**{"t": 0.5, "schedule": HOLD, "next_report": ReportAt(0.75),
                            "reply_to": 3, "seq": 4, **kw})


def _golden_messages() -> dict[str, tuple[StateReport | ControlPacket, bool]]:
    out: dict[str, tuple[StateReport | ControlPacket, bool]] = {}
    for k, s in SCHEDULE_EXAMPLES.items():
        out["schedule/" + k] = (_packet(schedule=s), False)
    for k, r in RULE_EXAMPLES.items():
        out["rule/" + k] = (_packet(next_report=r), False)
    for k, f in FALLBACK_EXAMPLES.items():
        out["fallback/" + k] = (_packet(next_report=NoReport(), fallback=f, start=0.6,
                                        mode="local"), False)
    out["report"] = (StateReport(7, 1.5, [1.0, 2.0, 3.0], "event"), False)
    out["certificate"] = (_packet(certificate={"a": 1, "b": [0.5]}), True)
    return out


#: wire.encode of _golden_messages(), recorded with the wire format as it was before the
#: schedules and rules carried their own codecs (isinstance ladders and integer tags in wire.py).
GOLDEN = {
    "schedule/SampleAndHold": (
        "4150010204000000000000000000e03f03000000000000000000f87f000001020001000000000000"
        "00f83f00000000000000c0333333333333d33f9a9999999999b93f01000000000000e83f04"
    ),
    "schedule/GridTrajectory-linear": (
        "4150010204000000000000000000e03f03000000000000000000f87f000002030001000000000000"
        "000000009a9999999999b93f000000000000d03f0000000000000000000000000000f03f00000000"
        "0000f0bf01000000000000e83f04"
    ),
    "schedule/GridTrajectory-hold": (
        "4150010204000000000000000000e03f03000000000000000000f87f000002020002000100000000"
        "000000009a9999999999c93f000000000000f03f0000000000000040000000000000084000000000"
        "0000104001000000000000e83f04"
    ),
    "schedule/LocalFeedback-K": (
        "4150010204000000000000000000e03f03000000000000000000f87f000003010003000000000000"
        "000040000000000000e0bf000000000000f43f9a9999999999a93f00000000000004400100000000"
        "0000e83f04"
    ),
    "schedule/LocalFeedback-K-continuous": (
        "4150010204000000000000000000e03f03000000000000000000f87f000003010003000000000000"
        "000040000000000000e0bf000000000000f43f000000000000f87f000000000000f07f0100000000"
        "0000e83f04"
    ),
    "schedule/LocalFeedback-law": (
        "4150010204000000000000000000e03f03000000000000000000f87f00000503007361749a999999"
        "9999b93f000000000000f03f01000000000000e83f04"
    ),
    "rule/ReportAt": (
        "4150010204000000000000000000e03f03000000000000000000f87f000001020001000000000000"
        "00f83f00000000000000c0333333333333d33f9a9999999999b93f01000000000000f43f04"
    ),
    "rule/NoReport": (
        "4150010204000000000000000000e03f03000000000000000000f87f000001020001000000000000"
        "00f83f00000000000000c0333333333333d33f9a9999999999b93f0204"
    ),
    "rule/RelativeErrorRule": (
        "4150010204000000000000000000e03f03000000000000000000f87f000001020001000000000000"
        "00f83f00000000000000c0333333333333d33f9a9999999999b93f030300000000000000f03f0000"
        "00000000e0bf0000000000000000333333333333d33f7b14ae47e17a843f000000000000244004"
    ),
    "rule/RelativeErrorRule-unbounded": (
        "4150010204000000000000000000e03f03000000000000000000f87f000001020001000000000000"
        "00f83f00000000000000c0333333333333d33f9a9999999999b93f030200000000000000e03f0000"
        "00000000e03f9a9999999999b93f7b14ae47e17a943f000000000000f07f04"
    ),
    "rule/PredictionErrorRule": (
        "4150010204000000000000000000e03f03000000000000000000f87f000001020001000000000000"
        "00f83f00000000000000c0333333333333d33f9a9999999999b93f0402000300000000000000f03f"
        "00000000000000009a9999999999b93f000000000000e03f9a9999999999c9bf9a9999999999a93f"
        "000000000000f03f0000000000000000000000000000000000000000000000000000000000000040"
        "0000000000000000000000000000000000000000000000000000000000000840000000000000d03f"
        "fa7e6abc7493583f04"
    ),
    "fallback/HoldLast": (
        "4150010204000000000000000000e03f03000000333333333333e33f010001020001000000000000"
        "00f83f00000000000000c0333333333333d33f9a9999999999b93f0204"
    ),
    "fallback/LocalFeedback-K": (
        "4150010204000000000000000000e03f03000000333333333333e33f010001020001000000000000"
        "00f83f00000000000000c0333333333333d33f9a9999999999b93f02030100030000000000000000"
        "40000000000000e0bf000000000000f43f9a9999999999b93f000000000000f07f"
    ),
    "fallback/LocalFeedback-law": (
        "4150010204000000000000000000e03f03000000333333333333e33f010001020001000000000000"
        "00f83f00000000000000c0333333333333d33f9a9999999999b93f02050300736174000000000000"
        "f87f000000000000f07f"
    ),
    "report": (
        "4150010107000000000000000000f83f020300000000000000f03f00000000000000400000000000"
        "000840"
    ),
    "certificate": (
        "4150010204000000000000000000e03f03000000000000000000f87f000101020001000000000000"
        "00f83f00000000000000c0333333333333d33f9a9999999999b93f01000000000000e83f04140000"
        "007b2261223a20312c202262223a205b302e355d7d"
    ),
}


# ---- (a) the registry --------------------------------------------------------------------


def _examples() -> Iterator[Schedule | Fallback | NextReport]:
    yield from SCHEDULE_EXAMPLES.values()
    yield from RULE_EXAMPLES.values()
    yield from FALLBACK_EXAMPLES.values()


def test_the_registries_hold_the_tags_of_the_protocol() -> None:
    """Tags as in the wire format: schedules 1-3, 5 (and 3, 4, 5 as fallback), rules 1-4, and
    the setpoint extensions (schedules 6, 7: local feedback with an offset; rules 5, 6: with an
    origin or a deadline) and the output-feedback one (rule 7: an absolute term); each tag
    belongs to one class and every class lists its own tags."""
    assert {t: c.__name__ for t, c in SCHEDULES.classes().items()} == {
        1: "SampleAndHold", 2: "GridTrajectory", 3: "LocalFeedback", 4: "HoldLast",
        5: "LocalFeedback", 6: "LocalFeedback", 7: "LocalFeedback"}
    assert {t: c.__name__ for t, c in NEXT_REPORTS.classes().items()} == {
        1: "ReportAt", 2: "NoReport", 3: "RelativeErrorRule", 4: "PredictionErrorRule",
        5: "RelativeErrorRule", 6: "PredictionErrorRule", 7: "RelativeErrorRule"}
    assert SCHEDULES.tags(Schedule) == {1, 2, 3, 5, 6, 7}
    assert SCHEDULES.tags(Fallback) == {3, 4, 5, 6, 7}
    assert NEXT_REPORTS.tags(NextReport) == {1, 2, 3, 4, 5, 6, 7}
    for registry in (SCHEDULES, NEXT_REPORTS):
        classes = set(registry.classes().values())
        tags = [tag for cls in classes for tag in cls.wire_tags]
        assert len(tags) == len(set(tags))
        assert all(registry.classes()[tag] is cls for cls in classes for tag in cls.wire_tags)
    assert LocalFeedback(K).wire_tag == 3 and LocalFeedback(None, law="sat").wire_tag == 5
    assert LocalFeedback(K, u_ref=[1.0]).wire_tag == 6
    assert LocalFeedback(None, law="sat", x_ref=[0.0, 1.0, 2.0]).wire_tag == 7
    assert RelativeErrorRule([1.0], 0.1, 0.1, origin=[0.5]).wire_tag == 5
    assert RelativeErrorRule([1.0], 0.1, 0.1, deadline=2.0).wire_tag == 5
    assert RelativeErrorRule([1.0], 0.1, 0.1).wire_tag == 3
    assert PredictionErrorRule(0.1, [[1.0]], [[1.0]], 1.0, deadline=2.0).wire_tag == 6


def test_every_registered_class_round_trips_through_the_wire() -> None:
    """Each registered class has an example here, in every place it is allowed (schedule,
    fallback, rule), and decode(encode(.)) gives the same class and the same bytes."""
    covered: set[type] = set()
    for part in _examples():
        covered.add(type(part))
        packets = []
        if isinstance(part, Schedule):
            packets.append(_packet(schedule=part))
        if isinstance(part, Fallback):
            packets.append(_packet(fallback=part))
        if isinstance(part, NextReport):
            packets.append(_packet(next_report=part))
        assert packets
        for pkt in packets:
            data = wire.encode(pkt)
            back = wire.decode(data)
            assert isinstance(back, ControlPacket)
            for name in ("schedule", "fallback", "next_report"):
                assert type(getattr(back, name)) is type(getattr(pkt, name))
            assert wire.encode(back) == data
    registered = set(SCHEDULES.classes().values()) | set(NEXT_REPORTS.classes().values())
    assert registered <= covered, sorted(c.__name__ for c in registered - covered)


def test_registering_a_taken_tag_or_a_foreign_class_is_refused() -> None:
    """A second class cannot take a tag, and a rule cannot be registered as a schedule."""

    @dataclass(frozen=True)
    class Clash(NoReport):
        wire_tags = (1,)

    with pytest.raises(ValueError, match="taken by ReportAt"):
        NEXT_REPORTS.register(Clash)
    with pytest.raises(TypeError, match="must derive from InputPlan"):
        SCHEDULES.register(Clash)  # type: ignore[arg-type]
    assert NEXT_REPORTS.classes()[1] is ReportAt


def test_an_unregistered_class_is_neither_encoded_nor_decoded() -> None:
    """TypeError when encoding a part of no registered class; DecodeError on an unknown tag and
    on a tag that is not allowed in its place."""

    @dataclass(frozen=True)
    class Unknown(NoReport):
        wire_tags = (99,)

    with pytest.raises(TypeError, match="cannot encode next-report rule Unknown"):
        wire.encode(_packet(next_report=Unknown()))
    schedule_at = 16 + 14                       # header, then reply_to, start, mode, flags
    rule_at = schedule_at + 1 + 4 + 8 * 4       # after HOLD: tag, N and m, 2 values, 2 times
    data = bytearray(wire.encode(_packet(next_report=NoReport())))
    assert (data[schedule_at], data[rule_at]) == (1, 2)
    data[rule_at] = 99
    with pytest.raises(wire.DecodeError, match="unknown next-report rule tag 99"):
        wire.decode(bytes(data))
    data[rule_at], data[schedule_at] = 2, 4     # HoldLast as the schedule
    with pytest.raises(wire.DecodeError, match="schedule tag 4 is not allowed here"):
        wire.decode(bytes(data))


# ---- (b) golden bytes ----------------------------------------------------------------------


@pytest.mark.parametrize("name", list(GOLDEN))
def test_bytes_on_the_wire_are_those_of_the_former_encoder(name: str) -> None:
    """The encoding of one message of each schedule, fallback and rule kind is byte for byte
    the one recorded before the restructuring (the ledger counts these bytes)."""
    msg, certificate = _golden_messages()[name]
    data = wire.encode(msg, include_certificate=certificate)
    assert data.hex() == "".join(GOLDEN[name])
    assert wire.encode(wire.decode(data), include_certificate=certificate) == data


# ---- (b') the setpoint extensions: new tags, old bytes kept ------------------------------------

EXTENSION_EXAMPLES: dict[str, ControlPacket] = {
    "schedule/LocalFeedback-K-offset": _packet(schedule=LocalFeedback(
        K, 0.05, duration=2.5, x_ref=[1.0, 0.0, -1.0], u_ref=[0.5])),
    "schedule/LocalFeedback-law-offset": _packet(schedule=LocalFeedback(
        None, 0.1, duration=1.0, law="sat", u_ref=[0.25])),
    "rule/RelativeErrorRule-origin": _packet(next_report=RelativeErrorRule(
        [1.0, -0.5, 0.0], 0.3, 0.01, max_interval=10.0, origin=[0.5, 0.5, 0.5])),
    "rule/RelativeErrorRule-deadline": _packet(next_report=RelativeErrorRule(
        [0.5, 0.5], 0.1, 0.02, deadline=3.0)),
    "rule/PredictionErrorRule-deadline": _packet(next_report=PredictionErrorRule(
        0.25, [[1.0, 0.0, 0.1], [0.5, -0.2, 0.05]], np.diag([1.0, 2.0, 3.0]), 1.5e-3,
        deadline=0.75)),
}
#: wire.encode of EXTENSION_EXAMPLES, recorded when the setpoint extensions were added: the
#: body of the thesis's variant (the golden bytes above) followed by the new fields.
EXTENSION_GOLDEN = {
    "schedule/LocalFeedback-K-offset": (
        "4150010204000000000000000000e03f03000000000000000000f87f000006010003000000000000"
        "000040000000000000e0bf000000000000f43f9a9999999999a93f00000000000004400300000000"
        "000000f03f0000000000000000000000000000f0bf0100000000000000e03f01000000000000e83f"
        "04"
    ),
    "schedule/LocalFeedback-law-offset": (
        "4150010204000000000000000000e03f03000000000000000000f87f00000703007361749a999999"
        "9999b93f000000000000f03f00000100000000000000d03f01000000000000e83f04"
    ),
    "rule/RelativeErrorRule-origin": (
        "4150010204000000000000000000e03f03000000000000000000f87f000001020001000000000000"
        "00f83f00000000000000c0333333333333d33f9a9999999999b93f050300000000000000f03f0000"
        "00000000e0bf0000000000000000333333333333d33f7b14ae47e17a843f00000000000024400300"
        "000000000000e03f000000000000e03f000000000000e03f000000000000f07f04"
    ),
    "rule/RelativeErrorRule-deadline": (
        "4150010204000000000000000000e03f03000000000000000000f87f000001020001000000000000"
        "00f83f00000000000000c0333333333333d33f9a9999999999b93f050200000000000000e03f0000"
        "00000000e03f9a9999999999b93f7b14ae47e17a943f000000000000f07f00000000000000000840"
        "04"
    ),
    "rule/PredictionErrorRule-deadline": (
        "4150010204000000000000000000e03f03000000000000000000f87f000001020001000000000000"
        "00f83f00000000000000c0333333333333d33f9a9999999999b93f0602000300000000000000f03f"
        "00000000000000009a9999999999b93f000000000000e03f9a9999999999c9bf9a9999999999a93f"
        "000000000000f03f0000000000000000000000000000000000000000000000000000000000000040"
        "0000000000000000000000000000000000000000000000000000000000000840000000000000d03f"
        "fa7e6abc7493583f000000000000e83f04"
    ),
}


@pytest.mark.parametrize("name", list(EXTENSION_GOLDEN))
def test_the_extensions_have_their_own_tags_and_bytes(name: str) -> None:
    """A shifted local feedback, a rule with an origin or a deadline: the recorded bytes, a
    round trip, and the same object without the new fields encodes to the thesis's tag."""
    packet = EXTENSION_EXAMPLES[name]
    data = wire.encode(packet)
    assert data.hex() == "".join(EXTENSION_GOLDEN[name])
    back = wire.decode(data)
    assert isinstance(back, ControlPacket) and wire.encode(back) == data
    part = packet.schedule if name.startswith("schedule/") else packet.next_report
    plain = dataclasses.replace(part, **{f: None for f in ("x_ref", "u_ref", "origin")
                                         if hasattr(part, f)},
                                **({"deadline": math.inf} if hasattr(part, "deadline") else {}))
    assert plain.wire_tag in (3, 4, 5) and plain.wire_tag != part.wire_tag


def test_the_golden_messages_keep_their_bytes_once_capped_at_infinity() -> None:
    """capped(inf) gives every golden message's rule back unchanged in bytes (a report
    deadline that never comes is no deadline)."""
    for name, (msg, certificate) in _golden_messages().items():
        if not isinstance(msg, ControlPacket):
            continue
        capped = dataclasses.replace(msg, next_report=msg.next_report.capped(math.inf))
        if not isinstance(msg.next_report, NoReport):
            assert wire.encode(capped, include_certificate=certificate).hex() == \
                "".join(GOLDEN[name])


def test_malformed_extensions_are_refused() -> None:
    """A tag 6/7 local feedback without an offset, a tag 5 rule with neither origin nor
    deadline and a tag 6 rule with an infinite deadline are not messages of the protocol
    (each built from a thesis message: its part's tag changed, the new fields appended)."""
    schedule_at = 16 + 14                       # header, then reply_to, start, mode, flags
    rule_at = schedule_at + 1 + 4 + 8 * 4       # after HOLD: tag, N and m, 2 values, 2 times
    cases = [
        (_packet(schedule=LocalFeedback(None, 0.1, duration=1.0, law="sat")), schedule_at, 7,
         2 + 3 + 16, struct.pack("<HH", 0, 0), "without an offset"),
        (_packet(next_report=RelativeErrorRule([0.5, 0.5], 0.1, 0.02)), rule_at, 5,
         2 + 16 + 24, struct.pack("<Hd", 0, math.inf), "neither origin nor deadline"),
        (_packet(next_report=RULE_EXAMPLES["PredictionErrorRule"]), rule_at, 6,
         4 + 6 * 8 + 9 * 8 + 16, struct.pack("<d", math.inf), "bad deadline"),
    ]
    for packet, at, tag, body, extra, message in cases:
        data = bytearray(wire.encode(packet))
        end = at + 1 + body
        data[at] = tag
        data[end:end] = extra
        with pytest.raises(wire.DecodeError, match=message):
            wire.decode(bytes(data))
        data[end:end + len(extra)] = b""        # the legacy body under the new tag: truncated
        with pytest.raises(wire.DecodeError):
            wire.decode(bytes(data))


# ---- behaviour carried by the classes -------------------------------------------------------

S1 = SampleAndHold([[1.0]], [0.1])
K2 = np.array([[1.0, 2.0]])


#: packet_problem of the packets below for n = 2, m = 1 and the local law "sat", as the former
#: isinstance-based packet_problem gave them.
PROBLEMS = {
    "ok": (ControlPacket(0.0, S1, ReportAt(0.1)), None),
    "nan t": (ControlPacket(math.nan, S1, ReportAt(0.1)), "non-finite time"),
    "inf start": (ControlPacket(0.0, S1, ReportAt(0.1), start=math.inf), "non-finite time"),
    "sah shape": (ControlPacket(0.0, SampleAndHold([[1.0, 2.0]], [0.1]), ReportAt(0.1)),
                  "bad sample-and-hold schedule"),
    "sah zero": (ControlPacket(0.0, SampleAndHold([[1.0]], [0.0]), ReportAt(0.1)),
                 "bad sample-and-hold schedule"),
    "grid t0": (ControlPacket(0.0, GridTrajectory([0.1, 0.2], [[0.0], [1.0]]), ReportAt(0.1)),
                "bad grid trajectory"),
    "grid dec": (ControlPacket(0.0, GridTrajectory([0.0, 0.2, 0.1], [[0.0], [1.0], [2.0]]),
                               ReportAt(0.1)), "bad grid trajectory"),
    "law": (ControlPacket(0.0, LocalFeedback(None, law="kappa"), NoReport()),
            "no local controller named 'kappa'"),
    "gain": (ControlPacket(0.0, LocalFeedback(np.ones((2, 2))), NoReport()), "bad local gain"),
    "period": (ControlPacket(0.0, LocalFeedback(K2, period=0.0), NoReport()),
               "bad local period"),
    "duration": (ControlPacket(0.0, LocalFeedback(K2, duration=math.nan), NoReport()),
                 "bad local duration"),
    "fallback gain": (ControlPacket(0.0, S1, ReportAt(0.1), fallback=LocalFeedback(K2[:, :1])),
                      "bad local gain"),
    "fallback sah": (ControlPacket(0.0, S1, ReportAt(0.1),
                                   fallback=SampleAndHold([[1.0]], [-1.0])),
                     "bad sample-and-hold schedule"),
    "report t": (ControlPacket(0.0, S1, ReportAt(math.nan)), "non-finite report time"),
    "check": (ControlPacket(0.0, S1, RelativeErrorRule([1.0, 0.0], 0.1, 0.0)),
              "bad check period"),
    "x_ref": (ControlPacket(0.0, S1, RelativeErrorRule([1.0, 0.0, 0.0], 0.1, 0.1)),
              "bad reference state"),
    "pred": (ControlPacket(0.0, S1, PredictionErrorRule(0.1, [[1.0, 0.0, 0.0]], np.eye(2), 1.0)),
             "bad prediction"),
    "pred W": (ControlPacket(0.0, S1, PredictionErrorRule(0.1, [[1.0, 0.0]], np.eye(3), 1.0)),
               "bad prediction"),
    "pred nan": (ControlPacket(0.0, S1, PredictionErrorRule(0.1, [[math.nan, 0.0]], np.eye(2),
                                                            1.0)), "bad prediction"),
    "pred period": (ControlPacket(0.0, S1, PredictionErrorRule(math.inf, [[1.0, 0.0]],
                                                               np.eye(2), 1.0)),
                    "bad check period"),
    "schedule first": (ControlPacket(0.0, SampleAndHold([[1.0]], [0.0]), ReportAt(math.nan)),
                       "bad sample-and-hold schedule"),
    "law and rule": (ControlPacket(0.0, LocalFeedback(None, law="sat"),
                                   RelativeErrorRule([1.0, 0.0], 0.1, 0.1)), None),
}


@pytest.mark.parametrize("case", list(PROBLEMS))
def test_packet_problem_gives_the_messages_of_each_class(case: str) -> None:
    """packet_problem, a loop over the packet's parts, says what it said as an isinstance
    ladder."""
    packet, expected = PROBLEMS[case]
    assert packet_problem(packet, 2, 1, ("sat",)) == expected


def test_what_the_rules_tell_the_plant_node() -> None:
    """report_time, first_check, expects_report and interval of the built-in rules."""
    assert ReportAt(2.0).report_time(1.0) == 2.0 and ReportAt(2.0).report_time(3.0) == 3.0
    assert ReportAt(2.0).first_check(0.0, 0.0) == math.inf
    assert NoReport().report_time(1.0) == math.inf and NoReport().first_check(0, 0) == math.inf
    assert ReportAt(2.0).expects_report and not NoReport().expects_report
    rule = RelativeErrorRule([1.0, 0.0], 0.1, 0.25)
    assert rule.expects_report and rule.report_time(1.0) == math.inf
    assert rule.first_check(1.0, 1.0) == pytest.approx(1.25)   # j >= 1
    assert rule.first_check(1.0, 1.3) == pytest.approx(1.5)    # activated late: next check
    assert rule.first_check(1.0, 1.5) == pytest.approx(1.75)
    assert _packet().interval() == pytest.approx(0.25)
    assert _packet(next_report=rule).interval() is None
    assert _packet(next_report=NoReport()).interval() is None


def test_describe_is_the_text_of_the_failure_log() -> None:
    """Schedule.describe(), as the controller node logs a failure's fallback."""
    assert SampleAndHold([[1.0]], [0.2]).describe() == \
        "hold the last input for 0.2 s, then report again"
    assert LocalFeedback(K, 0.1, duration=0.5).describe() == \
        "local feedback u = K x for 0.5 s, then report again"


def test_a_failing_decision_logs_the_schedule_description() -> None:
    """ControllerNode records the failure packet's schedule.describe() as its fallback."""

    class Failing:
        base_interval = 0.5
        estimate = None
        solves = type("Solves", (), {"drain": staticmethod(lambda: [])})()

        def decide(self, t: float, x: np.ndarray) -> ControlPacket:
            raise RuntimeError("no solution")

        def failure_packet(self, t: float, x: np.ndarray) -> ControlPacket:
            return ControlPacket(t, LocalFeedback(K2, 0.1, duration=0.5), ReportAt(t + 0.5))

        def restart(self) -> None:
            pass

    node = ControllerNode(Failing(), Ledger())  # type: ignore[arg-type]
    node.receive(StateReport(0, 0.0, [1.0, 0.0]), 0.0)
    assert node.failures == [{"t": 0.0, "reason": "RuntimeError: no solution",
                              "fallback": "local feedback u = K x for 0.5 s, then report again"}]


# ---- (c) a new rule: one class plus its registration ----------------------------------------


@dataclass(frozen=True, eq=False)
class NormBoundRule(EventRule):
    """A toy event rule: report at the first check time at which ||x|| > bound."""

    check_period: float
    bound: float

    wire_tags = (200,)

    def violated(self, t: float, start: float, x: np.ndarray) -> bool:
        return bool(np.linalg.norm(x) > self.bound)

    def problem(self, n: int, m: int, laws: Collection[str] = ()) -> str | None:
        period = super().problem(n, m, laws)
        if period is not None:
            return period
        return None if math.isfinite(self.bound) and self.bound > 0 else "bad bound"

    def encode(self) -> bytes:
        return struct.pack("<dd", self.check_period, self.bound)

    @classmethod
    def decode(cls, r: Reader, tag: int) -> Self:
        return cls(*r.unpack("<dd"))


@pytest.fixture
def norm_bound_rule() -> Iterator[type[NormBoundRule]]:
    """NormBoundRule registered for the test only."""
    NEXT_REPORTS.register(NormBoundRule)
    yield NormBoundRule
    NEXT_REPORTS.unregister(NormBoundRule)


def test_a_new_rule_crosses_the_wire_and_drives_the_plant(norm_bound_rule) -> None:
    """Registered, the toy rule is validated, encoded, decoded and evaluated by the plant node
    at its check times without any change to wire.py, plant_node.py or packet_problem."""
    rule = norm_bound_rule(check_period=0.1, bound=1.0)
    sent = ControlPacket(t=0.0, schedule=SampleAndHold([[0.5]], [1.0]), next_report=rule,
                         reply_to=0, seq=0)
    assert packet_problem(sent, 2, 1) is None
    assert packet_problem(ControlPacket(t=0.0, schedule=sent.schedule,
                                        next_report=norm_bound_rule(0.1, -1.0)), 2, 1) \
        == "bad bound"
    data = wire.encode(sent)
    assert len(data) == len(wire.encode(ControlPacket(t=0.0, schedule=sent.schedule,
                                                      next_report=NoReport()))) + 16
    packet = wire.decode(data)
    assert isinstance(packet, ControlPacket)
    assert isinstance(packet.next_report, NormBoundRule)
    assert (packet.next_report.check_period, packet.next_report.bound) == (0.1, 1.0)
    assert packet.interval() is None

    ledger = Ledger()
    node = PlantNode(2, 1, ledger)
    node.initial_report(0.0, np.array([0.3, 0.0]))
    assert node.receive(packet, 0.0)
    assert node.next_action() == pytest.approx(0.1)              # the first check
    assert node.act(0.1, np.array([0.6, 0.0])) is None          # ||x|| <= 1: a measurement
    assert ledger.measurements == 1
    assert node.next_action() == pytest.approx(0.2)
    report = node.act(0.2, np.array([0.9, 0.9]))                # ||x|| > 1: report
    assert report is not None and report.reason == "event" and report.t == pytest.approx(0.2)
    assert ledger.measurements == 1
    assert node.next_action() == pytest.approx(1.0)              # then only the schedule's end


def test_a_new_rule_that_never_fires_reports_at_the_schedule_end(norm_bound_rule) -> None:
    """Like every rule that expects a report, the toy rule gets a "schedule-end" report when
    the schedule runs out first; the plant then applies the fallback."""
    packet = wire.decode(wire.encode(ControlPacket(
        t=0.0, schedule=SampleAndHold([[0.5]], [0.25]), next_report=norm_bound_rule(0.1, 5.0),
        reply_to=0, seq=0)))
    ledger = Ledger()
    node = PlantNode(2, 1, ledger)
    node.initial_report(0.0, np.zeros(2))
    node.receive(packet, 0.0)
    reasons = []
    t = 0.0
    while t < 0.25 - 1e-12:
        t = node.next_action()
        report = node.act(t, np.zeros(2))
        reasons.append(None if report is None else report.reason)
    assert reasons == [None, None, "schedule-end"]
    assert ledger.measurements == 2 and node.in_fallback


def test_the_new_rule_is_gone_after_unregistering() -> None:
    """The fixture's unregistration leaves the registry as the protocol defines it."""
    assert 200 not in NEXT_REPORTS.classes()
    with pytest.raises(TypeError):
        wire.encode(ControlPacket(t=0.0, schedule=S1, next_report=NormBoundRule(0.1, 1.0)))
