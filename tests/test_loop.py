"""The closed loop end to end (simulate) and the plant node's rules, on Example 3.2."""

from __future__ import annotations

import math

import numpy as np
import pytest

from apmpc.errors import SolverFailure
from apmpc.loop.channel import Channel
from apmpc.loop.ledger import Ledger
from apmpc.loop.plant_node import PlantNode
from apmpc.loop.protocol import (
    ControlPacket,
    Hold,
    LocalFeedback,
    NoReport,
    ReportAt,
    SampleAndHold,
)
from apmpc.loop.simulation import simulate
from apmpc.strategies.periodic import PeriodicLinearMPC

Q4, R = np.eye(4), np.array([[0.1]])
X0 = np.array([1.0, 0.0, 0.0, 0.0])
X0_SATURATING = np.array([2.0, 0.0, 0.3, -0.5])
DURATION = 30.0


def _periodic(cart, cart_constraints, cls=PeriodicLinearMPC):
    return cls(cart, Q4, R, horizon=10.0, delta=0.1, constraints=cart_constraints)


def _lossy():
    return {"uplink": Channel(delay=(0.01, 0.05), loss=0.2, seed=1),
            "downlink": Channel(delay=(0.01, 0.05), loss=0.2, seed=1)}


@pytest.fixture(scope="module")
def periodic_run(cart, cart_constraints):
    """Periodic MPC of Example 3.2 (T_p = 10, delta = 0.1, |u| <= 10) over [0, 30]."""
    strategy = _periodic(cart, cart_constraints)
    return strategy, simulate(cart, strategy, X0, DURATION)


@pytest.fixture(scope="module")
def lossy_run(cart, cart_constraints):
    """The same loop over channels with delays in [0.01, 0.05] and 20% loss both ways."""
    strategy = _periodic(cart, cart_constraints)
    return simulate(cart, strategy, X0, DURATION, **_lossy())


def _trapezoid_cost(result, Q, R):
    x, u, t = result.x, result.u, result.t
    run = np.einsum("ij,jk,ik->i", x, Q, x)
    # u[j] is applied on [t_j, t_{j+1}): integrate it exactly, x'Qx by the trapezoid rule
    ucost = np.einsum("ij,jk,ik->i", u[:-1], R, u[:-1]) @ np.diff(t)
    return float(np.sum(0.5 * (run[1:] + run[:-1]) * np.diff(t)) + ucost)


def test_periodic_counts_transmissions_as_the_thesis(periodic_run):
    """Sampling every 0.1 over [0, 30] gives 301 transmission instants (Table 3.2, both ends)
    and one OCP solve per instant; the ledger balances."""
    _, res = periodic_run
    assert res.completed and res.failures == []
    assert res.metrics["transmissions"] == 301
    assert len(res.report_times) == 301
    assert np.allclose(res.report_times, 0.1 * np.arange(301), atol=1e-9)
    assert res.metrics["ocp_solves"] == 301 == res.ledger.ocp_solves
    assert res.ledger.balanced()
    assert res.ledger.reports_sent == res.ledger.packets_sent == 301
    assert res.metrics["measurements"] == 0
    assert res.t[0] == 0.0 and res.t[-1] == pytest.approx(DURATION)
    assert np.all(np.diff(res.t) > 0)


def test_periodic_converges_within_the_input_bound(periodic_run):
    """The state reaches ||x|| <= 1e-3 and stays there; |u| <= 10 throughout."""
    _, res = periodic_run
    assert res.metrics["convergence_time"] is not None
    assert np.linalg.norm(res.x[-1]) <= 1e-3
    assert np.max(np.abs(res.u)) <= 10.0 + 1e-9
    assert res.metrics["max_constraint_violation"] <= 1e-9


def test_periodic_cost_equals_optimal_cost_when_nothing_is_active(periodic_run):
    """From x0 = [1, 0, 0, 0] no input or terminal constraint is ever active, so the MPC is the
    sampled-data LQR (P_f solves the DARE) and the cost of the run is J_1*(x0) = x0'P_f x0 up to
    the tail x(30)'P_f x(30); the recorded (exact) cost also matches a trapezoid rule."""
    strategy, res = periodic_run
    certs = [d["certificate"] for d in res.decisions]
    assert not any(c["terminal_active"] for c in certs)
    assert np.max(np.abs(res.u)) < 10.0 - 1e-3
    J0 = strategy.problem.qp(1).solve(X0).cost
    assert certs[0]["cost"] == pytest.approx(J0, rel=1e-12)
    assert res.metrics["cost"] == pytest.approx(J0, rel=1e-6)
    assert res.metrics["cost"] == pytest.approx(_trapezoid_cost(res, Q4, R), rel=1e-3)


@pytest.mark.parametrize("x0", [X0, X0_SATURATING], ids=["x0", "saturating"])
def test_optimal_cost_decreases_by_the_stage_cost(cart, cart_constraints, x0):
    """With Assumption 3.1, J_1*(x_{k+1}) <= J_1*(x_k) - F(x_k, u_k, delta) along the nominal loop
    (shifted-sequence argument); hence the run's cost is at most J_1*(x0), also when |u| <= 10
    is active."""
    strategy = _periodic(cart, cart_constraints)
    res = simulate(cart, strategy, x0, DURATION)
    certs = [d["certificate"] for d in res.decisions]
    J = np.array([c["cost"] for c in certs])
    F = np.array([c["stage_cost"] for c in certs])
    assert np.all(J[1:] - J[:-1] <= -F[:-1] + 1e-9 * J[0])
    assert res.metrics["cost"] <= J[0] * (1 + 1e-9)
    assert np.max(np.abs(res.u)) <= 10.0 + 1e-9
    assert res.metrics["convergence_time"] is not None
    if x0 is X0_SATURATING:
        assert np.max(np.abs(res.u)) == pytest.approx(10.0)   # the bound is really active


def test_lossy_delayed_channel_run_completes_and_balances(lossy_run):
    """Loss and random delay both ways: the run completes, sent = received + lost in each
    direction, lost reports are retried, and the state still converges without failures."""
    res = lossy_run
    led = res.ledger
    assert res.completed and res.failures == []
    assert led.balanced()
    assert led.reports_sent == led.reports_received + led.reports_lost
    assert led.packets_sent == led.packets_received + led.packets_lost
    assert led.report_retries > 0
    assert led.packets_lost > 0 and led.reports_lost > 0
    assert led.ocp_solves == led.reports_received - led.reports_stale
    assert np.max(np.linalg.norm(res.x, axis=1)) < 5.0
    assert res.metrics["convergence_time"] is not None
    assert np.linalg.norm(res.x[-1]) <= 1e-3
    assert np.max(np.abs(res.u)) <= 10.0 + 1e-9


def test_same_seeds_reproduce_the_run(cart, cart_constraints, lossy_run):
    """Seeded channels make a run reproducible: trajectory, reports and ledger are identical."""
    again = simulate(cart, _periodic(cart, cart_constraints), X0, DURATION, **_lossy())
    assert np.array_equal(again.t, lossy_run.t)
    assert np.array_equal(again.x, lossy_run.x)
    assert np.array_equal(again.u, lossy_run.u)
    assert again.report_times == lossy_run.report_times
    assert again.ledger == lossy_run.ledger
    assert again.metrics["cost"] == lossy_run.metrics["cost"]
    other = simulate(cart, _periodic(cart, cart_constraints), X0, DURATION,
                     uplink=Channel(delay=(0.01, 0.05), loss=0.2, seed=2),
                     downlink=Channel(delay=(0.01, 0.05), loss=0.2, seed=2))
    assert other.ledger != lossy_run.ledger


class _FailsAtFifth(PeriodicLinearMPC):
    """Periodic MPC whose 5th decision raises SolverFailure."""

    calls = 0

    def decide(self, t, x):
        self.calls += 1
        if self.calls == 5:
            raise SolverFailure("injected failure")
        return super().decide(t, x)


@pytest.fixture(scope="module")
def failing_run(cart, cart_constraints):
    strategy = _periodic(cart, cart_constraints, _FailsAtFifth)
    return strategy, simulate(cart, strategy, X0, DURATION)


def test_solver_failure_is_recorded_and_the_run_goes_on(failing_run):
    """A SolverFailure is recorded once with its time and reason; the plant gets the fallback
    (u = K x for one interval), the run completes and converges, the trajectory is intact."""
    strategy, res = failing_run
    assert res.completed
    assert len(res.failures) == 1
    f = res.failures[0]
    assert f["t"] == pytest.approx(0.4)
    assert "SolverFailure" in f["reason"] and "injected failure" in f["reason"]
    assert "local feedback" in f["fallback"]
    bad = [d for d in res.decisions if d["failure"] is not None]
    assert len(bad) == 1 and bad[0]["mode"] == "local"
    assert res.metrics["transmissions"] == 301
    assert res.metrics["ocp_solves"] == 300
    assert res.ledger.balanced()
    # the trajectory is intact: increasing times over [0, 30], finite, converged
    assert res.t[0] == 0.0 and res.t[-1] == pytest.approx(DURATION)
    assert np.all(np.diff(res.t) > 0) and np.all(np.isfinite(res.x))
    assert res.metrics["convergence_time"] is not None
    # on [0.4, 0.5) the plant applied the local controller u = K x(0.4)
    i = int(np.argmin(np.abs(res.t - 0.4)))
    j = int(np.argmin(np.abs(res.t - 0.5)))
    K = strategy.terminal.K
    assert np.allclose(res.u[i:j], K @ res.x[i], rtol=1e-12, atol=1e-12)


def test_failure_fallback_reuses_the_report_sample(failing_run):
    """The local controller starting at the report instant t = 0.4 uses the state sampled for
    that report (plant_node docstring), so the run has no extra plant-side measurement."""
    _, res = failing_run
    assert res.metrics["measurements"] == 0


# ---- plant node -----------------------------------------------------------------------------

def _node():
    ledger = Ledger()
    node = PlantNode(2, 1, ledger)
    node.initial_report(0.0, np.array([1.0, 0.0]))
    return node, ledger


def _hold_packet(values, durations, *, t=0.0, start=None, reply_to=0, rule=None,
                 fallback=None):
    kw = {} if fallback is None else {"fallback": fallback}
    return ControlPacket(t=t, schedule=SampleAndHold(values, durations),
                         next_report=rule or ReportAt(t + sum(durations)), start=start,
                         reply_to=reply_to, seq=reply_to, **kw)


def test_plant_node_applies_a_late_packet_from_its_arrival():
    """A packet arriving after its start is applied from its arrival, with the part of its
    schedule that is still ahead; before it arrives the initial input (0) is held."""
    node, _ = _node()
    law, _ = node.law(0.0)
    assert isinstance(law, Hold) and np.array_equal(law.u, [0.0])
    pkt = _hold_packet([[1.0], [2.0]], [0.1, 0.1])
    assert node.receive(pkt, 0.03)
    law, until = node.law(0.03)
    assert np.array_equal(law.u, [1.0]) and until == pytest.approx(0.1)
    law, until = node.law(0.1)
    assert np.array_equal(law.u, [2.0]) and until == pytest.approx(0.2)
    # arriving after the first hold is over: the second value applies at once
    node2, _ = _node()
    assert node2.receive(_hold_packet([[1.0], [2.0]], [0.1, 0.1]), 0.15)
    law, until = node2.law(0.15)
    assert np.array_equal(law.u, [2.0]) and until == pytest.approx(0.2)


def test_plant_node_keeps_an_early_packet_until_its_start():
    """A packet whose schedule starts later waits: it is activated at its start time."""
    node, _ = _node()
    assert node.receive(_hold_packet([[3.0]], [0.1], start=0.05), 0.02)
    law, _ = node.law(0.02)
    assert np.array_equal(law.u, [0.0])
    assert node.next_action() == pytest.approx(0.05)
    assert node.act(0.05, np.array([1.0, 0.0])) is None
    law, until = node.law(0.05)
    assert np.array_equal(law.u, [3.0]) and until == pytest.approx(0.15)


def test_plant_node_drops_stale_packets():
    """A packet answering an older (or the same) report than the one applied is dropped and
    counted as stale; the applied schedule is unchanged."""
    node, ledger = _node()
    assert node.receive(_hold_packet([[4.0]], [0.1], reply_to=0), 0.0)
    report = node.act(0.1, np.array([1.0, 0.0]))                 # ReportAt(0.1): seq 1
    assert report is not None and report.seq == 1 and report.reason == "scheduled"
    assert node.receive(_hold_packet([[5.0]], [0.1], t=0.1, reply_to=1), 0.12)
    assert not node.receive(_hold_packet([[7.0]], [0.1], reply_to=0), 0.13)
    assert not node.receive(_hold_packet([[8.0]], [0.1], t=0.1, reply_to=1), 0.14)
    assert ledger.packets_stale == 2
    law, _ = node.law(0.14)
    assert np.array_equal(law.u, [5.0])


def _drive(node, until, state):
    """Run the plant node's own timeline: act at every next_action up to ``until``."""
    events = []
    t = 0.0
    for _ in range(10000):
        t = node.next_action()
        if not math.isfinite(t) or t > until + 1e-9:
            break
        report = node.act(t, state(t))
        law, _ = node.law(t)
        events.append((t, report, law))
    return events


def _state(t):
    return np.array([1.0 + t, -2.0 * t])


K2 = np.array([[-0.5, 0.25]])


def test_plant_node_falls_back_to_sampled_local_feedback():
    """When the schedule runs out (NoReport), the fallback u = K x is sampled every period at the
    plant, each sample a counted measurement, with no report."""
    node, ledger = _node()
    pkt = _hold_packet([[1.0]], [0.1], rule=NoReport(), fallback=LocalFeedback(K2, period=0.04))
    node.receive(pkt, 0.0)
    events = _drive(node, 0.3, _state)
    assert all(r is None for _, r, _ in events)
    ticks = [t for t, _, _ in events]
    assert ticks == pytest.approx([0.1, 0.14, 0.18, 0.22, 0.26, 0.30])
    for t, _, law in events:
        assert isinstance(law, Hold)
        assert np.allclose(law.u, K2 @ _state(t))
    assert ledger.measurements == len(ticks)


def test_plant_node_reports_at_schedule_end_and_reuses_that_sample():
    """If the schedule ends before the next report time, the plant reports ("schedule-end") and
    the fallback's first sample is the reported one (not an extra measurement)."""
    node, ledger = _node()
    pkt = _hold_packet([[1.0]], [0.1], rule=ReportAt(1.0),
                       fallback=LocalFeedback(K2, period=0.05))
    node.receive(pkt, 0.0)
    events = _drive(node, 0.25, _state)
    assert events[0][0] == pytest.approx(0.1)
    assert events[0][1] is not None and events[0][1].reason == "schedule-end"
    assert np.allclose(events[0][2].u, K2 @ _state(0.1))
    assert [t for t, _, _ in events] == pytest.approx([0.1, 0.15, 0.2, 0.25])
    assert all(r is None for _, r, _ in events[1:])
    assert ledger.measurements == 3


class _CollapsesAfterTenthDecision(PeriodicLinearMPC):
    """Periodic MPC that, from its 10th decision on, asks for the next report at once."""

    calls = 0

    def decide(self, t, x):
        self.calls += 1
        packet = super().decide(t, x)
        if self.calls < 10:
            return packet
        return ControlPacket(t=t, schedule=packet.schedule, next_report=ReportAt(t),
                             fallback=packet.fallback, certificate=packet.certificate)


def test_decision_rate_guard_stops_a_strategy_that_asks_for_zero_intervals(cart,
                                                                          cart_constraints):
    """A strategy whose intervals collapse to zero cannot spin at one instant: the loop stops
    after 100 decisions within one base interval, says why, keeps the trajectory up to then,
    and the result is marked incomplete."""
    strategy = _periodic(cart, cart_constraints, _CollapsesAfterTenthDecision)
    res = simulate(cart, strategy, X0, DURATION)
    assert not res.completed
    reason = res.failures[-1]["reason"]
    assert reason.startswith("DecisionRateExceeded") and "collapse" in reason
    assert 9 + 98 <= len(res.decisions) <= 9 + 100     # the window holds 100 decisions
    assert res.t[-1] == pytest.approx(0.9)
    assert np.all(np.isfinite(res.x)) and res.x.shape[0] == res.t.shape[0]
    assert len(set(res.report_times)) == 10
