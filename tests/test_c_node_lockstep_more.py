"""The generated C plant node in lockstep with the Python plant node: the nonlinear and the
remaining example scenarios (GridTrajectory with its ramps, PredictionErrorRule (5.24)-(5.25),
adaptive samples, setpoints of a nonlinear plant), the envelope with a plant id under heavy
loss, and a node generated for every plan and rule answered with packets of every kind.

cartpole-adaptive-samples.toml (Algorithm 4.2 on a 4-state plant) takes some 15 s per decision
here, so its controller's answers are replayed from a recorded lockstep run of the same
scenario, seed and channel (:data:`ANSWERS`, written by ``python
tests/test_c_node_lockstep_more.py --record``): both nodes get the same packets, which is all
the lockstep needs of them; a report the recording has no answer for is decided live.  The
harness and what is checked: tests/test_c_node_lockstep.py.  Skipped, with the reason, without
a C compiler."""

from __future__ import annotations

import json
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest
from test_c_node_lockstep import Network, check_books, run_lockstep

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
)
from apmpc.loop.wire import decode, encode
from apmpc.nodegen import node_spec
from apmpc.nodegen.host import c_compiler
from apmpc.scenario.loading import EXAMPLES_DIR, load_scenario

pytestmark = pytest.mark.skipif(c_compiler() is None, reason="no C compiler (cc, gcc, clang)")

EXAMPLES = [
    ("vanderpol-intermittent-event.toml", 3.0),          # Algorithm 5.1: PredictionErrorRule
    ("vanderpol-variable-horizon.toml", 3.0),
    ("pendulum-adaptive-samples.toml", 3.0),             # Algorithm 4.2: several samples
    ("pendulum-30deg.toml", 3.0),                        # a setpoint of a nonlinear plant
    ("hover-operating-point.toml", 3.0),
    ("unicycle-periodic.toml", 2.0),                     # GridTrajectory (ramps), m = 2
    ("spring-mass-damper-bursty.toml", 3.0),
    ("unstable-self-triggered.toml", 2.0),
]


@pytest.mark.parametrize(("example", "duration"), EXAMPLES, ids=[e for e, _ in EXAMPLES])
def test_c_node_is_the_python_node_on_the_wire(example, duration, tmp_path):
    """Bit-identical reports, the same inputs (1e-12) and the same fate of every datagram."""
    cled, fates, steps, py = run_lockstep(EXAMPLES_DIR / example, duration, tmp_path,
                                          plant_id=None, seed=31)
    check_books(cled, fates, py)
    assert steps > 5 and cled["reports_sent"] >= 3


def test_c_node_with_a_plant_id_under_heavy_loss(tmp_path):
    """Envelope version 2 (the plant's own key), 30 % loss: retries with back-off and the
    fallback, dropped and counted the same way (a shared-key envelope: unknown-plant)."""
    cled, fates, _, py = run_lockstep(EXAMPLES_DIR / "cart-pendulum-self-triggered.toml", 5.0,
                                      tmp_path, plant_id=2**63 + 5, seed=7, loss=0.3)
    check_books(cled, fates, py)
    assert cled["report_retries"] > 0 and fates["unknown-plant"] > 0


class EveryKind(Network):
    """Answers the reports with packets of every plan and rule in turn (what no single
    strategy sends): SampleAndHold with many samples (numpy's pairwise sum of their hold
    times), GridTrajectory with linear and held pieces and an empty interval, LocalFeedback
    sampled and continuous with setpoint offsets (clipped to U when sampled), HoldLast;
    ReportAt, RelativeErrorRule with an origin and a deadline and with an absolute term,
    PredictionErrorRule with a deadline; starts in the future (a packet waiting for its
    start, replaced by a newer one) and NoReport at the end."""

    def __init__(self, sc, plant_id, seed, loss):
        super().__init__(sc, plant_id, seed, loss)
        self.n, self.m = sc.model.n, sc.model.m
        self.K = np.asarray(sc.strategy.fallback_gain, float) * 3.0   # saturates at times
        self.k = 0
        self.end = None

    def decide(self, report, t):
        rng, n, m, K = self.rng, self.n, self.m, self.K
        x = np.asarray(report.x, float)
        self.k += 1
        u = lambda rows: rng.uniform(-12.0, 12.0) * np.ones((rows, m))  # noqa: E731
        kind = self.k % 6
        start = t + rng.choice([0.0, 0.0, 0.03])
        sampled = LocalFeedback(K, 0.03, x_ref=0.1 * x, u_ref=np.full(m, 0.5))
        continuous = LocalFeedback(K, None, 0.2, x_ref=0.05 * x, u_ref=np.full(m, -0.2))
        if self.end is not None and t > self.end:
            schedule, rule, fallback = continuous, NoReport(), LocalFeedback(K)
        elif kind == 0:
            d = rng.choices([0.01, 0.013, 0.05, 0.021], k=13)
            schedule, rule, fallback = SampleAndHold(u(13), d), ReportAt(start + sum(d)), HoldLast()
        elif kind == 1:
            times = [0.0, 0.05, 0.05, 0.12, 0.2]
            schedule = GridTrajectory(times, u(5), rng.choice(["linear", "hold"]))
            rule, fallback = ReportAt(start + 0.25), sampled
        elif kind == 2:
            schedule = GridTrajectory([0.0, 0.1, 0.3], u(3), "hold")
            rule = RelativeErrorRule(x, 0.3, 0.02, 0.5, origin=np.zeros(n), deadline=t + 0.4)
            fallback = continuous
        elif kind == 3:
            schedule = continuous
            rule = RelativeErrorRule(x, 0.2, 0.025, epsilon=0.01, deadline=t + 0.6)
            fallback = sampled
        elif kind == 4:
            predicted = np.array([x * 0.97 ** j for j in range(1, 15)])
            schedule = SampleAndHold(u(1), [0.5])
            rule = PredictionErrorRule(0.02, predicted, np.eye(n), 0.05, deadline=t + 0.3)
            fallback = HoldLast()
        else:
            schedule, rule, fallback = sampled, ReportAt(t + 0.15), HoldLast()
        return ControlPacket(t=t, schedule=schedule, next_report=rule, fallback=fallback,
                             start=None if start == t else start, reply_to=report.seq,
                             seq=self.k)


def test_every_plan_and_rule_in_lockstep(tmp_path):
    """The node generated for every plan and rule, answered with packets of every kind (and
    NoReport at the end), over the lossy, duplicating channel with bad traffic."""
    def network(sc, plant_id, seed, loss):
        net = EveryKind(sc, plant_id, seed, loss)
        net.end = 5.0
        return net
    cled, fates, steps, py = run_lockstep(EXAMPLES_DIR / "cart-pendulum-self-triggered.toml",
                                          6.0, tmp_path, plant_id=None, seed=11,
                                          every_kind=True, network=network)
    check_books(cled, fates, py)
    reasons = {r.reason for r in py.node.reports}
    faults = {f for r in py.node.reports for f in r.faults}
    assert {"event", "scheduled", "schedule-end", "retry"} <= reasons, reasons
    assert {"late_packet", "fallback", "retry", "stale_packet"} <= faults, faults
    assert cled["measurements"] > 0 and steps > 100


ANSWERS = Path(__file__).with_name("c_node_cartpole_answers.json")
"""The recorded answers of cartpole-adaptive-samples.toml's controller in its lockstep run."""
CARTPOLE = {"example": "cartpole-adaptive-samples.toml", "duration": 3.0, "seed": 31}


class Replayed(Network):
    """The scenario's controller, its ``answers`` read from a recording by the report they
    answer (wire bytes, or None: no packet); a report the recording has no answer for is
    decided by the controller itself (counted in ``live``)."""

    def __init__(self, sc, plant_id, seed, loss, answers: dict[int, bytes | None]):
        super().__init__(sc, plant_id, seed, loss)
        self.answers, self.live = answers, 0

    def decide(self, report, t):
        if report.seq not in self.answers:
            self.live += 1
            return super().decide(report, t)
        data = self.answers[report.seq]
        return None if data is None else decode(data)


class Recording(Network):
    """The scenario's controller, its answers kept by the report they answer."""

    def __init__(self, sc, plant_id, seed, loss):
        super().__init__(sc, plant_id, seed, loss)
        self.answers: dict[int, str | None] = {}

    def decide(self, report, t):
        packet = super().decide(report, t)
        self.answers[report.seq] = None if packet is None else encode(packet).hex()
        return packet


def test_cartpole_adaptive_samples_in_lockstep_on_recorded_answers(tmp_path):
    """Algorithm 4.2 on the cart-pole: bit-identical reports, the same inputs (1e-12) and the
    same fate of every datagram, on its controller's recorded answers."""
    record = json.loads(ANSWERS.read_text(encoding="utf-8"))
    assert {k: record[k] for k in CARTPOLE} == CARTPOLE
    answers = {int(k): None if v is None else bytes.fromhex(v)
               for k, v in record["answers"].items()}
    nets: list[Replayed] = []

    def network(sc, plant_id, seed, loss):
        nets.append(Replayed(sc, plant_id, seed, loss, answers))
        return nets[-1]

    cled, fates, steps, py = run_lockstep(
        EXAMPLES_DIR / CARTPOLE["example"], CARTPOLE["duration"], tmp_path, plant_id=None,
        seed=CARTPOLE["seed"], network=network, max_payload=record["max_payload"])
    check_books(cled, fates, py)
    assert steps > 10 and cled["reports_sent"] >= 3
    print(f"cartpole: {steps} steps, {cled['reports_sent']} reports, {nets[0].live} of them "
          "decided live")


def record_cartpole() -> None:
    """Run the cart-pole's lockstep with its controller deciding live and write the answers
    to :data:`ANSWERS` (minutes: every decision is an NLP of Algorithm 4.2)."""
    sc = load_scenario(EXAMPLES_DIR / CARTPOLE["example"])
    max_payload = node_spec(sc).max_payload
    nets: list[Recording] = []

    def network(sc, plant_id, seed, loss):
        nets.append(Recording(sc, plant_id, seed, loss))
        return nets[-1]

    with tempfile.TemporaryDirectory() as tmp:
        run_lockstep(EXAMPLES_DIR / CARTPOLE["example"], CARTPOLE["duration"], Path(tmp),
                     plant_id=None, seed=CARTPOLE["seed"], network=network,
                     max_payload=max_payload)
    ANSWERS.write_text(json.dumps({**CARTPOLE, "max_payload": max_payload,
                                   "answers": nets[0].answers}, indent=1) + "\n",
                       encoding="utf-8")


if __name__ == "__main__" and sys.argv[1:] == ["--record"]:
    record_cartpole()
