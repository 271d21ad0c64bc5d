"""Faults of the networked loop and the theorem check of every decision (apmpc.loop.faults).

A theorem of the thesis holds under its assumptions: every message arrives, in time, and the
plant applies what was planned.  The plant node records when that was not so, the controller
node adds what it sees, and the run counts each decision's theorem check as held, violated
under a fault, or violated with no fault (never acceptable)."""

from __future__ import annotations

import numpy as np
import pytest

import apmpc
from apmpc.loop import wire
from apmpc.loop.controller_node import ControllerNode
from apmpc.loop.faults import (
    FAULTS,
    PLANT_FAULTS,
    TheoremCheck,
    fault_bits,
    faults_of_bits,
    theorem_counts,
)
from apmpc.loop.ledger import Ledger
from apmpc.loop.plant_node import PlantNode
from apmpc.loop.protocol import ControlPacket, LocalFeedback, ReportAt, SampleAndHold, StateReport
from apmpc.loop.strategy import Strategy, checked_constraints

X0 = np.array([1.0, 0.0])


def _packet(t, hold, *, reply_to, start=None, fallback=None):
    kw = {} if fallback is None else {"fallback": fallback}
    return ControlPacket(t=t, schedule=SampleAndHold([[1.0]], [hold]),
                         next_report=ReportAt((t if start is None else start) + hold),
                         start=start, reply_to=reply_to, seq=reply_to, **kw)


# ---- the wire ---------------------------------------------------------------------------------

@pytest.mark.parametrize("faults", [frozenset(), frozenset(PLANT_FAULTS),
                                    frozenset({"late_packet"}), frozenset({"retry", "fallback"})])
def test_report_faults_survive_the_wire_in_the_reason_byte(faults):
    """The plant's faults ride in the upper bits of the report's reason byte: the datagram is
    as long as before, and a report without faults is byte for byte the old one."""
    report = StateReport(7, 0.5, X0, "retry", faults)
    data = wire.encode(report)
    back = wire.decode(data)
    assert back.faults == faults and back.reason == "retry"
    assert len(data) == 16 + 3 + 8 * 2
    plain = wire.encode(StateReport(7, 0.5, X0, "retry"))
    assert data[:16] == plain[:16] and data[17:] == plain[17:]
    assert (data[16] & 7) == plain[16] and (data[16] >> 3) == fault_bits(faults)


def test_the_reason_byte_holds_five_faults_and_an_unknown_reason_is_a_decode_error():
    """Bits 0-2 the reason (five values), bits 3-7 the five plant faults: every fault bit is
    meaningful, and a reason value 5, 6 or 7 is refused whatever the faults."""
    assert len(PLANT_FAULTS) == 5
    assert faults_of_bits(fault_bits(PLANT_FAULTS)) == frozenset(PLANT_FAULTS)
    with pytest.raises(ValueError):
        faults_of_bits(1 << 5)
    assert set(PLANT_FAULTS) < set(FAULTS)
    for reason in (5, 6, 7):
        data = bytearray(wire.encode(StateReport(1, 0.0, X0, "retry", frozenset(PLANT_FAULTS))))
        data[16] = (data[16] & ~7) | reason
        with pytest.raises(wire.DecodeError):
            wire.decode(bytes(data))


# ---- the plant node ---------------------------------------------------------------------------

def _node():
    node = PlantNode(2, 1, Ledger(), timeout=0.5)
    node.initial_report(0.0, X0)
    return node


def test_a_packet_on_time_and_a_report_at_its_end_carry_no_fault():
    """A packet that arrives at its start, and a report at the end of its schedule answered at
    that instant: the brief switch to the fallback between the two is no fault."""
    node = _node()
    assert node.receive(_packet(0.0, 0.2, reply_to=0), 0.0)
    node.act(0.2, X0)                         # the report at 0.2, the schedule ends there
    report = node.reports[-1]
    assert report.t == pytest.approx(0.2) and report.faults == frozenset()
    assert node.receive(_packet(0.2, 0.2, reply_to=1), 0.2)
    node.act(0.4, X0)
    assert node.reports[-1].faults == frozenset()


def test_a_late_packet_and_the_fallback_it_caused_are_reported():
    """A packet that arrives after its start is applied from its arrival ("late_packet"); the
    fallback applied while the plant waited for it is a fault too ("fallback")."""
    node = _node()
    assert node.receive(_packet(0.0, 0.2, reply_to=0), 0.0)
    node.act(0.2, X0)                         # report 1 at 0.2: no answer yet -> fallback
    assert node.in_fallback
    assert node.receive(_packet(0.2, 0.2, reply_to=1), 0.25)    # 0.05 s late
    node.act(0.4, X0)
    assert node.reports[-1].faults == {"late_packet", "fallback"}


def test_a_retry_and_a_stale_packet_are_reported():
    """An unanswered report is repeated ("retry"); a packet older than the one applied is
    dropped ("stale_packet") and named in the next report."""
    node = _node()
    node.act(0.5, X0)                         # no answer within the timeout
    retry = node.reports[-1]
    assert retry.reason == "retry" and "retry" in retry.faults
    assert node.receive(_packet(0.5, 0.2, reply_to=1), 0.5)
    assert not node.receive(_packet(0.0, 0.2, reply_to=0), 0.55)  # the first answer, late
    node.act(0.7, X0)
    assert "stale_packet" in node.reports[-1].faults


# ---- the controller node ----------------------------------------------------------------------

class _Hold(Strategy):
    name = "hold"

    def __init__(self, outside: bool = False):
        super().__init__()
        self.model = apmpc.LinearModel([[0.0, 1.0], [0.0, 0.0]], [[0.0], [1.0]])
        self.Q, self.R = np.eye(2), np.eye(1)
        self.constraints = checked_constraints(self.model, None)
        self.base_interval = 0.1
        self.outside = outside

    def _decide(self, t, x):
        cert = {"outside_region": True} if self.outside else {}
        return ControlPacket(t=t, schedule=SampleAndHold([[0.0]], [0.1]),
                             next_report=ReportAt(t + 0.1), certificate=cert,
                             fallback=LocalFeedback(np.zeros((1, 2)), 0.1))


def test_the_controller_names_lost_reports_and_the_region_in_the_certificate():
    node = ControllerNode(_Hold(), Ledger())
    node.receive(StateReport(0, 0.0, X0), 0.0)
    node.receive(StateReport(3, 0.3, X0, "retry", frozenset({"retry"})), 0.3)   # 1, 2 lost
    first, second = (d.as_dict()["certificate"]["faults"] for d in node.decisions)
    assert first == [] and second == ["report_lost", "retry"]
    outside = ControllerNode(_Hold(outside=True), Ledger())
    outside.receive(StateReport(0, 0.0, X0), 0.0)
    assert outside.decisions[0].as_dict()["certificate"]["faults"] == ["outside_region"]


# ---- the counts -------------------------------------------------------------------------------

def test_theorem_counts_sort_checks_by_their_faults():
    check = TheoremCheck("Theorem 3.1 (3.18)", True, 1.0, 2.0).as_dict()
    bad = TheoremCheck("Theorem 3.1 (3.18)", False, 3.0, 2.0).as_dict()
    none = TheoremCheck("Theorem 3.1 (3.18)", None).as_dict()
    certs = [{"theorem": none, "faults": []}, {"theorem": check, "faults": []},
             {"theorem": bad, "faults": ["late_packet"]}, {"theorem": bad, "faults": []},
             {"faults": []}]
    assert theorem_counts(certs) == {"name": "Theorem 3.1 (3.18)", "held": 1,
                                     "violated_under_fault": 1, "violated_no_fault": 1,
                                     "not_checked": 1}
    assert theorem_counts([{"faults": []}]) is None


# ---- closed loops -----------------------------------------------------------------------------

def _alg31():
    plant = apmpc.LinearModel([[0.0, 1.0], [2.0, -1.0]], [[0.0], [1.0]])     # unstable
    box = apmpc.Constraints(2, 1, u_min=-6.0, u_max=6.0, x_min=[-3, -6], x_max=[3, 6])
    return plant, apmpc.MultipleDiscretizations(plant, np.eye(2), [[0.1]], horizon=2.0,
                                                delta=0.05, M=8, constraints=box)


def test_theorem_3_1_holds_at_every_checked_decision_of_an_ideal_loop():
    """On an ideal channel no decision names a fault and (3.18) holds at each one after the
    first (Theorem 3.1): the count says so."""
    plant, strategy = _alg31()
    res = apmpc.simulate(plant, strategy, [1.0, 0.0], 4.0)
    assert all(d["certificate"]["faults"] == [] for d in res.decisions)
    checks = res.metrics["theorem_checks"]
    assert checks["held"] == len(res.decisions) - 1 and checks["not_checked"] == 1
    assert checks["violated_no_fault"] == checks["violated_under_fault"] == 0


def test_every_violation_of_theorem_3_1_under_loss_names_a_fault():
    """With 20 % loss on both links, every decision whose (3.18) check fails names the fault
    that put it outside Theorem 3.1's assumptions, and the counts add up."""
    plant, strategy = _alg31()
    res = apmpc.simulate(plant, strategy, [1.0, 0.0], 6.0,
                         uplink=apmpc.Channel(loss=0.2, seed=3),
                         downlink=apmpc.Channel(loss=0.2, delay=(0.0, 0.04), seed=4))
    faulty = [d for d in res.decisions if d["certificate"]["faults"]]
    assert faulty, "the lossy channel should touch some decisions"
    for d in res.decisions:
        if d["certificate"]["theorem"]["holds"] is False:
            assert d["certificate"]["faults"]
    checks = res.metrics["theorem_checks"]
    assert checks["violated_no_fault"] == 0
    assert sum(checks[k] for k in ("held", "violated_under_fault", "violated_no_fault",
                                   "not_checked")) == len(res.decisions)


def test_a_disturbance_the_scheme_does_not_model_is_named_at_every_decision():
    """Periodic MPC's decrease is nominal: under a disturbance every decision names the fault
    "disturbance", so no violation can be counted as one with no fault.  Algorithm 3.1 with
    Remark 3.3's w_max covering the disturbance names none."""
    plant, strategy = _alg31()
    w = apmpc.UniformDisturbance(2, bound=0.05, seed=1, step=0.1)
    periodic = apmpc.PeriodicLinearMPC(plant, np.eye(2), [[0.1]], horizon=2.0, delta=0.05,
                                       constraints=strategy.constraints)
    res = apmpc.simulate(plant, periodic, [1.0, 0.0], 2.0, disturbance=w)
    assert all("disturbance" in d["certificate"]["faults"] for d in res.decisions)
    assert res.metrics["theorem_checks"]["violated_no_fault"] == 0
    covered = apmpc.MultipleDiscretizations(plant, np.eye(2), [[0.1]], horizon=2.0,
                                            delta=0.05, M=8, constraints=strategy.constraints,
                                            w_max=0.05)
    res = apmpc.simulate(plant, covered, [1.0, 0.0], 2.0, disturbance=w)
    assert not any(d["certificate"]["faults"] for d in res.decisions)
    assert res.metrics["theorem_checks"]["violated_no_fault"] == 0
