"""Setpoints: strategies steered to a steady state answer in plant coordinates (against twins
regulating the shifted problem), rules capped at a setpoint change, and the Tracking wrapper with
one strategy per segment."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np
import pytest

import apmpc
from apmpc.errors import InputError
from apmpc.loop import wire
from apmpc.loop.ledger import Ledger
from apmpc.loop.plant_node import PlantNode
from apmpc.loop.protocol import (
    TIME_TOLERANCE,
    ControlPacket,
    GridTrajectory,
    HoldLast,
    LocalFeedback,
    NoReport,
    PredictionErrorRule,
    RelativeErrorRule,
    ReportAt,
    SampleAndHold,
    hold_packet,
    packet_problem,
)
from apmpc.loop.strategy import Strategy, checked_constraints

RNG = np.random.default_rng(20240607)
N, M = 3, 2
X_S = np.array([1.5, -0.75, 2.0])
U_S = np.array([0.4, -1.25])
K = np.array([[-1.0, 0.5, 0.25], [0.2, -0.8, 0.1]])


def sat(e: np.ndarray) -> np.ndarray:
    """A nonlinear local law kappa(e) = clip(K e, -0.5, 0.5)."""
    return np.clip(K @ e, -0.5, 0.5)


SCHEDULES = {
    "sample-and-hold": SampleAndHold(RNG.normal(size=(3, M)), [0.2, 0.3, 0.25]),
    "grid-linear": GridTrajectory([0.0, 0.2, 0.2, 0.5], RNG.normal(size=(4, M)), "linear"),
    "grid-hold": GridTrajectory([0.0, 0.3, 0.6], RNG.normal(size=(3, M)), "hold"),
    "feedback-sampled": LocalFeedback(K, 0.07, duration=0.6),
    "feedback-continuous": LocalFeedback(K, None, duration=0.6),
    "law-sampled": LocalFeedback(None, 0.05, duration=0.6, law="sat"),
    "law-continuous": LocalFeedback(None, None, duration=0.6, law="sat"),
    "feedback-offset": LocalFeedback(K, 0.1, duration=0.6, x_ref=[0.1, 0.2, -0.3],
                                     u_ref=[0.5, 0.0]),
}
FALLBACKS = {
    "hold": HoldLast(),
    "feedback": LocalFeedback(K, 0.08),
    "law": LocalFeedback(None, None, law="sat"),
}
RULES = {
    "report-at": ReportAt(0.45),
    "no-report": NoReport(),
    "relative-error": RelativeErrorRule(RNG.normal(size=N), 0.3, 0.03, max_interval=2.0),
    "relative-error-origin": RelativeErrorRule(RNG.normal(size=N), 0.2, 0.04,
                                               origin=RNG.normal(size=N) * 0.1),
    "prediction-error": PredictionErrorRule(0.05, RNG.normal(size=(12, N)) * 0.1, np.eye(N),
                                            0.4),
}


def _drive(packet: ControlPacket, offset: np.ndarray, states: np.ndarray, duration: float
           ) -> tuple[list[tuple[float, np.ndarray]], list[tuple[float, str]]]:
    """A plant node applying ``packet`` while the plant is at ``states[j] + offset`` at the
    j-th instant it visits (its own action times and points in between): the inputs applied
    (t, u) and the reports (t, reason)."""
    node = PlantNode(N, M, Ledger(), local_laws={"sat": sat})
    node.initial_report(0.0, states[0] + offset)
    assert node.receive(dataclasses.replace(packet, reply_to=0, seq=0), 0.0)
    inputs, reports = [], []
    t, j = 0.0, 0
    while t < duration and j < len(states):
        x = states[j] + offset
        report = node.act(t, x)
        if report is not None:
            reports.append((t, report.reason))
            node.receive(dataclasses.replace(packet, t=t, reply_to=report.seq, seq=j), t)
        law, until = node.law(t)
        u = law.value(t, x)
        inputs.append((t, u))
        node.applied(u)
        step = min(until, node.next_action()) - t
        t = t + (step if j % 2 else 0.5 * step) if math.isfinite(step) else t + 0.05
        j += 1
    return inputs, reports


# ---- a strategy steered to (x_s, u_s) against its twin regulating the shifted problem -----

PA = np.array([[0.1, 1.0, 0.0], [-0.5, -0.4, 0.3], [0.0, 0.2, -0.6]])
PB = np.array([[0.0, 0.0], [1.0, 0.0], [0.2, 1.0]])
P3 = apmpc.LinearModel(PA, PB, name="three-state")
TARGET = apmpc.SteadyState(X_S, U_S)   # any (x_s, u_s): the twins need no A x_s + B u_s = 0
BOX = apmpc.Constraints(N, M, u_min=[-3.0, -3.0], u_max=[3.0, 3.0], x_min=[-4.0] * N,
                        x_max=[4.0] * N)
SHIFTED = BOX.shifted(X_S, U_S)
Q3, R3 = np.eye(N), 0.1 * np.eye(M)


def _twin(kind: str) -> Strategy:
    """One strategy of the shifted problem (error coordinates about TARGET)."""
    if kind == "event-triggered-feedback":
        return apmpc.EventTriggeredFeedback(P3, Q3, R3, check_period=0.02, max_interval=1.0)
    if kind == "self-triggered-feedback":
        return apmpc.SelfTriggeredFeedback(P3, Q3, R3, check_period=0.02, max_interval=1.0)
    terminal = apmpc.discrete_terminal(P3, Q3, R3, 0.1, SHIFTED)
    if kind == "periodic":
        return apmpc.PeriodicLinearMPC(P3, Q3, R3, horizon=1.0, delta=0.1, constraints=SHIFTED,
                                       terminal=terminal)
    if kind == "multiple-discretizations":
        return apmpc.MultipleDiscretizations(P3, Q3, R3, horizon=1.0, delta=0.1, M=4,
                                             constraints=SHIFTED, terminal=terminal)
    return apmpc.PeriodicNonlinearMPC(P3, Q3, R3, horizon=1.0, delta=0.1, constraints=SHIFTED,
                                      terminal=terminal, apply="trajectory")


@pytest.mark.parametrize("kind", ["periodic", "multiple-discretizations",
                                  "event-triggered-feedback", "self-triggered-feedback",
                                  "nonlinear-trajectory"])
def test_a_steered_strategy_makes_the_plant_apply_u_s_plus_the_error_input(kind: str) -> None:
    """At plant states x the steered strategy's packets make the plant apply exactly u_s + (what
    its twin's packets give at e = x - x_s) and report at the same instants for the same
    reasons (schedule, fallback and next-report rule exercised); its certificates carry the
    target."""
    steered, regulating = _twin(kind).steer_to(TARGET), _twin(kind)
    assert steered.target is TARGET and regulating.target is None
    for e0 in RNG.normal(size=(3, N)) * 0.5:
        for t in (0.0, 0.1):
            plant = steered.decide(t, X_S + e0)
            err = regulating.decide(t, e0)
            assert plant.certificate.pop("target") == {"x_s": X_S.tolist(),
                                                       "u_s": U_S.tolist(), "y": None}
            assert "target" not in err.certificate
            assert packet_problem(plant, N, M) is None
            states = e0 + RNG.normal(size=(300, N)) * 0.3
            err_inputs, err_reports = _drive(dataclasses.replace(err, t=0.0), np.zeros(N),
                                             states, 1.2)
            plant_inputs, plant_reports = _drive(dataclasses.replace(plant, t=0.0), X_S,
                                                 states, 1.2)
            assert plant_reports == err_reports
            assert [t for t, _ in plant_inputs] == [t for t, _ in err_inputs]
            for (_, u), (_, v) in zip(plant_inputs, err_inputs, strict=True):
                np.testing.assert_allclose(u, U_S + v, rtol=0, atol=1e-9)
    np.testing.assert_allclose(steered.last_input, U_S + regulating.last_input, atol=1e-9)
    np.testing.assert_allclose(steered.held_error_input(), regulating.held_error_input(),
                               atol=1e-9)


def test_the_parts_a_steered_strategy_builds() -> None:
    """plant_input, plant_state, error_input and local_feedback: u_s + v, x_s + e, u - u_s and
    the offsets (x_ref, u_ref) = (x_s, u_s) (none about the origin); the fallback, failure
    packet, terminal test and constraints of a steered strategy are about the target."""
    steered, regulating = _twin("periodic").steer_to(TARGET), _twin("periodic")
    v, e = RNG.normal(size=(4, M)), RNG.normal(size=N)
    assert np.array_equal(steered.coords.plant_input(v), v + U_S)
    assert np.array_equal(steered.coords.plant_state(e), e + X_S)
    assert np.array_equal(steered.coords.error_input(v + U_S), v + U_S - U_S)
    assert np.array_equal(regulating.coords.plant_input(v), v)
    lf, plain = steered.coords.local_feedback(K, 0.07), regulating.coords.local_feedback(K, 0.07)
    assert np.array_equal(lf.x_ref, X_S) and np.array_equal(lf.u_ref, U_S)
    assert plain.x_ref is None and plain.u_ref is None and plain.wire_tag == 3
    assert "u_ref + K (x - x_ref)" in lf.describe()
    fb = steered.fallback()
    assert np.array_equal(fb.x_ref, X_S) and np.array_equal(fb.K, regulating.fallback().K)
    failure = steered.failure_packet(0.0, X_S)
    assert failure.mode == "local" and np.array_equal(failure.schedule.u_ref, U_S)
    assert steered.in_terminal(0.0, X_S) and not regulating.in_terminal(0.0, X_S)
    assert steered.target_at(3.0) is TARGET.x and regulating.target_at(3.0) is None
    np.testing.assert_allclose(steered.plant_constraints.x_max, BOX.x_max)
    np.testing.assert_allclose(steered.plant_constraints.u_min, BOX.u_min)
    assert regulating.plant_constraints is regulating.constraints
    assert steered.target_schedule()[0]["x_s"] == X_S.tolist() \
        and regulating.target_schedule() is None


def test_a_strategy_steers_to_one_steady_state() -> None:
    """steer_to the same steady state again is allowed; to another one, or a steady state of
    the wrong size, is refused (build one strategy per target)."""
    strategy = _twin("event-triggered-feedback").steer_to(TARGET)
    strategy.steer_to(apmpc.SteadyState(X_S.copy(), U_S.copy()))
    with pytest.raises(InputError, match="one strategy per steady state") as info:
        strategy.steer_to(apmpc.SteadyState(X_S + 1.0, U_S))
    assert info.value.key == "target"
    with pytest.raises(InputError, match="3 states and 2 inputs"):
        _twin("event-triggered-feedback").steer_to(apmpc.SteadyState(np.zeros(2), U_S))
    with pytest.raises(InputError, match="one strategy per steady state") as info:
        apmpc.Tracking(P3, [apmpc.Segment(0.0, X_S, U_S, strategy),
                            apmpc.Segment(1.0, X_S + 1.0, U_S, strategy)])
    assert info.value.key == "segments[1].strategy"
    tracking = apmpc.Tracking(P3, [apmpc.Segment(0.0, X_S, U_S, _twin("periodic"))])
    with pytest.raises(InputError, match="give the setpoints as segments"):
        tracking.steer_to(TARGET)


def _parts() -> list[Any]:
    parts: list[Any] = []
    steered = _twin("event-triggered-feedback").steer_to(TARGET)
    parts.extend([*SCHEDULES.values(), *FALLBACKS.values(), *RULES.values()])
    parts.extend(rule.capped(0.3) for rule in RULES.values())
    parts.append(steered.decide(0.0, X_S + 0.1).next_report)          # (2.3) about x_s
    parts.append(steered.decide(0.0, X_S + 0.1).next_report.capped(0.3))
    parts.append(steered.coords.local_feedback(None, 0.1, law="sat"))
    parts.append(LocalFeedback(None, 0.1, law="sat", u_ref=U_S))      # one offset only
    parts.append(LocalFeedback(K, None, x_ref=X_S))
    return parts


def test_every_steered_or_capped_part_round_trips_through_the_wire() -> None:
    """wire.decode(wire.encode(.)) of a packet carrying each part a steered strategy sends,
    or a capped one, gives the same class, the same fields and the same bytes."""
    for part in _parts():
        slot = ("next_report" if isinstance(part, ReportAt | NoReport | RelativeErrorRule
                                            | PredictionErrorRule)
                else "fallback" if isinstance(part, HoldLast) else "schedule")
        packet = dataclasses.replace(
            ControlPacket(t=0.5, schedule=SCHEDULES["sample-and-hold"], next_report=ReportAt(1.0),
                          reply_to=2, seq=3), **{slot: part})
        data = wire.encode(packet)
        back = wire.decode(data)
        assert isinstance(back, ControlPacket)
        got = getattr(back, slot)
        assert type(got) is type(part) and wire.encode(back) == data
        for f in dataclasses.fields(part):
            a, b = getattr(got, f.name), getattr(part, f.name)
            if isinstance(b, np.ndarray) or isinstance(a, np.ndarray):
                assert np.array_equal(a, b), f.name
            else:
                assert a == b, f.name
        if isinstance(part, LocalFeedback) and part.has_offset:
            assert wire.encode(dataclasses.replace(packet, fallback=part)) is not None


def test_capped_rules_report_by_the_deadline() -> None:
    """capped(t_end): ReportAt(min(t, t_end)); NoReport -> ReportAt(t_end); an event rule gets
    the deadline t_end, its report_time, at which the plant reports ("scheduled") unless the
    event fired before; a capped rule with a later deadline keeps the earlier one."""
    assert ReportAt(5.0).capped(3.0) == ReportAt(3.0)
    late = ReportAt(2.0)
    assert late.capped(3.0) is late
    assert NoReport().capped(3.0) == ReportAt(3.0)
    rule = RelativeErrorRule(np.ones(N), 0.5, 0.1)
    capped = rule.capped(0.35)
    assert capped.deadline == 0.35 and capped.capped(1.0).deadline == 0.35
    assert rule.report_time(0.0) == math.inf and capped.report_time(0.0) == 0.35
    assert capped.report_time(0.5) == 0.5                          # activated after it
    assert RULES["prediction-error"].capped(0.2).deadline == 0.2
    # the plant: the rule does not fire (x = x_ref), the deadline makes it report
    packet = ControlPacket(t=0.0, schedule=SampleAndHold(np.zeros((1, M)), [5.0]),
                           next_report=capped, reply_to=0, seq=0)
    node = PlantNode(N, M, Ledger())
    node.initial_report(0.0, np.ones(N))
    node.receive(wire.decode(wire.encode(packet)), 0.0)
    t, reasons = 0.0, []
    while not reasons:
        t = node.next_action()
        report = node.act(t, np.ones(N))
        if report is not None:
            reasons.append((t, report.reason))
    assert reasons == [(0.35, "scheduled")]
    # ... but the event fires first when x leaves the ball of (2.3)
    node = PlantNode(N, M, Ledger())
    node.initial_report(0.0, np.ones(N))
    node.receive(packet, 0.0)
    assert node.next_action() == pytest.approx(0.1)
    assert node.act(0.1, 3 * np.ones(N)).reason == "event"


def test_the_new_fields_are_checked() -> None:
    """packet_problem names a bad offset, a bad origin and a NaN deadline."""
    s = SampleAndHold(np.zeros((1, M)), [0.1])
    assert packet_problem(ControlPacket(0.0, LocalFeedback(K, x_ref=np.ones(2)), NoReport()),
                          N, M) == "bad local offset"
    assert packet_problem(ControlPacket(0.0, s, ReportAt(1.0),
                                        fallback=LocalFeedback(K, u_ref=[np.nan, 0.0])),
                          N, M) == "bad local offset"
    assert packet_problem(ControlPacket(0.0, s, RelativeErrorRule(np.ones(N), 0.1, 0.1,
                                                                  origin=np.ones(2))),
                          N, M) == "bad reference state"
    assert packet_problem(ControlPacket(0.0, s, RelativeErrorRule(np.ones(N), 0.1, 0.1,
                                                                  deadline=math.nan)),
                          N, M) == "bad deadline"
    assert packet_problem(ControlPacket(0.0, s, RULES["prediction-error"].capped(-math.inf)),
                          N, M) == "bad deadline"


# ---- Tracking on a linear thermal plant ----------------------------------------------------

A = np.array([[-1.0, 0.5], [0.5, -1.5]])
B = np.array([[1.0], [0.2]])
C = np.array([[0.0, 1.0]])
PLANT = apmpc.LinearModel(A, B, C=C, name="thermal")
Q, R = np.eye(2), np.array([[0.05]])
U_MAX = 10.0
STEP = 10.0
DURATION = 20.0
RADIUS = 1e-3


def steady_state(y_ref: float) -> tuple[np.ndarray, np.ndarray]:
    """(x_s, u_s) with A x_s + B u_s = 0, C x_s = y_ref: [A B; C 0] [x_s; u_s] = [0; y_ref]."""
    M_ = np.block([[A, B], [C, np.zeros((1, 1))]])
    z = np.linalg.solve(M_, np.r_[0.0, 0.0, y_ref])
    return z[:2], z[2:]


def _inner(kind: str, u_s: np.ndarray) -> Strategy:
    if kind == "periodic":
        shifted = apmpc.Constraints(2, 1, u_min=-U_MAX - u_s, u_max=U_MAX - u_s)
        return apmpc.PeriodicLinearMPC(PLANT, Q, R, horizon=1.0, delta=0.1,
                                       constraints=shifted)
    return apmpc.EventTriggeredFeedback(PLANT, Q, R)


def _tracking(kind: str, setpoints: tuple[float, ...] = (1.0, 2.0)) -> apmpc.Tracking:
    segments = []
    for i, y in enumerate(setpoints):
        x_s, u_s = steady_state(y)
        segments.append(apmpc.Segment(i * STEP, x_s, u_s, _inner(kind, u_s), y=[y]))
    return apmpc.Tracking(PLANT, segments,
                          constraints=apmpc.Constraints(2, 1, u_min=-U_MAX, u_max=U_MAX))


_RUNS: dict[str, tuple[apmpc.Tracking, apmpc.Result]] = {}


def _run(kind: str) -> tuple[apmpc.Tracking, apmpc.Result]:
    if kind not in _RUNS:
        strategy = _tracking(kind)
        _RUNS[kind] = strategy, apmpc.simulate(PLANT, strategy, [0.0, 0.0], DURATION,
                                               convergence_radius=RADIUS)
    return _RUNS[kind]


@pytest.mark.parametrize("kind", ["periodic", "event"])
def test_the_plant_converges_to_each_setpoint(kind: str) -> None:
    """u_s != 0: before the step at t = 10 the state is at the first x_s, at the end at the
    second, and the input holds the second u_s."""
    res = _run(kind)[1]
    (x1, u1), (x2, u2) = steady_state(1.0), steady_state(2.0)
    assert np.all(u1 != 0) and res.completed and res.failures == []
    before = (res.t > STEP - 1.0) & (res.t < STEP)
    assert np.max(np.linalg.norm(res.x[before] - x1, axis=1)) < 1e-2
    assert np.linalg.norm(res.x[-1] - x2) < RADIUS
    assert np.linalg.norm(res.u[-1] - u2) < 1e-2
    assert np.allclose(C @ res.x[-1], 2.0, atol=RADIUS)
    if kind == "periodic":      # the shifted bounds U - u_s are the plant's U: active, kept
        assert res.metrics["max_constraint_violation"] == 0.0
        assert np.max(res.u) == pytest.approx(U_MAX, abs=1e-9)
    else:                       # (2.2) is unconstrained: the step overshoots the plant's U
        assert res.metrics["max_constraint_violation"] > 0.0


def _at_step(times: list[float]) -> list[float]:
    """The times at the step t = 10, to within the loop's same-instant tolerance (the plant's
    check times carry the rounding of their sums)."""
    return [t for t in times if abs(t - STEP) <= TIME_TOLERANCE]


def test_the_plant_reports_at_the_setpoint_change() -> None:
    """The event-triggered inner rule is capped at t = 10: the plant reports at 10, the
    decision there answers with the second segment, and every report is answered (the ledger
    counts the extra report and packet)."""
    res = _run("event")[1]
    assert len(_at_step(res.report_times)) == 1
    at_step = [d for d in res.decisions if _at_step([d["t"]])]
    assert len(at_step) == 1
    assert np.allclose(at_step[0]["certificate"]["target"]["x_s"], steady_state(2.0)[0])
    before = [d for d in res.decisions if d["t"] < STEP - TIME_TOLERANCE]
    assert all(np.allclose(d["certificate"]["target"]["x_s"], steady_state(1.0)[0])
               for d in before)
    led = res.ledger
    assert led.reports_sent == led.packets_sent == len(res.decisions) \
        == res.metrics["transmissions"]


def test_without_the_cap_the_report_at_the_change_is_missing() -> None:
    """The report at the change comes from the capped rule: with a second segment (here to
    the same target) the plant reports at t = 10; with the first segment alone it does not
    (the inner rule never fires at 10 in this run), and the reports before 10 are the same."""
    strategy = _tracking("event", (1.0, 1.0))      # a "change" to the same target
    res = apmpc.simulate(PLANT, strategy, [0.0, 0.0], DURATION)
    assert len(_at_step(res.report_times)) == 1
    single = _tracking("event", (1.0,))
    res_single = apmpc.simulate(PLANT, single, [0.0, 0.0], DURATION)
    assert _at_step(res_single.report_times) == []
    before = STEP - TIME_TOLERANCE                 # the cap changes nothing before the step
    assert [t for t in res.report_times if t < before] \
        == [t for t in res_single.report_times if t < before]


def test_the_metrics_are_measured_against_the_target() -> None:
    """convergence_time is the second segment's: the first sampled time after the step from
    which ||x - x_s2|| <= radius until the end; terminal_entry_time is the entry into Phi
    around x_s2; segments lists both (the regulation metrics would never converge)."""
    strategy, res = _run("periodic")
    x1, x2 = steady_state(1.0)[0], steady_state(2.0)[0]
    m = res.metrics
    segs = m["segments"]
    assert [s["x_s"] for s in segs] == [x1.tolist(), x2.tolist()]
    assert segs[0]["t_start"] == 0.0 and segs[1]["t_start"] == pytest.approx(STEP, abs=1e-9)
    tc = m["convergence_time"]
    assert tc is not None and STEP < tc < DURATION and tc == segs[1]["convergence_time"]
    err = np.linalg.norm(res.x - x2, axis=1)
    assert np.all(err[res.t >= tc] <= RADIUS) and err[res.t < tc][-1] > RADIUS
    assert segs[0]["convergence_time"] is not None and segs[0]["convergence_time"] < STEP
    entry = m["terminal_entry_time"]
    assert entry == segs[1]["terminal_entry_time"] and STEP <= entry <= tc
    inner2 = strategy.segments[1].strategy
    j = int(np.searchsorted(res.t, entry))
    assert inner2.terminal.contains(res.x[j] - x2) and not inner2.terminal.contains(
        res.x[j - 1] - x2)
    assert segs[0]["terminal_entry_time"] < STEP
    # the same trajectory measured against the origin: no convergence
    assert np.all(np.linalg.norm(res.x[res.t > 5.0], axis=1) > RADIUS)
    event_metrics = _run("event")[1].metrics
    assert event_metrics["terminal_entry_time"] is None
    assert all(s["terminal_entry_time"] is None for s in event_metrics["segments"])


@pytest.mark.parametrize("kind", ["periodic", "event"])
def test_a_single_segment_at_the_origin_is_the_inner_strategy(kind: str) -> None:
    """Tracking with one segment at x_s = u_s = 0 runs exactly as its inner strategy alone:
    the same reports, transmissions, trajectory (to 1e-12) and regulation metrics."""
    x0 = [1.5, -1.0]
    zeros = np.zeros(1)
    inner = _inner(kind, zeros)
    plain = apmpc.simulate(PLANT, inner, x0, DURATION)
    wrapped = apmpc.simulate(PLANT, apmpc.Tracking(PLANT, [apmpc.Segment(0.0, np.zeros(2), zeros,
                                                                         inner)]), x0, DURATION)
    assert wrapped.report_times == plain.report_times
    assert wrapped.metrics["transmissions"] == plain.metrics["transmissions"]
    assert wrapped.t.shape == plain.t.shape
    np.testing.assert_allclose(wrapped.t, plain.t, rtol=0, atol=1e-12)
    np.testing.assert_allclose(wrapped.x, plain.x, rtol=0, atol=1e-12)
    np.testing.assert_allclose(wrapped.u, plain.u, rtol=0, atol=1e-12)
    for key in ("convergence_time", "terminal_entry_time", "measurements", "ocp_solves"):
        assert wrapped.metrics[key] == plain.metrics[key], key
    assert wrapped.strategy == plain.strategy == inner.name
    assert "segments" not in plain.metrics and len(wrapped.metrics["segments"]) == 1


def test_the_wrapper_keeps_the_strategy_contract() -> None:
    """Name, intervals, settings with the targets, constants per segment, solves of the inner
    strategies counted by the controller node, fallback and failure packet translated."""
    strategy, res = _run("periodic")
    assert strategy.name == "periodic" and strategy.terminal is None
    assert strategy.base_interval == 0.1 and strategy.constraints.u_max[0] == U_MAX
    assert res.metrics["ocp_solves"] == len(res.decisions) > 0
    settings = res.settings["strategy"]
    assert [s["t"] for s in settings["segments"]] == [0.0, STEP]
    assert settings["segments"][1]["y"] == [2.0]
    assert settings["segments"][1]["strategy"]["name"] == "periodic"
    assert len(res.constants["segments"]) == 2
    x2, u2 = steady_state(2.0)
    strategy.decide(STEP + 1.0, x2 + 0.1)
    fb = strategy.fallback()
    assert isinstance(fb, LocalFeedback) and np.array_equal(fb.u_ref, u2)
    failure = strategy.failure_packet(STEP + 1.0, x2)
    assert failure.certificate["failure"] and failure.mode == "local"
    assert failure.certificate["target"]["u_s"] == u2.tolist()
    assert np.array_equal(failure.schedule.x_ref, x2)
    early = strategy.failure_packet(STEP - 0.05, x2)               # capped at the change
    assert early.next_report == ReportAt(STEP)
    mixed = apmpc.Tracking(PLANT, [(0.0, _Steady(*steady_state(1.0)), _inner("event", U_S)),
                                   (1.0, _Steady(*steady_state(2.0)), _inner("periodic",
                                                                             U_S[:1]))])
    assert mixed.name == "event-triggered-feedback+periodic" and mixed.base_interval == 0.01


@dataclasses.dataclass
class _Steady:
    """A steady state as the target computation gives it (x_s, u_s; no y)."""

    x_s: np.ndarray
    u_s: np.ndarray


class _Recording(Strategy):
    """An inner strategy that records its resets and decisions (u = -e, report after 0.5)."""

    name = "recording"

    def __init__(self) -> None:
        super().__init__()
        self.model = PLANT
        self.Q, self.R = Q, R
        self.constraints = checked_constraints(PLANT, None)
        self.base_interval = 0.5
        self.resets = 0
        self.seen: list[tuple[float, list[float]]] = []
        self.held: list[list[float]] = []

    def reset(self) -> None:
        super().reset()
        self.resets += 1
        self.seen = []
        self.held = []

    def _decide(self, t: float, x: np.ndarray) -> ControlPacket:
        self.seen.append((t, x.tolist()))
        self.held.append(self.held_error_input().tolist())
        self.warn_once("w", f"warned at {t:g}")
        return hold_packet(t, self.coords.plant_input([-x[0]]), 0.5)


def test_a_new_segment_resets_its_inner_strategy_and_sees_the_error() -> None:
    """The inner strategy decides on e = x - x_s of its segment, is reset the first time it
    decides after a change (not again within its segment), its warnings survive; a report
    interval that would overrun the change is cut at the change."""
    a, b = _Recording(), _Recording()
    x_a, x_b = np.array([1.0, 2.0]), np.array([-1.0, 0.5])
    tracking = apmpc.Tracking(PLANT, [apmpc.Segment(0.0, x_a, [0.5], a),
                                      apmpc.Segment(0.8, x_b, [-0.25], b),
                                      apmpc.Segment(2.0, x_a, [0.5], a)])
    tracking.reset()
    assert (a.resets, b.resets) == (1, 1)
    p0 = tracking.decide(0.0, [1.0, 3.0])
    assert a.seen == [(0.0, [0.0, 1.0])] and p0.next_report == ReportAt(0.5)
    np.testing.assert_array_equal(p0.schedule.values, [[0.5]])
    p1 = tracking.decide(0.5, [2.0, 2.0])
    assert p1.next_report == ReportAt(0.8)                          # capped at the change
    assert p1.certificate["target"] == {"x_s": [1.0, 2.0], "u_s": [0.5], "y": None}
    assert a.resets == 1
    p2 = tracking.decide(0.8, [0.0, 0.0])
    assert b.resets == 2 and b.seen == [(0.8, [1.0, -0.5])]
    assert b.held == [[-0.25]]           # the plant still holds a's u = -0.5: v = -0.5 + 0.25
    np.testing.assert_array_equal(p2.schedule.values, [[-1.25]])    # u_s + (-e_1)
    tracking.decide(1.3, [0.0, 0.0])
    assert b.resets == 2
    tracking.decide(2.0, [1.0, 2.0])
    assert a.resets == 2 and a.seen == [(2.0, [0.0, 0.0])]
    assert tracking.target_at(1.0).tolist() == x_b.tolist()
    assert tracking.target_at(2.0 - 1e-12).tolist() == x_a.tolist()   # within the tolerance
    assert sorted(tracking.warnings) == ["warned at 0", "warned at 0.8", "warned at 2"]
    assert tracking.in_terminal(0.0, x_a) is None


@pytest.mark.parametrize("segments, key", [
    ([], "segments"),
    ([(1.0, _Steady(np.zeros(2), np.zeros(1)), None)], "segments[0].t"),
    ([(0.0, _Steady(np.zeros(3), np.zeros(1)), None)], "segments[0]"),
    ([(0.0, "no steady state", None)], "segments[0]"),
    ([(0.0, _Steady(np.zeros(2), np.zeros(1)), "not a strategy")], "segments[0].strategy"),
])
def test_bad_segments_are_refused(segments: list[Any], key: str) -> None:
    """InputError naming the segment: none, a first start not at 0, a steady state of the wrong
    size or kind, something else than a strategy."""
    with pytest.raises(InputError) as info:
        apmpc.Tracking(PLANT, segments)
    assert info.value.key == key


def test_segments_must_start_at_increasing_times() -> None:
    """A segment starting with or before its predecessor is refused."""
    inner = _Recording()
    with pytest.raises(InputError, match="increasing") as info:
        apmpc.Tracking(PLANT, [apmpc.Segment(0.0, np.zeros(2), [0.0], inner),
                               apmpc.Segment(0.0, np.ones(2), [1.0], inner)])
    assert info.value.key == "segments[1].t"
